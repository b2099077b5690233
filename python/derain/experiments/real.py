"""`derain experiment real`: do the deraining models help, or harm, real camera frames?

On a real clip that training never saw, made rainy by ``derain data rainify`` (the held-out
``udacity_solid_white_right_960x540``), every model derains each frame through the Rust engine the
service runs, and the report gives PSNR/SSIM against the clean frame of the rainy input and of each
model's output, for:

- the rainify recording's rain folders (the generator's physics, light and heavy);
- rain made by another program: ``streak_filter_rain``, a 2-D screen-space filter (motion-blurred
  noise screened over the frame, the classic photo-editing recipe) that shares nothing with our
  physics, so a model that only learnt our renderer's streaks is caught out;
- the clean frame itself: what a model does to a frame with no rain (it should come back unchanged).

Everything is compared at the contract's 256x256 frame (``derain.contract.prepare_frame``), which is
what the networks see and return; with ``--full-frame`` also at the camera's own size, through the
engine's ``derain_full`` (each square of the frame's short side derained, the correction carried to
the camera's pixels by a guided filter), which is what a camera beside the service gets back.
Writes ``real.md``, ``real.json`` and a grid of frames.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

RESULTS_FILE = "real.json"
REPORT_FILE = "real.md"
FIG_GRID = "real_grid.png"
OTHER_RAIN = "streak_filter"
#: the report's own columns: a model named so would add its scores into the input's
RESERVED_COLUMNS = frozenset({"input", "clean"})


def streak_filter_rain(clean: np.ndarray, rng: np.random.Generator, amount: float = 0.5) -> np.ndarray:
    """Rain by a 2-D photo filter: sparse noise, motion-blurred along one slanted direction, screened
    over a slightly darkened, lower-contrast frame. ``amount`` in (0, 1] sets density and strength."""
    import cv2

    h, w = clean.shape[:2]
    image = clean.astype(np.float32) / 255.0
    image = 0.85 * image + 0.06  # overcast: flatter and darker
    noise = (rng.random((h, w)) > 1.0 - 0.004 * amount * 4).astype(np.float32)
    length = max(5, int(round(w * 0.05)))
    angle = np.radians(rng.uniform(-20, 20))
    kernel = np.zeros((length, length), np.float32)
    c = (length - 1) / 2
    for t in np.linspace(-c, c, length * 2):
        x, y = int(round(c + t * np.sin(angle))), int(round(c + t * np.cos(angle)))
        kernel[y, x] = 1.0
    kernel /= kernel.sum()
    streaks = cv2.filter2D(cv2.GaussianBlur(noise, (0, 0), 0.6), -1, kernel)
    streaks = np.clip(streaks * (6.0 + 6.0 * amount), 0.0, 1.0)[..., None] * 0.8
    screened = 1.0 - (1.0 - image) * (1.0 - streaks)
    return (np.clip(screened, 0.0, 1.0) * 255.0).round().astype(np.uint8)


def evaluate_clip(
    recording,
    towns: Sequence[str],
    models: dict[str, Any],
    every: int,
    seed: int,
    keep: int = 3,
    full_frame: bool = False,
) -> tuple[dict[str, Any], list[dict[str, np.ndarray]]]:
    """Mean PSNR/SSIM per (rain, image) over the clip's frames, and a few frames for the grid;
    with ``full_frame``, at the camera's size through each engine's ``run_full`` (no grid)."""
    from derain import contract
    from derain.experiments.steering import image_scores

    if full_frame:
        prepare, score, keep = np.ascontiguousarray, partial(image_scores, regions=False), 0
        runs = {name: engine.run_full for name, engine in models.items()}
    else:
        prepare, score = contract.prepare_frame, image_scores
        runs = {name: engine.run for name, engine in models.items()}

    # the towns of one clip may hold different rain (rainify's --intensity per town): each rain's
    # row is the mean over the frames that have it
    rains = {t: [w for w in ("light_rain", "heavy_rain") if w in recording.town_weathers(t)] for t in towns}
    sums: dict[str, dict[str, dict[str, float]]] = {}
    counts: dict[str, int] = {}
    sizes: set[str] = set()
    count = 0
    frames_kept: list[dict[str, np.ndarray]] = []
    selected = [(t, r) for t in towns for r in recording.frames(t)][::every]
    keep_at = {int((2 * i + 1) * len(selected) / (2 * keep)) for i in range(keep)}
    for i, (town, record) in enumerate(selected):
        clean = prepare(recording.load_image(town, "clear", record.frame))
        if full_frame:
            sizes.add(f"{clean.shape[1]}x{clean.shape[0]}")
        inputs = {w: prepare(recording.load_image(town, w, record.frame)) for w in rains[town]}
        inputs[OTHER_RAIN] = streak_filter_rain(clean, np.random.default_rng([seed, i]))
        inputs["clear"] = clean
        shown: dict[str, np.ndarray] = {"clean": clean}
        for rain, image in inputs.items():
            counts[rain] = counts.get(rain, 0) + 1
            row = sums.setdefault(rain, {})
            for name, value in score(image, clean).items():
                row.setdefault("input", {}).setdefault(name, 0.0)
                row["input"][name] += value
            for model_name, run in runs.items():
                out = run(image)
                for name, value in score(out, clean).items():
                    row.setdefault(model_name, {}).setdefault(name, 0.0)
                    row[model_name][name] += value
                if i in keep_at:
                    shown[f"{rain}|{model_name}"] = out
            if i in keep_at:
                shown[f"{rain}|input"] = image
        if i in keep_at:
            frames_kept.append(shown)
        count += 1
    if count == 0:
        raise ValueError(f"{recording.root}: no frames in {', '.join(towns)}")
    means = {
        rain: {img: {k: v / counts[rain] for k, v in vals.items()} for img, vals in row.items()}
        for rain, row in sums.items()
    }
    result: dict[str, Any] = {"frames": count, "frames_per_rain": counts, "scores": means}
    if full_frame:
        result["sizes"] = sorted(sizes)
    return result, frames_kept


def figure_grid(frames: list[dict[str, np.ndarray]], model_names: list[str], rain: str, path: Path) -> None:
    """One row per kept frame: rainy input | each model's output | clean."""
    from PIL import Image, ImageDraw

    columns = ["input", *model_names]
    tile = 256
    labels = [f"{rain} input", *model_names, "clean"]
    frames = [shown for shown in frames if f"{rain}|input" in shown]  # a clip's towns of other rain
    sheet = Image.new("RGB", (tile * len(labels), tile * len(frames) + 18), "white")
    draw = ImageDraw.Draw(sheet)
    for c, label in enumerate(labels):
        draw.text((c * tile + 4, 3), label, fill="black")
    for r, shown in enumerate(frames):
        for c, column in enumerate(columns):
            sheet.paste(Image.fromarray(shown[f"{rain}|{column}"]), (c * tile, 18 + r * tile))
        sheet.paste(Image.fromarray(shown["clean"]), (len(columns) * tile, 18 + r * tile))
    path.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(path, optimize=True)


