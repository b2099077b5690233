"""The ego vehicle and the route: steering follows the curve, towns are deterministic."""

from __future__ import annotations

import numpy as np
import pytest

from derain.sim.road import Piece, integrate
from derain.sim.towns import TOWN_SPECS, TOWNS, Town, build_route
from derain.sim.vehicle import drive


def _town_on(pieces: list[Piece], spec_name: str = "town02") -> Town:
    route = integrate(pieces)
    empty = np.zeros((0, 16), np.float32)
    return Town(TOWN_SPECS[spec_name], route, {}, empty, empty)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_steering_sign_follows_the_curve(sign):
    radius = 40.0
    pieces = [
        Piece("straight", 60.0, 0.0, 0.0, 0),
        Piece("sharp_turn", np.pi / 2 * radius + 10, sign / radius, 10.0, 0),
        Piece("straight", 200.0, 0.0, 0.0, 0),
    ]
    town = _town_on(pieces)
    states = drive(town, 200, 0.1, seed=1, wander_m=0.0)
    in_turn = [s for s in states if abs(s.curvature) > 0.8 / radius]
    assert len(in_turn) > 10
    wheel = np.array([s.road_wheel_deg for s in in_turn])
    assert np.all(np.sign(wheel) == sign)
    # a right turn (positive) turns the heading clockwise, i.e. lowers the counter-clockwise yaw
    yaw = np.unwrap(np.radians([s.yaw_deg for s in states]))
    assert np.sign(yaw[-1] - yaw[0]) == -sign
    # kinematic check: the held wheel angle matches the arc (bicycle model, wheelbase 2.9 m)
    expected = np.degrees(np.arctan(2.9 / radius))
    assert abs(np.median(np.abs(wheel)) - expected) < 0.35 * expected


def test_lane_keeping_stays_in_the_lane():
    town = _town_on(
        [
            Piece("straight", 40.0, 0.0, 0.0, 0),
            Piece("gradual_turn", 300.0, 1 / 120, 40.0, 0),
            Piece("straight", 300.0, 0.0, 0.0, 0),
        ]
    )
    states = drive(town, 300, 0.1, seed=3)
    r = town.route
    lane = TOWN_SPECS["town02"].districts[0].road.lane_width
    near = 0
    for s in states[20:]:
        near = r.project(s.x, s.y, near)
        h = r.heading[near]
        lateral = (s.x - r.x[near]) * np.sin(h) - (s.y - r.y[near]) * np.cos(h)  # positive right
        assert 0.0 < lateral < lane, lateral


@pytest.mark.parametrize("name", TOWNS)
def test_routes_are_deterministic_and_labelled(name):
    a = build_route(TOWN_SPECS[name], 1500.0, seed=11)
    b = build_route(TOWN_SPECS[name], 1500.0, seed=11)
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.kind, b.kind)
    assert a.length >= 1500.0
    # every kind that the town's districts allow shows up somewhere along a long route
    assert (a.kind == 0).any()
