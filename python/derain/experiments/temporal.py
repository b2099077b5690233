"""`derain experiment temporal`: does deraining with the frames before beat deraining one frame?

On the test town, a single-frame model and a temporal one (same architecture and training budget,
the temporal one reading the current frame and the K-1 before it) derain every frame of the
heavy- and light-rain sequences through the Rust engine the service runs. The temporal model is fed
exactly what a live stream gives it: the frames before, oldest first, the sequence's first frame
repeated at its start (``derain.data.samplers.window``, the windows it was trained on).

Reported per model and rain: PSNR/SSIM against the clear frame (every frame), PilotNet's MAE against
the recorded angle on the lane-following frames (those ``derain experiment steering`` uses), and
flicker: the mean absolute change between consecutive output frames (8-bit levels) minus that of
the clear frames, so 0 means the output changes exactly as much as the scene does. Writes
``temporal.md``, ``temporal.json`` (``single`` and ``temporal``: ``psnr_heavy``, ``ssim_heavy``,
``mae_heavy_deg``, ``flicker`` ... for programs) and a side-by-side GIF of the heavy-rain run.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

RESULTS_FILE = "temporal.json"
REPORT_FILE = "temporal.md"
GIF_FILE = "temporal_heavy_rain.gif"
GIF_FRAMES = 30  # frames of the side-by-side GIF (10 frames/s: 3 s)
RAINS = ("heavy_rain", "light_rain")
SHORT = {"heavy_rain": "heavy", "light_rain": "light"}


def flicker(frames: Sequence[np.ndarray]) -> float:
    """Mean absolute change between consecutive uint8 frames, in 8-bit levels."""
    if len(frames) < 2:
        return 0.0
    stack = np.stack(frames).astype(np.int16)
    return float(np.abs(np.diff(stack, axis=0)).mean())


def windows(frames: Sequence[np.ndarray], size: int) -> list[list[np.ndarray]]:
    """Each frame's window of ``size`` frames ending at it, oldest first, the first frame repeated
    where the sequence is younger than the window (the training windows)."""
    from derain.data.samplers import window

    return [[frames[j] for j in window([len(frames)], i, size)] for i in range(len(frames))]


def _mae(predictions: Sequence[float], recorded: Sequence[float]) -> float:
    return float(np.mean(np.abs(np.asarray(predictions) - np.asarray(recorded))))


def pool_town_scores(chunks: Sequence[tuple[int, int, dict[str, Any]]]) -> dict[str, Any]:
    """One model's scores over the test towns from each town's (frames, lane-following frames,
    scores): image scores and flicker weighted by the town's frames, the steering MAEs (``mae_*``,
    over the lane-following frames only) by its lane-following frames, so that both are the means
    over the pooled frames they were measured on."""
    pooled: dict[str, Any] = {}
    for key, value in chunks[0][2].items():
        if key == "frames_per_window":
            pooled[key] = value
            continue
        weights = [lane if key.startswith("mae_") else n for n, lane, _ in chunks]
        total = sum(weights)
        pooled[key] = sum(w * s[key] for w, (_, _, s) in zip(weights, chunks, strict=True) if w) / total
    return pooled


def _require_lane_angles(recording, towns: Sequence[str]) -> None:
    """Refuse, before any frame is derained, test towns whose lane-following frames PilotNet is
    scored on are missing or have no recorded angle (a rainify recording of footage without angles
    wrote NaN into the report and invalid JSON)."""
    from derain.experiments.steering import lane_following, require_recorded_angles

    lane = [(town, r) for town in towns for r in lane_following(recording.frames(town))]
    if not lane:
        raise ValueError(
            f"{recording.root}: the test town(s) {', '.join(towns)} have no lane-following frames"
        )
    require_recorded_angles(
        [(recording.root / town / "frames.csv", r) for town, r in lane], "the temporal test"
    )


def evaluate_model(
    derainer,
    steerer,
    sequences: dict[str, list[np.ndarray]],
    clear: list[np.ndarray],
    lane: np.ndarray,
    recorded: np.ndarray,
) -> tuple[dict[str, Any], dict[str, list[np.ndarray]]]:
    """One model on every rain sequence of the test town: scores, MAE, flicker, and its outputs."""
    from derain.experiments.steering import image_scores

    result: dict[str, Any] = {"frames_per_window": int(derainer.frames)}
    outputs: dict[str, list[np.ndarray]] = {}
    for rain, frames in sequences.items():
        started = time.perf_counter()
        if derainer.frames > 1:
            derained = [np.asarray(derainer.derain_window(w)) for w in windows(frames, derainer.frames)]
        else:
            derained = [np.asarray(derainer.derain(f)) for f in frames]
        seconds = time.perf_counter() - started
        scores = [image_scores(d, c) for d, c in zip(derained, clear, strict=True)]
        angles = [float(steerer.steer(derained[i])) for i in np.flatnonzero(lane)]
        short = SHORT[rain]
        result[f"psnr_{short}"] = float(np.mean([s["psnr"] for s in scores]))
        result[f"ssim_{short}"] = float(np.mean([s["ssim"] for s in scores]))
        result[f"mae_{short}_deg"] = _mae(angles, recorded[lane])
        result[f"flicker_{short}"] = flicker(derained) - flicker(clear)
        result[f"ms_per_frame_{short}"] = 1e3 * seconds / len(frames)
        outputs[rain] = derained
    result["flicker"] = result["flicker_heavy"]
    return result, outputs


def write_gif(
    path: Path, columns: Sequence[Sequence[np.ndarray]], count: int = GIF_FRAMES, scale: int = 128
) -> Path:
    """Side by side, one column per sequence (same length), the first ``count`` frames, each scaled
    to ``scale`` pixels, at 10 frames/s."""
    import cv2
    from PIL import Image

    images = []
    for i in range(min(count, len(columns[0]))):
        row = np.concatenate(
            [cv2.resize(c[i], (scale, scale), interpolation=cv2.INTER_AREA) for c in columns], axis=1
        )
        images.append(Image.fromarray(row))
    path.parent.mkdir(parents=True, exist_ok=True)
    images[0].save(path, save_all=True, append_images=images[1:], duration=100, loop=0, optimize=True)
    return path


def temporal_markdown(results: dict[str, Any]) -> str:
    single, temporal = results["single"], results["temporal"]
    k = temporal["frames_per_window"]
    rows = [
        ("PSNR derained heavy (dB)", "psnr_heavy", 2),
        ("SSIM derained heavy", "ssim_heavy", 3),
        ("PSNR derained light (dB)", "psnr_light", 2),
        ("SSIM derained light", "ssim_light", 3),
        ("PilotNet MAE derained heavy (°)", "mae_heavy_deg", 2),
        ("PilotNet MAE derained light (°)", "mae_light_deg", 2),
        ("flicker heavy (8-bit levels above the clear frames')", "flicker_heavy", 2),
        ("flicker light", "flicker_light", 2),
        ("GFLOPs per frame", "gflops", 3),
    ]
    inputs = results["inputs"]
    lines = [
        "# Temporal deraining: the frames before vs one frame",
        "",
        f"Made by `{results['command']}` on {results['frames']} frames of the test town "
        f"({', '.join(results['towns'])}), every frame of the heavy- and light-rain runs, through the Rust "
        f"engine; steering on the {results['lane_frames']} lane-following frames with `{results['pilotnet']}`. "
        f"The temporal model reads the current frame and the {k - 1} before it (oldest first; the run's "
        "first frame repeated at its start, as in training).",
        "",
        f"| | rainy input | single-frame (`{results['single_model']}`) | temporal, K = {k} "
        f"(`{results['temporal_model']}`) | change |",
        "|---|---:|---:|---:|---:|",
    ]
    for label, key, digits in rows:
        base = inputs.get(key)
        base_text = f"{base:.{digits}f}" if base is not None else ""
        change = temporal[key] - single[key]
        lines.append(
            f"| {label} | {base_text} | {single[key]:.{digits}f} | {temporal[key]:.{digits}f} | {change:+.{digits}f} |"
        )
    lines += ["", "Training budget of each model (from its provenance):", ""]
    for name in ("single", "temporal"):
        budget = results["budgets"][name]
        lines.append(f"- {name}: {budget}")
    lines += [
        "",
        "`temporal.json` also holds the wall time per frame of each model in this run "
        "(`ms_per_frame_*`, the machine as it was: shared with other jobs, so not a benchmark).",
    ]
    gain = temporal["psnr_heavy"] - single["psnr_heavy"]
    lines += [
        "",
        "## What it says",
        "",
        f"- Heavy rain: the temporal model is {gain:+.2f} dB PSNR against the single-frame model "
        f"(target +1 dB: {'met' if gain >= 1.0 else 'not met'}), and flicker changes by "
        f"{temporal['flicker_heavy'] - single['flicker_heavy']:+.2f} levels "
        f"({'less' if temporal['flicker_heavy'] < single['flicker_heavy'] else 'not less'} flicker).",
        f"- Steering on derained heavy rain: {single['mae_heavy_deg']:.2f}° single vs {temporal['mae_heavy_deg']:.2f}° "
        f"temporal (heavy rain itself {inputs['mae_heavy_deg']:.2f}°, clear {inputs['mae_clear_deg']:.2f}°).",
        "",
    ]
    if results.get("ceiling"):
        lines += _ceiling_markdown(results)
    lines += [
        f"![heavy rain | single-frame | temporal | clear]({GIF_FILE})",
        "",
        "Columns of the GIF: heavy rain, single-frame derained, temporal derained, clear.",
        "",
    ]
    return "\n".join(lines)


def _ceiling_scores(
    recording, town: str, sequences: dict[str, list[np.ndarray]], clear: list[np.ndarray], single
) -> dict[str, list[float]]:
    """Per frame of one town: how far each rain's drops take a frame from its drop-free twin, the
    twin against the clear frame, and the single-frame model on the twin (see temporal_ceiling)."""
    from derain import contract
    from derain.experiments.steering import image_psnr, image_scores
    from derain.experiments.temporal_ceiling import check_matches_recording, render_without_drops

    twins = render_without_drops(recording, town, RAINS)
    scores: dict[str, list[float]] = {
        "match_psnr_db": [check_matches_recording(recording, town, twins["clear"])]
    }
    for rain in RAINS:
        short = SHORT[rain]
        prepared = [contract.prepare_frame(image) for image in twins[rain]]
        derained = [np.asarray(single.derain(f)) for f in prepared]
        scores[f"psnr_{short}_drops"] = [
            image_psnr(r, t) for r, t in zip(sequences[rain], prepared, strict=True)
        ]
        outputs = [image_scores(d, c) for d, c in zip(derained, clear, strict=True)]
        scores[f"psnr_{short}_without_drops"] = [
            image_psnr(t, c) for t, c in zip(prepared, clear, strict=True)
        ]
        scores[f"psnr_{short}_single_without_drops"] = [s["psnr"] for s in outputs]
        scores[f"ssim_{short}_single_without_drops"] = [s["ssim"] for s in outputs]
    return scores


def _ceiling_markdown(results: dict[str, Any]) -> list[str]:
    ceiling, single, temporal = results["ceiling"], results["single"], results["temporal"]
    lines = [
        "## The ceiling: the same rain without its drops",
        "",
        "Frames of one weather differ only in where the drops fall (new every frame); light, fog and "
        "wet road are the same in each. So the frames before can tell the model only where this "
        "frame's drops are and what they hide. The generator renders the test town again in the same "
        "weathers without the drops (its clear frames re-rendered "
        + (
            "identical to the recorded ones"
            if ceiling.get("clear_rerender_min_psnr_db") is None
            else f"at least {ceiling['clear_rerender_min_psnr_db']:.1f} dB from the recorded ones"
        )
        + "), and the single-frame model derains those too: what it would score had every drop "
        "been removed perfectly before it, the most any use of the frames before can reach with it.",
        "",
        "| | heavy rain | light rain |",
        "|---|---:|---:|",
    ]

    def gain(short: str) -> float:  # what the drop-free twin is worth to the single-frame model
        return ceiling[f"psnr_{short}_single_without_drops"] - single[f"psnr_{short}"]

    def bound(short: str) -> float:  # the same from the error budget
        return drop_bound_db(ceiling[f"psnr_{short}_drops"], single[f"psnr_{short}"])

    rows = [  # (label, value of a rain, format)
        (
            "PSNR of the rainy frame against its drop-free twin (dB)",
            lambda r: ceiling[f"psnr_{r}_drops"],
            ".2f",
        ),
        (
            "PSNR of the drop-free twin against the clear frame (dB)",
            lambda r: ceiling[f"psnr_{r}_without_drops"],
            ".2f",
        ),
        ("single-frame model on the rain, PSNR (dB)", lambda r: single[f"psnr_{r}"], ".2f"),
        (
            "single-frame model on the drop-free twin, PSNR (dB)",
            lambda r: ceiling[f"psnr_{r}_single_without_drops"],
            ".2f",
        ),
        ("ceiling of the frames before: the difference (dB)", gain, "+.2f"),
        ("single-frame model on the rain, SSIM", lambda r: single[f"ssim_{r}"], ".3f"),
        (
            "single-frame model on the drop-free twin, SSIM",
            lambda r: ceiling[f"ssim_{r}_single_without_drops"],
            ".3f",
        ),
        (
            "the drops' error as a share of the single-frame model's (%)",
            lambda r: 100 * drop_share(ceiling[f"psnr_{r}_drops"], single[f"psnr_{r}"]),
            ".2f",
        ),
        ("gain if all of it were taken off (dB)", bound, "+.2f"),
        (
            "temporal model's gain over the single-frame model (dB)",
            lambda r: temporal[f"psnr_{r}"] - single[f"psnr_{r}"],
            "+.2f",
        ),
    ]
    for label, value, spec in rows:
        lines.append(f"| {label} | {format(value('heavy'), spec)} | {format(value('light'), spec)} |")
    lines += [
        "",
        "The share and its gain estimate the same from the error budget (mean PSNRs as MSEs): the drops' "
        "whole difference from the drop-free frame, against what the single-frame model leaves wrong. "
        "The drops weigh more in SSIM, which reads structure: that is where the frames before can help.",
        "",
        f"On heavy rain, removing every drop perfectly is worth {gain('heavy'):+.2f} dB to the "
        f"single-frame model (and at most {bound('heavy'):+.2f} dB by the error budget): "
        + (
            "below the +1 dB target, so on this generator's rain no temporal model reaches it; what is "
            "left after the single-frame model is the weather's light, the same in every frame."
            if max(gain("heavy"), bound("heavy")) < 1.0
            else "the ceiling leaves room for the +1 dB target."
        ),
        "",
    ]
    return lines


def drop_share(psnr_drops: float, psnr_single: float) -> float:
    """The drops' mean squared difference from the drop-free frame as a share of the single-frame
    model's mean squared error, from the two (mean) PSNRs."""
    return 10 ** (-psnr_drops / 10) / 10 ** (-psnr_single / 10)


