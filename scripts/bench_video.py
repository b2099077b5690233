"""Benchmark (not a test): `derain video` frames/s at 256x256 and 1280x720, and how the Rust
bindings scale from one Python thread to two.

    .venv/bin/python scripts/bench_video.py [--model models/derain.onnx]
        [--steering-model models/pilotnet.onnx] [--frames 60] [--workers 1 2]

Synthetic rainy frames (a gradient scene with bright streaks) are written as a lossless video for
each size, then run through ``derain_video`` with the side-by-side layout, overlay and CSV on, the
way a user runs it. The thread check runs 2N pipeline calls on one thread, then N on each of two
threads, on the same frames, and reports the speedup (about 2x on two free cores when the GIL is
released during inference; 1x if it were held).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import threading
import time
from pathlib import Path


def synthetic_video(path: Path, width: int, height: int, frames: int, fps: float = 30.0) -> None:
    import cv2
    import numpy as np

    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), fps, (width, height))
    for t in range(frames):
        scene = np.stack(
            [90 + 60 * np.sin(xx / 40 + t / 10 + c) * (yy / height) for c in range(3)],
            axis=-1,
        )
        for _ in range(height // 3):
            r, c = rng.integers(0, height - 20), rng.integers(0, width)
            scene[r : r + 20, c] = 230
        writer.write(np.clip(scene, 0, 255).astype(np.uint8))
    writer.release()


def thread_scaling(pipeline, frame, calls: int) -> tuple[float, float]:
    def work(n: int) -> None:
        for _ in range(n):
            pipeline.run(frame)

    work(2)  # warm up
    start = time.perf_counter()
    work(2 * calls)
    one = time.perf_counter() - start
    threads = [threading.Thread(target=work, args=(calls,)) for _ in range(2)]
    start = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    two = time.perf_counter() - start
    return one, two


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=Path("models/derain.onnx"))
    parser.add_argument("--steering-model", type=Path, default=Path("models/pilotnet.onnx"))
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--workers", type=int, nargs="+", default=[1, os.cpu_count() or 1])
    args = parser.parse_args()

    import numpy as np

    import derain
    from derain.video import derain_video

    pipeline = derain.Pipeline.load(args.model, args.steering_model)
    print(f"models: {args.model} + {args.steering_model}; {os.cpu_count()} cores")
    print(f"{'input':>10} {'workers':>7} {'frames':>6} {'frames/s':>9}")
    with tempfile.TemporaryDirectory() as tmp:
        for width, height in ((256, 256), (1280, 720)):
            source = Path(tmp) / f"in_{width}x{height}.mkv"
            synthetic_video(source, width, height, args.frames)
            for workers in args.workers:
                summary = derain_video(
                    source,
                    Path(tmp) / "out.mp4",
                    pipeline=pipeline,
                    workers=workers,
                    progress=False,
                    overwrite=True,  # one scratch output, written again per run
                )
                print(
                    f"{width}x{height:<5} {workers:>7} {summary['frames']:>6} {summary['frames_per_second']:>9.1f}"
                )
    frame = np.random.default_rng(1).integers(0, 256, size=(720, 1280, 3), dtype=np.uint8)
    calls = max(4, args.frames // 4)
    one, two = thread_scaling(pipeline, frame, calls)
    print(
        f"threads: {2 * calls} Pipeline.run calls on 1 thread {one:.2f} s, on 2 threads {two:.2f} s "
        f"(speedup {one / two:.2f}x)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
