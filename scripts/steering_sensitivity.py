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


def _photometric(**factors: float) -> Transform:
    """The training augmentation's own transform (derain.data.datasets.SteeringAugmentation), so the
    probe changes a frame exactly as ``train-steering --contrast/--saturation`` does."""
    from derain.data.datasets import SteeringAugmentation

    return SteeringAugmentation(**factors).photometric


def _veil(frame: np.ndarray) -> np.ndarray:
    return np.clip(frame.astype(np.float32) * 0.7 + 0.3 * 150, 0, 255).round().astype(np.uint8)


#: name -> a transform of a uint8 HxWx3 frame
TRANSFORMS: dict[str, Transform] = {
    "as recorded": lambda f: f,
    "exposure x0.7": _photometric(brightness=0.7),
    "exposure x1.3": _photometric(brightness=1.3),
    "contrast x0.6": _photometric(contrast=0.6),
    "contrast x1.4": _photometric(contrast=1.4),
    "saturation x0.45": _photometric(saturation=0.45),
    "grey": _photometric(saturation=0.0),
    "veil (0.7 f + 45)": _veil,
}


def sensitivity(steerer, recording, town: str, every: int) -> list[dict]:
    """One row per transform: MAE and mean error (all, straight, gradual turns) in degrees."""
    from derain.experiments.steering import clear_lane_following

    frames, records = clear_lane_following(recording, town, every)
    truth = np.array([r.steering_wheel_deg for r in records])
    straight = np.array([r.segment == "straight" for r in records])
    rows = []
    for name, transform in TRANSFORMS.items():
        predictions = np.array([float(steerer.run(np.ascontiguousarray(transform(f)))) for f in frames])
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
