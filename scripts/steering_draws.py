"""Clear-frame steering error of one or more PilotNets on several recordings' towns, pooled.

The steering test scores PilotNet on one recording's test town: 84 lane-following frames at
``--every 3``, whose route (how many gradual turns, how much highway) decides the ranking of two
steering models as much as the models do (pilotnet-v5 against v8: 2.98 deg against 3.62 there,
2.98 against 2.76 pooled over five draws of the same town). This scores each model on every
lane-following clear frame of each ``--town ROOT:TOWN`` (any recording, e.g. more seeds of the
test town: ``derain data generate --preset cpu --seed 19 --towns town05 --out data/test-s19``) and
pools them: MAE, the signed mean error (positive = further right than recorded) and that mean on
straight road, per town and pooled.

    PYTHONPATH=python .venv/bin/python scripts/steering_draws.py \
        --model models/pilotnet.onnx runs/pilotnet-v9/pilotnet.onnx \
        --town data:town05 data/extra-s7:town05 data/test-s19:town05
"""

from __future__ import annotations

import argparse

import numpy as np


def town_frames(root: str, town: str, every: int) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    """The prepared clear frames of a town's lane-following frames, their angles and straight flags."""
    from derain.data.datasets import open_recording
    from derain.experiments.steering import clear_lane_following

    frames, records = clear_lane_following(open_recording(root), town, every)
    angles = np.array([r.steering_wheel_deg for r in records])
    straight = np.array([r.segment == "straight" for r in records])
    return frames, angles, straight


def summary(error: np.ndarray, straight: np.ndarray) -> str:
    on_straight = f"{error[straight].mean():+.2f}" if straight.any() else "—"
    return f"{np.abs(error).mean():.2f} ({error.mean():+.2f}, straight {on_straight})"


def parse_town(text: str) -> tuple[str, str]:
    root, sep, town = text.rpartition(":")
    if not sep or not root or not town:
        raise argparse.ArgumentTypeError(f"expected ROOT:TOWN (e.g. data:town05), got {text!r}")
    return root, town


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", nargs="+", required=True, help="steering models (ONNX)")
    parser.add_argument("--town", nargs="+", type=parse_town, required=True, help="ROOT:TOWN, one or more")
    parser.add_argument("--every", type=int, default=1, help="every K-th lane-following frame (default 1)")
    parser.add_argument("--backend", default="onnxruntime", choices=["rust", "onnxruntime"])
    args = parser.parse_args()
    if args.every < 1:
        parser.error(f"--every must be at least 1, got {args.every}")

    from derain.experiments import engines

    towns = [(root, town, *town_frames(root, town, args.every)) for root, town in args.town]
    sizes = ", ".join(f"{root}:{town} {len(frames)}" for root, town, frames, _, _ in towns)
    print(
        f"lane-following clear frames (every {args.every}): {sizes}; degrees: MAE (mean error, on straight road)\n"
    )
    print("| model | " + " | ".join(f"{root}:{town}" for root, town, *_ in towns) + " | pooled |")
    print("|---|" + "---:|" * (len(towns) + 1))
    for path in args.model:
        steerer = engines.load(path, "steering", args.backend, threads=1)
        cells, errors, flags = [], [], []
        for _, _, frames, angles, straight in towns:
            predictions = np.array([float(steerer.run(np.ascontiguousarray(f))) for f in frames])
            cells.append(summary(predictions - angles, straight))
            errors.append(predictions - angles)
            flags.append(straight)
        cells.append(summary(np.concatenate(errors), np.concatenate(flags)))
        print(f"| {path} | " + " | ".join(cells) + " |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
