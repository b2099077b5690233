"""Inference speed of one deraining model on three engines, on this machine: tract (the Rust engine,
through the bindings), onnxruntime and PyTorch, each on one thread.

Every engine gets the same float32 (1, 3, 256, 256) input and runs the network only (the contract's
preprocessing is the same Rust code whichever engine runs after it), so the columns compare engines,
not pipelines; tract's full frame-to-frame call (crop, resize, network, 8-bit output) is measured
beside it. PyTorch runs the architecture named in the ONNX provenance, rebuilt in eval mode: an
exported graph cannot be turned back into the trained module, and the weights' values do not change
the cost. Each measurement is a short bounded loop: a warm-up call, then calls until ``seconds`` have
passed or ``max_iterations`` were made, whichever is first; the median call is reported.
"""

from __future__ import annotations

import os
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np


def time_calls(
    call: Callable[[], Any], seconds: float = 3.0, min_iterations: int = 3, max_iterations: int = 200
) -> dict[str, float]:
    """Median, min and mean milliseconds per call over a bounded loop (after one warm-up call)."""
    call()
    samples: list[float] = []
    deadline = time.perf_counter() + seconds
    while len(samples) < max_iterations and (len(samples) < min_iterations or time.perf_counter() < deadline):
        start = time.perf_counter()
        call()
        samples.append((time.perf_counter() - start) * 1000.0)
    return {
        "median_ms": statistics.median(samples),
        "min_ms": min(samples),
        "mean_ms": statistics.fmean(samples),
        "iterations": len(samples),
    }


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def measure_derain_speed(
    model_path: str | os.PathLike, seconds: float = 3.0, bench_core_steering: Path | None = None
) -> dict[str, Any]:
    """ms/frame of the deraining model at ``model_path`` on tract, onnxruntime and PyTorch.

    An engine that cannot run here (the bindings not built, say) is reported with its error rather
    than failing the whole table. With ``bench_core_steering`` (a PilotNet ONNX file), tract's release
    build is timed too, through ``scripts/bench_core.py``.
    """
    import torch

    from derain.experiments.engines import read_provenance

    path = Path(model_path)
    provenance = read_provenance(path, "derain")
    rng = np.random.default_rng(0)
    tensor = rng.random((1, 3, 256, 256), dtype=np.float32)
    frame = (tensor[0].transpose(1, 2, 0) * 255).round().astype(np.uint8)
    rows: list[dict[str, Any]] = []

    def add(engine: str, what: str, make: Callable[[], Callable[[], Any]]) -> None:
        try:
            call = make()
            rows.append({"engine": engine, "measures": what, **time_calls(call, seconds)})
        except Exception as exc:  # report it and measure the others
            rows.append({"engine": engine, "measures": what, "error": f"{type(exc).__name__}: {exc}"})

    def tract_network():
        from derain import _native

        derainer = _native.Derainer(str(path))
        return lambda: derainer.run_tensor(tensor)

    def tract_frame():
        from derain import _native

        derainer = _native.Derainer(str(path))
        return lambda: derainer.derain(frame)

    def onnxruntime_network():
        from derain.experiments.engines import onnxruntime_session

        session = onnxruntime_session(path)
        name = session.get_inputs()[0].name
        return lambda: session.run(None, {name: tensor})

    def torch_network():
        from derain.models import build_model

        model = build_model(provenance["model"], provenance.get("arch") or {}).eval()
        x = torch.from_numpy(tensor)

        def call():
            with torch.inference_mode():
                model(x)

        return call

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        add("tract (bindings, as built)", "network", tract_network)
        add("onnxruntime (1 thread)", "network", onnxruntime_network)
        add("PyTorch eager (1 thread)", "network", torch_network)
        add("tract (bindings, as built)", "frame to frame", tract_frame)
    finally:
        torch.set_num_threads(threads)
    if bench_core_steering is not None:
        try:
            rows += bench_core_rows(path, Path(bench_core_steering))
        except Exception as exc:  # a failed cargo bench leaves the in-process table standing
            rows.append({"engine": "tract (release, cargo bench)", "measures": "network", "error": str(exc)})
    from derain.models import build_model, parameter_count

    model = build_model(provenance["model"], provenance.get("arch") or {})
    return {
        "model": str(path),
        "model_name": provenance.get("model"),
        "arch": provenance.get("arch"),
        "parameters": parameter_count(model),
        "cpu": cpu_name(),
        "logical_cpus": os.cpu_count(),
        "torch": torch.__version__,
        "onnxruntime": _version("onnxruntime"),
        "seconds_per_engine": seconds,
        "rows": rows,
    }


#: The criterion benchmarks of ``scripts/bench_core.py`` reported beside the in-process rows.
BENCH_CORE_ROWS = {
    "derain/network": "network",
    "derain/frame_640x480": "frame to frame (640x480 in)",
    "pipeline/frame_640x480": "pipeline: derain + steer twice (640x480 in)",
}


def bench_core_rows(derain_model: Path, steering_model: Path) -> list[dict[str, Any]]:
    """tract in a release build, timed by the core engineer's ``scripts/bench_core.py`` (criterion,
    ``cargo bench``), for the same ONNX files: rows for the speed table.

    The in-process tract rows time the bindings as they were built (``maturin develop`` builds the
    crate in its dev profile), so the release numbers are what the service gets.
    """
    import importlib.util
    import subprocess
    import sys

    script = Path(__file__).resolve().parents[3] / "scripts" / "bench_core.py"
    if not script.is_file():
        raise FileNotFoundError(f"{script} does not exist (it ships with the repository, not the package)")
    spec = importlib.util.spec_from_file_location("bench_core", script)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    cmd = [
        sys.executable,
        str(script),
        "--derain",
        str(derain_model),
        "--steering",
        str(steering_model),
        "--cargo",
    ]
    subprocess.run(cmd, check=True)
    means = module.criterion_means(list(BENCH_CORE_ROWS))
    return [
        {"engine": "tract (release, cargo bench)", "measures": what, "median_ms": means[name], "min_ms": None,
         "mean_ms": None, "iterations": None}
        for name, what in BENCH_CORE_ROWS.items()
        if name in means
    ]  # fmt: skip


def _version(module: str) -> str:
    try:
        return __import__(module).__version__
    except Exception:  # reported as unknown; the table still renders
        return "unknown"


def speed_markdown(speed: dict[str, Any]) -> str:
    """The speed table as markdown."""
    lines = [
        f"Model `{speed['model']}` ({speed['model_name']}, {speed['arch']}, "
        f"{speed['parameters']:,} parameters) "
        f"on {speed['cpu']} ({speed['logical_cpus']} logical CPUs); median of a bounded loop "
        f"(~{speed['seconds_per_engine']:g} s per engine), one thread each.",
        "",
        "| Engine | Measures | ms/frame (median) | min | frames/s | calls |",
        "|---|---|---:|---:|---:|---:|",
    ]
    for row in speed["rows"]:
        if "error" in row:
            lines.append(f"| {row['engine']} | {row['measures']} | not measured: {row['error']} | | | |")
            continue
        fps = 1000.0 / row["median_ms"] if row["median_ms"] > 0 else float("inf")
        low = f"{row['min_ms']:.2f}" if row.get("min_ms") is not None else "—"
        calls = row["iterations"] if row.get("iterations") is not None else "criterion"
        lines.append(
            f"| {row['engine']} | {row['measures']} | {row['median_ms']:.2f} | {low} | {fps:.1f} | {calls} |"
        )
    return "\n".join(lines) + "\n"
