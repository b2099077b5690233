"""`derain experiment batching`: the paper's Table 1 and Figures 8-9 on our data.

STSB, STRB and RTRB each train the deraining network with the same budget over several seeds. Every
run is an ordinary ``derain train`` run folder (``<runs>/<scheme>-s<seed>/``), so runs are
resumable: an unfinished one continues from its checkpoint (``--resume``), and a larger ``--epochs``
extends finished runs. When a run is complete, its small result files (``config.json``,
``metrics.jsonl``, ``summary.json`` and ``scores.json``, the final model's scores on the train split;
never the checkpoint) are copied to a results folder meant to be committed
(``reports/runs/batching/<scheme>-s<seed>/``). A run whose results are there is never trained again,
even on a machine without its run folder, so the table can be filled over several invocations
(``--max-new-runs`` bounds one). The report is built from whatever runs are complete and names the
missing ones: scores per scheme (mean, standard deviation, 95% interval over seeds), paired
comparisons of the schemes over seeds with their p-values, the per-epoch validation curves and their
seed spread (the paper's "STSB trains unstably", as a number), and Figures 8-9 from the first seed's
model of each scheme where its checkpoint is still on disk.
"""

from __future__ import annotations

import gc
import json
import math
import shutil
import statistics
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from derain.experiments import paper, stats

SCHEMES = tuple(paper.TABLE1_MSE)  # stsb, strb, rtrb: the paper's order
METRICS = ("mse", "psnr", "ssim")
SPLITS = ("train", "val", "test")
TRAIN_EVAL_FILE = "experiment_train_eval.json"
SCORES_FILE = "scores.json"  # in a results folder: the final model's train-split scores
RESULTS_ROOT = Path("reports/runs/batching")
RESULTS_FILE = "batching.json"
REPORT_FILE = "batching.md"
FIG_SINGLE = "batching_single_frame.png"
FIG_CONSECUTIVE = "batching_consecutive_frames.png"
FIG_CURVES = "batching_val_loss.png"


