"""`derain eval`: MSE, PSNR and SSIM of a deraining model on a split of a recording, per engine.

Each rainy frame goes through the chosen engine (``--backend rust`` is the service's own path,
through the bindings); its clear partner goes through the same contract crop and resize, and the
metrics compare the two 256x256 frames in [0, 1]. The rainy input itself is scored the same way,
so the table shows what deraining gained.
"""

from __future__ import annotations

import argparse
import json
import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

SPLITS = ("train", "val", "test")


def evaluate(
    model: str | os.PathLike[str],
    data: str | os.PathLike[str],
    split: str = "test",
    backend: str = "rust",
    rain: str = "heavy_rain",
    limit: int | None = None,
    workers: int | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Scores ``model`` on every (rainy, clear) pair of ``split``; returns per-town and overall
    means of MSE, PSNR and SSIM for the derained frames and for the rainy inputs."""
    import numpy as np
    from tqdm import tqdm

    from derain.data.datasets import open_recording, rain_weathers, town_rain_weathers
    from derain.experiments.engines import load

    recording = open_recording(data)
    towns = recording.split_towns(split)
    if not towns:
        raise ValueError(f"{data} has no towns in the {split!r} split (towns: {', '.join(recording.towns)})")
    held = {town: town_rain_weathers(recording, town, rain) for town in towns}
    jobs = []
    for weather in rain_weathers(rain):
        for town in towns:
            if weather not in held[town]:
                continue  # ``both`` over a town of one rain
            pairs = recording.pairs(town, rainy=weather)
            if limit is not None:
                pairs = pairs[:limit]
            jobs.extend((town, weather, record.frame) for record, _, _ in pairs)
    if not jobs:
        raise ValueError(f"{data}: the {split!r} split has no {rain} frame pairs")

    engine = load(model, "derain", backend)
    # The rust and onnxruntime engines release the GIL; torch runs its own intra-op threads, and
    # Python threads on top of it would only contend.
    workers = 1 if backend == "torch" else (workers or (os.cpu_count() or 1))

    prepared = recording.load_prepared  # the contract's refusals (too small, too large) name the file

    def score(job: tuple[str, str, int]) -> tuple[str, str, np.ndarray]:
        town, weather, frame = job
        rainy = prepared(town, weather, frame)
        clear = prepared(town, "clear", frame)
        derained = engine.run(rainy)
        return town, weather, _metrics(np.stack([derained, rainy]), np.stack([clear, clear]))

    rows: list[tuple[str, str, np.ndarray]] = []
    bar = tqdm(total=len(jobs), desc=f"eval {backend}", unit="frame", disable=not progress)
    with ThreadPoolExecutor(max_workers=workers) as pool:
        for row in pool.map(score, jobs):
            rows.append(row)
            bar.update()
    bar.close()
    return _summarise(rows, model=model, data=data, split=split, backend=backend, rain=rain)


def _metrics(images: Any, targets: Any) -> Any:
    """[[mse, psnr, ssim] for each image] of uint8 (N, 256, 256, 3) images against their targets."""
    import numpy as np
    import torch

    from derain.metrics import mse, psnr, ssim

    def unit(x: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(x).permute(0, 3, 1, 2).float().div_(255.0)

    a, b = unit(images), unit(targets)
    with torch.no_grad():
        return torch.stack([mse(a, b), psnr(a, b), ssim(a, b)], dim=1).numpy()


def _summarise(rows, **about: Any) -> dict[str, Any]:
    import numpy as np

    def means(values: list[np.ndarray]) -> dict[str, dict[str, float]]:
        stacked = np.stack(values)  # frames x (derained, rainy) x (mse, psnr, ssim)
        out = {}
        for i, which in enumerate(("derained", "rainy")):
            m = stacked[:, i].mean(axis=0)
            out[which] = {"mse": float(m[0]), "psnr": float(m[1]), "ssim": float(m[2])}
        return out

    by_group: dict[str, list[np.ndarray]] = {}
    for town, weather, values in rows:
        by_group.setdefault(f"{town}/{weather}", []).append(values)
    return {
        **{k: os.fspath(v) if isinstance(v, os.PathLike) else v for k, v in about.items()},
        "frames": len(rows),
        "overall": means([values for _, _, values in rows]),
        "groups": {group: {"frames": len(v), **means(v)} for group, v in sorted(by_group.items())},
    }


def format_report(report: dict[str, Any]) -> str:
    """A plain-text table: one line per town/weather and the overall mean."""
    groups = [*report["groups"].items(), ("overall", {"frames": report["frames"], **report["overall"]})]
    width = max(24, *(len(name) for name, _ in groups))  # a long town name keeps the columns
    header = (
        f"{'group':<{width}} {'frames':>6}  {'MSE':>8} {'PSNR dB':>8} {'SSIM':>6}   "
        "(rainy input: MSE PSNR SSIM)"
    )
    about = f"[{report['split']}, {report['rain']}, backend {report['backend']}]"
    lines = [f"{report['model']} on {report['data']} {about}", header]
    for name, g in groups:
        d, r = g["derained"], g["rainy"]
        lines.append(
            f"{name:<{width}} {g['frames']:>6}  {d['mse']:>8.5f} {d['psnr']:>8.2f} {d['ssim']:>6.3f}   "
            f"({r['mse']:.5f} {r['psnr']:.2f} {r['ssim']:.3f})"
        )
    return "\n".join(lines)


def register(subparsers: argparse._SubParsersAction, name: str, help: str) -> None:
    from derain.experiments.engines import BACKENDS

    parser = subparsers.add_parser(name, help=help, description=__doc__.splitlines()[0])
    parser.add_argument(
        "--model",
        type=Path,
        default=Path("models/derain.onnx"),
        help="ONNX file (rust, onnxruntime) or training run folder (torch); default %(default)s",
    )
    parser.add_argument(
        "--data", type=Path, default=Path("data"), help="recording folder (default %(default)s)"
    )
    parser.add_argument("--split", choices=SPLITS, default="test")
    parser.add_argument("--backend", choices=BACKENDS, default="rust", help="engine (default %(default)s)")
    parser.add_argument(
        "--rain",
        choices=("heavy_rain", "light_rain", "both"),
        default="heavy_rain",
        help="rainy weather scored (both: each a town holds)",
    )
    parser.add_argument("--limit", type=int, help="at most this many frames per town and rain weather")
    parser.add_argument("--workers", type=int, help="parallel frames (default: all cores; torch: 1)")
    parser.add_argument("--json", type=Path, help="also write the report as JSON here")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    from derain import DerainError

    if args.limit is not None and args.limit < 1:
        raise ValueError(f"--limit must be at least 1, got {args.limit}")
    if args.workers is not None and args.workers < 1:
        raise ValueError(f"--workers must be at least 1, got {args.workers}")
    if args.json is not None:
        check_report_path(args.json, args.model, args.data)
    try:
        report = evaluate(
            args.model,
            args.data,
            split=args.split,
            backend=args.backend,
            rain=args.rain,
            limit=args.limit,
            workers=args.workers,
            progress=not args.no_progress,
        )
    except DerainError as exc:  # the engine's message names the model file and the problem
        raise ValueError(str(exc)) from exc
    print(format_report(report))
    if args.json is not None:
        from derain.files import atomic_write_text

        args.json.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(args.json, json.dumps(report, indent=2) + "\n")
    return 0


def check_report_path(path: Path, model: Path, data: Path) -> None:
    """Refuses, before any frame is scored, a ``--json`` path that is a folder or would replace
    the model or a file of the recording (it replaced them after the whole evaluation)."""
    if path.is_dir():
        raise ValueError(f"--json {path}: a folder, not a file")
    target, model_path = path.resolve(), Path(model).resolve()
    # the model file itself, or a file of the run folder --backend torch reads
    if target == model_path or (model_path in target.parents and target.exists()):
        raise ValueError(f"--json {path}: would replace the model {model}")
    if Path(data).resolve() in (target, *target.parents):
        raise ValueError(f"--json {path}: lies in the recording {data}; write the report elsewhere")
