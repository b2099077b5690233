"""How a steering model's predictions move when only the photometry of a clear frame changes.

A PilotNet should steer by the road's geometry; a global change of exposure, contrast or colour
leaves the road where it is, so every row here would ideally match the first. For each town, every
``--every``-th lane-following clear frame is transformed and steered, and the error against the
recorded angle is summarised: MAE, its mean (the signed offset: positive = further right than
recorded), and that mean on straight road and in gradual turns.

    PYTHONPATH=python .venv/bin/python scripts/steering_sensitivity.py \
        --model models/pilotnet.onnx --data data --towns town02 town05
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

import numpy as np

Transform = Callable[[np.ndarray], np.ndarray]


def _grey(frame: np.ndarray) -> np.ndarray:
    return frame.mean(axis=2, keepdims=True)


#: name -> a transform of a float32 HxWx3 frame in 0..255 (clipped and rounded afterwards)
TRANSFORMS: dict[str, Transform] = {
    "as recorded": lambda f: f,
    "exposure x0.7": lambda f: f * 0.7,
    "exposure x1.3": lambda f: f * 1.3,
    "contrast x0.6": lambda f: (f - f.mean()) * 0.6 + f.mean(),
    "contrast x1.4": lambda f: (f - f.mean()) * 1.4 + f.mean(),
    "saturation x0.45": lambda f: f * 0.45 + _grey(f) * 0.55,
    "grey": lambda f: np.repeat(_grey(f), 3, axis=2),
    "veil (0.7 f + 45)": lambda f: f * 0.7 + 0.3 * 150,
}


def sensitivity(steerer, recording, town: str, every: int) -> list[dict]:
    """One row per transform: MAE and mean error (all, straight, gradual turns) in degrees."""
    from derain import contract
    from derain.experiments.steering import lane_following

    records = lane_following(recording.frames(town))[::every]
    if not records:
        raise ValueError(f"{recording.root / town} has no lane-following frames")
    frames = [
        contract.prepare_frame(recording.load_image(town, "clear", r.frame)).astype(np.float32)
        for r in records
    ]
    truth = np.array([r.steering_wheel_deg for r in records])
    straight = np.array([r.segment == "straight" for r in records])
    rows = []
    for name, transform in TRANSFORMS.items():
        predictions = np.array(
            [float(steerer.run(np.clip(transform(f), 0, 255).round().astype(np.uint8))) for f in frames]
        )
        error = predictions - truth
        rows.append(
            {
                "town": town,
                "transform": name,
                "frames": len(records),
                "mae": float(np.abs(error).mean()),
                "mean": float(error.mean()),
                "mean_straight": float(error[straight].mean()) if straight.any() else float("nan"),
                "mean_turn": float(error[~straight].mean()) if (~straight).any() else float("nan"),
            }
        )
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="models/pilotnet.onnx", help="the steering model (ONNX)")
    parser.add_argument("--data", default="data", help="recording folder")
    parser.add_argument(
        "--towns", nargs="+", default=None, help="default: the recording's val and test towns"
    )
    parser.add_argument("--every", type=int, default=3, help="every K-th lane-following frame (default 3)")
    parser.add_argument("--backend", default="onnxruntime", choices=["rust", "onnxruntime"])
    args = parser.parse_args()
    if args.every < 1:
        parser.error(f"--every must be at least 1, got {args.every}")

    from derain.data.datasets import open_recording
    from derain.experiments import engines

    steerer = engines.load(args.model, "steering", args.backend, threads=1)
    recording = open_recording(args.data)
    towns = args.towns or [*recording.split_towns("val"), *recording.split_towns("test")]
    print(f"{args.model} on {args.data}, every {args.every} lane-following clear frame(s), degrees\n")
    print("| town | frames | transform | MAE | mean error | mean, straight | mean, gradual turns |")
    print("|---|---:|---|---:|---:|---:|---:|")
    for town in towns:
        for row in sensitivity(steerer, recording, town, args.every):
            print(
                f"| {row['town']} | {row['frames']} | {row['transform']} | {row['mae']:.2f} | "
                f"{row['mean']:+.2f} | {row['mean_straight']:+.2f} | {row['mean_turn']:+.2f} |"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
