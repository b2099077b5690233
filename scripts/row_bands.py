"""PSNR of each deraining model in three bands of frame rows: above, on and below PilotNet's road crop.

A loss that works through the steering network (``derain train --steering-weight``) has gradients
only on the road crop's rows, while the weights it moves are shared by the whole frame: this says
where a model's PSNR is lost or won. Frames are prepared by the contract, run through onnxruntime
(one thread) and rounded to 8 bits as the service does; the bands' PSNR is of their mean MSE.

    .venv/bin/python scripts/row_bands.py --data data --town town05 --every 5 \\
        --model shipped=models/derain.onnx --model w16rs=runs/product-w16rs/derain.onnx
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def band_psnrs(
    sessions: dict, rainy_paths: list[Path], clear_paths: list[Path], bands: list[tuple[int, int]]
):
    """Per model, the PSNR (dB) of each band over all frames (PSNR of the mean MSE)."""
    from PIL import Image

    from derain.contract import prepare_frame

    sums = {name: np.zeros(len(bands)) for name in sessions}
    for rainy_path, clear_path in zip(rainy_paths, clear_paths, strict=True):
        rainy = prepare_frame(np.asarray(Image.open(rainy_path).convert("RGB")))
        clear = prepare_frame(np.asarray(Image.open(clear_path).convert("RGB"))).astype(np.float32) / 255.0
        x = (rainy.astype(np.float32) / 255.0).transpose(2, 0, 1)[None]
        for name, session in sessions.items():
            y = session.run(None, {session.get_inputs()[0].name: x})[0][0].transpose(1, 2, 0)
            y = np.round(np.clip(y, 0.0, 1.0) * 255.0) / 255.0
            for b, (top, bottom) in enumerate(bands):
                sums[name][b] += float(((y[top:bottom] - clear[top:bottom]) ** 2).mean())
    return {name: 10.0 * np.log10(len(rainy_paths) / s) for name, s in sums.items()}


def main() -> int:
    import onnxruntime as ort

    from derain import contract

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True, help="a recording (derain data generate)")
    parser.add_argument("--town", required=True, help="a town of the recording, e.g. town05")
    parser.add_argument("--model", action="append", required=True, metavar="NAME=FILE", help="repeat")
    parser.add_argument("--every", type=int, default=5, help="one frame in every N (default 5)")
    args = parser.parse_args()

    crop = contract.default_contract("steering")["road_crop"]
    top, bottom = crop["top"], crop["top"] + crop["height"]
    bands = [(0, top), (top, bottom), (bottom, 256)]
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    sessions = {}
    for spec in args.model:
        name, sep, path = spec.partition("=")
        if not sep or not Path(path).is_file():
            parser.error(f"--model {spec!r}: expected NAME=FILE with an existing ONNX file")
        sessions[name] = ort.InferenceSession(path, options, providers=["CPUExecutionProvider"])
    town = args.data / args.town
    clear_paths = sorted((town / "clear").glob("*.png"))[:: args.every]
    if not clear_paths:
        parser.error(f"{town / 'clear'}: no frames")
    print(
        f"{args.data}/{args.town}, {len(clear_paths)} frames; bands of rows: {bands} (the road crop is the middle one)"
    )
    for weather in ("heavy_rain", "light_rain"):
        rainy_paths = [town / weather / p.name for p in clear_paths]
        for name, psnrs in band_psnrs(sessions, rainy_paths, clear_paths, bands).items():
            cells = ", ".join(f"rows {a}-{b}: {p:.2f} dB" for (a, b), p in zip(bands, psnrs, strict=True))
            print(f"{weather:>10} {name:>10}: {cells}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
