"""The README's before/after picture: a heavy-rain test-town frame, the derained frame, the clear frame.

    .venv/bin/python scripts/before_after.py --data data --frame 126 --out docs/before_after.png

The derained frame comes from the Rust Pipeline through the bindings, which tests/test_end_to_end.py
proves byte-identical to what `derain-server` answers on POST /derain for the same frame.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

import derain
from derain import contract
from derain.data.layout import Recording


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path("data"))
    parser.add_argument("--town", default="town05")
    parser.add_argument("--frame", type=int, default=126)
    parser.add_argument("--models", type=Path, default=Path("models"))
    parser.add_argument("--out", type=Path, default=Path("docs/before_after.png"))
    args = parser.parse_args()

    recording = Recording.open(args.data)
    rainy = recording.load_image(args.town, "heavy_rain", args.frame)
    clear = recording.load_image(args.town, "clear", args.frame)
    pipeline = derain.Pipeline.load(args.models / "derain.onnx", args.models / "pilotnet.onnx")
    result = pipeline.run(rainy)
    panels = [
        (contract.prepare_frame(rainy), f"heavy rain  (PilotNet {result['steering_raw_deg']:+.1f} deg)"),
        (result["derained"], f"derain-server  (PilotNet {result['steering_derained_deg']:+.1f} deg)"),
        (contract.prepare_frame(clear), "clear (ground truth)"),
    ]
    record = recording.frames(args.town)[args.frame]
    sheet = Image.new("RGB", (256 * 3 + 16, 256 + 44), "white")
    draw = ImageDraw.Draw(sheet)
    for i, (image, label) in enumerate(panels):
        sheet.paste(Image.fromarray(np.asarray(image)), (i * 264, 22))
        draw.text((i * 264 + 4, 5), label, fill="black")
    draw.text(
        (4, 256 + 26),
        f"{args.town} frame {args.frame}: recorded steering {record.steering_wheel_deg:+.1f} deg",
        fill="black",
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
