"""`derain experiment drive`: does deraining make PilotNet steer better on your own rainy drive?

Footage of real rain has no clean twin, so no PSNR can be had; what a car does have is its own log
of the drive. For every lane-following frame of the drive (the log's ``segment``: sharp turns and
intersections are left out, as the steering test leaves them out), PilotNet steers on the frame as
the camera saw it, rain and all, and on the frame derained, and both angles are compared with the
angle the driver steered. Frames are read as ``derain data rainify`` reads them (an image folder in
natural order, or a video) and the log is joined as there (:mod:`derain.data.drive_log`), so a drive
made rainy by rainify and the same drive's rainy frames read here give the same angles.

Writes ``drive.json`` (the numbers), ``drive.md`` (the report), ``drive_frames.csv`` (one row a
frame) and ``drive_steering.png`` (the three angles along the drive).
"""

from __future__ import annotations

import csv
import io
import math
import time
from collections.abc import Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

JSON_FILE = "drive.json"
REPORT_FILE = "drive.md"
FRAMES_FILE = "drive_frames.csv"
FIGURE_FILE = "drive_steering.png"
#: the two frames PilotNet steers on, and their labels
CONDITIONS = {"raw": "Rainy frame as the camera saw it", "derained": "Derained frame (ours)"}
#: frames held at once per job: camera frames are large, so the drive is read as it is evaluated
FRAMES_IN_FLIGHT_PER_JOB = 4


@dataclass(frozen=True)
class DriveFrame:
    """One evaluated frame: where it is in its drive, the driver's angle and PilotNet's two."""

    drive: str
    frame: int  # position in the input (before --every)
    time_s: float
    segment: str
    recorded_deg: float
    raw_deg: float
    derained_deg: float


def logged_frames(
    source: Path, drive_log, fps: float, container_times: bool, every: int, max_frames: int | None
) -> Iterator[tuple[int, float, dict, np.ndarray]]:
    """``(input frame, time, the log's values, RGB frame)`` of every frame read, in order, timed as
    rainify times them."""
    from derain.data.rainify import read_frames

    for input_frame, time_s, rgb in read_frames(source, None, every, max_frames, fps, container_times):
        yield input_frame, time_s, drive_log.at(input_frame, time_s), rgb


def evaluate_drive(
    drive: str,
    frames: Iterator[tuple[int, float, dict, np.ndarray]],
    derainer,
    steerer,
    jobs: int,
    excluded: Sequence[str],
) -> tuple[list[DriveFrame], dict[str, int]]:
    """PilotNet on each lane-following frame, raw and derained (``jobs`` threads: the engines
    release the GIL); also how many frames of each excluded segment were left out."""
    from derain import contract

    def one(item: tuple[int, float, dict, np.ndarray]) -> DriveFrame:
        input_frame, time_s, values, rgb = item
        prepared = contract.prepare_frame(rgb)
        return DriveFrame(
            drive=drive,
            frame=input_frame,
            time_s=time_s,
            segment=values["segment"],
            recorded_deg=float(values["steering_wheel_deg"]),
            raw_deg=float(steerer.run(prepared)),
            derained_deg=float(steerer.run(derainer.run(prepared))),
        )

    left_out: dict[str, int] = {}
    results: list[DriveFrame] = []
    pending: list[tuple[int, float, dict, np.ndarray]] = []
    with ThreadPoolExecutor(max_workers=max(1, jobs)) as pool:
        for item in frames:
            segment = item[2]["segment"]
            if segment in excluded:
                left_out[segment] = left_out.get(segment, 0) + 1
                continue
            pending.append(item)
            if len(pending) >= FRAMES_IN_FLIGHT_PER_JOB * max(1, jobs):
                results.extend(pool.map(one, pending))
                pending = []
        results.extend(pool.map(one, pending))
    return results, left_out


def drive_summary(frames: Sequence[DriveFrame], draws: int = 10_000, seed: int = 0) -> dict[str, Any]:
    """Each condition's error against the recorded angles, and the derained frame's absolute error
    minus the raw frame's, frame by frame, with a bootstrap interval of its mean."""
    from derain.experiments.stats import bootstrap_interval
    from derain.metrics import mae, r2_score

    if not frames:
        raise ValueError("no frames to evaluate")
    recorded = np.array([f.recorded_deg for f in frames])
    predicted = {
        "raw": np.array([f.raw_deg for f in frames]),
        "derained": np.array([f.derained_deg for f in frames]),
    }
    conditions = {}
    for name, values in predicted.items():
        error = values - recorded
        r2 = r2_score(recorded, values) if error.size > 1 else math.nan
        conditions[name] = {
            "mae_deg": mae(values, recorded),
            "max_abs_error_deg": float(np.abs(error).max()),
            "mean_error_deg": float(error.mean()),
            "sd_error_deg": float(error.std(ddof=1)) if error.size > 1 else 0.0,
            "r2_vs_recorded": r2 if math.isfinite(r2) else None,  # None: one frame, or one recorded angle
        }
    gain = np.abs(predicted["derained"] - recorded) - np.abs(predicted["raw"] - recorded)
    return {
        "frames": len(frames),
        "conditions": conditions,
        "derained_minus_raw_abs_error": {
            "mean_deg": float(gain.mean()),
            "interval95": bootstrap_interval(gain.tolist(), draws=draws, seed=seed),
            "draws": draws,
            "seed": seed,
            "frames_better": int((gain < 0).sum()),
            "frames_worse": int((gain > 0).sum()),
        },
    }


