"""Seven towns modelled on the paper's CARLA maps, each built deterministically from a seed.

A town is a sequence of districts (road style, scenery style, how often the road turns). The route
is grown piece by piece inside one district after another, then the scenery is placed beside it,
kept off every road surface, and grouped into cells for the renderer.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from derain.sim import meshes as M
from derain.sim.road import Intersection, Piece, RoadStyle, Route, integrate

TOWNS = ("town01", "town02", "town03", "town04", "town05", "town07", "town10")

URBAN = RoadStyle(lanes_per_side=1, lane_width=3.5, centre="double_yellow", sidewalk_width=3.0)
AVENUE = RoadStyle(lanes_per_side=2, lane_width=3.3, centre="double_yellow", sidewalk_width=4.0)
RESIDENTIAL = RoadStyle(lanes_per_side=1, lane_width=3.2, centre="dashed_white", sidewalk_width=2.2)
RURAL = RoadStyle(lanes_per_side=1, lane_width=2.9, centre="dashed_white", sidewalk_width=0.0, shoulder=0.5)
HIGHWAY = RoadStyle(
    lanes_per_side=2, lane_width=3.6, centre="median", sidewalk_width=0.0, guardrail=True, shoulder=1.5
)


@dataclass(frozen=True)
class District:
    """One kind of neighbourhood: its road, how the road bends, and what stands beside it."""

    road: RoadStyle
    ego_lane: int  # 0 = the lane next to the centre line
    speed: float  # cruising speed, m/s
    length: float  # metres of route before the next district
    turns: tuple[float, float, float, float]  # weights: straight, gradual, sharp, intersection
    straight_m: tuple[float, float]
    gradual_radius: tuple[float, float]
    gradual_angle_deg: tuple[float, float]
    sharp_radius: tuple[float, float]
    buildings: str  # "none" | "town" | "urban" | "downtown" | "residential" | "farm" | "commercial"
    building_gap: tuple[float, float]
    street_trees: float  # probability per 12 m per side
    forest: float  # trees per 100 m^2 behind the street
    lights_every: float  # street-light spacing (0 = none)
    roundabouts: float = 0.0  # share of intersections that are roundabouts
    fields: bool = False
    mountains: bool = False
    metro: bool = False
    water_side: int = 0  # -1 left, +1 right, 0 none
    water_from: float = 0.0  # lateral distance where the water starts
    water_to: float = 0.0


@dataclass(frozen=True)
class TownSpec:
    name: str
    districts: tuple[District, ...]
    ground_color: tuple[float, float, float]
    hills_height: float  # height of the distant hill ring, metres


def _d(**kw) -> District:
    base = dict(
        ego_lane=0,
        speed=9.0,
        length=800.0,
        turns=(0.45, 0.25, 0.15, 0.15),
        straight_m=(40, 120),
        gradual_radius=(90, 250),
        gradual_angle_deg=(20, 60),
        sharp_radius=(14, 22),
        buildings="town",
        building_gap=(2, 12),
        street_trees=0.3,
        forest=0.0,
        lights_every=35.0,
    )
    base.update(kw)
    return District(**base)


TOWN_SPECS: dict[str, TownSpec] = {
    "town01": TownSpec(
        "town01",
        (
            _d(
                road=URBAN,
                buildings="town",
                forest=0.35,
                street_trees=0.35,
                water_side=1,
                water_from=28,
                water_to=90,
                length=900,
            ),
            _d(road=URBAN, buildings="town", forest=0.5, street_trees=0.2, building_gap=(8, 30), length=700),
        ),
        (0.34, 0.45, 0.22),
        120.0,
    ),
    "town02": TownSpec(
        "town02",
        (
            _d(
                road=RESIDENTIAL,
                buildings="residential",
                street_trees=0.45,
                forest=0.15,
                speed=8.0,
                turns=(0.4, 0.2, 0.2, 0.2),
                length=1000,
            ),
        ),
        (0.36, 0.47, 0.24),
        80.0,
    ),
    "town03": TownSpec(
        "town03",
        (
            _d(
                road=AVENUE,
                buildings="urban",
                metro=True,
                street_trees=0.25,
                roundabouts=0.4,
                speed=10.0,
                turns=(0.45, 0.2, 0.15, 0.2),
                length=900,
            ),
            _d(road=URBAN, buildings="urban", street_trees=0.3, roundabouts=0.3, length=700),
        ),
        (0.40, 0.42, 0.30),
        100.0,
    ),
    "town04": TownSpec(
        "town04",
        (
            _d(
                road=HIGHWAY,
                ego_lane=1,
                speed=19.0,
                buildings="none",
                mountains=True,
                forest=0.12,
                street_trees=0.0,
                lights_every=0.0,
                turns=(0.4, 0.6, 0.0, 0.0),
                straight_m=(120, 400),
                gradual_radius=(300, 700),
                gradual_angle_deg=(15, 50),
                length=3500,
            ),
            _d(road=URBAN, buildings="town", forest=0.2, street_trees=0.3, length=700),
        ),
        (0.33, 0.42, 0.22),
        420.0,
    ),
    "town05": TownSpec(
        "town05",
        (
            _d(
                road=HIGHWAY,
                ego_lane=1,
                speed=18.0,
                buildings="none",
                forest=0.05,
                street_trees=0.0,
                lights_every=60.0,
                turns=(0.45, 0.55, 0.0, 0.0),
                straight_m=(150, 400),
                gradual_radius=(280, 650),
                gradual_angle_deg=(15, 45),
                length=1800,
            ),
            _d(
                road=RESIDENTIAL,
                buildings="residential",
                street_trees=0.55,
                forest=0.1,
                speed=8.0,
                length=600,
            ),
            _d(road=AVENUE, buildings="commercial", street_trees=0.6, speed=10.0, length=600),
            _d(road=AVENUE, buildings="downtown", street_trees=0.15, speed=10.0, length=600),
        ),
        (0.36, 0.45, 0.25),
        160.0,
    ),
    "town07": TownSpec(
        "town07",
        (
            _d(
                road=RURAL,
                buildings="farm",
                fields=True,
                street_trees=0.25,
                forest=0.04,
                lights_every=0.0,
                speed=9.0,
                turns=(0.3, 0.45, 0.2, 0.05),
                straight_m=(30, 90),
                gradual_radius=(45, 140),
                gradual_angle_deg=(25, 80),
                sharp_radius=(16, 26),
                building_gap=(40, 140),
                length=1200,
            ),
        ),
        (0.42, 0.50, 0.24),
        180.0,
    ),
    "town10": TownSpec(
        "town10",
        (
            _d(
                road=AVENUE,
                buildings="downtown",
                street_trees=0.2,
                water_side=-1,
                water_from=45,
                water_to=3000,
                speed=10.0,
                length=900,
            ),
            _d(road=AVENUE, buildings="downtown", street_trees=0.3, speed=10.0, length=700),
        ),
        (0.42, 0.43, 0.38),
        60.0,
    ),
}


@dataclass
class Town:
    """Everything a worker needs to render and drive a town."""

    spec: TownSpec
    route: Route
    cells: dict[tuple[int, int], np.ndarray]
    static: np.ndarray  # drawn every frame: ground, sea
    hills: np.ndarray  # drawn around the camera: the distant skyline


def town_index(name: str) -> int:
    if name not in TOWN_SPECS:
        raise ValueError(f"unknown town {name!r}; known towns: {', '.join(TOWNS)}")
    return TOWNS.index(name)


# ----------------------------------------------------------------------------------------------- route


def _grow_route(spec: TownSpec, length_needed: float, rng: np.random.Generator) -> tuple[list[Piece], list]:
    pieces: list[Piece] = []
    markers = []  # (piece index, roundabout?)
    heading = 0.0
    total, district_i, district_end = 0.0, 0, spec.districts[0].length
    limit = np.radians(95.0)
    while total < length_needed:
        if total >= district_end:
            district_i = (district_i + 1) % len(spec.districts)
            district_end = total + spec.districts[district_i].length
            # district changes happen at a junction, as when leaving a highway by an exit
            pieces.append(Piece("intersection", 36.0, 0.0, 0.0, district_i))
            markers.append((len(pieces) - 1, False))
            total += 36.0
            continue
        d = spec.districts[district_i]
        kind = rng.choice(4, p=np.asarray(d.turns) / sum(d.turns))
        if pieces and pieces[-1].kind in ("sharp_turn", "intersection") and kind >= 2:
            kind = 0  # never two junction manoeuvres back to back
        if kind == 0:
            length = float(rng.uniform(*d.straight_m))
            pieces.append(Piece("straight", length, 0.0, 0.0, district_i))
        elif kind in (1, 2):
            if kind == 1:
                radius = float(rng.uniform(*d.gradual_radius))
                angle = np.radians(rng.uniform(*d.gradual_angle_deg))
                ramp = min(radius * angle * 0.35, 40.0)
            else:
                radius = float(rng.uniform(*d.sharp_radius))
                angle = np.radians(rng.uniform(75, 95))
                ramp = 6.0
            # turn back toward the main direction when far off it; this keeps the route from crossing itself
            p_right = np.clip(0.5 + heading / limit, 0.1, 0.9)
            sign = 1.0 if rng.random() < p_right else -1.0
            if abs(heading - sign * angle) > limit:
                sign = -sign
            if abs(heading - sign * angle) > limit:
                pieces.append(Piece("straight", float(rng.uniform(*d.straight_m)), 0.0, 0.0, district_i))
                total += pieces[-1].length
                continue
            length = angle * radius + ramp  # each ramp turns half as much as the held arc
            pieces.append(
                Piece("sharp_turn" if kind == 2 else "gradual_turn", length, sign / radius, ramp, district_i)
            )
            heading -= sign * angle
        else:
            roundabout = rng.random() < d.roundabouts
            if roundabout:
                # a chicane around a central island: right in, left around, right out
                r = 16.0
                a = np.radians(30.0)
                for sign, ang in ((1.0, a), (-1.0, 2 * a), (1.0, a)):
                    pieces.append(Piece("intersection", ang * r + 4.0, sign / r, 4.0, district_i))
                markers.append((len(pieces) - 2, True))
            else:
                pieces.append(Piece("intersection", 36.0, 0.0, 0.0, district_i))
                markers.append((len(pieces) - 1, False))
        total += pieces[-1].length if kind != 3 or not markers[-1][1] else sum(p.length for p in pieces[-3:])
    return pieces, markers


def build_route(spec: TownSpec, length_needed: float, seed: int) -> Route:
    rng = np.random.default_rng([seed, town_index(spec.name), 1])
    pieces = [Piece("straight", 60.0, 0.0, 0.0, 0)]  # start on a straight, as a recording does
    grown, markers = _grow_route(spec, length_needed + 200.0, rng)
    pieces += grown
    markers = [(i + 1, r) for i, r in markers]
    route = integrate(pieces)
    starts = np.cumsum([0.0] + [p.length for p in pieces])
    for piece_i, roundabout in markers:
        mid_s = starts[piece_i] + pieces[piece_i].length / 2
        i = route.index_at(mid_s)
        if roundabout:
            d = spec.districts[pieces[piece_i].district]
            r = 1.0 / abs(pieces[piece_i].curvature)
            h = route.heading[i]
            # the island's centre is the left-turn arc's centre of curvature (to the left of the route)
            cx, cy = route.x[i] - r * np.sin(h), route.y[i] + r * np.cos(h)
            island = max(3.0, r - d.road.half_width - 0.5)
            route.intersections.append(
                Intersection(mid_s, float(cx), float(cy), float(h + np.pi / 2), True, island)
            )
        else:
            route.intersections.append(
                Intersection(mid_s, float(route.x[i]), float(route.y[i]), float(route.heading[i] + np.pi / 2))
            )
    return route


# ----------------------------------------------------------------------------------------------- scenery


class _Clearance:
    """Keeps scenery off the roads: distance from points to every road centreline sample."""

    def __init__(self) -> None:
        self.xy: list[np.ndarray] = []
        self.half: list[np.ndarray] = []
        self.occupied: set[tuple[int, int]] = set()

    def add_road(self, xy: np.ndarray, half_width: np.ndarray | float) -> None:
        self.xy.append(np.asarray(xy, dtype=np.float32))
        self.half.append(np.broadcast_to(np.asarray(half_width, dtype=np.float32), (len(xy),)).copy())

    def freeze(self) -> None:
        self._xy = np.concatenate(self.xy)
        self._half = np.concatenate(self.half)
        self._grid: dict[tuple[int, int], np.ndarray] = {}
        keys = np.floor(self._xy / 50.0).astype(np.int64)
        order = np.lexsort((keys[:, 1], keys[:, 0]))
        ks = keys[order]
        change = np.nonzero(np.any(np.diff(ks, axis=0) != 0, axis=1))[0] + 1
        for a, b in zip(np.r_[0, change], np.r_[change, len(ks)], strict=True):
            self._grid[(int(ks[a, 0]), int(ks[a, 1]))] = order[a:b]

    def margin(self, pts: np.ndarray, reach: float = 60.0) -> float:
        """Smallest (distance to a road centre - that road's half width) over ``pts`` (N, 2)."""
        pts = np.asarray(pts, dtype=np.float32).reshape(-1, 2)
        cx, cy = np.floor(pts.mean(axis=0) / 50.0).astype(int)
        span = int(np.ceil(reach / 50.0)) + 1
        idx = [
            self._grid[(cx + i, cy + j)]
            for i in range(-span, span + 1)
            for j in range(-span, span + 1)
            if (cx + i, cy + j) in self._grid
        ]
        if not idx:
            return 1e9
        sel = np.concatenate(idx)
        d = np.sqrt(((pts[:, None, :] - self._xy[None, sel, :]) ** 2).sum(-1)) - self._half[None, sel]
        return float(d.min())

    def footprint_free(self, cx: float, cy: float, radius: float) -> bool:
        r = int(np.ceil(radius / 4.0))
        gx, gy = int(cx // 4), int(cy // 4)
        return all((gx + i, gy + j) not in self.occupied for i in range(-r, r + 1) for j in range(-r, r + 1))

    def occupy(self, cx: float, cy: float, radius: float) -> None:
        r = int(np.ceil(radius / 4.0))
        gx, gy = int(cx // 4), int(cy // 4)
        for i in range(-r, r + 1):
            for j in range(-r, r + 1):
                self.occupied.add((gx + i, gy + j))


def _footprint(cx, cy, heading, length, depth) -> np.ndarray:
    ch, sh = np.cos(heading), np.sin(heading)
    pts = []
    for u in (-0.5, 0.0, 0.5):
        for v in (-0.5, 0.0, 0.5):
            pts.append((cx + u * length * ch - v * depth * sh, cy + u * length * sh + v * depth * ch))
    return np.asarray(pts)


PASTELS = np.array(
    [
        (0.86, 0.80, 0.68),
        (0.78, 0.70, 0.60),
        (0.90, 0.88, 0.82),
        (0.70, 0.55, 0.45),
        (0.62, 0.64, 0.66),
        (0.82, 0.74, 0.58),
        (0.74, 0.78, 0.80),
        (0.66, 0.48, 0.40),
    ]
)
GLASS = np.array([(0.55, 0.62, 0.70), (0.48, 0.55, 0.62), (0.66, 0.68, 0.70), (0.40, 0.46, 0.52)])


class _SceneBuilder:
    def __init__(self, spec: TownSpec, route: Route, rng: np.random.Generator) -> None:
        self.spec, self.route, self.rng = spec, route, rng
        self.cells = M.CellMeshes()
        self.static: list[np.ndarray] = []
        self.clear = _Clearance()
        self.half = np.array([spec.districts[d].road.half_width for d in route.district])
        self.sidewalk = np.array([spec.districts[d].road.sidewalk_width for d in route.district])
        # no sidewalk, curb or rail through a junction box
        self.in_junction = np.zeros(len(route.s), dtype=bool)
        for inter in route.intersections:
            span = 22.0 if inter.roundabout else 12.0
            lo, hi = route.index_at(inter.s - span), route.index_at(inter.s + span)
            self.in_junction[lo : hi + 1] = True

    # -- roads
    def roads(self) -> None:
        r = self.route
        step = 2  # every metre
        idx = np.arange(0, len(r.s), step)
        self.clear.add_road(r.points(0.0, idx), self.half[idx] + self.sidewalk[idx])
        z_road = 0.0
        for d_i, district in enumerate(self.spec.districts):
            road = district.road
            mask = r.district[idx] == d_i
            if not mask.any():
                continue
            for run in _runs(mask):
                ii = idx[run]
                if len(ii) < 2:
                    continue
                ii = np.r_[ii, min(ii[-1] + step, len(r.s) - 1)]
                self._road_strip(ii, road, z_road)
        for inter in r.intersections:
            self._crossroad(inter)

    def _road_strip(self, ii: np.ndarray, road: RoadStyle, z: float) -> None:
        r = self.route
        hw = road.half_width
        left, right = r.points(-hw, ii), r.points(hw, ii)
        zs = np.full((len(ii), 1), z)
        s = r.s[ii]
        centre = {"double_yellow": 1.0, "dashed_white": 0.0, "median": 2.0, "none": 3.0}[road.centre]
        marks = np.where(self.in_junction[ii], 0.0, 1.0)
        extra = np.stack(
            [
                np.full(len(ii), road.lanes_per_side),
                np.full(len(ii), road.lane_width),
                np.full(len(ii), centre),
                marks,
            ],
            axis=1,
        )
        v = M.strip(
            np.hstack([left, zs]),
            np.hstack([right, zs]),
            np.stack([-np.full_like(s, hw), s], 1),
            np.stack([np.full_like(s, hw), s], 1),
            (0.22, 0.22, 0.23),
            M.MAT_ROAD,
            extra,
            up=(0, 0, 1),
        )
        self.cells.add_per_triangle(v)
        sw = road.sidewalk_width
        for side in (-1.0, 1.0):
            for run in _runs(~self.in_junction[ii]):
                jj = ii[run]
                if len(jj) < 2:
                    continue
                if sw > 0:
                    self._sidewalk(jj, side, hw, sw)
                else:
                    self._verge(jj, side, hw)
                if road.guardrail:
                    self._guardrail(jj, side * (hw + 0.5))
        if road.centre == "median":
            for run in _runs(~self.in_junction[ii]):
                jj = ii[run]
                if len(jj) >= 2:
                    self._barrier(jj)

    def _sidewalk(self, jj, side, hw, sw) -> None:
        r = self.route
        s = r.s[jj]
        top = 0.15
        inner, outer = r.points(side * hw, jj), r.points(side * (hw + sw), jj)
        n = len(jj)
        z0, z1 = np.full((n, 1), 0.0), np.full((n, 1), top)
        curb = (0.62, 0.62, 0.60)
        a, b = (np.hstack([inner, z0]), np.hstack([inner, z1]))
        self.cells.add_per_triangle(
            M.strip(a, b, np.stack([s, np.zeros(n)], 1), np.stack([s, np.full(n, top)], 1), curb, M.MAT_PLAIN)
        )
        a, b = np.hstack([inner, z1]), np.hstack([outer, z1])
        self.cells.add_per_triangle(
            M.strip(
                a,
                b,
                np.stack([np.zeros(n), s], 1),
                np.stack([np.full(n, sw), s], 1),
                (0.60, 0.59, 0.56),
                M.MAT_SIDEWALK,
                up=(0, 0, 1),
            )
        )
        a, b = np.hstack([outer, z1]), np.hstack([outer, np.full((n, 1), -0.15)])
        self.cells.add_per_triangle(M.strip(a, b, np.zeros((n, 2)), np.zeros((n, 2)), curb, M.MAT_PLAIN))

    def _verge(self, jj, side, hw) -> None:
        r = self.route
        n = len(jj)
        a = np.hstack([r.points(side * hw, jj), np.zeros((n, 1))])
        b = np.hstack([r.points(side * (hw + 1.5), jj), np.full((n, 1), -0.14)])
        self.cells.add_per_triangle(
            M.strip(a, b, a[:, :2], b[:, :2], (0.42, 0.40, 0.34), M.MAT_GROUND, up=(0, 0, 1))
        )

    def _guardrail(self, jj, lateral) -> None:
        r = self.route
        n = len(jj)
        p = r.points(lateral, jj)
        s = r.s[jj]
        a, b = np.hstack([p, np.full((n, 1), 0.45)]), np.hstack([p, np.full((n, 1), 0.8)])
        self.cells.add_per_triangle(
            M.strip(
                a,
                b,
                np.stack([s, np.zeros(n)], 1),
                np.stack([s, np.full(n, 0.35)], 1),
                (0.72, 0.73, 0.74),
                M.MAT_METAL,
            )
        )
        for k in range(0, n, 4):
            self.cells.add(M.cylinder(p[k, 0], p[k, 1], -0.1, 0.7, 0.08, 0.08, (0.5, 0.5, 0.5), sides=4))

    def _barrier(self, jj) -> None:
        r = self.route
        n = len(jj)
        s = r.s[jj]
        for side in (-1.0, 1.0):
            base = np.hstack([r.points(side * 0.45, jj), np.zeros((n, 1))])
            top = np.hstack([r.points(side * 0.2, jj), np.full((n, 1), 0.85)])
            self.cells.add_per_triangle(
                M.strip(
                    base,
                    top,
                    np.stack([s, np.zeros(n)], 1),
                    np.stack([s, np.full(n, 0.85)], 1),
                    (0.70, 0.69, 0.66),
                    M.MAT_PLAIN,
                )
            )
        a = np.hstack([r.points(-0.2, jj), np.full((n, 1), 0.85)])
        b = np.hstack([r.points(0.2, jj), np.full((n, 1), 0.85)])
        self.cells.add_per_triangle(
            M.strip(a, b, np.zeros((n, 2)), np.zeros((n, 2)), (0.74, 0.73, 0.70), M.MAT_PLAIN, up=(0, 0, 1))
        )

    def _crossroad(self, inter: Intersection) -> None:
        d = self.spec.districts[self.route.district[self.route.index_at(inter.s)]]
        road = URBAN if d.road.centre == "median" else d.road
        hw = road.half_width
        ch, sh = np.cos(inter.heading), np.sin(inter.heading)
        length = 70.0
        t = np.linspace(-length, length, 71)
        if inter.roundabout:
            t = t[np.abs(t) > inter.island_radius + 1.0]
        for part in ([t[t < 0]], [t[t > 0]]) if inter.roundabout else ([t],):
            tt = part[0]
            if len(tt) < 2:
                continue
            cx, cy = inter.x + tt * ch, inter.y + tt * sh
            nx, ny = sh, -ch  # right of the crossing road's direction
            z = np.full((len(tt), 1), -0.01)
            left = np.stack([cx - hw * nx, cy - hw * ny], 1)
            right = np.stack([cx + hw * nx, cy + hw * ny], 1)
            centre = {"double_yellow": 1.0, "dashed_white": 0.0, "none": 3.0}[road.centre]
            # markings and sidewalks only outside the main road: across a junction the route runs through
            # the crossing's centre; around a roundabout it passes beside the island
            clear_of_route = np.abs(tt) if not inter.roundabout else self._distance_to_route(cx, cy, inter.s)
            marks = (clear_of_route > self.half[self.route.index_at(inter.s)] + 3.0).astype(float)
            extra = np.stack(
                [
                    np.full(len(tt), road.lanes_per_side),
                    np.full(len(tt), road.lane_width),
                    np.full(len(tt), centre),
                    marks,
                ],
                1,
            )
            v = M.strip(
                np.hstack([left, z]),
                np.hstack([right, z]),
                np.stack([np.full_like(tt, -hw), tt], 1),
                np.stack([np.full_like(tt, hw), tt], 1),
                (0.22, 0.22, 0.23),
                M.MAT_ROAD,
                extra,
                up=(0, 0, 1),
            )
            self.cells.add_per_triangle(v)
            self.clear.add_road(np.stack([cx, cy], 1), hw + road.sidewalk_width)
            if road.sidewalk_width > 0:
                far = clear_of_route > self.half[self.route.index_at(inter.s)] + road.sidewalk_width + 0.5
                for seg in _runs(far):
                    if len(seg) < 2:
                        continue
                    for side in (-1.0, 1.0):
                        ss = tt[seg]
                        n = len(ss)
                        ix, iy = inter.x + ss * ch + side * hw * nx, inter.y + ss * sh + side * hw * ny
                        ox = inter.x + ss * ch + side * (hw + road.sidewalk_width) * nx
                        oy = inter.y + ss * sh + side * (hw + road.sidewalk_width) * ny
                        top = np.full((n, 1), 0.15)
                        a = np.hstack([np.stack([ix, iy], 1), top])
                        b = np.hstack([np.stack([ox, oy], 1), top])
                        self.cells.add_per_triangle(
                            M.strip(
                                a,
                                b,
                                np.stack([np.zeros(n), ss], 1),
                                np.stack([np.full(n, 3.0), ss], 1),
                                (0.60, 0.59, 0.56),
                                M.MAT_SIDEWALK,
                                up=(0, 0, 1),
                            )
                        )
                        self.cells.add_per_triangle(
                            M.strip(
                                np.hstack([np.stack([ix, iy], 1), np.zeros((n, 1))]),
                                a,
                                np.zeros((n, 2)),
                                np.zeros((n, 2)),
                                (0.62, 0.62, 0.6),
                                M.MAT_PLAIN,
                            )
                        )
        if inter.roundabout:
            self.cells.add(
                M.cylinder(
                    inter.x,
                    inter.y,
                    -0.1,
                    0.2,
                    inter.island_radius,
                    inter.island_radius,
                    (0.62, 0.62, 0.6),
                    sides=20,
                    cap=False,
                )
            )
            self.cells.add(
                M.cylinder(
                    inter.x,
                    inter.y,
                    0.2,
                    0.22,
                    inter.island_radius - 0.3,
                    inter.island_radius - 0.3,
                    (0.30, 0.48, 0.22),
                    sides=20,
                    mat=M.MAT_GROUND,
                    cap=True,
                )
            )
            self.cells.add(
                M.cylinder(inter.x, inter.y, 0.2, 4.5, 0.8, 0.5, (0.7, 0.68, 0.62), sides=8, cap=True)
            )
            self.cells.add(M.blob(inter.x, inter.y, 6.0, 1.8, 1.8, (0.30, 0.45, 0.20), self.rng))
            self.clear.add_road(np.array([[inter.x, inter.y]]), inter.island_radius + 1.0)
        else:
            self._traffic_light(inter)

    def _distance_to_route(self, x: np.ndarray, y: np.ndarray, s: float, span: float = 90.0) -> np.ndarray:
        """Distance from each point to the route's centreline within ``span`` metres of ``s``."""
        r = self.route
        lo, hi = r.index_at(s - span), r.index_at(s + span)
        d2 = (x[:, None] - r.x[None, lo : hi + 1]) ** 2 + (y[:, None] - r.y[None, lo : hi + 1]) ** 2
        return np.sqrt(d2.min(axis=1))

    def _traffic_light(self, inter: Intersection) -> None:
        r = self.route
        hw = self.half[r.index_at(inter.s)]
        cross_hw = 7.0
        s_stop = inter.s - cross_hw - 2.0
        i = r.index_at(s_stop)
        h = r.heading[i]
        px, py = r.point(s_stop, hw + 1.0)
        self.cells.add(M.cylinder(px, py, 0.0, 5.6, 0.12, 0.12, (0.25, 0.26, 0.27), sides=6, mat=M.MAT_METAL))
        # arm reaching over the ego lane, head facing the driver
        ax, ay = r.point(s_stop, hw * 0.4)
        arm = M.box(
            (px + ax) / 2,
            (py + ay) / 2,
            h + np.pi / 2,
            float(np.hypot(ax - px, ay - py)) + 0.2,
            0.15,
            5.3,
            0.15,
            (0.25, 0.26, 0.27),
            mat=M.MAT_METAL,
        )
        self.cells.add(arm)
        head = M.box(ax, ay, h, 0.35, 0.4, 4.1, 1.2, (0.12, 0.12, 0.12), mat=M.MAT_PLAIN)
        self.cells.add(head)
        back = np.array([np.cos(h), np.sin(h)]) * -0.21
        for k, col, mat in (
            (0, (0.15, 0.05, 0.05), M.MAT_PLAIN),
            (1, (0.15, 0.12, 0.03), M.MAT_PLAIN),
            (2, (0.2, 1.0, 0.45), M.MAT_EMISSIVE),
        ):
            z = 5.05 - k * 0.36
            c = np.array([ax, ay]) + back
            nx, ny = -np.sin(h) * 0.12, np.cos(h) * 0.12
            self.cells.add(
                M.quad(
                    (c[0] + nx, c[1] + ny, z - 0.12),
                    (c[0] - nx, c[1] - ny, z - 0.12),
                    (c[0] - nx, c[1] - ny, z + 0.12),
                    (c[0] + nx, c[1] + ny, z + 0.12),
                    col,
                    mat,
                )
            )
        # stop line across the ego's half of the road
        a, b = r.point(s_stop - 0.25, 0.2), r.point(s_stop - 0.25, hw - 0.3)
        c2, d2 = r.point(s_stop + 0.25, hw - 0.3), r.point(s_stop + 0.25, 0.2)
        self.cells.add(
            M.quad(
                (a[0], a[1], 0.01),
                (b[0], b[1], 0.01),
                (c2[0], c2[1], 0.01),
                (d2[0], d2[1], 0.01),
                (0.92, 0.92, 0.9),
                M.MAT_PLAIN,
                normal=(0, 0, 1),
            )
        )

    # -- roadside
    def roadside(self) -> None:
        r = self.route
        self.clear.freeze()
        for d_i, district in enumerate(self.spec.districts):
            mask = r.district == d_i
            for run in _runs(mask):
                if len(run) < 4:
                    continue
                s0, s1 = r.s[run[0]], r.s[run[-1]]
                for side in (-1.0, 1.0):
                    self._street_furniture(district, s0, s1, side)
                    self._buildings(district, s0, s1, side)
                    if district.fields:
                        self._fields(district, s0, s1, side)
                    if district.forest > 0:
                        self._forest(district, s0, s1, side)
                    if district.mountains:
                        self._mountains(district, s0, s1, side)
                if district.metro:
                    self._metro(district, s0, s1)
                if district.water_side:
                    self._water(district, run)

    def _ok(self, pts: np.ndarray, need: float) -> bool:
        return self.clear.margin(pts) >= need

    def _street_furniture(self, d: District, s0: float, s1: float, side: float) -> None:
        r, rng = self.route, self.rng
        hw = d.road.half_width
        sw = d.road.sidewalk_width
        edge = hw + (sw - 0.6 if sw > 0 else 1.2)
        # street lights
        if d.lights_every > 0:
            offset = 0.0 if side > 0 else d.lights_every / 2
            for s in np.arange(s0 + offset + 5, s1, d.lights_every):
                i = r.index_at(s)
                if self.in_junction[i]:
                    continue
                px, py = r.point(s, side * edge)
                if not self._ok([(px, py)], 0.3 - sw):
                    continue
                self._street_light(px, py, r.heading[i], side, hw, edge)
        # street trees
        if d.street_trees > 0 and sw > 0:
            for s in np.arange(s0 + 6, s1, 12.0):
                if rng.random() > d.street_trees:
                    continue
                i = r.index_at(s)
                if self.in_junction[i]:
                    continue
                px, py = r.point(s + rng.uniform(-2, 2), side * (hw + sw * 0.55))
                if self._ok([(px, py)], 0.4 - sw):
                    self._tree(px, py, scale=rng.uniform(0.7, 1.0))
        elif d.street_trees > 0:
            for s in np.arange(s0 + 6, s1, 14.0):
                if rng.random() > d.street_trees:
                    continue
                px, py = r.point(s, side * (hw + rng.uniform(3.5, 9.0)))
                if self._ok([(px, py)], 2.5):
                    self._tree(px, py, scale=rng.uniform(0.8, 1.3))
        # signs
        for s in np.arange(s0 + 20, s1, 90.0):
            if rng.random() > 0.45:
                continue
            i = r.index_at(s)
            if self.in_junction[i]:
                continue
            px, py = r.point(s, side * (edge + 0.3))
            if self._ok([(px, py)], 0.2 - sw):
                self._sign(px, py, r.heading[i], side, large=d.road.centre == "median")

    def _street_light(self, px, py, h, side, hw, edge) -> None:
        pole = (0.45, 0.46, 0.47)
        self.cells.add(M.cylinder(px, py, 0.0, 8.0, 0.13, 0.08, pole, sides=6, mat=M.MAT_METAL))
        reach = min(2.5, edge - hw + 1.5)
        nx, ny = -side * np.sin(h) * -1, side * np.cos(h) * -1  # toward the road
        ex, ey = px + nx * reach, py + ny * reach
        self.cells.add(
            M.box((px + ex) / 2, (py + ey) / 2, h + np.pi / 2, reach, 0.12, 7.85, 0.12, pole, mat=M.MAT_METAL)
        )
        self.cells.add(
            M.box(ex, ey, h + np.pi / 2, 0.9, 0.35, 7.75, 0.18, (0.35, 0.35, 0.36), mat=M.MAT_METAL)
        )

    def _sign(self, px, py, h, side, large=False) -> None:
        rng = self.rng
        col = [(0.75, 0.12, 0.10), (0.12, 0.28, 0.65), (0.92, 0.92, 0.90), (0.10, 0.45, 0.22)][
            rng.integers(4)
        ]
        height = 4.5 if large else 2.3
        size = 2.2 if large else 0.75
        self.cells.add(
            M.cylinder(
                px, py, 0.0, height + size / 2, 0.05, 0.05, (0.55, 0.56, 0.57), sides=4, mat=M.MAT_METAL
            )
        )
        self.cells.add(
            M.box(
                px,
                py,
                h + np.pi / 2,
                size * (1.8 if large else 1.0),
                0.05,
                height - size / 2,
                size,
                col,
                mat=M.MAT_PLAIN,
                roof=False,
            )
        )

    def _tree(self, px, py, scale=1.0, conifer=None) -> None:
        rng = self.rng
        if conifer is None:
            conifer = rng.random() < 0.3
        trunk_h = (2.2 if not conifer else 1.2) * scale
        self.cells.add(
            M.cylinder(px, py, -0.1, trunk_h + 0.8, 0.2 * scale, 0.14 * scale, (0.33, 0.25, 0.18), sides=5)
        )
        g = rng.uniform(0.8, 1.15)
        col = np.array([0.22, 0.38, 0.14]) * g if not conifer else np.array([0.14, 0.28, 0.14]) * g
        if conifer:
            h = rng.uniform(6, 11) * scale
            self.cells.add(
                M.cylinder(px, py, trunk_h, trunk_h + h, 2.0 * scale, 0.0, col, sides=7, mat=M.MAT_FOLIAGE)
            )
        else:
            rx = rng.uniform(2.0, 3.2) * scale
            self.cells.add(M.blob(px, py, trunk_h + rx * 0.9, rx, rx * rng.uniform(0.8, 1.1), col, rng))

    def _buildings(self, d: District, s0: float, s1: float, side: float) -> None:
        if d.buildings == "none":
            return
        r, rng = self.route, self.rng
        hw = d.road.half_width + d.road.sidewalk_width
        s = s0 + rng.uniform(0, 10)
        while s < s1:
            kind = d.buildings
            if kind == "town":
                kind = "residential" if rng.random() < 0.4 else "urban_low"
            length, depth, height, setback = {
                "residential": (
                    rng.uniform(8, 13),
                    rng.uniform(8, 11),
                    rng.uniform(3.0, 6.5),
                    rng.uniform(4, 9),
                ),
                "urban_low": (
                    rng.uniform(10, 22),
                    rng.uniform(10, 16),
                    rng.uniform(6, 14),
                    rng.uniform(0.5, 3),
                ),
                "urban": (rng.uniform(14, 30), rng.uniform(14, 22), rng.uniform(10, 32), rng.uniform(0.5, 2)),
                "commercial": (
                    rng.uniform(12, 28),
                    rng.uniform(12, 20),
                    rng.uniform(5, 16),
                    rng.uniform(0.5, 3),
                ),
                "downtown": (
                    rng.uniform(20, 36),
                    rng.uniform(20, 32),
                    rng.uniform(35, 140),
                    rng.uniform(1, 3),
                ),
                "farm": (rng.uniform(12, 22), rng.uniform(8, 14), rng.uniform(5, 8), rng.uniform(12, 40)),
            }[kind]
            sc = s + length / 2
            i = r.index_at(sc)
            lateral = side * (hw + setback + depth / 2)
            cx, cy = r.point(sc, lateral)
            h = r.heading[i]
            pts = _footprint(cx, cy, h, length, depth)
            if (
                not self.in_junction[i]
                and self._ok(pts, 0.3)
                and self.clear.footprint_free(cx, cy, min(length, depth) / 2)
            ):
                self._building(kind, cx, cy, h, length, depth, height, side)
                self.clear.occupy(cx, cy, max(length, depth) / 2)
            s += length + rng.uniform(*d.building_gap)

    def _building(self, kind, cx, cy, h, length, depth, height, side) -> None:
        rng = self.rng
        if kind == "residential":
            col = PASTELS[rng.integers(len(PASTELS))] * rng.uniform(0.9, 1.05)
            self.cells.add(
                M.box(
                    cx,
                    cy,
                    h,
                    length,
                    depth,
                    -0.2,
                    height + 0.2,
                    col,
                    M.MAT_FACADE,
                    extra=(3.2, 3.0, 0.35, 0.0),
                    roof=False,
                )
            )
            roof_col = [(0.45, 0.22, 0.18), (0.30, 0.30, 0.32), (0.40, 0.32, 0.26)][rng.integers(3)]
            self.cells.add(M.gable_roof(cx, cy, h, length, depth, height, rng.uniform(2.0, 3.5), roof_col))
            for _ in range(rng.integers(0, 3)):
                ox, oy = rng.uniform(-length / 2, length / 2), rng.uniform(-2, 2)
                bx = cx + ox * np.cos(h) - (depth / 2 + 2.5 + oy) * np.sin(h) * -side
                by = cy + ox * np.sin(h) + (depth / 2 + 2.5 + oy) * np.cos(h) * -side
                if self._ok([(bx, by)], 1.5):
                    self.cells.add(M.blob(bx, by, 0.6, 1.0, 0.8, (0.22, 0.36, 0.15), rng))
        elif kind == "farm":
            barn = rng.random() < 0.6
            col = (0.58, 0.16, 0.12) if barn else (0.85, 0.82, 0.74)
            self.cells.add(
                M.box(
                    cx,
                    cy,
                    h,
                    length,
                    depth,
                    -0.2,
                    height,
                    col,
                    M.MAT_FACADE,
                    extra=(6.0, 4.0, 0.15, 0.0),
                    roof=False,
                )
            )
            self.cells.add(
                M.gable_roof(cx, cy, h, length, depth, height - 0.2, depth * 0.35, (0.35, 0.33, 0.32))
            )
            if rng.random() < 0.5:
                sx, sy = cx + (length / 2 + 4) * np.cos(h), cy + (length / 2 + 4) * np.sin(h)
                self.cells.add(
                    M.cylinder(sx, sy, -0.1, 12, 2.5, 2.5, (0.75, 0.76, 0.74), sides=10, mat=M.MAT_METAL)
                )
                self.cells.add(
                    M.cylinder(sx, sy, 12, 14, 2.6, 0.2, (0.55, 0.56, 0.55), sides=10, mat=M.MAT_METAL)
                )
        else:
            if kind == "downtown":
                col = GLASS[rng.integers(len(GLASS))] * rng.uniform(0.9, 1.1)
                extra = (rng.uniform(1.6, 2.6), rng.uniform(3.4, 4.0), rng.uniform(0.7, 0.88), 1.0)
            elif kind == "urban":
                col = PASTELS[rng.integers(len(PASTELS))] * rng.uniform(0.75, 1.0)
                extra = (rng.uniform(2.4, 3.4), 3.4, rng.uniform(0.45, 0.65), 0.0)
            else:
                col = PASTELS[rng.integers(len(PASTELS))] * rng.uniform(0.8, 1.05)
                extra = (rng.uniform(2.6, 3.6), 3.3, rng.uniform(0.35, 0.55), 0.0)
            self.cells.add(
                M.box(
                    cx,
                    cy,
                    h,
                    length,
                    depth,
                    -0.2,
                    height + 0.2,
                    col,
                    M.MAT_FACADE,
                    extra=extra,
                    roof_color=(0.38, 0.38, 0.38),
                )
            )
            if kind == "downtown" and rng.random() < 0.5:
                # a setback tower on the podium
                self.cells.add(
                    M.box(
                        cx,
                        cy,
                        h,
                        length * 0.65,
                        depth * 0.65,
                        height,
                        height * rng.uniform(0.2, 0.5),
                        col * 0.95,
                        M.MAT_FACADE,
                        extra=extra,
                        roof_color=(0.35, 0.35, 0.36),
                    )
                )

    def _fields(self, d: District, s0: float, s1: float, side: float) -> None:
        r, rng = self.route, self.rng
        hw = d.road.half_width + 2.0
        s = s0
        crops = [(0.72, 0.62, 0.30), (0.38, 0.52, 0.20), (0.45, 0.35, 0.24), (0.55, 0.60, 0.25)]
        while s < s1:
            length = rng.uniform(60, 160)
            e = min(s + length, s1)
            ii = np.arange(r.index_at(s), r.index_at(e) + 1, 8)
            if len(ii) >= 2 and np.abs(r.curvature[ii]).max() * 90 < 0.5 and not self.in_junction[ii].any():
                near, far = hw + rng.uniform(1, 4), hw + rng.uniform(50, 110)
                a = np.hstack([r.points(side * near, ii), np.full((len(ii), 1), -0.06)])
                b = np.hstack([r.points(side * far, ii), np.full((len(ii), 1), -0.06)])
                col = crops[rng.integers(len(crops))]
                ang = rng.uniform(0, np.pi)
                extra = (np.cos(ang), np.sin(ang), rng.uniform(1.2, 2.5), 0.0)
                self.static.append(M.strip(a, b, a[:, :2], b[:, :2], col, M.MAT_FIELD, extra, up=(0, 0, 1)))
            s = e + rng.uniform(5, 30)

    def _forest(self, d: District, s0: float, s1: float, side: float) -> None:
        r, rng = self.route, self.rng
        hw = d.road.half_width + d.road.sidewalk_width
        area = (s1 - s0) * 70.0
        n = int(area / 100.0 * d.forest)
        for _ in range(n):
            s = rng.uniform(s0, s1)
            lat = side * (hw + 6 + rng.exponential(25.0))
            px, py = r.point(s, lat)
            if self.clear.footprint_free(px, py, 2.0) and self._ok([(px, py)], 3.0):
                self._tree(px, py, scale=rng.uniform(0.9, 1.6), conifer=rng.random() < 0.5)

    def _mountains(self, d: District, s0: float, s1: float, side: float) -> None:
        r, rng = self.route, self.rng
        for s in np.arange(s0, s1, 120.0):
            radius = rng.uniform(70, 220)
            lat = side * (d.road.half_width + radius * rng.uniform(1.0, 1.5) + 15)
            px, py = r.point(s + rng.uniform(-50, 50), lat)
            if self.clear.margin(np.array([[px, py]]), reach=radius + 100) < radius * 0.95 + 8:
                continue
            self.static.append(_hill(px, py, radius, radius * rng.uniform(0.35, 0.7), rng))

    def _metro(self, d: District, s0: float, s1: float) -> None:
        r = self.route
        lat = d.road.half_width + d.road.sidewalk_width + 5.0
        ii = np.arange(r.index_at(s0), r.index_at(s1) + 1, 4)
        ok = np.array([self.clear.margin(r.points(lat, np.array([i])), 30) > 3.5 for i in ii])
        for run in _runs(ok):
            jj = ii[run]
            if len(jj) < 6:
                continue
            n = len(jj)
            s = r.s[jj]
            for la, lb, za, zb, up in (
                (lat - 3, lat + 3, 7.0, 7.0, (0, 0, -1)),
                (lat - 3, lat - 3, 7.0, 8.4, None),
                (lat + 3, lat + 3, 7.0, 8.4, None),
                (lat - 3, lat + 3, 8.4, 8.4, (0, 0, 1)),
            ):
                a = np.hstack([r.points(la, jj), np.full((n, 1), za)])
                b = np.hstack([r.points(lb, jj), np.full((n, 1), zb)])
                self.cells.add_per_triangle(
                    M.strip(
                        a,
                        b,
                        np.stack([s, np.zeros(n)], 1),
                        np.stack([s, np.ones(n)], 1),
                        (0.62, 0.61, 0.58),
                        M.MAT_PLAIN,
                        up=up,
                    )
                )
            for k in range(0, n, 6):
                px, py = r.points(lat, jj[k : k + 1])[0]
                self.cells.add(
                    M.box(px, py, r.heading[jj[k]], 1.2, 1.8, -0.1, 7.1, (0.6, 0.59, 0.56), M.MAT_PLAIN)
                )
            for la in (lat - 2.2, lat + 2.2):  # rails
                a = np.hstack([r.points(la, jj), np.full((n, 1), 8.4)])
                b = np.hstack([r.points(la, jj), np.full((n, 1), 8.6)])
                self.cells.add_per_triangle(
                    M.strip(a, b, np.zeros((n, 2)), np.zeros((n, 2)), (0.35, 0.33, 0.30), M.MAT_METAL)
                )

    def _water(self, d: District, run: np.ndarray) -> None:
        r = self.route
        ii = run[::8]
        if len(ii) < 2:
            return
        side = d.water_side
        hw = d.road.half_width + d.road.sidewalk_width
        a = np.hstack([r.points(side * (hw + d.water_from), ii), np.full((len(ii), 1), -0.05)])
        b = np.hstack([r.points(side * (hw + d.water_to), ii), np.full((len(ii), 1), -0.05)])
        self.static.append(M.strip(a, b, a[:, :2], b[:, :2], (0.10, 0.22, 0.30), M.MAT_WATER, up=(0, 0, 1)))
        # a low embankment wall along the shore
        e = np.hstack([r.points(side * (hw + d.water_from), ii), np.full((len(ii), 1), 0.3)])
        f = np.hstack([r.points(side * (hw + d.water_from), ii), np.full((len(ii), 1), -0.6)])
        self.static.append(
            M.strip(e, f, np.zeros((len(ii), 2)), np.zeros((len(ii), 2)), (0.55, 0.53, 0.50), M.MAT_PLAIN)
        )


def _hill(cx, cy, radius, height, rng, rings=6, sides=16) -> np.ndarray:
    rr = np.linspace(0, 1, rings + 1)
    ang = np.linspace(0, 2 * np.pi, sides + 1)
    noise = 1.0 + 0.25 * rng.standard_normal((rings + 1, sides + 1))
    noise[:, -1] = noise[:, 0]
    noise[0, :] = 1.0
    R, A = np.meshgrid(rr, ang, indexing="ij")
    z = height * (1 - R**2) ** 1.5 * noise - 0.3
    z[-1, :] = -0.3
    P = np.stack([cx + R * radius * np.cos(A), cy + R * radius * np.sin(A), z], axis=-1)
    a, b, c, d = P[:-1, :-1], P[1:, :-1], P[1:, 1:], P[:-1, 1:]
    tris = np.stack([a, b, c, a, c, d], axis=2).reshape(-1, 3, 3)
    n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-9
    n[n[:, 2] < 0] *= -1
    pos = tris.reshape(-1, 3)
    col = (0.30, 0.36, 0.20)
    return M._vertices(pos, np.repeat(n, 3, axis=0), col, pos[:, :2], M.MAT_GROUND, (1.0, 0, 0, 0))


def _hill_ring(height: float, rng: np.random.Generator, radius=1600.0, sides=180) -> np.ndarray:
    """A ring of hills on the horizon, drawn centred on the camera so it never gets closer."""
    ang = np.linspace(0, 2 * np.pi, sides + 1)
    prof = np.zeros(sides + 1)
    for k in (2, 3, 5, 9, 17, 31):
        prof += rng.uniform(0.3, 1.0) / k**0.6 * np.sin(k * ang + rng.uniform(0, 2 * np.pi))
    prof = height * (0.55 + 0.45 * prof / np.abs(prof).max())
    prof[-1] = prof[0]
    inner = np.stack([radius * np.cos(ang), radius * np.sin(ang), prof], 1)
    outer = np.stack([(radius + 400) * np.cos(ang), (radius + 400) * np.sin(ang), np.full_like(ang, -5.0)], 1)
    base = np.stack([radius * 0.9 * np.cos(ang), radius * 0.9 * np.sin(ang), np.full_like(ang, -5.0)], 1)
    col = (0.33, 0.40, 0.36)
    return np.concatenate(
        [
            M.strip(base, inner, base[:, :2], inner[:, :2], col, M.MAT_GROUND, (2.0, 0, 0, 0)),
            M.strip(inner, outer, inner[:, :2], outer[:, :2], col, M.MAT_GROUND, (2.0, 0, 0, 0)),
        ]
    )


def _runs(mask: np.ndarray) -> list[np.ndarray]:
    """Index arrays of the consecutive True runs of ``mask``."""
    idx = np.nonzero(mask)[0]
    if len(idx) == 0:
        return []
    breaks = np.nonzero(np.diff(idx) > 1)[0] + 1
    return np.split(idx, breaks)


def build_town(name: str, seed: int, route_length: float) -> Town:
    """Build a town's route and scenery; identical for identical (name, seed, route_length)."""
    spec = TOWN_SPECS[name] if name in TOWN_SPECS else None
    if spec is None:
        raise ValueError(f"unknown town {name!r}; known towns: {', '.join(TOWNS)}")
    route = build_route(spec, route_length, seed)
    rng = np.random.default_rng([seed, town_index(name), 2])
    builder = _SceneBuilder(spec, route, rng)
    builder.roads()
    builder.roadside()
    x0, x1 = route.x.min() - 3000, route.x.max() + 3000
    y0, y1 = route.y.min() - 3000, route.y.max() + 3000
    ground = M.quad(
        (x0, y0, -0.15),
        (x1, y0, -0.15),
        (x1, y1, -0.15),
        (x0, y1, -0.15),
        spec.ground_color,
        M.MAT_GROUND,
        uv=[(x0, y0), (x1, y0), (x1, y1), (x0, y1)],
        normal=(0, 0, 1),
    )
    static = np.concatenate([ground, *builder.static]) if builder.static else ground
    hills = _hill_ring(spec.hills_height, np.random.default_rng([seed, town_index(name), 3]))
    return Town(
        spec=spec,
        route=route,
        cells=builder.cells.cells(),
        static=np.ascontiguousarray(static),
        hills=np.ascontiguousarray(hills),
    )


def route_length_for(name: str, frames: int, dt: float) -> float:
    """Metres of route a recording of ``frames`` frames needs (with slack for slow corners)."""
    spec = TOWN_SPECS[name]
    top = max(d.speed for d in spec.districts)
    return frames * dt * top * 1.05 + 100.0
