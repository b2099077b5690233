"""A training run folder: its checkpoint, resolved config and results, read and written in one place.

``runs/NAME/`` holds ``config.json`` (the resolved configuration), ``checkpoint.pt`` (the latest
epoch, written atomically so a crash never leaves a torn file), ``metrics.jsonl`` and ``metrics.csv``
(one row per epoch) and, once training has finished, ``summary.json`` (final and test metrics). A run
with ``keep_best`` also holds ``best.pt``: the weights of its lowest validation loss, which its test
metrics, evaluation and export use (``checkpoint.pt`` stays the latest epoch, for ``--resume``).
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import torch
from torch import nn

from derain.files import atomic_write

CHECKPOINT = "checkpoint.pt"
BEST = "best.pt"  # the weights of the lowest validation loss, for runs with keep_best
CONFIG = "config.json"
METRICS_JSONL = "metrics.jsonl"
METRICS_CSV = "metrics.csv"
SUMMARY = "summary.json"


class RunError(RuntimeError):
    """A run folder is missing, incomplete or inconsistent."""


def write_json(path: Path, value: Any) -> None:
    def write(tmp: str) -> None:
        Path(tmp).write_text(json.dumps(value, indent=2, sort_keys=True) + "\n")

    atomic_write(path, write)


def read_json(path: Path) -> dict[str, Any]:
    """A run's JSON file, which is always an object (a config, a summary, scores)."""
    try:
        value = json.loads(path.read_text())
    except FileNotFoundError as exc:
        raise RunError(f"{path} is missing") from exc
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RunError(f"cannot read {path}: {exc}") from exc
    if not isinstance(value, dict):
        raise RunError(f"{path}: expected a JSON object, got {type(value).__name__}")
    return value


def save_checkpoint(run_dir: Path, state: dict[str, Any]) -> None:
    atomic_write(run_dir / CHECKPOINT, lambda tmp: torch.save(state, tmp))


def save_best(run_dir: Path, state: dict[str, Any]) -> None:
    atomic_write(run_dir / BEST, lambda tmp: torch.save(state, tmp))


def kept_weights(run_dir: Path) -> str:
    """Which file holds the weights a run is used with: ``best.pt`` for a run trained with
    ``keep_best``, else ``checkpoint.pt``."""
    config_path = Path(run_dir) / CONFIG
    keep_best = config_path.is_file() and bool(read_json(config_path).get("keep_best"))
    return BEST if keep_best else CHECKPOINT


def load_checkpoint(
    run_dir: Path, map_location: str | torch.device = "cpu", name: str = CHECKPOINT
) -> dict[str, Any]:
    path = run_dir / name
    if not path.is_file():
        raise RunError(f"{path} is missing: nothing to resume or export (train first)")
    try:
        state = torch.load(path, map_location=map_location, weights_only=False)
    except Exception as exc:  # torch raises many types for a corrupt file
        raise RunError(f"cannot load {path}: {exc}") from exc
    for key in ("model", "arch", "state_dict", "epoch"):
        if key not in state:
            raise RunError(f"{path} is not a derain checkpoint (no {key!r})")
    return state


def append_metrics(run_dir: Path, row: dict[str, Any]) -> None:
    with open(run_dir / METRICS_JSONL, "a") as f:
        f.write(json.dumps(row, sort_keys=True) + "\n")
    write_metrics_csv(run_dir)


def read_metrics(run_dir: Path, torn_tail_ok: bool = False) -> list[dict[str, Any]]:
    """The run's metric rows; with ``torn_tail_ok`` a last line that is not JSON (a run killed while
    writing it) is left out instead of refused."""
    path = run_dir / METRICS_JSONL
    if not path.exists():
        return []
    rows = []
    lines = [(n, line) for n, line in enumerate(path.read_text().splitlines(), 1) if line.strip()]
    for n, line in lines:
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError as exc:
            if torn_tail_ok and n == lines[-1][0]:
                break
            raise RunError(f"{path}:{n} is not JSON: {exc}") from exc
    return rows


