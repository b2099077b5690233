"""Time tract (the Rust core) and onnxruntime on the same ONNX files, one thread each, in one run, and
print the minimum and the median ms per frame side by side, with the CPU they ran on.

    PYTHONPATH=python .venv/bin/python scripts/bench_core.py [--derain FILE] [--steering FILE] [--cargo]

The engines are timed interleaved, round by round (tract, onnxruntime, tract, ...), both pinned to the
same CPU core with ``sched_setaffinity`` where the OS has it: on a shared machine the speed moves
between rounds, and only interleaving makes the ratio fair. The minimum is the engine's speed, the
median what a busy machine gave.

- ``tract (bindings)`` is the Rust core as Python loads it (``derain._native``, built by
  ``scripts/setup.sh`` in the dev profile with dependencies at opt-level 3; no LTO), so it needs no
  extra build. The frame rows prepare a 1280x720 camera frame (the contract's centre crop + resize),
  decode a 1280x720 camera JPEG (``derain.decode_image``: libjpeg-turbo; Pillow's decode of the
  same bytes beside it), do both in one go, and take the service's way in
  (``derain.decode_and_prepare``: only the JPEG's centre square decoded, then resized).
- ``--cargo`` also runs the release build's criterion benchmarks (``cargo bench -p derain-core``:
  ``inference`` and ``frame_path``, fat LTO; a cold build takes minutes) and prints their medians,
  including the JPEG decode of a 1280x720 frame (synthetic, and a real dashcam frame when
  ``../shared/real/`` is beside the checkout).
- ``--server`` also runs ``derain-loadgen`` (the release build, ``cargo build --release -p
  derain-server``, or else the dev build ``cargo test`` leaves) with camera-sized JPEG frames, real ones from ``../shared/real/`` when
  present: one sequential HTTP client against the core (the HTTP overhead, also from 5 rounds in
  which the two take turns, each round's HTTP frames split by their ``server-timing`` into work,
  encoding, queue and the rest) and one WebSocket stream (frames/s derain + steer), and prints its
  table.

Without ``models/derain.onnx`` / ``models/pilotnet.onnx`` (and no flags) it exports random-initialised
stand-ins (derain_net width 32, PilotNet) to ``target/bench-models/``: speed does not depend on the
weights.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
BENCH_MODELS = ROOT / "target" / "bench-models"
#: criterion benchmarks printed with --cargo (names as the benches define them)
CRITERION_ROWS = (
    "derain/network",
    "derain/network_tract_defaults",
    "steer/network",
    "derain/frame_640x480",
    "steer/frame_640x480",
    "pipeline/frame_640x480",
    "frame/decode_jpeg_1280x720",
    "frame/prepare_1280x720",
    "frame/decode_and_prepare_1280x720",
    "frame/decode_jpeg_1280x720_image_crate",
    "frame/decode_real_jpeg",
    "frame/decode_real_jpeg_image_crate",
    "frame/decode_and_prepare_real_jpeg",
    "frame/decode_jpeg_1280x720_centre",
    "frame/decode_and_prepare_1280x720_centre",
    "frame/decode_real_jpeg_centre",
    "frame/decode_and_prepare_real_jpeg_centre",
)


# the networks with the direct ops' AVX2 loops, timed beside the default where that is AVX-512
AVX2_ROWS = ("derain/network, AVX2 loops (8 lanes)", "steer/network, AVX2 loops (8 lanes)")


#: a decoded camera frame derained to the contract's square, and at its own size (derain_full: two
#: squares of 720 through the network, the guided filter, the blend)
FULL_FRAME_ROWS = ("derain/square_of_1280x720", "derain/full_frame_1280x720")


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


def onnxruntime_call(path: Path) -> Callable[[], object]:
    """One-thread, sequential onnxruntime session on ``path``, fed a constant input."""
    from derain.experiments.engines import onnxruntime_session

    session = onnxruntime_session(path)
    (inp,) = session.get_inputs()
    feed = {inp.name: np.full(inp.shape, 0.5, dtype=np.float32)}
    return lambda: session.run(None, feed)


def tract_calls(derain: Path, steering: Path, jpeg: bytes) -> dict[str, Callable[[], object]]:
    """The Rust core through the bindings: each network on a constant input, a camera frame's
    preparation (1280x720 RGB -> the contract's 256x256 square), and the decode of ``jpeg``. On a
    CPU whose default is the AVX-512 loops, each network also with the AVX2 loops (8 lanes), so
    the two widths are compared in the same rounds."""
    from derain import _native

    derainer, steerer = _native.Derainer(str(derain)), _native.Steerer(str(steering))
    d_in = np.full(derainer.info()["input_shape"], 0.5, dtype=np.float32)
    s_in = np.full(steerer.info()["input_shape"], 0.5, dtype=np.float32)
    camera = np.random.default_rng(0).integers(0, 256, size=(720, 1280, 3), dtype=np.uint8)
    decoded = _native.decode_image(jpeg)
    narrow: dict[str, Callable[[], object]] = {}
    if _native.direct_vectors().startswith("AVX-512"):
        derainer8 = _native.Derainer(str(derain), vector_lanes=8)
        steerer8 = _native.Steerer(str(steering), vector_lanes=8)
        narrow = {
            AVX2_ROWS[0]: lambda: derainer8.run_tensor(d_in),
            AVX2_ROWS[1]: lambda: steerer8.run_tensor(s_in),
        }
    return {
        "derain/network": lambda: derainer.run_tensor(d_in),
        "steer/network": lambda: steerer.run_tensor(s_in),
        **narrow,
        "frame/prepare_1280x720": lambda: _native.prepare_frame(camera),
        "frame/decode_jpeg": lambda: _native.decode_image(jpeg),
        "frame/decode_and_prepare_jpeg": lambda: _native.prepare_frame(_native.decode_image(jpeg)),
        # the service's way in: only the centre square decoded, no array between decode and resize
        "frame/decode_and_prepare_jpeg_centre": lambda: _native.decode_and_prepare(jpeg),
        # a decoded camera frame derained: the contract's square, and the whole frame at its size
        "derain/square_of_1280x720": lambda: derainer.derain(decoded),
        "derain/full_frame_1280x720": lambda: derainer.derain_full(decoded),
    }


def camera_jpeg() -> tuple[bytes, str]:
    """A camera's 1280x720 JPEG and what it is: the shared Udacity clip's first frame when it is
    beside the checkout, else a synthetic frame (gradients and noise) Pillow encodes at quality 90."""
    real = REAL_CAMERA / "1.jpg"
    if real.exists():
        return real.read_bytes(), "the shared Udacity frame"
    import io

    from PIL import Image

    y, x = np.mgrid[0:720, 0:1280]
    noise = np.random.default_rng(1).integers(0, 16, size=(720, 1280))
    rgb = np.stack([x % 256, (y + noise) % 256, (x + y) % 256], axis=-1).astype(np.uint8)
    out = io.BytesIO()
    Image.fromarray(rgb).save(out, format="JPEG", quality=90)
    return out.getvalue(), "synthetic, quality 90"


def pillow_decode_call(jpeg: bytes) -> Callable[[], object]:
    """Pillow decoding the same bytes (libjpeg-turbo too), its decode alone (``Image.load``: no copy
    into numpy, which costs Pillow more than the decode): the reference row."""
    import io

    from PIL import Image

    def decode() -> object:
        image = Image.open(io.BytesIO(jpeg))
        image.load()
        return image

    return decode


def time_interleaved(
    calls: dict[tuple[str, str], Callable[[], object]], rounds: int, runs: int
) -> dict[tuple[str, str], list[float]]:
    """ms of every call, ``runs`` per round each, the calls taking turns round by round."""
    for call in calls.values():  # warm-up: plans, caches, lazy packing
        for _ in range(3):
            call()
    times: dict[tuple[str, str], list[float]] = {key: [] for key in calls}
    for _ in range(rounds):
        for key, call in calls.items():
            for _ in range(runs):
                start = time.perf_counter()
                call()
                times[key].append((time.perf_counter() - start) * 1e3)
    return times


def criterion_means(names: list[str] | tuple[str, ...]) -> dict[str, float]:
    """Median ms of each criterion benchmark; criterion stores "a/b" under the folder "a_b"."""
    out = {}
    for name in names:
        folder = ROOT / "target" / "criterion" / name.replace("/", "_")
        found = sorted(folder.glob("**/new/estimates.json"))
        if found:
            data = json.loads(found[0].read_text())
            out[name] = data["median"]["point_estimate"] / 1e6
    return out


def run_criterion(derain: Path, steering: Path, core: int | None) -> dict[str, float]:
    env = dict(
        os.environ, DERAIN_BENCH_DERAIN=str(derain.resolve()), DERAIN_BENCH_STEERING=str(steering.resolve())
    )
    pin = ["taskset", "-c", str(core)] if core is not None else []
    for bench in ("inference", "frame_path"):
        cmd = [*pin, "cargo", "bench", "-p", "derain-core", "--bench", bench]
        print("$", " ".join(cmd), file=sys.stderr)
        subprocess.run(cmd, cwd=ROOT, env=env, check=True)
    return criterion_means(CRITERION_ROWS)


#: real 1280x720 dashcam frames the server rows send, when the shared footage is beside the checkout
REAL_CAMERA = ROOT.parent / "shared" / "real" / "udacity_highway_1280x720"


def run_loadgen(derain: Path, steering: Path, frames: int) -> None:
    """One sequential HTTP client and one WebSocket stream of camera-sized JPEGs, through the
    release ``derain-loadgen`` (server in-process on 127.0.0.1); prints its table as it comes."""
    target = Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target"))
    # the release build (fat LTO) when there is one, else the dev build `cargo test` leaves
    # (dependencies at opt-level 3, no LTO), and say which
    found = [target / profile / "derain-loadgen" for profile in ("release", "debug")]
    loadgen = next((p for p in found if p.exists()), None)
    if loadgen is None:
        raise SystemExit(
            f"derain-loadgen not found in {target}: run `cargo build --release -p derain-server` first"
        )
    real = sorted(REAL_CAMERA.glob("*.jpg"), key=lambda p: int(p.stem) if p.stem.isdigit() else 0)[:8]
    source = [arg for path in real for arg in ("--frame", str(path))] or [
        "--size",
        "1280x720",
        "--format",
        "jpeg",
    ]
    cmd = [str(loadgen), "--model", str(derain), "--steering-model", str(steering), "--frames", str(frames)]
    # the overhead from alternating rounds too: the stages alone run a minute apart and drift
    cmd += ["--streams", "1", "--http-clients", "1", "--overhead-rounds", "5", *source]
    print(f"\n$ {' '.join(cmd)}", flush=True)
    subprocess.run(cmd, cwd=ROOT, check=True)


def cpu_line() -> str:
    from derain.experiments.speed import cpu_name

    flags = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                have = set(line.split(":", 1)[1].split())
                wanted = ("avx2", "fma", "avx512f", "avx512_bf16", "amx_tile")
                flags = " ".join(f for f in wanted if f in have)
                break
    except OSError:
        pass
    return f"{cpu_name()} ({os.cpu_count()} logical CPUs; {flags or 'flags unknown'})"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--derain", type=Path)
    parser.add_argument("--steering", type=Path)
    parser.add_argument("--rounds", type=int, default=5, help="interleaved rounds (default 5)")
    parser.add_argument("--runs", type=int, default=10, help="calls per engine and round (default 10)")
    parser.add_argument("--core", type=int, default=1, help="CPU core to pin both engines to (default 1)")
    parser.add_argument("--cargo", action="store_true", help="also run the release build's criterion benches")
    parser.add_argument(
        "--server",
        action="store_true",
        help="also run derain-loadgen: HTTP overhead and one 1280x720 JPEG stream",
    )
    parser.add_argument("--server-frames", type=int, default=64, help="frames per loadgen stage (default 64)")
    args = parser.parse_args()

    derain, steering = args.derain, args.steering
    if derain is None or steering is None:
        shipped = ROOT / "models" / "derain.onnx", ROOT / "models" / "pilotnet.onnx"
        standins = shipped if all(p.exists() for p in shipped) else export_standins()
        derain, steering = derain or standins[0], steering or standins[1]

    core: int | None = None
    if hasattr(os, "sched_setaffinity") and args.core in os.sched_getaffinity(0):
        os.sched_setaffinity(0, {args.core})
        core = args.core
    jpeg, jpeg_source = camera_jpeg()
    tract = tract_calls(derain, steering, jpeg)
    calls = {
        ("derain/network", "tract"): tract["derain/network"],
        ("derain/network", "ort"): onnxruntime_call(derain),
        ("steer/network", "tract"): tract["steer/network"],
        ("steer/network", "ort"): onnxruntime_call(steering),
        **{(name, "tract"): tract[name] for name in AVX2_ROWS if name in tract},
        ("frame/prepare_1280x720", "tract"): tract["frame/prepare_1280x720"],
        ("frame/decode_jpeg", "tract"): tract["frame/decode_jpeg"],
        ("frame/decode_jpeg", "ort"): pillow_decode_call(jpeg),
        ("frame/decode_and_prepare_jpeg", "tract"): tract["frame/decode_and_prepare_jpeg"],
        ("frame/decode_and_prepare_jpeg_centre", "tract"): tract["frame/decode_and_prepare_jpeg_centre"],
        **{(name, "tract"): tract[name] for name in FULL_FRAME_ROWS},
    }
    times = time_interleaved(calls, args.rounds, args.runs)
    for name, network in zip(AVX2_ROWS, ("derain/network", "steer/network"), strict=True):
        if (name, "tract") in times:  # the same onnxruntime rounds as the default's
            times[(name, "ort")] = times[(network, "ort")]

    print(f"\nCPU: {cpu_line()}")
    print(
        f"models: {derain} , {steering}; one thread, pinned to core {core if core is not None else '(unpinned)'}"
    )
    from derain import _native

    print(f"{args.rounds} interleaved rounds x {args.runs} calls per engine")
    print(f"tract's direct convolution loops: {_native.direct_vectors()}")
    print(f"tract's matrix kernels (the products the direct ops leave): {_native.tract_kernels()}")
    print(f"JPEG rows: a 1280x720 camera JPEG ({jpeg_source}); their reference column is Pillow's decode")
    print(
        "| measurement | tract (bindings) min / median ms | onnxruntime (Pillow) min / median ms | tract / ref (min) |"
    )
    print("|---|---:|---:|---:|")
    rows = (
        "derain/network",
        "steer/network",
        *(name for name in AVX2_ROWS if (name, "tract") in times),
        "frame/prepare_1280x720",
        "frame/decode_jpeg",
        "frame/decode_and_prepare_jpeg",
        "frame/decode_and_prepare_jpeg_centre",
        *FULL_FRAME_ROWS,
    )
    for name in rows:
        ours, theirs = times[(name, "tract")], times.get((name, "ort"))
        cells = [f"{min(ours):.2f} / {statistics.median(ours):.2f}"]
        if theirs:
            cells += [
                f"{min(theirs):.2f} / {statistics.median(theirs):.2f}",
                f"{min(ours) / min(theirs):.2f}",
            ]
        else:
            cells += ["", ""]
        print(f"| {name} | " + " | ".join(cells) + " |")

    if args.cargo:
        release = run_criterion(derain, steering, core)
        ort_min = {name: min(times[(name, "ort")]) for name in ("derain/network", "steer/network")}
        ort_min["derain/network_tract_defaults"] = ort_min["derain/network"]
        print("\nrelease build (criterion medians; onnxruntime: the minimum above)")
        print("| measurement | tract release (ms) | onnxruntime (ms) | tract / ort |")
        print("|---|---:|---:|---:|")
        for name in CRITERION_ROWS:
            ours, theirs = release.get(name), ort_min.get(name)
            ratio = f"{ours / theirs:.2f}" if ours and theirs else ""
            theirs_cell = f"{theirs:.2f}" if theirs else ""
            print(f"| {name} | {ours if ours else float('nan'):.2f} | {theirs_cell} | {ratio} |")
    if args.server:
        if core is not None:  # the server's workers and its clients get every core back
            os.sched_setaffinity(0, set(range(os.cpu_count() or 1)))
        run_loadgen(derain, steering, args.server_frames)
    return 0


if __name__ == "__main__":
    sys.exit(main())