def frames_csv(frames: Sequence[DriveFrame]) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(["drive", "frame", "time_s", "segment", "recorded_deg", "raw_deg", "derained_deg"])
    for f in frames:
        writer.writerow(
            [f.drive, f.frame, f"{f.time_s:.3f}", f.segment]
            + [f"{v:.4f}" for v in (f.recorded_deg, f.raw_deg, f.derained_deg)]
        )
    return buf.getvalue()


def figure_steering(frames: Sequence[DriveFrame], path: Path) -> None:
    """The driver's angle and PilotNet's on the raw and the derained frames along the drive(s)."""
    from derain.experiments.figures import pyplot, save_figure

    plt = pyplot()
    drives = list(dict.fromkeys(f.drive for f in frames))
    fig, axes = plt.subplots(len(drives), 1, figsize=(9, 3.2 * len(drives)), squeeze=False)
    for ax, drive in zip(axes[:, 0], drives, strict=True):
        mine = [f for f in frames if f.drive == drive]
        t = np.array([f.time_s for f in mine])
        ax.plot(t, [f.recorded_deg for f in mine], color="black", lw=1.4, label="recorded (the driver)")
        ax.plot(t, [f.raw_deg for f in mine], color="tab:red", lw=1.0, label=CONDITIONS["raw"])
        ax.plot(t, [f.derained_deg for f in mine], color="tab:green", lw=1.0, label=CONDITIONS["derained"])
        ax.set_title(f"{drive}: steering-wheel angle along the drive")
        ax.set_xlabel("time (s)")
        ax.set_ylabel("steering wheel (deg)")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    save_figure(fig, path)


def _interval_text(interval: Sequence[float] | None) -> str:
    return f"[{interval[0]:+.3f}, {interval[1]:+.3f}]" if interval else "(too few frames)"


def _per_drive(drives: Sequence[dict[str, Any]]) -> list[str]:
    """Each drive's own numbers, and on how many deraining lowered the error: drives, not the
    frames of one, are the independent repeats a claim needs."""
    lines = [
        "### Per drive",
        "",
        "| Drive | Frames | MAE raw (deg) | MAE derained (deg) | Derained − raw [95%] |",
        "|---|---:|---:|---:|---:|",
    ]
    lower = 0
    for d in drives:
        s = d["summary"]
        gain = s["derained_minus_raw_abs_error"]
        lower += gain["mean_deg"] < 0
        lines.append(
            f"| {d['drive']} | {s['frames']} | {s['conditions']['raw']['mae_deg']:.3f} | "
            f"{s['conditions']['derained']['mae_deg']:.3f} | {gain['mean_deg']:+.3f} "
            f"{_interval_text(gain['interval95'])} |"
        )
    return [*lines, "", f"Deraining lowered PilotNet's mean error on {lower} of {len(drives)} drives."]