def truncate_metrics(run_dir: Path, last_epoch: int) -> None:
    """Drop rows after ``last_epoch`` (written after the last checkpoint by a run that then died),
    and a torn last line."""
    rows = [r for r in read_metrics(run_dir, torn_tail_ok=True) if int(r.get("epoch", 0)) <= last_epoch]

    def write(tmp: str) -> None:
        Path(tmp).write_text("".join(json.dumps(r, sort_keys=True) + "\n" for r in rows))

    atomic_write(run_dir / METRICS_JSONL, write)
    write_metrics_csv(run_dir)


def settle_for_resume(run_dir: Path, state: dict[str, Any], keep_best: bool) -> None:
    """Makes the run folder agree with its checkpoint before training goes on from it.

    An epoch ends by writing its checkpoint (with the epoch's metric row inside), then its row,
    then, with ``keep_best`` and a new lowest validation loss, ``best.pt``; a run killed between
    them left a checkpoint whose row or best weights are missing. Rows past the checkpoint go, its
    own row is put back where it is missing, and where its epoch is the best one ``best.pt`` is
    written from it."""
    epoch = int(state["epoch"])
    truncate_metrics(run_dir, epoch)
    rows = read_metrics(run_dir)
    row = state.get("metrics_row")
    if row is not None and not any(int(r.get("epoch", 0)) == epoch for r in rows):
        append_metrics(run_dir, row)
        rows.append(row)
    scored = [r for r in rows if r.get("val_loss") is not None]
    if not keep_best or not scored:
        return
    best = min(scored, key=lambda r: float(r["val_loss"]))  # the first of equals, as the loop keeps
    if int(best.get("epoch", 0)) != epoch:
        return
    held = load_checkpoint(run_dir, name=BEST)["epoch"] if (run_dir / BEST).is_file() else None
    if held != epoch:
        save_best(
            run_dir,
            {
                "model": state["model"],
                "arch": state["arch"],
                "state_dict": state["state_dict"],
                "epoch": epoch,
            },
        )


def mark_unfinished(run_dir: Path, epochs: int) -> None:
    """A finished run about to train on to ``epochs``: its ``summary.json`` says at once that it is
    not complete (the old summary kept under ``previous``), so that a run stopped before its new end
    is neither exported with the old end's test metrics nor taken as done by the batching experiment."""
    path = run_dir / SUMMARY
    if not path.is_file():
        return
    try:
        previous: dict[str, Any] | None = read_json(path)
    except RunError:
        previous = None  # a torn summary is no record of anything: replaced all the same
    if previous is not None and not previous.get("complete"):
        return
    write_json(path, {"complete": False, "epochs": epochs, "previous": previous})


def write_metrics_csv(run_dir: Path) -> None:
    rows = read_metrics(run_dir)
    columns = sorted({k for r in rows for k in r}, key=lambda k: (k != "epoch", k))

    def write(tmp: str) -> None:
        with open(tmp, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=columns)
            writer.writeheader()
            writer.writerows(rows)

    atomic_write(run_dir / METRICS_CSV, write)


def load_model(run_dir: Path) -> tuple[nn.Module, dict[str, Any]]:
    """The run's model (eval mode, CPU) and its checkpoint: the best epoch's for a ``keep_best`` run."""
    from derain.models import build_model

    state = load_checkpoint(run_dir, name=kept_weights(run_dir))
    model = build_model(state["model"], state["arch"])
    model.load_state_dict(state["state_dict"])
    return model.eval(), state