RAIN_LABELS = {
    "light_rain": "light rain (rainify, our physics)",
    "heavy_rain": "heavy rain (rainify, our physics)",
    OTHER_RAIN: "streak-filter rain (another program: 2-D filter)",
    "clear": "no rain: the clean frame itself",
}


def score_table(results: dict[str, Any], names: list[str]) -> list[str]:
    """The markdown table of one size's scores: a row per rain, the input and each model."""
    from derain.metrics import psnr_text

    lines = ["| Rain | Input | " + " | ".join(names) + " |", "|---|---:|" + "---:|" * len(names)]
    for rain, row in results["scores"].items():
        cells = [f"{psnr_text(row['input']['psnr'])} / {row['input']['ssim']:.3f}"]
        for name in names:
            sc = row[name]
            better = sc["psnr"] > row["input"]["psnr"] and sc["ssim"] > row["input"]["ssim"]
            mark = "" if rain == "clear" else (" ✓" if better else " ✗")
            cells.append(f"{psnr_text(sc['psnr'])} / {sc['ssim']:.3f}{mark}")
        label = RAIN_LABELS.get(rain, rain)
        frames = results.get("frames_per_rain", {}).get(rain, results["frames"])
        if frames != results["frames"]:  # a rain only some of the clip's towns hold
            label += f", {frames} frames"
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return lines


