"""PSNR of each deraining model in three bands of frame rows: above, on and below PilotNet's road crop.

A loss that works through the steering network (``derain train --steering-weight``) has gradients
only on the road crop's rows, while the weights it moves are shared by the whole frame: this says
where a model's PSNR is lost or won. Frames are prepared by the contract and derained by the Rust
engine, as ``derain experiment real`` does; each band's PSNR is that of its mean MSE over the frames.

    .venv/bin/python scripts/row_bands.py --data data --town town05 --every 5 \\
        --model shipped=models/derain.onnx --model w16rs=runs/product-w16rs/derain.onnx
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def band_psnrs(
    recording, town: str, weather: str, engines: dict, frames: list[int], bands: list[tuple[int, int]]
):
    """Per model, the PSNR (dB) of each band of rows over ``frames`` (PSNR of the mean MSE)."""
    from derain import contract

    sums = {name: np.zeros(len(bands)) for name in engines}
    for frame in frames:
        rainy = contract.prepare_frame(recording.load_image(town, weather, frame))
        clear = contract.prepare_frame(recording.load_image(town, "clear", frame)).astype(np.float64)
        for name, engine in engines.items():
            derained = engine.run(rainy).astype(np.float64)
            for b, (top, bottom) in enumerate(bands):
                sums[name][b] += float(((derained[top:bottom] - clear[top:bottom]) ** 2).mean())
    return {name: 10.0 * np.log10(255.0**2 * len(frames) / s) for name, s in sums.items()}


def main() -> int:
    from derain import contract
    from derain.data.layout import Recording
    from derain.experiments import engines

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True, help="a recording (derain data generate)")
    parser.add_argument("--town", required=True, help="a town of the recording, e.g. town05")
    parser.add_argument("--model", action="append", required=True, metavar="NAME=FILE", help="repeat")
    parser.add_argument("--every", type=int, default=5, help="one frame in every N (default 5)")
    args = parser.parse_args()

    loaded = {}
    for spec in args.model:
        name, sep, path = spec.partition("=")
        if not sep or not name or not path:
            parser.error(f"--model {spec!r}: expected NAME=FILE")
        try:
            loaded[name] = engines.load(path, "derain", "rust", threads=1)
        except engines.EngineError as exc:
            parser.error(str(exc))
    recording = Recording.open(args.data)
    frames = [record.frame for record in recording.frames(args.town)][:: args.every]
    top, bottom = contract.road_rows()
    bands = [(0, top), (top, bottom), (bottom, 256)]
    print(
        f"{args.data}/{args.town}, {len(frames)} frames; bands of rows: {bands} (the road crop is the middle one)"
    )
    for weather in ("heavy_rain", "light_rain"):
        for name, psnrs in band_psnrs(recording, args.town, weather, loaded, frames, bands).items():
            cells = ", ".join(f"rows {a}-{b}: {p:.2f} dB" for (a, b), p in zip(bands, psnrs, strict=True))
            print(f"{weather:>10} {name:>10}: {cells}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