def load_run_for_export(run_dir: Path) -> tuple[nn.Module, dict[str, Any]]:
    """The model and the provenance record docs/contract.md describes."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunError(f"run folder {run_dir} does not exist")
    model, state = load_model(run_dir)
    config = read_json(run_dir / CONFIG)
    summary = read_json(run_dir / SUMMARY) if (run_dir / SUMMARY).exists() else {}
    if not summary.get("complete"):
        raise RunError(
            f"{run_dir} has not finished training (no complete {SUMMARY}); "
            f"resume it with --resume before exporting"
        )
    check_summary_is_of_the_weights(run_dir, summary, state)
    data_meta = config.get("data_meta") or {}
    provenance = {
        "model": state["model"],
        "arch": state["arch"],
        "scheme": config.get("scheme"),
        "rain": config.get("rain"),
        "data": {
            "preset": data_meta.get("preset"),
            "generator": data_meta.get("generator"),
            "generator_version": data_meta.get("generator_version", data_meta.get("version")),
            "max_frames_per_town": config.get("max_frames_per_town"),
        },
        "epochs": int(summary.get("epochs") or state["epoch"]),
        # the epoch whose weights these are: the last, or the best validation one (keep_best)
        "kept_epoch": int(state["epoch"]),
        "seed": config.get("seed"),
        "metrics": summary.get("test", {}),
        "commit": config.get("commit"),
        "run": run_dir.name,
        "training": training_budget(config, read_metrics(run_dir)),
    }
    return model, provenance


def check_summary_is_of_the_weights(run_dir: Path, summary: dict[str, Any], state: dict[str, Any]) -> None:
    """Refuses a complete summary of another epoch count than the weights beside it: a finished run
    extended and stopped before its new end (by a version that left its summary as it was) would
    otherwise export with the old end's epochs and test metrics and the new weights."""
    if summary.get("epochs") is None:
        return  # an older summary without the count: nothing to compare
    epochs = int(summary["epochs"])
    trained = int(state["epoch"])
    if kept_weights(run_dir) == BEST:  # these are the best epoch's weights; the last is checkpoint.pt's
        if (run_dir / CHECKPOINT).is_file():
            trained = int(load_checkpoint(run_dir)["epoch"])
        elif trained <= epochs:
            return  # best.pt alone: the best may be any of the run's epochs
    if trained != epochs:
        raise RunError(
            f"{run_dir}: {SUMMARY} is of {epochs} epochs, but the run has trained {trained}: it was "
            "extended and not finished; resume it with --resume before exporting"
        )


def training_budget(config: dict[str, Any], rows: list[dict[str, Any]]) -> dict[str, Any]:
    """What a run cost and how it trained: frames seen, seconds in epochs, precision, the recipe."""
    frames = 0
    for row in rows:
        if row.get("frames") is not None:
            frames += int(row["frames"])
        elif row.get("frames_per_s") is not None and row.get("epoch_s") is not None:  # older runs
            frames += round(float(row["frames_per_s"]) * float(row["epoch_s"]))
    return {
        "frames_seen": frames,
        "epoch_seconds": round(sum(float(r.get("epoch_s") or 0.0) for r in rows), 1),
        "precision": config.get("precision_used", "fp32"),
        "device": config.get("device") or "auto",
        "device_used": config.get("device_used"),
        "cpu": config.get("cpu"),
        "threads": config.get("torch_threads", config.get("threads")),
        "batch_size": config.get("batch_size"),
        "lr": config.get("lr"),
        "lr_schedule": config.get("lr_schedule", "constant"),
        "identity_share": config.get("identity_share", 0.0),
        "augment": bool(config.get("augment", False)),
        "augment_share": config.get("augment_share", 1.0) if config.get("augment") else None,
        "loss": config.get("loss"),
        "extra_data": config.get("extra_data") or [],
        "init_from": config.get("init_from"),
        # a fine-tuned run: what its starting weights had cost (recursively), and the sum of both
        "init_budget": config.get("init_budget"),
        "total_frames_seen": frames + int((config.get("init_budget") or {}).get("total_frames_seen", 0)),
        "total_epoch_seconds": round(
            sum(float(r.get("epoch_s") or 0.0) for r in rows)
            + float((config.get("init_budget") or {}).get("total_epoch_seconds", 0.0)),
            1,
        ),
    }