def report_markdown(results: dict[str, Any]) -> str:
    from derain.experiments.steering import model_line

    s = results["summary"]
    gain = s["derained_minus_raw_abs_error"]
    interval = gain["interval95"]
    shown = _interval_text(interval)
    left_out = ", ".join(f"{n} {k}" for k, n in results["left_out"].items()) or "none"
    lines = [
        "# Steering on a drive: the rainy frames as they came, and derained",
        "",
        "Generated by `derain experiment drive`; every number below is measured, none typed.",
        "",
        "## Set-up",
        "",
        *(
            f"- Drive `{d['drive']}`: `{d['source']}`, log `{d['log']}` (keyed by {d['keyed_by']}), "
            f"frames timed by {d['frame_times']}, every {d['every']}: {d['frames']} frames evaluated"
            for d in results["drives"]
        ),
        f"- Left out (not lane following, as the steering test does): {left_out}.",
        f"- Engine: `--backend {results['backend']}`; {results['jobs']} frames in parallel; "
        f"{results['seconds']:.0f} s.",
        model_line("Deraining model (ours)", results["models"]["derain"]),
        model_line("PilotNet", results["models"]["pilotnet"]),
        "- Error = PilotNet's predicted steering-wheel angle minus the driver's recorded one, in degrees.",
        "",
        "## Steering error against the driver",
        "",
        "| PilotNet on | MAE (deg) | Max abs error | Mean error | SD of the error | R² vs recorded |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for name, label in CONDITIONS.items():
        c = s["conditions"][name]
        r2 = f"{c['r2_vs_recorded']:.3f}" if c["r2_vs_recorded"] is not None else "—"
        lines.append(
            f"| {label} | {c['mae_deg']:.3f} | {c['max_abs_error_deg']:.2f} | {c['mean_error_deg']:+.2f} | "
            f"{c['sd_error_deg']:.2f} | {r2} |"
        )
    verdict = (
        "lower: deraining made PilotNet steer closer to the driver"
        if interval and interval[1] < 0
        else "higher: deraining made PilotNet steer further from the driver"
        if interval and interval[0] > 0
        else "not separated from zero by this drive"
    )
    lines += ["", *_per_drive(results["drives"])] if len(results["drives"]) > 1 else []
    lines += [
        "",
        f"Derained minus raw absolute error, frame by frame: mean {gain['mean_deg']:+.3f}° {shown} (95% "
        f"percentile bootstrap over the frames, {gain['draws']:,} draws, seed {gain['seed']}): {verdict}. "
        f"Better on {gain['frames_better']} frames, worse on {gain['frames_worse']} of {s['frames']}. "
        "Consecutive frames of one drive are not independent, so the interval is narrower than another "
        "drive's spread would make it: compare several drives before a claim.",
        "",
        f"![steering along the drive]({FIGURE_FILE})",
        "",
        f"Per-frame angles: [{FRAMES_FILE}]({FRAMES_FILE}).",
        "",
    ]
    return "\n".join(lines)


def run_drive(
    inputs: Sequence[Path],
    drive_logs: Sequence[Path],
    out: Path,
    derain_model: Path,
    pilotnet_model: Path,
    towns: Sequence[str] | None = None,
    fps: float | None = None,
    every: int = 1,
    max_frames: int | None = None,
    backend: str = "rust",
    jobs: int | None = None,
    log=print,
) -> dict[str, Any]:
    """Evaluate every drive (one log each, in order) and write the report into ``out``."""
    import json
    import os

    from derain.data.drive_log import DriveLogError, read_drive_log
    from derain.data.rainify import frame_rate, town_names
    from derain.experiments import engines
    from derain.experiments.figures import write_text
    from derain.experiments.steering import EXCLUDED_SEGMENTS, model_info

    if len(drive_logs) != len(inputs):
        raise ValueError(
            f"--drive-log gives {len(drive_logs)} log(s) for {len(inputs)} input(s); give one per --in, in order"
        )
    if every < 1 or (max_frames is not None and max_frames < 1):
        raise ValueError(f"--every and --max-frames must be at least 1 (got {every}, {max_frames})")
    started = time.perf_counter()
    logs = [read_drive_log(p) for p in drive_logs]  # every log and frame rate, before a frame is derained
    rates = [frame_rate(Path(source), fps, drive_log) for source, drive_log in zip(inputs, logs, strict=True)]
    names = town_names(inputs, towns)
    if len(set(names)) != len(names):
        raise ValueError(f"inputs share a drive name ({names}); name them with --town")
    derainer = engines.load(derain_model, "derain", backend)
    steerer = engines.load(pilotnet_model, "steering", backend)
    jobs = jobs or os.cpu_count() or 1
    frames: list[DriveFrame] = []
    left_out: dict[str, int] = {}
    drives = []
    for source, name, drive_log, rate in zip(inputs, names, logs, rates, strict=True):
        log(f"drive: {name} ({source}) on --backend {backend}, {jobs} jobs")
        try:
            evaluated, skipped = evaluate_drive(
                name,
                logged_frames(Path(source), drive_log, rate, fps is None, every, max_frames),
                derainer,
                steerer,
                jobs,
                EXCLUDED_SEGMENTS,
            )
        except DriveLogError as exc:
            raise ValueError(str(exc)) from exc
        if not evaluated:
            raise ValueError(f"{source}: no lane-following frames to evaluate (left out: {skipped})")
        frames += evaluated
        for k, n in skipped.items():
            left_out[k] = left_out.get(k, 0) + n
        drives.append(
            {
                "drive": name,
                "source": str(source),
                "log": str(drive_log.path),
                "keyed_by": drive_log.key,
                "log_sha256": drive_log.sha256,
                "fps": rate,
                "frame_times": "the video's own timestamps"
                if fps is None and Path(source).is_file()
                else f"position / {rate:g} frames/s",
                "every": every,
                "frames": len(evaluated),
                "summary": drive_summary(evaluated),
            }
        )
    results = {
        "drives": drives,
        "left_out": left_out,
        "backend": backend,
        "jobs": jobs,
        "models": {"derain": model_info(derainer), "pilotnet": model_info(steerer)},
        "summary": drive_summary(frames),
        "seconds": time.perf_counter() - started,
    }
    out.mkdir(parents=True, exist_ok=True)
    figure_steering(frames, out / FIGURE_FILE)
    write_text(out / FRAMES_FILE, frames_csv(frames))
    write_text(out / JSON_FILE, json.dumps(results, indent=2) + "\n")
    write_text(out / REPORT_FILE, report_markdown(results))
    log(f"wrote {out / REPORT_FILE}")
    return results
