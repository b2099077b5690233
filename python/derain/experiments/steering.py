"""`derain experiment steering`: the paper's Table 2 and Figures 10-16 on our data.

PilotNet predicts the steering-wheel angle of every lane-following frame of the test town (the
paper left out intersections and sharp turns, where PilotNet was never meant to work) for six
conditions: clear, light rain, heavy rain, our derained heavy and light rain, and PReNet's derained
heavy rain. Reported: the mean absolute error against the recorded angle (Table 2), the regression
of the clear-frame predictions on each condition's with its R² (Figures 15-16), the per-frame error
along the run (Figures 13-14), a rainy / clear / PReNet / ours grid of three scenes (Figures
10-12), and how close each derained frame is to the clear one (PSNR, SSIM). The models run on the
engine chosen by ``--backend``: by default the Rust engine the service runs.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import time
from collections.abc import Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from derain.data.layout import LANE_FOLLOWING_SEGMENTS, SEGMENTS, FrameRecord
from derain.experiments import paper

#: Segment kinds the evaluation leaves out, as the paper did (PilotNet is a lane follower).
EXCLUDED_SEGMENTS = tuple(s for s in SEGMENTS if s not in LANE_FOLLOWING_SEGMENTS)

#: condition -> its label in tables and plots.
CONDITIONS: dict[str, str] = {
    "clear": "Clear",
    "light_rain": "Light rain",
    "heavy_rain": "Heavy rain",
    "derained_heavy": "Derained heavy rain (ours)",
    "derained_light": "Derained light rain (ours)",
    "prenet_heavy": "Derained heavy rain (PReNet)",
    "derained_clear": "Clear through ours (do no harm)",
}
#: image -> (its label, the weather it was made from) for the deraining-quality table.
IMAGES: dict[str, tuple[str, str]] = {
    "heavy_rain": ("Heavy rain (input)", "heavy_rain"),
    "prenet_heavy": ("PReNet on heavy rain", "heavy_rain"),
    "derained_heavy": ("Ours on heavy rain", "heavy_rain"),
    "light_rain": ("Light rain (input)", "light_rain"),
    "derained_light": ("Ours on light rain", "light_rain"),
    "derained_clear": ("Ours on a clear frame (vs itself)", "clear"),
}
RESULTS_FILE = "steering.json"
REPORT_FILE = "steering.md"
FRAMES_FILE = "steering_frames.csv"
SPEED_FILE = "speed.json"
FIG_SCENES = "steering_scenes.png"
FIG_ERROR_HEAVY = "steering_error_heavy.png"
FIG_ERROR_LIGHT = "steering_error_light.png"
FIG_REGRESSION_HEAVY = "steering_regression_heavy.png"
FIG_REGRESSION_LIGHT = "steering_regression_light.png"
#: what PReNet adds to a frame's evaluation; ``--skip-prenet`` leaves it out
PRENET_CONDITION = "prenet_heavy"


def lane_following(records: Iterable, excluded: Sequence[str] = EXCLUDED_SEGMENTS) -> list:
    """The frames the steering evaluation keeps: every record whose ``segment`` is not excluded."""
    return [r for r in records if r.segment not in excluded]


# ------------------------------------------------------------------------------------------ evaluation


@dataclass
class FrameResult:
    town: str
    frame: int
    segment: str
    recorded_deg: float
    predictions: dict[str, float]
    image_scores: dict[str, dict[str, float]]  # image -> {"psnr", "ssim"} against the clear frame
    images: dict[str, np.ndarray] | None = None  # kept only for the scene figure


def evaluated_keys(frames: Sequence[FrameResult], table: Iterable[str]) -> list[str]:
    """The keys of ``table`` (CONDITIONS or IMAGES) the frames were evaluated on, in its order:
    all of them, or all but PReNet's when the run skipped it."""
    if not frames:
        return list(table)
    return [k for k in table if k in frames[0].predictions or k in frames[0].image_scores]


def clear_lane_following(recording, town: str, every: int = 1) -> tuple[list[np.ndarray], list]:
    """The prepared (256x256) clear frames of every ``every``-th lane-following frame of a town, and
    their records: what the steering scripts score a PilotNet on."""

    records = lane_following(recording.frames(town))[::every]
    if not records:
        raise ValueError(f"{recording.root / town} has no lane-following frames")
    frames = [recording.load_prepared(town, "clear", r.frame) for r in records]
    return frames, records


