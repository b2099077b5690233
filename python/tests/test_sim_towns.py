"""Towns: built deterministically, with the listed features, and nothing standing on the road."""

from __future__ import annotations

import numpy as np
import pytest

from derain.sim import meshes as M
from derain.sim.towns import TOWN_SPECS, build_town


def _all_vertices(town) -> np.ndarray:
    return np.concatenate([*town.cells.values(), town.static])


@pytest.fixture(scope="module", params=["town02", "town10", "town07"])
def town(request):
    return build_town(request.param, seed=3, route_length=700.0)


def _margin_to_road(town, pts: np.ndarray) -> np.ndarray:
    """For each point: distance to the route's centreline minus the road's half-width there."""
    r = town.route
    half = np.array([town.spec.districts[d].road.half_width for d in r.district])
    idx = np.arange(0, len(r.s), 4)
    margin = np.full(len(pts), np.inf)
    for chunk in np.array_split(idx, max(1, len(idx) // 200)):
        d = (
            np.hypot(pts[:, None, 0] - r.x[None, chunk], pts[:, None, 1] - r.y[None, chunk])
            - half[None, chunk]
        )
        margin = np.minimum(margin, d.min(axis=1))
    return margin


def test_buildings_and_poles_stay_off_the_road(town):
    v = _all_vertices(town)
    low = v[:, 2] < 2.5  # tree crowns and signal arms may reach over the road higher up
    walls = v[(v[:, 11] == M.MAT_FACADE) & low]
    poles = v[(v[:, 11] == M.MAT_METAL) & low]  # street lights, signs, guardrails
    for solid in (walls, poles):
        if len(solid):
            assert _margin_to_road(town, solid[:, :2]).min() > 0.0


def test_town_has_its_features(town):
    mats = set(np.unique(_all_vertices(town)[:, 11]).astype(int))
    assert {M.MAT_ROAD, M.MAT_GROUND, M.MAT_FOLIAGE, M.MAT_METAL} <= mats  # road, terrain, trees, poles
    spec = TOWN_SPECS[town.spec.name]
    if any(d.water_side for d in spec.districts):
        assert M.MAT_WATER in mats
    if any(d.fields for d in spec.districts):
        assert M.MAT_FIELD in mats
    if any(d.buildings != "none" for d in spec.districts):
        assert M.MAT_FACADE in mats
    assert len(town.hills) > 0  # the distant skyline


def test_same_seed_same_geometry():
    a = build_town("town01", seed=9, route_length=150.0)
    b = build_town("town01", seed=9, route_length=150.0)
    assert a.cells.keys() == b.cells.keys()
    for key in a.cells:
        np.testing.assert_array_equal(a.cells[key], b.cells[key])
    c = build_town("town01", seed=10, route_length=150.0)
    assert not np.array_equal(_all_vertices(a)[:1000], _all_vertices(c)[:1000])
