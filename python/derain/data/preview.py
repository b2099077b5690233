"""Contact sheets of a recording: for each town, a few consecutive frames in every weather."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from derain.data.layout import WEATHERS, Recording, png_size


def contact_sheet(
    root: str | Path,
    out: str | Path,
    towns: list[str] | None = None,
    frames: int = 3,
    start: int | None = None,
    scale: float = 0.5,
) -> Path:
    """Write a PNG grid: one row per (town, frame), columns clear / light_rain / heavy_rain (those
    the recording's towns hold)."""
    from PIL import Image, ImageDraw

    rec = Recording.open(root)
    towns = towns or rec.towns
    unknown = [t for t in towns if t not in rec.towns]
    if unknown:
        raise ValueError(f"{rec.root}: no town(s) {', '.join(unknown)} (has {', '.join(rec.towns)})")
    # a column per weather some town holds; a town without it (rainify's one --intensity) gets a blank
    columns = [w for w in WEATHERS if any(w in rec.town_weathers(t) for t in towns)]
    rows = []
    for town in towns:
        held = rec.town_weathers(town)
        recs = rec.frames(town)
        first = len(recs) // 2 - frames // 2 if start is None else start
        first = max(0, min(first, len(recs) - frames))
        for r in recs[first : first + frames]:
            tiles = []
            for weather in columns:
                if weather in held:
                    im = Image.fromarray(rec.load_image(town, weather, r.frame))
                else:
                    im = Image.new("RGB", png_size(rec.image_path(town, "clear", r.frame)))
                im = im.resize(
                    (max(1, int(im.width * scale)), max(1, int(im.height * scale))), Image.BILINEAR
                )
                draw = ImageDraw.Draw(im)
                lines = [f"{town} #{r.frame} {weather}" + ("" if weather in held else ": none")]
                if weather == "clear":
                    lines.append(f"steer {r.steering_wheel_deg:+.0f} deg, {r.segment}")
                for k, line in enumerate(lines):
                    box = draw.textbbox((2, 1 + 11 * k), line)
                    draw.rectangle((0, box[1] - 1, box[2] + 2, box[3] + 1), fill=(0, 0, 0))
                    draw.text((2, 1 + 11 * k), line, fill=(255, 255, 255))
                tiles.append(np.asarray(im))
            rows.append(np.concatenate(tiles, axis=1))
    if not rows:
        raise ValueError(f"{rec.root}: nothing to preview")
    # towns of different frame sizes: each row padded with black to the widest
    widest = max(row.shape[1] for row in rows)
    rows = [np.pad(row, ((0, 0), (0, widest - row.shape[1]), (0, 0))) for row in rows]
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.concatenate(rows, axis=0)).save(out, optimize=True)
    return out