@dataclass
class Budget:
    """What every run of the experiment gets; stated in the report."""

    epochs: int = 100
    width: int = 64
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    schemes: list[str] = field(default_factory=lambda: list(SCHEMES))
    batch_size: int = 10
    rain: str = "heavy_rain"
    max_frames_per_town: int | None = None
    max_eval_frames_per_town: int | None = None
    train_eval_frames_per_town: int = 40
    device: str | None = None
    threads: int | None = None
    workers: int | None = None
    cache: str | None = None

    def validate(self) -> None:
        if self.epochs < 1:
            raise ValueError(f"--epochs must be at least 1, not {self.epochs}")
        if self.width < 1:
            raise ValueError(f"--width must be at least 1, not {self.width}")
        if not self.seeds:
            raise ValueError("--seeds needs at least one seed")
        if len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"--seeds repeats a seed: {self.seeds}")
        unknown = [s for s in self.schemes if s not in SCHEMES]
        if unknown or not self.schemes:
            raise ValueError(f"--schemes must be among {', '.join(SCHEMES)}, not {unknown or 'nothing'}")
        for name in ("max_frames_per_town", "max_eval_frames_per_town", "train_eval_frames_per_town"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be at least 1, not {value}")


# ------------------------------------------------------------------------------------------- the runs


def run_name(scheme: str, seed: int) -> str:
    return f"{scheme}-s{seed}"


def wanted_settings(data: Path, scheme: str, seed: int, budget: Budget) -> dict[str, Any]:
    """The settings a run folder must have been made with to count as this experiment's run."""
    return {
        "data": str(Path(data).resolve()),
        "scheme": scheme,
        "seed": seed,
        "arch": {"width": budget.width},
        "batch_size": budget.batch_size,
        "rain": budget.rain,
        "max_frames_per_town": budget.max_frames_per_town,
        "max_eval_frames_per_town": budget.max_eval_frames_per_town,
        "model": "derain_net",
    }


def plan_run(run_dir: Path, wanted: dict[str, Any], epochs: int) -> str:
    """What to do with a run folder: ``"train"`` (nothing there), ``"resume"`` (a checkpoint short of
    ``epochs`` or without its final test scores) or ``"done"``.

    Refuses a folder made with other settings, or trained for more epochs than asked, because its
    numbers would not belong to this budget.
    """
    from derain import checkpoint

    if not (run_dir / checkpoint.CHECKPOINT).is_file():
        return "train"
    config = checkpoint.read_json(run_dir / checkpoint.CONFIG)
    saved = dict(config)
    saved["data"] = str(Path(saved.get("data", "")).resolve())
    different = [
        f"{key} {saved.get(key)!r} (wanted {value!r})"
        for key, value in wanted.items()
        if saved.get(key) != value
    ]
    if different:
        raise ValueError(
            f"{run_dir} holds a run made with other settings: {', '.join(different)}; "
            "choose another --runs folder or remove it"
        )
    done_epochs = len(checkpoint.read_metrics(run_dir))
    summary_path = run_dir / checkpoint.SUMMARY
    summary = checkpoint.read_json(summary_path) if summary_path.is_file() else {}
    trained = int(summary.get("epochs", done_epochs)) if summary.get("complete") else done_epochs
    if trained > epochs:
        raise ValueError(
            f"{run_dir} was trained for {trained} epochs, more than --epochs {epochs}; "
            "choose another --runs folder or ask for at least as many epochs"
        )
    if summary.get("complete") and trained == epochs:
        return "done"
    return "resume"


def train_argv(data: Path, run_dir: Path, scheme: str, seed: int, budget: Budget, resume: bool) -> list[str]:
    """The ``derain train`` command line of one run."""
    if resume:
        argv = ["train", "--out", str(run_dir), "--resume", "--epochs", str(budget.epochs)]
    else:
        argv = [
            "train",
            "--data",
            str(Path(data).resolve()),
            "--out",
            str(run_dir),
            "--scheme",
            scheme,
            "--seed",
            str(seed),
            "--epochs",
            str(budget.epochs),
            "--width",
            str(budget.width),
            "--batch-size",
            str(budget.batch_size),
            "--rain",
            budget.rain,
        ]
        if budget.max_frames_per_town is not None:
            argv += ["--max-frames-per-town", str(budget.max_frames_per_town)]
        if budget.max_eval_frames_per_town is not None:
            argv += ["--max-eval-frames-per-town", str(budget.max_eval_frames_per_town)]
    for flag, value in (
        ("--device", budget.device),
        ("--threads", budget.threads),
        ("--workers", budget.workers),
        ("--cache", budget.cache),
    ):
        if value is not None:
            argv += [flag, str(value)]
    return argv


def run_trainer(argv: list[str]) -> None:
    """Run ``derain <argv>`` in this process; a failure raises with the command line."""
    from derain.cli import main

    code = main(argv)
    if code != 0:
        raise RuntimeError(f"`derain {' '.join(argv)}` failed with exit code {code} (its error is above)")


def published_state(
    result_dir: Path,
    wanted: dict[str, Any],
    identity: dict[str, Any],
    epochs: int,
    train_eval_frames: int | None = None,
) -> str:
    """A results folder's state: ``"missing"`` (no complete results), ``"short"`` (complete, fewer
    epochs than asked: to be extended), ``"rescore"`` (complete, its train split scored on another
    number of frames per town than ``train_eval_frames``) or ``"done"``. Refuses results made with
    other settings or on other data, and results of more epochs than asked."""
    from derain import checkpoint

    files = [result_dir / checkpoint.CONFIG, result_dir / checkpoint.SUMMARY, result_dir / SCORES_FILE]
    if not all(f.is_file() for f in files):
        return "missing"
    config = checkpoint.read_json(result_dir / checkpoint.CONFIG)
    different = [
        f"{key} {config.get(key)!r} (wanted {value!r})"
        for key, value in wanted.items()
        if key != "data" and config.get(key) != value
    ]
    from derain.data.datasets import recording_identity

    theirs = recording_identity(config.get("data_meta", {}))
    different += [
        f"recording {key} {theirs[key]!r} (wanted {identity[key]!r})"
        for key in identity
        if theirs[key] != identity[key]
    ]
    if different:
        raise ValueError(
            f"{result_dir} holds results made with other settings: {', '.join(different)}; "
            "choose another --results folder or remove it"
        )
    summary = checkpoint.read_json(result_dir / checkpoint.SUMMARY)
    if not summary.get("complete"):
        return "missing"
    trained = int(summary.get("epochs", 0))
    if trained > epochs:
        raise ValueError(
            f"{result_dir} holds a run of {trained} epochs, more than --epochs {epochs}; "
            "choose another --results folder or ask for at least as many epochs"
        )
    if trained != epochs:
        return "short"
    scored_on = checkpoint.read_json(result_dir / SCORES_FILE).get("frames_per_town")
    if train_eval_frames is not None and scored_on != train_eval_frames:
        return "rescore"
    return "done"


def publish_run(
    run_dir: Path, result_dir: Path, train_scores: dict[str, float], frames_per_town: int
) -> None:
    """Copy a complete run's small result files (never its checkpoint) into its results folder."""
    from derain import checkpoint

    result_dir.mkdir(parents=True, exist_ok=True)
    for name in (checkpoint.CONFIG, checkpoint.METRICS_JSONL):
        shutil.copyfile(run_dir / name, result_dir / name)
    epochs = len(checkpoint.read_metrics(run_dir))
    checkpoint.write_json(
        result_dir / SCORES_FILE,
        {"epoch": epochs, "frames_per_town": frames_per_town, "scores": train_scores},
    )
    shutil.copyfile(run_dir / checkpoint.SUMMARY, result_dir / checkpoint.SUMMARY)  # last: marks it complete


def train_all(
    data: Path,
    runs: Path,
    budget: Budget,
    log=print,
    results: Path | None = None,
    max_new_runs: int | None = None,
) -> dict[str, str]:
    """Train (or resume, or skip) every scheme x seed run and publish each complete one to ``results``.

    Returns {run name: what was done}: ``done`` (results already there, or a finished run folder
    only scored and published), ``train``, ``resume``, or ``left`` (not started: ``max_new_runs``
    runs were trained or resumed in this invocation already)."""
    from derain import checkpoint
    from derain.data.datasets import recording_identity, recording_meta

    results = Path(results) if results is not None else runs
    identity = recording_identity(recording_meta(data))
    plans = {}
    for scheme in budget.schemes:
        for seed in budget.seeds:
            name = run_name(scheme, seed)
            wanted = wanted_settings(data, scheme, seed, budget)
            state = published_state(results / name, wanted, identity, budget.epochs, train_eval_limit(budget))
            if state == "done":
                plans[name] = (scheme, seed, runs / name, "published")
            elif state == "rescore":
                # the report states one number of train frames for every run: score this one again
                if plan_run(runs / name, wanted, budget.epochs) != "done":
                    scored_on = checkpoint.read_json(results / name / SCORES_FILE).get("frames_per_town")
                    raise ValueError(
                        f"{results / name}: its train split was scored on the first {scored_on} frames "
                        f"of each train town, not {train_eval_limit(budget)} (--train-eval-frames-per-town), "
                        f"and its checkpoint is not in {runs / name} to score it again; "
                        f"ask for --train-eval-frames-per-town {scored_on}"
                    )
                plans[name] = (scheme, seed, runs / name, "done")
            else:
                plans[name] = (scheme, seed, runs / name, plan_run(runs / name, wanted, budget.epochs))
    actions: dict[str, str] = {}
    started = 0
    for name, (_scheme, _seed, run_dir, plan) in plans.items():
        if plan == "published":
            log(f"{name}: complete ({budget.epochs} epochs) in {results / name}, skipped")
            actions[name] = "done"
            continue
        if plan != "done":
            if max_new_runs is not None and started >= max_new_runs:
                log(f"{name}: left for a later invocation (--max-new-runs {max_new_runs})")
                actions[name] = "left"
                continue
            started += 1
            log(f"{name}: {'resuming' if plan == 'resume' else 'training'} to {budget.epochs} epochs")
            run_trainer(train_argv(data, run_dir, _scheme, _seed, budget, resume=plan == "resume"))
            gc.collect()  # the trainer's frame cache goes before the next run builds its own
        log(f"{name}: scoring the train split and publishing to {results / name}")
        scores = train_split_scores(run_dir, data, budget)
        publish_run(run_dir, results / name, scores, train_eval_limit(budget))
        actions[name] = plan
    return actions


# ------------------------------------------------------------------------------------------ scoring


def _prepare(batch, device):
    from derain.data.datasets import to_unit_float

    return to_unit_float(batch["rainy"].to(device)), to_unit_float(batch["clear"].to(device))


def score_split(model, dataset, batch_size: int = 10, device: str | None = None) -> dict[str, float]:
    """Mean MSE, PSNR and SSIM of a model over a ``PairedFrames`` dataset, as the trainer scores."""
    from derain.train import Task, evaluate, image_metrics, make_loss, select_device

    task = Task(
        train=dataset,
        val=dataset,
        test=dataset,
        loss=make_loss("mse"),
        metrics=image_metrics,
        prepare=_prepare,
    )
    from derain.settings import TrainSettings

    settings = TrainSettings(batch_size=batch_size, workers=0)  # evaluation runs in fp32 on the CPU
    where = select_device(device)
    return evaluate(model.to(where), task, dataset, settings, where)


def train_eval_limit(budget: Budget) -> int:
    """Frames per train town the train split is scored on."""
    limit = budget.train_eval_frames_per_town
    return limit if budget.max_frames_per_town is None else min(limit, budget.max_frames_per_town)


def train_split_scores(run_dir: Path, data: Path, budget: Budget) -> dict[str, float]:
    """The final model's scores on the first frames of every train town (eval mode), cached in the
    run folder next to the checkpoint they belong to."""
    from derain import checkpoint
    from derain.data.datasets import PairedFrames, open_recording

    state_epoch = len(checkpoint.read_metrics(run_dir))
    limit = train_eval_limit(budget)
    cache = run_dir / TRAIN_EVAL_FILE
    if cache.is_file():
        saved = checkpoint.read_json(cache)
        if saved.get("epoch") == state_epoch and saved.get("frames_per_town") == limit:
            return saved["scores"]
    model, _ = checkpoint.load_model(run_dir)
    towns = open_recording(data).split_towns("train")
    dataset = PairedFrames(data, towns, budget.rain, limit)
    scores = score_split(model, dataset, budget.batch_size, budget.device)
    checkpoint.write_json(cache, {"epoch": state_epoch, "frames_per_town": limit, "scores": scores})
    return scores


def collect_run(result_dir: Path) -> dict[str, Any]:
    """One published run's numbers: scores per split, the per-epoch curves, its cost."""
    from derain import checkpoint

    rows = checkpoint.read_metrics(result_dir)
    summary = checkpoint.read_json(result_dir / checkpoint.SUMMARY)
    config = checkpoint.read_json(result_dir / checkpoint.CONFIG)
    train_scores = checkpoint.read_json(result_dir / SCORES_FILE)["scores"]
    final = rows[-1]
    scores = {f"train_{k}": float(train_scores[k]) for k in METRICS}
    scores.update({f"val_{k}": float(final[f"val_{k}"]) for k in METRICS})
    scores.update({f"test_{k}": float(summary["test"][f"test_{k}"]) for k in METRICS})
    scores["train_loss"] = float(final["train_loss"])
    return {
        "run": str(result_dir),
        "scheme": config["scheme"],
        "seed": int(config["seed"]),
        "epochs": len(rows),
        "scores": scores,
        "curves": {
            "epoch": [int(r["epoch"]) for r in rows],
            "train_loss": [float(r["train_loss"]) for r in rows],
            "val_loss": [float(r["val_loss"]) for r in rows],
        },
        "train_seconds": float(sum(float(r.get("epoch_s", 0.0)) for r in rows)),
        "frames_seen": int(sum(int(r.get("frames") or 0) for r in rows)),
        "parameters": config.get("parameters"),
        "flops_per_frame": config.get("flops_per_frame"),
        "device": config.get("device") or "auto",
        "precision": config.get("precision_used", "fp32"),
        "cpu": config.get("cpu"),
        "device_used": config.get("device_used"),
    }


def mean_std(values: list[float]) -> dict[str, Any]:
    """Mean and sample standard deviation (None for a single value) of a metric over seeds."""
    clean = [float(v) for v in values]
    return {
        "mean": statistics.fmean(clean),
        "std": statistics.stdev(clean) if len(clean) > 1 else None,
        "interval95": stats.interval95(clean),
        "n": len(clean),
        "values": clean,
    }


def aggregate(runs: list[dict[str, Any]]) -> dict[str, dict[str, dict[str, Any]]]:
    """{scheme: {metric: mean_std}} over the runs' seeds."""
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for scheme in SCHEMES:
        mine = [r for r in runs if r["scheme"] == scheme]
        if mine:
            keys = mine[0]["scores"].keys()
            out[scheme] = {k: mean_std([r["scores"][k] for r in mine]) for k in keys}
    return out


def ranking(summary: dict[str, dict[str, dict[str, Any]]], metric: str = "test_mse") -> list[str]:
    """Schemes from best to worst by the mean of ``metric`` (lower is better for MSE and loss)."""
    higher_better = metric.endswith(("psnr", "ssim"))
    return sorted(summary, key=lambda s: summary[s][metric]["mean"], reverse=higher_better)


def paired_wins(runs: list[dict[str, Any]], a: str, b: str, metric: str = "test_mse") -> tuple[int, int]:
    """In how many seeds scheme ``a`` had a lower ``metric`` than scheme ``b`` (of the seeds both ran)."""
    by_seed = {(r["scheme"], r["seed"]): r["scores"][metric] for r in runs}
    seeds = sorted({s for (sch, s) in by_seed if sch == a} & {s for (sch, s) in by_seed if sch == b})
    wins = sum(1 for s in seeds if by_seed[(a, s)] < by_seed[(b, s)])
    return wins, len(seeds)


COMPARED = ("test_mse", "test_psnr", "test_ssim", "val_mse")
PAIRS = (("strb", "rtrb"), ("strb", "stsb"), ("rtrb", "stsb"))  # the paper's ordering, pair by pair


def comparisons(runs: list[dict[str, Any]]) -> dict[str, dict[str, dict[str, Any]]]:
    """{"a-b": {metric: paired_comparison}} for every pair of schemes that both have runs."""
    out: dict[str, dict[str, dict[str, Any]]] = {}
    present = {r["scheme"] for r in runs}
    for a, b in PAIRS:
        if a in present and b in present:
            out[f"{a}-{b}"] = {
                metric: stats.paired_comparison(
                    {r["seed"]: r["scores"][metric] for r in runs if r["scheme"] == a},
                    {r["seed"]: r["scores"][metric] for r in runs if r["scheme"] == b},
                )
                for metric in COMPARED
            }
    return out


def stability(runs: list[dict[str, Any]]) -> dict[str, dict[str, float | None]]:
    """{scheme: curve_spread of its validation curves}."""
    return {
        scheme: stats.curve_spread([r["curves"]["val_loss"] for r in runs if r["scheme"] == scheme])
        for scheme in SCHEMES
        if any(r["scheme"] == scheme for r in runs)
    }


# ---------------------------------------------------------------------------------------------- figures


def derain_frames(model, frames: list[np.ndarray]) -> list[np.ndarray]:
    """A torch model's derained frames (uint8, through the contract's output conversion)."""
    import torch

    from derain import contract

    x = torch.from_numpy(np.stack([contract.frame_tensor(f) for f in frames]))
    with torch.no_grad():
        y = model.eval()(x).numpy()
    return [contract.output_to_image(out) for out in y]


def frame_psnr(a: np.ndarray, b: np.ndarray) -> float:
    from derain.metrics import psnr

    to_t = lambda im: np.ascontiguousarray(im.transpose(2, 0, 1), dtype=np.float32) / 255.0  # noqa: E731
    return float(psnr(to_t(a), to_t(b))[0])


def figure_frames(runs: dict[str, Path], data: Path, budget: Budget, out: Path) -> dict[str, Any]:
    """Fig. 8 and Fig. 9 analogues from the first seed's model of each scheme; returns what they show."""
    from derain import checkpoint
    from derain.data.datasets import PairedFrames, open_recording
    from derain.experiments.figures import image_grid

    recording = open_recording(data)
    town = recording.split_towns("test")[0]
    dataset = PairedFrames(data, [town], budget.rain, budget.max_eval_frames_per_town)
    n = len(dataset)
    middle = n // 2
    consecutive = [min(max(0, middle - 1) + i, n - 1) for i in range(3)]
    wanted = sorted(set([middle, *consecutive]))
    loaded = {i: dataset.load(i) for i in wanted}
    frames_of = {i: dataset.refs[i].frame for i in wanted}
    derained = {}
    for scheme, run_dir in runs.items():
        model, _ = checkpoint.load_model(run_dir)
        outs = derain_frames(model, [loaded[i][0] for i in wanted])
        derained[scheme] = dict(zip(wanted, outs, strict=True))
        del model
    schemes = list(runs)
    rainy, clear = loaded[middle]
    row = [rainy, clear, *[derained[s][middle] for s in schemes]]
    titles = ["rainy", "clear", *[s.upper() for s in schemes]]
    cells = [["", "", *[f"PSNR {frame_psnr(derained[s][middle], clear):.2f} dB" for s in schemes]]]
    image_grid(
        [row],
        out / FIG_SINGLE,
        column_titles=titles,
        cell_titles=cells,
        title=f"One test frame ({town}, frame {frames_of[middle]}) derained by each scheme",
    )
    rows = [[loaded[i][0] for i in consecutive], [loaded[i][1] for i in consecutive]]
    rows += [[derained[s][i] for i in consecutive] for s in schemes]
    row_titles = ["rainy", "clear", *[s.upper() for s in schemes]]
    cell_titles = [[""] * 3, [""] * 3] + [
        [f"PSNR {frame_psnr(derained[s][i], loaded[i][1]):.2f} dB" for i in consecutive] for s in schemes
    ]
    image_grid(
        rows,
        out / FIG_CONSECUTIVE,
        column_titles=[f"frame {frames_of[i]}" for i in consecutive],
        row_titles=row_titles,
        cell_titles=cell_titles,
        title=f"Three consecutive test frames ({town}) per scheme",
    )
    return {
        "town": town,
        "single_frame": frames_of[middle],
        "consecutive_frames": [frames_of[i] for i in consecutive],
    }


def figure_curves(runs: list[dict[str, Any]], path: Path) -> None:
    """Validation (solid, band = ± one standard deviation over seeds) and training loss (dashed) per
    epoch and scheme."""
    from derain.experiments.figures import pyplot, save_figure

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4))
    colours = {"stsb": "tab:red", "strb": "tab:green", "rtrb": "tab:blue"}
    for scheme in SCHEMES:
        mine = [r for r in runs if r["scheme"] == scheme]
        if not mine:
            continue
        length = min(len(r["curves"]["epoch"]) for r in mine)
        epochs = np.arange(1, length + 1)
        val = np.array([r["curves"]["val_loss"][:length] for r in mine])
        train = np.array([r["curves"]["train_loss"][:length] for r in mine])
        colour = colours.get(scheme)
        label = f"{scheme.upper()} validation (mean of {len(mine)} seed{'s' if len(mine) > 1 else ''})"
        mean = val.mean(axis=0)
        ax.plot(epochs, mean, color=colour, marker="o", markersize=3, label=label)
        if len(mine) > 1:
            std = val.std(axis=0, ddof=1)
            ax.fill_between(epochs, mean - std, mean + std, color=colour, alpha=0.2, lw=0)
        ax.plot(
            epochs,
            train.mean(axis=0),
            color=colour,
            linestyle="--",
            marker=".",
            label=f"{scheme.upper()} train",
        )
    ax.set_xlabel("epoch")
    ax.set_ylabel("MSE")
    ax.set_yscale("log")
    ax.set_title("Loss per epoch (band: ± one standard deviation over seeds)")
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    save_figure(fig, path)