def _as_float(image: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(image.transpose(2, 0, 1), dtype=np.float32)[None] / 255.0


def image_psnr(image: np.ndarray, clear: np.ndarray) -> float:
    """PSNR of one uint8 RGB frame against another, dB."""
    from derain.metrics import psnr

    return float(psnr(_as_float(image), _as_float(clear))[0])


def image_scores(image: np.ndarray, clear: np.ndarray, regions: bool = True) -> dict[str, float]:
    """PSNR and SSIM of the whole frame against the clear one and, with ``regions``, PSNR of two
    regions of a contract frame: the road PilotNet reads (the steering contract's road crop rows)
    and what lies above it (sky and far scenery, where the simulator's clear weather has sun and
    blue sky and its rain has none). A camera-size frame has no such rows: ``regions=False``."""
    from derain import contract
    from derain.metrics import psnr, ssim

    a, b = _as_float(image), _as_float(clear)
    scores = {"psnr": float(psnr(a, b)[0]), "ssim": float(ssim(a, b)[0])}
    if regions:
        top, bottom = contract.road_rows()
        scores["psnr_sky"] = float(psnr(a[..., :top, :], b[..., :top, :])[0])
        scores["psnr_road"] = float(psnr(a[..., top:bottom, :], b[..., top:bottom, :])[0])
    return scores


def evaluate_frame(
    recording, town: str, record, derainer, prenet, steerer, keep_images: bool, label: str | None = None
) -> FrameResult:
    """Every condition of one frame: derain, steer, and score the derained images. ``label`` names
    the town in the results (default ``town``; a second recording's towns carry its folder name);
    ``prenet`` None leaves PReNet's condition out."""

    frames = {
        w: recording.load_prepared(town, w, record.frame) for w in ("clear", "light_rain", "heavy_rain")
    }
    frames["derained_heavy"] = derainer.run(frames["heavy_rain"])
    frames["derained_light"] = derainer.run(frames["light_rain"])
    frames["derained_clear"] = derainer.run(frames["clear"])
    if prenet is not None:
        frames[PRENET_CONDITION] = prenet.run(frames["heavy_rain"])
    predictions = {c: float(steerer.run(frames[c])) for c in CONDITIONS if c in frames}
    scores = {name: image_scores(frames[name], frames["clear"]) for name in IMAGES if name in frames}
    return FrameResult(
        town=label or town,
        frame=int(record.frame),
        segment=record.segment,
        recorded_deg=float(record.steering_wheel_deg),
        predictions=predictions,
        image_scores=scores,
        images=frames if keep_images else None,
    )


def scene_positions(n: int, count: int = 3) -> list[int]:
    """Evenly spread positions (1/6, 1/2, 5/6 of the run for three) of the scenes to show."""
    if n <= 0:
        return []
    return sorted({min(n - 1, int((2 * i + 1) * n / (2 * count))) for i in range(count)})


def steering_summary(frames: Sequence[FrameResult]) -> dict[str, Any]:
    """MAE per condition, regression of clear predictions on each condition's, image scores."""
    from derain.metrics import linear_regression, mae

    if not frames:
        raise ValueError("no frames to evaluate")
    recorded = np.array([f.recorded_deg for f in frames])
    conditions = evaluated_keys(frames, CONDITIONS)
    preds = {c: np.array([f.predictions[c] for f in frames]) for c in conditions}
    errors = {c: preds[c] - recorded for c in conditions}
    out: dict[str, Any] = {
        "frames": len(frames),
        "mae_deg": {},
        "mean_error_deg": {},
        "error_sd_deg": {},
        "max_abs_error_deg": {},
        "regression": {},
    }
    for c in conditions:
        out["mae_deg"][c] = mae(preds[c], recorded)
        # The MAE mixes a constant offset (one town's look read as a turn) with frame-to-frame scatter;
        # the two call for different fixes, so both are kept.
        out["mean_error_deg"][c] = float(np.mean(errors[c]))
        out["error_sd_deg"][c] = float(np.std(errors[c]))
        out["max_abs_error_deg"][c] = float(np.max(np.abs(errors[c])))
    for c in conditions:
        if c == "clear":
            continue
        try:
            fit = linear_regression(preds[c], preds["clear"])
            out["regression"][c] = {"slope": fit.slope, "intercept": fit.intercept, "r2": fit.r2}
        except ValueError as exc:  # a condition whose predictions never change has no line
            out["regression"][c] = {"slope": None, "intercept": None, "r2": None, "why": str(exc)}
    out["image_scores"] = {
        name: {
            metric: float(np.mean([f.image_scores[name][metric] for f in frames]))
            for metric in ("psnr", "ssim", "psnr_sky", "psnr_road")
            if all(metric in f.image_scores[name] for f in frames)
        }
        for name in evaluated_keys(frames, IMAGES)
    }
    return out


@dataclass(frozen=True)
class EvaluatedTown:
    """A test town of one of the evaluated recordings, and the name its frames carry in the results."""

    recording: Any
    town: str
    label: str


def evaluated_towns(recording, more: Sequence[Any] = ()) -> list[EvaluatedTown]:
    """The test towns of ``recording`` (named as they are) and of each recording in ``more`` (named
    ``FOLDER/town``, so that two draws of one town stay apart in the per-frame file)."""
    towns = []
    for rec in (recording, *more):
        names = rec.split_towns("test")
        if not names:
            raise ValueError(f"{rec.root / 'meta.json'} names no test town present in the recording")
        prefix = "" if rec is recording else f"{rec.root.name}/"
        towns += [EvaluatedTown(rec, town, prefix + town) for town in names]
    labels = [t.label for t in towns]
    if len(set(labels)) != len(labels):
        raise ValueError(
            f"two test towns would share a name in the results: {labels}; give each recording its own folder name"
        )
    return towns


def evaluate_all(
    selected: list[tuple[EvaluatedTown, Any]], derainer, prenet, steerer, jobs: int, progress: bool
) -> list[FrameResult]:
    """Evaluate the frames in driving order on ``jobs`` threads (the engines release the GIL)."""
    from tqdm import tqdm

    keep = set(scene_positions(len(selected)))

    def one(item):
        i, (where, record) = item
        return evaluate_frame(
            where.recording,
            where.town,
            record,
            derainer,
            prenet,
            steerer,
            keep_images=i in keep,
            label=where.label,
        )

    bar = tqdm(total=len(selected), unit="frame", desc="steering", disable=not progress)
    results = []
    with ThreadPoolExecutor(max_workers=max(1, jobs)) as pool:
        for result in pool.map(one, enumerate(selected)):
            results.append(result)
            bar.update(1)
    bar.close()
    return results


# --------------------------------------------------------------------------------------------- figures


def _run_axis(frames: Sequence[FrameResult]) -> tuple[np.ndarray, str]:
    """x positions of the frames along the run: frame numbers, NaN-free, and the axis label."""
    towns = {f.town for f in frames}
    if len(towns) == 1:
        return np.array([f.frame for f in frames], dtype=float), f"frame of {next(iter(towns))}"
    return np.arange(len(frames), dtype=float), "test frame (driving order)"


def _break_gaps(x: np.ndarray, y: np.ndarray, step: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Insert NaN where more than ``step`` frames apart, so a line does not bridge excluded segments."""
    if len(x) < 2:
        return x, y
    gaps = np.where(np.diff(x) > step)[0]
    return np.insert(x, gaps + 1, np.nan), np.insert(y, gaps + 1, np.nan)


def figure_error_along_run(
    frames: Sequence[FrameResult], conditions: Sequence[str], path: Path, title: str, step: int = 1
) -> None:
    from derain.experiments.figures import pyplot, save_figure

    plt = pyplot()
    x, xlabel = _run_axis(frames)
    recorded = np.array([f.recorded_deg for f in frames])
    fig, ax = plt.subplots(figsize=(9, 3.8))
    turning = np.array([f.segment == "gradual_turn" for f in frames])
    if turning.any():
        for i in np.where(turning)[0]:
            ax.axvspan(x[i] - 0.5, x[i] + 0.5, color="0.9", lw=0)
        ax.plot([], [], color="0.85", lw=6, label="gradual turn")
    styles = {
        "clear": ("black", "-"),
        "heavy_rain": ("tab:red", "-"),
        "light_rain": ("tab:orange", "-"),
        "derained_heavy": ("tab:green", "-"),
        "derained_light": ("tab:green", "-"),
        "prenet_heavy": ("tab:purple", ":"),
    }
    for c in (c for c in conditions if c in frames[0].predictions):
        error = np.array([f.predictions[c] for f in frames]) - recorded
        colour, style = styles[c]
        xs, ys = _break_gaps(x, error, step)
        ax.plot(xs, ys, color=colour, linestyle=style, lw=1.2, label=CONDITIONS[c])
    ax.axhline(0.0, color="0.5", lw=0.8)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("predicted - recorded (steering-wheel deg)")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, ncol=3)
    save_figure(fig, path)


def figure_regression(
    frames: Sequence[FrameResult], summary: dict[str, Any], conditions: Sequence[str], path: Path, title: str
) -> None:
    from derain.experiments.figures import pyplot, save_figure

    plt = pyplot()
    conditions = [c for c in conditions if c in summary["regression"]]
    clear = np.array([f.predictions["clear"] for f in frames])
    fig, axes = plt.subplots(1, len(conditions), figsize=(4.2 * len(conditions), 4.2), squeeze=False)
    for ax, c in zip(axes[0], conditions, strict=True):
        x = np.array([f.predictions[c] for f in frames])
        ax.scatter(x, clear, s=8, alpha=0.6)
        lo = float(min(x.min(), clear.min()))
        hi = float(max(x.max(), clear.max()))
        span = np.linspace(lo, hi, 2)
        ax.plot(span, span, color="0.6", linestyle="--", lw=0.8, label="y = x")
        fit = summary["regression"][c]
        if fit["slope"] is not None:
            r2 = "n/a" if fit["r2"] is None or math.isnan(fit["r2"]) else f"{fit['r2']:.3f}"
            ax.plot(
                span,
                fit["slope"] * span + fit["intercept"],
                color="tab:red",
                label=f"y = {fit['slope']:.3f} x + {fit['intercept']:.3f}, R² = {r2}",
            )
        ax.set_xlabel(f"{CONDITIONS[c]}: predicted (deg)")
        ax.set_ylabel("Clear: predicted (deg)")
        ax.set_title(f"Clear vs {CONDITIONS[c]}", fontsize=9)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    save_figure(fig, path)


def _scene_caption(image: str, scores: dict[str, float] | None) -> str:
    if image == "clear" or scores is None:
        return ""
    if image == "heavy_rain":
        return f"PSNR {scores['psnr']:.1f} dB"
    return f"PSNR {scores['psnr']:.1f} dB, SSIM {scores['ssim']:.2f}"


def figure_scenes(frames: Sequence[FrameResult], path: Path) -> list[dict[str, Any]]:
    from derain.experiments.figures import image_grid

    shown = [f for f in frames if f.images is not None]
    columns = {"heavy_rain": "heavy rain", "clear": "clear (ground truth)"}
    if shown and PRENET_CONDITION in shown[0].images:
        columns[PRENET_CONDITION] = "PReNet"
    columns["derained_heavy"] = "ours"
    rows, cells, row_titles, scenes = [], [], [], []
    for n, f in enumerate(shown, 1):
        rows.append([f.images[k] for k in columns])
        s = f.image_scores
        cells.append([_scene_caption(k, s.get(k)) for k in columns])
        row_titles.append(f"scene {n}: {f.town} frame {f.frame}")
        scenes.append({"town": f.town, "frame": f.frame, "segment": f.segment})
    if rows:
        image_grid(
            rows,
            path,
            column_titles=list(columns.values()),
            row_titles=row_titles,
            cell_titles=cells,
            title=f"Three test scenes: {' / '.join(columns.values())} (Figures 10-12 analogue)",
            cell_inches=2.6,
        )
    return scenes


# ---------------------------------------------------------------------------------------------- report


def frames_csv(frames: Sequence[FrameResult]) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    conditions, images = evaluated_keys(frames, CONDITIONS), evaluated_keys(frames, IMAGES)
    writer.writerow(["town", "frame", "segment", "recorded_deg", *conditions, *(f"{n}_psnr" for n in images)])
    for f in frames:
        writer.writerow(
            [f.town, f.frame, f.segment, f"{f.recorded_deg:.4f}"]
            + [f"{f.predictions[c]:.4f}" for c in conditions]
            + [f"{f.image_scores[n]['psnr']:.3f}" for n in images]
        )
    return buf.getvalue()


def model_line(role: str, info: dict[str, Any]) -> str:
    prov = info.get("provenance", {})
    metrics = prov.get("metrics") or {}
    shown = ", ".join(f"{k} {v:.4g}" for k, v in metrics.items() if isinstance(v, int | float))
    data = prov.get("data") or {}
    parts = [
        f"`{info['path']}`",
        str(prov.get("model", "?")),
        f"arch {prov.get('arch')}",
        f"scheme {prov['scheme']}" if prov.get("scheme") else "",
        f"{prov['epochs']} epochs" if prov.get("epochs") is not None else "",
        f"data preset {data.get('preset')}" if isinstance(data, dict) and data.get("preset") else "",
        f"its own test metrics: {shown}" if shown else "",
        budget_text(prov.get("training")),
    ]
    return f"- {role}: " + ", ".join(p for p in parts if p)


def budget_text(budget: dict[str, Any] | None) -> str:
    """'trained on 412,000 frames in 96.1 min (bf16, AVX512)' from a provenance's training record."""
    if not budget:
        return "training budget not recorded (a model exported before budgets were)"
    cpu = budget.get("cpu") or {}
    where = ", ".join(str(x) for x in (budget.get("precision"), cpu.get("isa")) if x)
    minutes = float(budget.get("epoch_seconds") or 0.0) / 60
    return (
        f"trained on {int(budget.get('frames_seen') or 0):,} frames in {minutes:.1f} min of epochs ({where})"
    )


def steering_findings(results: dict[str, Any]) -> list[str]:
    """Factual sentences comparing our steering numbers with the paper's, derived from the numbers."""
    mae = results["summary"]["mae_deg"]
    p = paper.TABLE2_MAE_DEG
    facts = []
    label = lambda c: CONDITIONS[c].replace(" (ours)", "")  # noqa: E731
    ours_order, paper_order = order_text({c: mae[c] for c in p}, label), order_text(p, label)
    # (the paper's Table 2 has no PReNet row, so the order is the same with or without it)
    facts.append(
        f"MAE order, lowest first: ours {ours_order}; paper {paper_order}"
        + (" (the same order)." if ours_order == paper_order else " (a different order).")
    )
    if mae["heavy_rain"] > 0:
        ours_cut = 1 - mae["derained_heavy"] / mae["heavy_rain"]
        paper_cut = 1 - p["derained_heavy"] / p["heavy_rain"]
        facts.append(
            f"Deraining heavy rain {_change(ours_cut, 'PilotNet')} "
            f"({mae['heavy_rain']:.3f}° → {mae['derained_heavy']:.3f}°); in the paper it {_change(paper_cut)} "
            f"({p['heavy_rain']:.3f}° → {p['derained_heavy']:.3f}°)."
        )
        if PRENET_CONDITION in mae:
            effect = _change(1 - mae[PRENET_CONDITION] / mae["heavy_rain"])
            facts.append(
                f"PReNet's derained heavy rain {effect} ({mae[PRENET_CONDITION]:.3f}°); "
                "the paper reports no steering number for PReNet."
            )
    facts.append(
        f"Clear-frame MAE (PilotNet's inherent error): ours {mae['clear']:.3f}°, paper {p['clear']:.3f}°."
    )
    bias = results["summary"].get("mean_error_deg", {}).get("clear")
    spread = results["summary"].get("error_sd_deg", {}).get("clear")
    if bias is not None and spread is not None:
        facts.append(
            f"On clear frames PilotNet's error has a mean of {bias:+.3f}° (a constant offset) and a standard "
            f"deviation of {spread:.3f}° about it."
        )
    if mae["clear"] > 0:
        facts.append(
            f"Derained heavy rain steers at {mae['derained_heavy'] / mae['clear']:.2f}× the clear-frame MAE "
            f"(paper: {p['derained_heavy'] / p['clear']:.2f}×)."
        )
    scores = results["summary"].get("image_scores", {})
    if "derained_clear" in mae and "derained_clear" in scores:
        facts.append(
            f"Do no harm: a clear frame through our model comes back at {scores['derained_clear']['psnr']:.2f} dB "
            f"PSNR / {scores['derained_clear']['ssim']:.3f} SSIM from itself, and PilotNet's MAE on it is "
            f"{mae['derained_clear']:.3f}° (clear: {mae['clear']:.3f}°)."
        )
    if mae["light_rain"] > 0:
        ratio = mae["heavy_rain"] / mae["light_rain"]
        facts.append(
            f"Heavy-rain MAE is {ratio:.2f}× the light-rain MAE "
            f"(paper: {p['heavy_rain'] / p['light_rain']:.2f}×)."
        )
    reg = results["summary"]["regression"]
    for c, paper_r2 in paper.REGRESSION_R2.items():
        ours = reg[c]["r2"]
        ours_text = "undefined (constant predictions)" if ours is None or math.isnan(ours) else f"{ours:.3f}"
        facts.append(
            f"R² of clear vs {label(c).lower()} predictions: ours {ours_text}, paper {paper_r2:.3f}."
        )
    heavy = reg["heavy_rain"]["r2"]
    if heavy is not None and not math.isnan(heavy):
        facts.append(
            f"R² of clear vs heavy rain predictions: ours {heavy:.3f}; the paper gives no number "
            '("nearly no correlation").'
        )
    return facts


def order_text(values: dict[str, float], label, digits: int = 3) -> str:
    """'A < B = C < D': keys sorted by value, '=' between values equal to ``digits`` decimals."""
    keys = sorted(values, key=lambda k: values[k])
    text = label(keys[0])
    for prev, key in zip(keys, keys[1:], strict=False):
        same = round(values[prev], digits) == round(values[key], digits)
        text += (" = " if same else " < ") + label(key)
    return text


def _change(cut: float, whose: str = "") -> str:
    """'lowered X's MAE by 12%', 'raised ...' or 'left ... unchanged' for a relative reduction ``cut``."""
    subject = f"{whose}'s MAE" if whose else "it"
    if abs(cut) < 0.005:
        return f"left {subject} unchanged"
    return f"{'lowered' if cut > 0 else 'raised'} {subject} by {abs(cut):.0%}"


def _r2_text(value: float | None) -> str:
    return "n/a" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.3f}"


def steering_markdown(results: dict[str, Any]) -> str:
    from derain.metrics import SCORES_DEFINED

    s = results["summary"]
    excluded = results["excluded_by_segment"]
    lines = [
        "# Steering: Table 2 and Figures 10-16 on our data",
        "",
        "Generated by `derain experiment steering`; every number below is measured, none typed.",
        "",
        "## Set-up",
        "",
        f"- Data: `{results['data']}` (preset `{results['data_preset']}`)"
        + (
            f" and the test towns of {', '.join(f'`{m}`' for m in results['more_test'])}"
            if results.get("more_test")
            else ""
        )
        + ", test town(s) "
        f"{', '.join(results['towns'])}: {s['frames']} lane-following frames evaluated "
        f"(of {results['frames_total']}; left out as the paper did: "
        + (", ".join(f"{n} {k}" for k, n in sorted(excluded.items())) or "none")
        + (f"; one in every {results['every']} of them" if results.get("every", 1) > 1 else "")
        + (f"; capped at the first {results['max_frames']}" if results.get("max_frames") else "")
        + ").",
        f"- Engine: `--backend {results['backend']}`"
        + (" (the Rust core the service runs, through the bindings)" if results["backend"] == "rust" else "")
        + f"; {results['jobs']} frame{'s' if results['jobs'] != 1 else ''} in parallel; {results['seconds']:.0f} s.",
        model_line("Deraining model (ours)", results["models"]["derain"]),
        model_line("PReNet", results["models"]["prenet"])
        if results["models"].get("prenet")
        else "- PReNet: not evaluated (`--skip-prenet`)",
        model_line("PilotNet", results["models"]["pilotnet"]),
        "- Error = PilotNet's predicted steering-wheel angle minus the recorded one, in degrees.",
        "",
        "## Table 2: mean absolute steering error (degrees)",
        "",
        "| Condition | Ours | Paper | Max abs error (ours) | Mean error (ours) | SD of the error (ours) |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for c, label in CONDITIONS.items():
        if c not in s["mae_deg"]:
            continue
        p = paper.TABLE2_MAE_DEG.get(c)
        bias, spread = s.get("mean_error_deg", {}).get(c), s.get("error_sd_deg", {}).get(c)
        lines.append(
            f"| {label} | {s['mae_deg'][c]:.3f} | {f'{p:.3f}' if p is not None else '—'} | "
            f"{s['max_abs_error_deg'][c]:.2f} | {'—' if bias is None else f'{bias:+.2f}'} | "
            f"{'—' if spread is None else f'{spread:.2f}'} |"
        )
    lines += [
        "",
        'The paper\'s "Derained" row is derained heavy rain; '
        "it has no row for derained light rain or PReNet. Mean error: the signed mean (positive = PilotNet "
        "steers further right than recorded); SD: the errors' standard deviation about it.",
        "",
        "## Regression of clear-frame predictions on each condition's (Figures 15-16)",
        "",
        "| Condition (x) | Slope | Intercept (deg) | R² ours | R² paper |",
        "|---|---:|---:|---:|---:|",
    ]
    for c, fit in s["regression"].items():
        p = paper.REGRESSION_R2.get(c)
        slope = "—" if fit["slope"] is None else f"{fit['slope']:.3f}"
        intercept = "—" if fit["intercept"] is None else f"{fit['intercept']:.3f}"
        paper_r2 = f"{p:.3f}" if p else "—"
        lines.append(f"| {CONDITIONS[c]} | {slope} | {intercept} | {_r2_text(fit['r2'])} | {paper_r2} |")
    lines += [
        "",
        "## How close the derained frames are to the clear ones (mean over the evaluated frames)",
        "",
        f"PSNR and SSIM: {SCORES_DEFINED}. "
        "PSNR of the regions: the road PilotNet reads (its road crop) and everything above it (sky and far "
        "scenery; the simulator's clear weather has a sunny blue sky there, its rain an overcast grey one).",
        "",
        "| Image | PSNR (dB) | SSIM | PSNR road (dB) | PSNR above the road (dB) |",
        "|---|---:|---:|---:|---:|",
    ]
    for name, (label, _) in IMAGES.items():
        if name not in s["image_scores"]:
            continue
        sc = s["image_scores"][name]
        regions = " | ".join(f"{sc[k]:.2f}" if k in sc else "—" for k in ("psnr_road", "psnr_sky"))
        lines.append(f"| {label} | {sc['psnr']:.2f} | {sc['ssim']:.3f} | {regions} |")
    lines += ["", "## Findings beside the paper", ""]
    lines += [f"- {fact}" for fact in steering_findings(results)]
    scenes = results["scenes"]
    lines += [
        "",
        "## Figures",
        "",
        "Figures 10-12 analogue: "
        + "; ".join(
            f"scene {i}: {sc['town']} frame {sc['frame']} ({sc['segment']})" for i, sc in enumerate(scenes, 1)
        )
        + ".",
        "",
        f"![rainy, clear{', PReNet' if PRENET_CONDITION in s['mae_deg'] else ''} and ours for three scenes]"
        f"({FIG_SCENES})",
        "",
        "Figures 13-14 analogue: error along the run (grey bands: gradual turns).",
        "",
        f"![steering error along the run, heavy rain]({FIG_ERROR_HEAVY})",
        "",
        f"![steering error along the run, light rain]({FIG_ERROR_LIGHT})",
        "",
        "Figures 15-16 analogue: clear-frame predictions (y) against each condition's (x).",
        "",
        f"![regression, heavy rain]({FIG_REGRESSION_HEAVY})",
        "",
        f"![regression, light rain]({FIG_REGRESSION_LIGHT})",
        "",
        f"Per-frame predictions: [{FRAMES_FILE}]({FRAMES_FILE}).",
        "",
    ]
    return "\n".join(lines)


def model_info(engine) -> dict[str, Any]:
    return {"path": str(engine.source), "backend": engine.backend, "provenance": engine.provenance}


def require_recorded_angles(frames: list[tuple[Path, FrameRecord]], test: str) -> None:
    """Refuses, before any frame is derained, evaluated frames (each with its town's frames.csv)
    that have no recorded steering angle, naming the first one's frames.csv: footage rainified
    without angles failed at the end ("contains NaN") or wrote NaN into the report."""
    unknown = [(csv_path, r) for csv_path, r in frames if math.isnan(r.steering_wheel_deg)]
    if unknown:
        csv_path, record = unknown[0]
        raise ValueError(
            f"{csv_path}: no steering angle for {len(unknown)} evaluated frame(s) (first: frame "
            f"{record.frame}); {test} needs recorded angles"
        )


def run_steering(
    data: Path,
    derain_model: Path,
    prenet_model: Path | None,
    pilotnet_model: Path,
    out: Path,
    backend: str = "rust",
    max_frames: int | None = None,
    every: int = 1,
    jobs: int | None = None,
    more_test: Sequence[Path] = (),
    speed_seconds: float = 3.0,
    bench_core: bool = False,
    progress: bool = True,
    log=print,
) -> dict[str, Any]:
    """Evaluate, draw, and write ``steering.json``, ``steering.md``, the per-frame CSV, the figures
    and ``speed.json``. ``more_test``: recordings whose test towns join ``data``'s (e.g. other seeds of
    the test town, so that one route's few frames do not decide). ``prenet_model`` None leaves
    PReNet's row out: it is the same for every deraining model compared, and on tract it costs
    about 7 s a frame, 40 times the rest of a frame's evaluation."""
    from derain.data.datasets import open_recording, recording_meta
    from derain.experiments import engines, speed
    from derain.experiments.figures import write_text

    if max_frames is not None and max_frames < 1:
        raise ValueError(f"--max-frames must be at least 1, not {max_frames}")
    if every < 1:
        raise ValueError(f"--every must be at least 1, not {every}")
    started = time.perf_counter()
    data, out = Path(data), Path(out)
    recording = open_recording(data)
    sources = evaluated_towns(recording, [open_recording(p) for p in more_test])
    towns = [t.label for t in sources]
    derainer = engines.load(derain_model, "derain", backend)
    prenet = None if prenet_model is None else engines.load(prenet_model, "derain", backend)
    steerer = engines.load(pilotnet_model, "steering", backend)
    all_records = [(t, r) for t in sources for r in t.recording.frames(t.town)]
    kept = [(t, r) for t in sources for r in lane_following(t.recording.frames(t.town))]
    excluded: dict[str, int] = {}
    for _, r in all_records:
        if r.segment in EXCLUDED_SEGMENTS:
            excluded[r.segment] = excluded.get(r.segment, 0) + 1
    kept = kept[::every]
    if max_frames is not None:
        kept = kept[:max_frames]
    if not kept:
        raise ValueError(f"{data}: the test town(s) {', '.join(towns)} have no lane-following frames")
    require_recorded_angles(
        [(t.recording.root / t.town / "frames.csv", r) for t, r in kept], "the steering test"
    )
    jobs = jobs or os.cpu_count() or 1
    import torch

    # The frames run in parallel instead (for the torch backend and for the scores' SSIM alike):
    # several torch threads per frame thread only contend.
    torch.set_num_threads(1)
    log(
        f"steering: {len(kept)} lane-following frames of {', '.join(towns)} "
        f"on --backend {backend}, {jobs} jobs"
    )
    frames = evaluate_all(kept, derainer, prenet, steerer, jobs, progress)
    summary = steering_summary(frames)
    out.mkdir(parents=True, exist_ok=True)
    log("drawing figures")
    scenes = figure_scenes(frames, out / FIG_SCENES)
    figure_error_along_run(
        frames,
        ["clear", "heavy_rain", "derained_heavy", "prenet_heavy"],
        out / FIG_ERROR_HEAVY,
        "Steering error along the test run: heavy rain (Figure 13 analogue)",
        step=every,
    )
    figure_error_along_run(
        frames,
        ["clear", "light_rain", "derained_light"],
        out / FIG_ERROR_LIGHT,
        "Steering error along the test run: light rain (Figure 14 analogue)",
        step=every,
    )
    figure_regression(
        frames,
        summary,
        ["derained_heavy", "heavy_rain", "prenet_heavy"],
        out / FIG_REGRESSION_HEAVY,
        "Clear vs derained and heavy rain (Figure 15 analogue)",
    )
    figure_regression(
        frames,
        summary,
        ["derained_light", "light_rain"],
        out / FIG_REGRESSION_LIGHT,
        "Clear vs derained and light rain (Figure 16 analogue)",
    )
    results = {
        "data": str(data),
        "data_preset": recording_meta(data).get("preset", "unknown"),
        "towns": towns,
        "more_test": [str(p) for p in more_test],
        "frames_total": len(all_records),
        "excluded_by_segment": excluded,
        "max_frames": max_frames,
        "every": every,
        "backend": backend,
        "jobs": jobs,
        "models": {
            "derain": model_info(derainer),
            "prenet": None if prenet is None else model_info(prenet),
            "pilotnet": model_info(steerer),
        },
        "summary": summary,
        "paper": {"table2": paper.TABLE2_MAE_DEG, "r2": paper.REGRESSION_R2},
        "scenes": scenes,
        "seconds": time.perf_counter() - started,
    }
    results["findings"] = steering_findings(results)
    write_text(out / FRAMES_FILE, frames_csv(frames))
    write_text(out / RESULTS_FILE, json.dumps(results, indent=2, sort_keys=True) + "\n")
    write_text(out / REPORT_FILE, steering_markdown(results))
    log(f"wrote {out / REPORT_FILE}")
    if speed_seconds > 0:
        speed_model = derain_model if Path(derain_model).is_file() else None
        if speed_model is None:
            log("speed table skipped: it times an ONNX file, and --derain is a run folder")
        else:
            log("timing the deraining model on tract, onnxruntime and PyTorch")
            table = speed.measure_derain_speed(
                speed_model, seconds=speed_seconds, bench_core_steering=pilotnet_model if bench_core else None
            )
            write_text(out / SPEED_FILE, json.dumps(table, indent=2, sort_keys=True) + "\n")
            results["speed"] = table
    return results
