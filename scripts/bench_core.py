"""Time tract (the Rust core, via ``cargo bench``) and onnxruntime on the same ONNX files, one thread
each, in one run, and print ms per frame side by side.

    PYTHONPATH=python .venv/bin/python scripts/bench_core.py [--derain FILE] [--steering FILE]

Without ``models/derain.onnx`` / ``models/pilotnet.onnx`` (and no flags) it exports random-initialised
stand-ins (derain_net width 32, PilotNet) to ``target/bench-models/``: speed does not depend on the
weights. Both engines are pinned to the same CPU core with ``taskset`` when it is available.
onnxruntime times the network alone (the ``*/network`` rows); the Rust ``frame`` rows include
cropping and resizing a 640x480 frame.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
BENCH_MODELS = ROOT / "target" / "bench-models"


def export_standins() -> tuple[Path, Path]:
    import torch

    from derain.export import export_onnx
    from derain.models import build_model

    contracts = ROOT / "crates" / "derain-core" / "tests" / "fixtures" / "contracts"
    torch.manual_seed(0)
    out = []
    for name, config, kind in (("derain_net", {"width": 32}, "derain"), ("pilotnet", {}, "steering")):
        path = BENCH_MODELS / f"{name}.onnx"
        if not path.exists():
            contract = json.loads((contracts / f"{kind}.json").read_text())
            export_onnx(build_model(name, config), kind, path, {"bench": "random init"}, contract=contract)
        out.append(path)
    return out[0], out[1]


def time_onnxruntime(path: Path, runs: int) -> float:
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    (inp,) = session.get_inputs()
    x = np.full(inp.shape, 0.5, dtype=np.float32)
    for _ in range(3):
        session.run(None, {inp.name: x})
    times = []
    for _ in range(runs):
        start = time.perf_counter()
        session.run(None, {inp.name: x})
        times.append(time.perf_counter() - start)
    return statistics.median(times) * 1e3


def criterion_means(names: list[str]) -> dict[str, float]:
    """Median ms of each criterion benchmark; criterion stores "a/b" under the folder "a_b"."""
    out = {}
    for name in names:
        folder = ROOT / "target" / "criterion" / name.replace("/", "_")
        found = sorted(folder.glob("**/new/estimates.json"))
        if found:
            data = json.loads(found[0].read_text())
            out[name] = data["median"]["point_estimate"] / 1e6
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--derain", type=Path)
    parser.add_argument("--steering", type=Path)
    parser.add_argument("--runs", type=int, default=30, help="onnxruntime runs per model")
    parser.add_argument("--core", default="1", help="CPU core to pin both engines to")
    parser.add_argument("--skip-cargo", action="store_true", help="only time onnxruntime")
    args = parser.parse_args()

    derain, steering = args.derain, args.steering
    if derain is None or steering is None:
        shipped = ROOT / "models" / "derain.onnx", ROOT / "models" / "pilotnet.onnx"
        standins = shipped if all(p.exists() for p in shipped) else export_standins()
        derain, steering = derain or standins[0], steering or standins[1]

    pin = ["taskset", "-c", args.core] if shutil.which("taskset") else []
    if pin:
        os.sched_setaffinity(0, {int(args.core)})
    ort_ms = {
        "derain/network": time_onnxruntime(derain, args.runs),
        "steer/network": time_onnxruntime(steering, args.runs),
    }
    ort_ms["pipeline/networks"] = ort_ms["derain/network"] + 2 * ort_ms["steer/network"]

    rust_ms: dict[str, float] = {}
    if not args.skip_cargo:
        env = dict(
            os.environ,
            DERAIN_BENCH_DERAIN=str(derain.resolve()),
            DERAIN_BENCH_STEERING=str(steering.resolve()),
        )
        cmd = [*pin, "cargo", "bench", "-p", "derain-core", "--bench", "inference"]
        print("$", " ".join(cmd), file=sys.stderr)
        subprocess.run(cmd, cwd=ROOT, env=env, check=True)
        rust_ms = criterion_means(
            [
                "derain/network",
                "derain/network_tract_defaults",
                "derain/frame_640x480",
                "steer/network",
                "steer/frame_640x480",
                "pipeline/frame_640x480",
            ]
        )

    print(f"\nmodels: {derain} , {steering}; one thread, pinned to core {args.core if pin else '(unpinned)'}")
    print("| measurement | tract (ms) | onnxruntime (ms) | tract / ort |")
    print("|---|---:|---:|---:|")
    for name in (
        "derain/network",
        "derain/network_tract_defaults",
        "steer/network",
        "derain/frame_640x480",
        "steer/frame_640x480",
        "pipeline/frame_640x480",
    ):
        ort_key = {
            "pipeline/frame_640x480": "pipeline/networks",
            "derain/network_tract_defaults": "derain/network",
        }.get(name, name)
        ours, theirs = rust_ms.get(name), ort_ms.get(ort_key)
        ratio = f"{ours / theirs:.2f}" if ours and theirs else ""
        print(f"| {name} | {ours or float('nan'):.2f} | {theirs if theirs else float('nan'):.2f} | {ratio} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
