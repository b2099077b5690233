"""The ego vehicle: a kinematic bicycle driven by pure-pursuit lane keeping at a fixed time step.

A smooth, bounded lateral wander is added to the lane centre so that frames carry steering cues
beyond the road's own curvature (a human driver is never exactly centred).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from derain.sim.road import SEGMENT_KINDS, Route
from derain.sim.towns import Town

WHEELBASE_M = 2.9
MAX_ROAD_WHEEL_DEG = 35.0
MAX_ROAD_WHEEL_RATE_DEG_S = 40.0
LATERAL_ACCEL_LIMIT = 2.5  # m/s^2, slows the car for tight corners
SUBSTEPS = 5


def lookahead_m(speed: float) -> float:
    """How far ahead (m) the pure-pursuit controller aims at ``speed`` m/s: its gain on a heading
    error, 2 L / look-ahead, falls as the car goes faster (PilotNet's shift correction uses it)."""
    return max(5.0, 0.9 * speed)


def heading_gain(speed: float) -> float:
    """Road-wheel radians the controller steers per radian of heading error at ``speed`` m/s (small
    angles: atan(2 L sin(a) / d) ~ 2 L a / d)."""
    return 2 * WHEELBASE_M / lookahead_m(speed)


@dataclass(frozen=True)
class EgoState:
    frame: int
    time_s: float
    x: float
    y: float
    yaw_deg: float  # counter-clockwise from +x
    speed: float
    road_wheel_deg: float  # positive = steering right
    curvature: float  # route curvature at the car, 1/m, positive = right
    segment: str


def _wander(s: np.ndarray, rng: np.random.Generator, amplitude: float) -> np.ndarray:
    """A smooth offset in metres: a few sinusoids with periods of 60..400 m, bounded by ``amplitude``."""
    out = np.zeros_like(s)
    weights = []
    for period in (400.0, 170.0, 90.0, 60.0):
        w = rng.uniform(0.4, 1.0)
        weights.append(w)
        out += w * np.sin(2 * np.pi * s / period + rng.uniform(0, 2 * np.pi))
    return amplitude * out / sum(weights)


def lane_centre(town: Town) -> np.ndarray:
    """The ego lane's centre, metres right of the route, per route sample (before the wander).

    A lane change happens smoothly over ~40 m rather than as a jump in the target."""
    route = town.route
    lane = np.array([(d.ego_lane + 0.5) * d.road.lane_width for d in town.spec.districts])[route.district]
    k = 80
    return np.convolve(np.pad(lane, (k // 2, k - k // 2 - 1), mode="edge"), np.ones(k) / k, mode="valid")


def drive(town: Town, frames: int, dt: float, seed: int, wander_m: float = 0.45) -> list[EgoState]:
    """Drive ``frames`` frames along the town's route; deterministic for a given seed."""
    route: Route = town.route
    rng = np.random.default_rng([seed, 17])
    wander = _wander(route.s, rng, wander_m)
    districts = town.spec.districts
    target_lat = lane_centre(town) + wander
    cruise = np.array([d.speed for d in districts])[route.district]
    # slow for curvature ahead: the speed at each sample is capped by the tightest curve within 40 m
    cap = np.sqrt(LATERAL_ACCEL_LIMIT / np.maximum(np.abs(route.curvature), 1e-4))
    ahead = 80
    padded = np.pad(cap, (0, ahead), mode="edge")
    windows = np.lib.stride_tricks.sliding_window_view(padded, ahead + 1)
    speed_limit = np.minimum(cruise, windows.min(axis=1))

    i0 = 0
    x, y = route.point(0.0, float(target_lat[0]))
    yaw = float(route.heading[0])
    v = float(speed_limit[0]) * 0.8
    delta = 0.0
    h = dt / SUBSTEPS
    states: list[EgoState] = []
    near = i0
    for f in range(frames):
        near = route.project(x, y, near)
        states.append(
            EgoState(
                frame=f,
                time_s=round(f * dt, 6),
                x=x,
                y=y,
                yaw_deg=float(np.degrees(yaw)),
                speed=v,
                road_wheel_deg=float(np.degrees(delta)),
                curvature=float(route.curvature[near]),
                segment=SEGMENT_KINDS[int(route.kind[near])],
            )
        )
        for _ in range(SUBSTEPS):
            near = route.project(x, y, near)
            lookahead = lookahead_m(v)
            j = route.index_at(route.s[near] + lookahead)
            tx, ty = route.points(float(target_lat[j]), np.array([j]))[0]
            # angle from the car's heading to the target, positive when the target is to the right
            alpha = np.arctan2(ty - y, tx - x) - yaw
            alpha = -float((alpha + np.pi) % (2 * np.pi) - np.pi)
            dist = float(np.hypot(tx - x, ty - y))
            wanted = np.arctan2(2 * WHEELBASE_M * np.sin(alpha), dist)
            rate = np.radians(MAX_ROAD_WHEEL_RATE_DEG_S) * h
            delta += float(np.clip(wanted - delta, -rate, rate))
            delta = float(np.clip(delta, -np.radians(MAX_ROAD_WHEEL_DEG), np.radians(MAX_ROAD_WHEEL_DEG)))
            v += float(np.clip(speed_limit[near] - v, -3.0 * h, 1.5 * h))
            yaw -= v * np.tan(delta) / WHEELBASE_M * h
            x += v * np.cos(yaw) * h
            y += v * np.sin(yaw) * h
        if near >= len(route.s) - 2:
            raise RuntimeError(f"route of {town.spec.name} too short for {frames} frames")
    return states