# ------------------------------------------------------------------------------------------ the report


def batching_markdown(results: dict[str, Any]) -> str:
    """``batching.md`` from the results dict (see :mod:`derain.experiments.batching_report`)."""
    from derain.experiments.batching_report import batching_markdown as markdown

    return markdown(results)


def _frame_counts(data: Path, budget: Budget) -> tuple[dict[str, list[str]], dict[str, int]]:
    from derain.data.datasets import open_recording

    recording = open_recording(data)
    towns = {s: recording.split_towns(s) for s in SPLITS}
    limits = {"train": budget.max_frames_per_town, "val": budget.max_eval_frames_per_town}
    limits["test"] = budget.max_eval_frames_per_town
    counts = {}
    for split, names in towns.items():
        total = 0
        for town in names:
            n = len(recording.frames(town))
            total += n if limits[split] is None else min(n, limits[split])
        counts[split] = total * (2 if budget.rain == "both" else 1)
    return towns, counts


def machine_description() -> str:
    import os

    from derain.experiments.speed import cpu_name

    return f"{cpu_name()} ({os.cpu_count()} logical CPUs)"


def first_checkpoints(
    runs_root: Path, results: Path, budget: Budget, complete: list[str]
) -> dict[str, tuple[int, Path]]:
    """{scheme: (seed, run folder)} of the first complete seed per scheme whose checkpoint is still on
    disk and is the published model (same epochs), for Figures 8-9."""
    from derain import checkpoint

    found = {}
    for scheme in budget.schemes:
        for seed in budget.seeds:
            name = run_name(scheme, seed)
            run_dir = runs_root / name
            if name not in complete or not (run_dir / checkpoint.CHECKPOINT).is_file():
                continue
            if len(checkpoint.read_metrics(run_dir)) == len(checkpoint.read_metrics(results / name)):
                found[scheme] = (seed, run_dir)
                break
    return found