def real_markdown(results: dict[str, Any]) -> str:
    from derain.metrics import IDENTICAL_DEFINED, SCORES_DEFINED

    names = list(results["models"])
    lines = [
        "# Real camera frames: does deraining help or harm?",
        "",
        f"Generated by `{results['command']}`; every number is measured.",
        "",
        f"- Clip: `{results['data']}` towns {', '.join(results['towns'])} ({results['frames']} frames, one in "
        f"every {results['every']}), real footage held out of all training, rain added by `derain data rainify` "
        f"(seed {results['data_seed']}) and, as a check on rain we did not model, by a 2-D streak filter.",
        f"- Scores: PSNR / SSIM against the clean frame, {SCORES_DEFINED}, at the contract's 256×256 frame, "
        f"through the Rust engine (`derain.Pipeline`'s derainer); {IDENTICAL_DEFINED}.",
        "- Models:",
    ]
    for name, info in results["models"].items():
        lines.append(f"  - **{name}**: `{info['path']}` — {info['summary']}")
    lines += ["", *score_table(results, names)]
    lines += [
        "",
        "✓: the output is closer to the clean frame than the rainy input on both PSNR and SSIM (the frame "
        "left better than it came in); ✗: it is not. On the clean frame the input column is the frame "
        "itself (identical), so the model columns say how much a model changes a frame without rain.",
        "",
    ]
    full = results.get("full_frame")
    if full:
        guide = full["guide"]
        lines += [
            f"## At the camera's own size ({', '.join(full['sizes'])})",
            "",
            "The same frames as the service returns them when the whole camera frame is asked for "
            "(`derain.Derainer.derain_full`): every square of the frame's short side derained at the "
            "contract's frame, the network's correction carried to the camera's pixels by a guided "
            f"filter (radius {guide['radius']} at the contract's frame, ε {guide['eps']:g}), the squares "
            "blended where they overlap; scored against the clean camera frame.",
            "",
            *score_table(full, names),
            "",
        ]
    lines += ["## Frames", ""]
    for rain in results["grids"]:
        lines += [f"{RAIN_LABELS.get(rain, rain)}:", "", f"![{rain}]({results['grids'][rain]})", ""]
    return "\n".join(lines)


def run_real(
    data: Path,
    models: dict[str, Path],
    out: Path,
    every: int = 1,
    seed: int = 0,
    command: str = "derain experiment real",
    log=print,
    full_frame: bool = False,
) -> dict[str, Any]:
    from derain.data.datasets import open_recording
    from derain.experiments import engines
    from derain.experiments.figures import write_text
    from derain.experiments.steering import budget_text

    if every < 1:
        raise ValueError(f"--every must be at least 1, not {every}")
    if not models:
        raise ValueError("name at least one model (--model NAME=FILE)")
    for name in models:
        if name in RESERVED_COLUMNS:
            raise ValueError(
                f"--model {name}=...: {name!r} names the report's own column; choose another name"
            )
    started = time.perf_counter()
    recording = open_recording(data)
    towns = recording.split_towns("test") or recording.towns
    import torch

    torch.set_num_threads(1)  # the scores' SSIM: more threads only contend with the engine
    loaded = {name: engines.load(Path(path), "derain", "rust") for name, path in models.items()}
    log(f"real: {', '.join(towns)} of {data}, models {', '.join(loaded)}")
    results, kept = evaluate_clip(recording, towns, loaded, every, seed)
    if full_frame:
        from derain import _native

        log("real: again at the camera's own size (--full-frame)")
        results["full_frame"], _ = evaluate_clip(recording, towns, loaded, every, seed, full_frame=True)
        results["full_frame"]["guide"] = {
            "radius": _native.FULL_FRAME_GUIDE_RADIUS,
            "eps": _native.FULL_FRAME_GUIDE_EPS,
        }
    out.mkdir(parents=True, exist_ok=True)
    grids = {}
    for rain in ("heavy_rain", OTHER_RAIN, "clear"):
        if rain in results["scores"] and any(f"{rain}|input" in shown for shown in kept):
            name = FIG_GRID.replace(".png", f"_{rain}.png")
            figure_grid(kept, list(loaded), rain, out / name)
            grids[rain] = name
    info = {}
    for name, engine in loaded.items():
        prov = engine.provenance or {}
        data_info = prov.get("data") or {}
        extra = prov.get("training", {}) or {}
        summary = f"{prov.get('model', '?')} {prov.get('arch')}, data {data_info.get('preset', '?')}"
        summary += f", real frames: {'yes' if extra.get('extra_data') else 'no'}; " + budget_text(
            extra or None
        )
        info[name] = {"path": str(models[name]), "summary": summary, "provenance": prov}
    full = {
        "command": command,
        "data": str(data),
        "data_seed": recording.meta.get("seed"),
        "towns": towns,
        "every": every,
        "models": info,
        "grids": grids,
        "seconds": time.perf_counter() - started,
        **results,
    }
    write_text(out / RESULTS_FILE, json.dumps(full, indent=2, sort_keys=True) + "\n")
    write_text(out / REPORT_FILE, real_markdown(full))
    log(f"wrote {out / REPORT_FILE}")
    return full
