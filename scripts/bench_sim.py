"""Benchmark of the scene generator (not a test): frames per second, each frame in all 3 weathers.

    python scripts/bench_sim.py [--town town03] [--frames 30]

Measures one worker process (one rasteriser thread, as `derain data generate` runs them) and
projects the `cpu` and `paper` presets for this machine's core count. The end-to-end number is
the one `derain data generate` prints when it finishes.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("LP_NUM_THREADS", "1")


def main() -> None:
    from derain.data.layout import encode_png
    from derain.data.presets import PRESETS, SPLITS
    from derain.sim.generate import DEFAULT_SEED, drive_town, render_frame
    from derain.sim.renderer import Renderer

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--town", default="town03")
    parser.add_argument("--frames", type=int, default=30)
    args = parser.parse_args()
    t0 = time.perf_counter()
    town, states, _ = drive_town(args.town, 400, DEFAULT_SEED, 0.1, 14.0)
    renderer = Renderer(town)
    render_frame(renderer, states[0], DEFAULT_SEED, args.town)  # compile shaders
    build_s = time.perf_counter() - t0
    render_s = encode_s = 0.0
    cpu0 = time.process_time()
    for state in states[1 : 1 + args.frames]:
        t = time.perf_counter()
        images, _ = render_frame(renderer, state, DEFAULT_SEED, args.town)
        render_s += time.perf_counter() - t
        t = time.perf_counter()
        for image in images.values():
            encode_png(image)
        encode_s += time.perf_counter() - t
    cpu_per_frame = (time.process_time() - cpu0) / args.frames
    per_frame = (render_s + encode_s) / args.frames
    cores = os.cpu_count() or 1
    # CPU time is what a core spends on a frame; on a shared machine it is the fairer measure
    fps = cores / cpu_per_frame
    print(f"{args.town}: town build + first frame {build_s:.1f} s")
    print(
        f"per frame (clear + light_rain + heavy_rain): render {1e3 * render_s / args.frames:.0f} ms, "
        f"PNG {1e3 * encode_s / args.frames:.0f} ms of wall-clock time; {1e3 * cpu_per_frame:.0f} ms of CPU time"
    )
    print(f"one worker: {1 / per_frame:.2f} frames/s by the wall clock, {1 / cpu_per_frame:.2f} by CPU time")
    print(f"projected with {cores} workers on otherwise idle cores: {fps:.2f} frames/s")
    for preset, counts in PRESETS.items():
        total = sum(counts[s] * len(t) for s, t in SPLITS.items())
        print(
            f"  {preset:5s}: {total:6d} frames -> about {total / fps / 60:.1f} min (plus ~2 s per town per worker)"
        )


if __name__ == "__main__":
    main()