def keeps_earlier_figures(earlier: dict[str, Any], with_checkpoints: dict[str, tuple[int, Path]]) -> bool:
    """Whether the frame figures an earlier invocation drew stay: they show at least as many schemes
    as the checkpoints on disk could, each from a seed no later than the one on disk (figures drawn
    before their seeds were recorded came from the first seed whose checkpoint was there, so they
    are kept unless more schemes can be drawn now)."""
    if len(earlier.get("schemes") or []) < len(with_checkpoints):
        return False
    seeds = earlier.get("seeds")
    if seeds is None:
        return True
    return all(scheme in seeds and seeds[scheme] <= seed for scheme, (seed, _) in with_checkpoints.items())


def figure_seeds_text(figures: dict[str, Any]) -> str:
    """``STSB (seed 0), STRB (seed 0)``: which seed's model of each scheme the frame figures show."""
    seeds = figures.get("seeds") or {}
    return ", ".join(
        f"{s.upper()} (seed {seeds[s]})" if s in seeds else s.upper() for s in figures.get("schemes") or []
    )


def earlier_frame_figures(out: Path, budget: Budget) -> dict[str, Any] | None:
    """The frame figures (Figures 8-9) an earlier invocation of this budget drew into ``out``, if its
    ``batching.json`` says so and the image files are still there."""
    path = Path(out) / RESULTS_FILE
    if not path.is_file():
        return None
    try:
        earlier = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    figures = earlier.get("figures") or {}
    defining = ("epochs", "width", "rain", "batch_size", "max_frames_per_town", "max_eval_frames_per_town")
    now, then = asdict(budget), earlier.get("budget") or {}
    same_budget = all(then.get(k) == now[k] for k in defining)
    drawn = figures.get("schemes") and all(
        (Path(out) / figures.get(k, "")).is_file() for k in ("single", "consecutive")
    )
    return figures if same_budget and drawn else None


