"""How well can one frame predict the recorded steering angle? A ceiling from the generator's own state.

PilotNet is judged by its error against the recorded angles of the test town's lane-following frames.
How low that error can go depends on how much of the angle one frame shows. The generator knows the
true state behind every frame, so a regression of the recorded angle on the part of that state a
camera sees (the car's offset from its lane centre, its heading error against the road, the road's
curvature over the next 30 m) tells what a model that read those perfectly from the pixels would
score, without any image at all. The lane centre here leaves out the generator's lateral wander (the
driver's intent, not in the frame). A constant (the training angles' median) is the floor.

    derain experiment steering-ceiling --data data [--every 3] [--json reports/steering_ceiling.json]

The regression is least squares on the training towns' frames, scored on the test towns'
lane-following frames (every ``--every``-th, as `derain experiment steering` picks them); only
recordings made by this project's generator (``meta.json`` ``generator: derain.sim``) carry the state.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

#: route distances ahead of the car at which the road's curvature is read (m): what the frame shows
LOOK_AHEAD_M = (0.0, 5.0, 10.0, 15.0, 20.0, 30.0)

#: where `derain experiment report` looks for the result (beside steering.json)
RESULTS_FILE = "steering_ceiling.json"

#: feature groups, each a superset of the one before, and what they stand for
GROUPS = {
    "curvature": "the road's curvature 0-30 m ahead",
    "geometry": "+ offset from the lane centre and heading error (all in one frame)",
    "speed": "+ the car's speed and its products with the above (not in one frame)",
}


@dataclass(frozen=True)
class TownState:
    """Per frame of one town: the features (columns by group) and the recorded angle."""

    town: str
    frames: np.ndarray  # frame numbers
    lane_following: np.ndarray  # bool: what the steering test scores
    curvature: np.ndarray  # (N, len(LOOK_AHEAD_M)) 1/m
    offset_m: np.ndarray  # right of the lane centre (wander left out)
    heading_error_rad: np.ndarray  # car's heading minus the road's, wrapped to [-pi, pi)
    speed: np.ndarray  # m/s
    steering_deg: np.ndarray  # recorded steering-wheel angle


class CeilingError(ValueError):
    """The recording cannot be analysed (not made by this project's generator, or no frames)."""


def town_state(town: str, frames: int, meta: dict) -> TownState:
    """Drive the town again exactly as the generator did and read its state at every frame."""
    from derain.experiments.steering import lane_following
    from derain.sim.generate import drive_town
    from derain.sim.vehicle import lane_centre

    built, states, records = drive_town(
        town, frames, meta["seed"], meta["dt_s"], meta.get("steering_ratio", 1.0)
    )
    route = built.route
    centre = lane_centre(built)
    kept = {r.frame for r in lane_following(records)}
    near = 0
    offset, heading_error, curvature = [], [], []
    for state in states:
        near = route.project(state.x, state.y, near)
        h = route.heading[near]
        right = (state.x - route.x[near]) * np.sin(h) - (state.y - route.y[near]) * np.cos(h)
        offset.append(right - centre[near])
        heading_error.append((np.radians(state.yaw_deg) - h + np.pi) % (2 * np.pi) - np.pi)
        curvature.append([route.curvature[route.index_at(route.s[near] + d)] for d in LOOK_AHEAD_M])
    return TownState(
        town=town,
        frames=np.array([r.frame for r in records]),
        lane_following=np.array([r.frame in kept for r in records]),
        curvature=np.array(curvature, dtype=np.float64),
        offset_m=np.array(offset),
        heading_error_rad=np.array(heading_error),
        speed=np.array([state.speed for state in states]),
        steering_deg=np.array([r.steering_wheel_deg for r in records]),
    )


def design(state: TownState, group: str) -> np.ndarray:
    """The regression's design matrix (intercept first) of ``group``, a row per frame."""
    if group not in GROUPS:
        raise ValueError(f"unknown feature group {group!r}; choose one of {', '.join(GROUPS)}")
    columns = [np.ones(len(state.frames)), *state.curvature.T]
    if group in ("geometry", "speed"):
        columns += [state.offset_m, state.heading_error_rad]
    if group == "speed":
        columns += [state.speed, *(c * state.speed for c in columns[1:])]
    return np.stack(columns, axis=1)


def ceiling(train: list[TownState], test: list[TownState], every: int = 1) -> dict:
    """MAE on the test towns' lane-following frames of a constant and of each feature group; every
    ``every``-th of those frames, counted over the towns in order, as the steering test picks them."""
    if every < 1:
        raise ValueError(f"every must be at least 1, got {every}")

    def scored(per_town: list[np.ndarray]) -> np.ndarray:
        return np.concatenate([x[s.lane_following] for s, x in zip(test, per_town, strict=True)])[::every]

    truth = scored([s.steering_deg for s in test])
    if truth.size == 0:
        raise CeilingError("the test towns have no lane-following frames")
    labels = np.concatenate([s.steering_deg for s in train])
    result = {
        "test_frames": int(truth.size),
        "train_frames": int(labels.size),
        "label_sd_deg": float(truth.std()),
        "mae_deg": {"constant (training median)": float(np.abs(truth - np.median(labels)).mean())},
    }
    for group in GROUPS:
        x = np.concatenate([design(s, group) for s in train])
        beta, *_ = np.linalg.lstsq(x, labels, rcond=None)
        predicted = scored([design(s, group) for s in test]) @ beta
        result["mae_deg"][group] = float(np.abs(predicted - truth).mean())
    return result


def run(data: Path, every: int = 3, json_out: Path | None = None) -> dict:
    """Read ``data``'s meta.json and frames, analyse its train and test towns, print a table."""
    from derain.data.layout import Recording

    recording = Recording.open(data)
    meta = recording.meta
    if meta.get("generator") != "derain.sim":
        raise CeilingError(
            f"{data}: made by {meta.get('generator')!r}, not this project's generator: no state to read"
        )
    splits = meta["splits"]

    def states(split: str) -> list[TownState]:
        return [town_state(t, len(recording.frames(t)), meta) for t in splits[split]]

    result = ceiling(states("train"), states("test"), every)
    result |= {"data": str(data), "every": every, "test_towns": list(splits["test"])}
    print("\n".join(ceiling_markdown(result)))
    if json_out is not None:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(result, indent=2) + "\n")
    return result


def ceiling_markdown(result: dict) -> list[str]:
    """The result as a short markdown table, for the terminal and reports/README.md."""
    lines = [
        f"{result['test_frames']} lane-following test frames (every {result.get('every', 1)}), recorded "
        f"angles' sd {result['label_sd_deg']:.2f} deg; least squares on {result['train_frames']} "
        "training frames:",
        "",
        "| predictor of the recorded angle | MAE (deg) |",
        "|---|---:|",
    ]
    for name, mae in result["mae_deg"].items():
        lines.append(f"| {name}{': ' + GROUPS[name] if name in GROUPS else ''} | {mae:.2f} |")
    return lines