def drop_bound_db(psnr_drops: float, psnr_single: float) -> float:
    """PSNR gained if the drops' whole squared error came off the single-frame model's (inf if it
    would leave none)."""
    share = drop_share(psnr_drops, psnr_single)
    return float("inf") if share >= 1 else -10 * np.log10(1 - share)


def _gflops(provenance: dict[str, Any]) -> float:
    """The model's cost per frame, counted from the architecture its provenance records."""
    from derain.models import build_model, flops_per_frame

    return flops_per_frame(build_model(provenance["model"], provenance["arch"])) / 1e9


def _budget(provenance: dict[str, Any]) -> str:
    training = provenance.get("training") or {}
    parts = [f"{provenance.get('model')} {provenance.get('arch')}"]
    if training.get("frames_seen"):
        parts.append(f"{int(training['frames_seen']):,} frames seen")
    if training.get("epoch_seconds"):
        parts.append(f"{training['epoch_seconds'] / 60:.1f} min of epochs")
    if training.get("precision"):
        parts.append(str(training["precision"]))
    if provenance.get("epochs"):
        parts.append(f"{provenance['epochs']} epochs")
    return ", ".join(parts)


def run_temporal(
    data: Path,
    single_model: Path,
    temporal_model: Path,
    pilotnet: Path,
    out: Path,
    command: str,
    gif: bool = True,
    ceiling: bool = False,
    log=print,
) -> dict[str, Any]:
    """``ceiling``: also render the test town's rain again without its drops and score the
    single-frame model on it (``derain.experiments.temporal_ceiling``): the most the frames before can
    add at that model's level. Needs a recording made by the built-in generator."""
    import torch

    from derain import _native, contract
    from derain.data.datasets import open_recording
    from derain.experiments.engines import read_provenance
    from derain.experiments.steering import image_scores, lane_following

    # The scores (SSIM's convolutions) run on one torch thread: more only contend with the engine and
    # with whatever else runs on the machine (measured: 1.5 s per frame on 2 threads beside a training
    # run, 0.23 s on one).
    torch.set_num_threads(1)
    data, out = Path(data), Path(out)
    recording = open_recording(data)
    towns = recording.split_towns("test")
    if not towns:
        raise ValueError(f"{data / 'meta.json'} names no test town present in the recording")
    provenance = {
        name: read_provenance(Path(p), "derain")
        for name, p in (("single", single_model), ("temporal", temporal_model))
    }
    single = _native.Derainer(str(single_model))
    temporal = _native.Derainer(str(temporal_model))
    if single.frames != 1:
        raise ValueError(f"{single_model}: reads {single.frames} frames; --single needs a single-frame model")
    if temporal.frames < 2:
        raise ValueError(
            f"{temporal_model}: reads one frame; --temporal needs a temporal model (derain train --frames K)"
        )
    steerer = _native.Steerer(str(pilotnet))
    _require_lane_angles(recording, towns)

    results: dict[str, Any] = {"single": {}, "temporal": {}}
    per_model: dict[str, dict[str, list]] = {"single": {}, "temporal": {}}
    clear_all: list[np.ndarray] = []
    rainy_all: dict[str, list[np.ndarray]] = {r: [] for r in RAINS}
    lane_all: list[bool] = []
    recorded_all: list[float] = []
    input_flicker: dict[str, list[tuple[int, float]]] = {r: [] for r in RAINS}
    ceiling_scores: dict[str, list[float]] = {}
    for town in towns:  # each town is its own sequence: windows never cross towns
        records = recording.frames(town)
        lane_ids = {r.frame for r in lane_following(records)}
        clear = [contract.prepare_frame(recording.load_image(town, "clear", r.frame)) for r in records]
        sequences = {
            rain: [contract.prepare_frame(recording.load_image(town, rain, r.frame)) for r in records]
            for rain in RAINS
        }
        lane = np.array([r.frame in lane_ids for r in records])
        recorded = np.array([r.steering_wheel_deg for r in records], dtype=np.float64)
        log(f"temporal: {town}, {len(records)} frames, {int(lane.sum())} lane-following")
        for name, model in (("single", single), ("temporal", temporal)):
            scores, outputs = evaluate_model(model, steerer, sequences, clear, lane, recorded)
            per_model[name].setdefault("scores", []).append((len(records), int(lane.sum()), scores))
            # only the GIF's frames are kept (the first of the heavy-rain sequence), not every output
            shown = per_model[name].setdefault("heavy_rain", [])
            shown.extend(outputs["heavy_rain"][: max(GIF_FRAMES - len(shown), 0)])
        if ceiling:
            log(f"temporal: {town}, rendering its rain again without the drops")
            for key, values in _ceiling_scores(recording, town, sequences, clear, single).items():
                ceiling_scores.setdefault(key, []).extend(values)
        clear_all += clear
        for rain in RAINS:
            rainy_all[rain] += sequences[rain]
            input_flicker[rain].append((len(records), flicker(sequences[rain]) - flicker(clear)))
        lane_all += list(lane)
        recorded_all += list(recorded)
    for name in ("single", "temporal"):
        results[name] = pool_town_scores(per_model[name]["scores"])
        results[name]["gflops"] = _gflops(provenance[name])
    lane_mask = np.array(lane_all)
    recorded_arr = np.array(recorded_all)
    inputs: dict[str, float] = {}
    for rain in RAINS:
        short = SHORT[rain]
        scores = [image_scores(r, c) for r, c in zip(rainy_all[rain], clear_all, strict=True)]
        inputs[f"psnr_{short}"] = float(np.mean([s["psnr"] for s in scores]))
        inputs[f"ssim_{short}"] = float(np.mean([s["ssim"] for s in scores]))
        inputs[f"mae_{short}_deg"] = _mae(
            [float(steerer.steer(rainy_all[rain][i])) for i in np.flatnonzero(lane_mask)],
            recorded_arr[lane_mask],
        )
        inputs[f"flicker_{short}"] = sum(n * f for n, f in input_flicker[rain]) / len(clear_all)
    inputs["mae_clear_deg"] = _mae(
        [float(steerer.steer(clear_all[i])) for i in np.flatnonzero(lane_mask)], recorded_arr[lane_mask]
    )
    results.update(
        inputs=inputs,
        towns=towns,
        frames=len(clear_all),
        lane_frames=int(lane_mask.sum()),
        single_model=str(single_model),
        temporal_model=str(temporal_model),
        pilotnet=str(pilotnet),
        budgets={name: _budget(p) for name, p in provenance.items()},
        command=command,
    )
    if ceiling:
        match = min(ceiling_scores.pop("match_psnr_db"))
        results["ceiling"] = {k: float(np.mean(v)) for k, v in ceiling_scores.items()}
        results["ceiling"]["clear_rerender_min_psnr_db"] = None if np.isinf(match) else match
    out.mkdir(parents=True, exist_ok=True)
    if gif:
        write_gif(
            out / GIF_FILE,
            [
                rainy_all["heavy_rain"],
                per_model["single"]["heavy_rain"],
                per_model["temporal"]["heavy_rain"],
                clear_all,
            ],
        )
    (out / RESULTS_FILE).write_text(json.dumps(results, indent=2) + "\n")
    (out / REPORT_FILE).write_text(temporal_markdown(results))
    log(f"wrote {out / REPORT_FILE}, {out / RESULTS_FILE}")
    return results