def run_batching(
    data: Path,
    out: Path,
    runs_root: Path,
    budget: Budget,
    log=print,
    results_root: Path | None = None,
    max_new_runs: int | None = None,
) -> dict[str, Any]:
    """Train what is missing (at most ``max_new_runs`` runs), publish each complete run to
    ``results_root``, and write ``batching.json``, ``batching.md`` and the figures from every complete
    run of the budget, naming the missing ones."""
    from derain.data.datasets import open_recording, recording_meta

    budget.validate()
    if max_new_runs is not None and max_new_runs < 0:
        raise ValueError(f"--max-new-runs must be at least 0, not {max_new_runs}")
    data, out, runs_root = Path(data), Path(out), Path(runs_root)
    results_root = Path(results_root) if results_root is not None else runs_root
    open_recording(data)  # a missing or malformed recording fails here, before any training
    towns, frames = _frame_counts(data, budget)
    for split in SPLITS:
        if not towns[split]:
            raise ValueError(f"{data / 'meta.json'} names no {split} towns present in the recording")
    started = time.perf_counter()
    log(
        f"batching experiment: schemes {', '.join(budget.schemes)} x seeds {budget.seeds}, "
        f"{budget.epochs} epochs, width {budget.width}, {frames['train']} train pairs; runs in {runs_root}, "
        f"results in {results_root}"
    )
    actions = train_all(data, runs_root, budget, log=log, results=results_root, max_new_runs=max_new_runs)
    names = [run_name(scheme, seed) for scheme in budget.schemes for seed in budget.seeds]
    # every run train_all did not leave for later is published by now
    complete = [n for n in names if actions[n] != "left"]
    missing = [n for n in names if n not in complete]
    if not complete:
        raise ValueError(
            f"no run of this budget is complete yet in {results_root} (missing: {', '.join(missing)}); "
            "train at least one (--max-new-runs 1 or more)"
        )
    collected = [collect_run(results_root / n) for n in complete]
    summary = aggregate(collected)
    out.mkdir(parents=True, exist_ok=True)
    log("drawing figures")
    figures: dict[str, Any] = {}
    with_checkpoints = first_checkpoints(runs_root, results_root, budget, complete)
    earlier = earlier_frame_figures(out, budget)
    if earlier and keeps_earlier_figures(earlier, with_checkpoints):
        # checkpoints stay out of git and off a fresh machine: the frame figures an earlier invocation
        # drew from as many schemes and seeds no later are kept rather than redrawn from later seeds
        log(
            f"keeping the frame figures of {figure_seeds_text(earlier)} (no earlier seed's checkpoints on disk)"
        )
        figures = earlier
    elif with_checkpoints:
        figures = {
            **figure_frames({s: run_dir for s, (_, run_dir) in with_checkpoints.items()}, data, budget, out),
            "schemes": list(with_checkpoints),
            "seeds": {s: seed for s, (seed, _) in with_checkpoints.items()},
        }
    figure_curves(collected, out / FIG_CURVES)
    results = {
        "data": str(data),
        "data_preset": recording_meta(data).get("preset", "unknown"),
        "data_generator": recording_meta(data).get("generator", "unknown"),
        "towns": towns,
        "frames": frames,
        "budget": asdict(budget),
        "results": str(results_root),
        "train_eval_frames_per_town": min(
            budget.train_eval_frames_per_town, budget.max_frames_per_town or math.inf
        ),
        "parameters": collected[0]["parameters"],
        "flops_per_frame": collected[0]["flops_per_frame"],
        "runs": collected,
        "actions": actions,
        "missing": missing,
        "summary": summary,
        "comparisons": comparisons(collected),
        "stability": stability(collected),
        "ranking_test_mse": ranking(summary),
        "paper": {"table1": paper.TABLE1_MSE, "ranking_test_mse": paper.TABLE1_RANKING},
        "train_seconds": sum(r["train_seconds"] for r in collected),
        "wall_seconds": time.perf_counter() - started,
        "machine": machine_description(),
        "machines": sorted({_machine_text(r) for r in collected} - {None}),
        "figures": {**figures, "single": FIG_SINGLE, "consecutive": FIG_CONSECUTIVE, "curves": FIG_CURVES},
    }
    from derain.experiments.figures import write_text

    write_text(out / RESULTS_FILE, json.dumps(results, indent=2, sort_keys=True) + "\n")
    write_text(out / REPORT_FILE, batching_markdown(results))
    log(f"wrote {out / REPORT_FILE}" + (f"; missing runs: {', '.join(missing)}" if missing else ""))
    return results


def _machine_text(run: dict[str, Any]) -> str | None:
    """What trained a run: its GPU where it ran on one (the CPU beside it did not train), else its CPU."""
    device = run.get("device_used") or ""
    if device.startswith("cuda"):
        return f"{device.partition(' ')[2] or device} (GPU)"
    return _cpu_text(run.get("cpu"))


def _cpu_text(cpu: dict[str, Any] | None) -> str | None:
    if not cpu:
        return None
    return f"{cpu.get('name') or 'a CPU'} ({cpu.get('isa', '?')}, bf16 {'yes' if cpu.get('bf16') else 'no'})"
