"""`derain data ...`: generate, inspect and preview recordings, or collect one from CARLA."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path


def register(subparsers, name: str = "data", help: str = "generate, inspect and preview recordings") -> None:
    parser = subparsers.add_parser(name, help=help, description=__doc__)
    sub = parser.add_subparsers(dest="data_command", metavar="ACTION")
    parser.set_defaults(func=lambda args: (parser.print_help(), 2)[1])

    gen = sub.add_parser("generate", help="render a recording with the built-in driving simulator")
    gen.add_argument("--preset", default="cpu", choices=("paper", "cpu", "tiny"))
    gen.add_argument("--out", type=Path, required=True, help="recording root (created; resumed if present)")
    gen.add_argument("--towns", nargs="+", help="only these towns (default: all seven)")
    gen.add_argument("--frames", type=int, help="frames per town, overriding the preset")
    gen.add_argument("--seed", type=int, default=None)
    gen.add_argument("--steering-ratio", type=float, default=None, help="steering wheel / road wheel angle")
    gen.add_argument("--workers", type=int, default=None, help="processes (default or 0: all cores)")
    gen.add_argument(
        "--fps",
        type=float,
        default=None,
        help="camera frames per second (default 10, CARLA's 0.1 s step; a dashcam records 25-30)",
    )
    gen.add_argument(
        "--random-weather",
        action="store_true",
        help="rain folders get a weather drawn per stretch of road from continuous ranges (not the presets)",
    )
    gen.set_defaults(func=_generate)

    ins = sub.add_parser("inspect", help="count frames, check partners and image sizes")
    ins.add_argument("root", type=Path)
    ins.add_argument("--quick", action="store_true", help="check that files exist, not their headers")
    ins.set_defaults(func=_inspect)

    pre = sub.add_parser("preview", help="contact sheet: clear / light / heavy for frames of each town")
    pre.add_argument("root", type=Path)
    pre.add_argument("--out", type=Path, help="PNG to write (default: <root>/preview.png)")
    pre.add_argument("--towns", nargs="+", help="only these towns")
    pre.add_argument("--frames", type=int, default=3, help="consecutive frames per town")
    pre.add_argument("--start", type=int, default=None, help="first frame (default: the middle)")
    pre.add_argument("--scale", type=float, default=0.5, help="thumbnail scale")
    pre.set_defaults(func=_preview)

    from derain.data import rainify

    rainify.register(sub)

    col = sub.add_parser("collect-carla", help="record clear and rainy runs from a CARLA server")
    col.add_argument("--host", default="localhost")
    col.add_argument("--port", type=int, default=2000)
    col.add_argument("--town", required=True, help="e.g. town05 (CARLA map Town05)")
    col.add_argument("--frames", type=int, required=True)
    col.add_argument("--out", type=Path, required=True)
    col.add_argument("--steering-ratio", type=float, default=None)
    col.add_argument("--seed", type=int, default=0)
    col.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for the server")
    col.set_defaults(func=_collect_carla)


def _generate(args: argparse.Namespace) -> int:
    from derain.sim.generate import DEFAULT_DT_S, DEFAULT_SEED, DEFAULT_STEERING_RATIO, generate

    if args.fps is not None and not 0.5 <= args.fps <= 120:
        print(f"error: --fps must be between 0.5 and 120, got {args.fps}", file=sys.stderr)
        return 2
    summary = generate(
        args.out,
        preset=args.preset,
        towns=args.towns,
        frames=args.frames,
        seed=DEFAULT_SEED if args.seed is None else args.seed,
        steering_ratio=DEFAULT_STEERING_RATIO if args.steering_ratio is None else args.steering_ratio,
        dt=DEFAULT_DT_S if args.fps is None else 1.0 / args.fps,
        workers=args.workers,
        random_weather=args.random_weather,
    )
    print(
        f"{summary.root}: {summary.frames_total} frames, rendered {summary.frames_rendered} in "
        f"{summary.seconds:.1f} s ({summary.frames_per_second:.2f} frames/s, 3 weathers each)"
    )
    return 0


def _inspect(args: argparse.Namespace) -> int:
    from derain.data.layout import RAIN_WEATHERS, WEATHERS, Recording, RecordingError, frame_images

    try:
        rec = Recording.open(args.root)
    except RecordingError as exc:
        print(f"derain data inspect: error: {exc}", file=sys.stderr)
        return 1
    size = rec.image_size
    print(
        f"{rec.root}: {rec.meta.get('generator', '?')} {rec.meta.get('generator_version', '')}, "
        f"preset {rec.meta.get('preset', '?')}, camera {size[0]}x{size[1]}"
        if size
        else f"{rec.root}"
    )
    for split in ("train", "val", "test"):
        towns = rec.split_towns(split)
        if not towns:
            continue
        n = sum(len(rec.frames(t)) for t in towns)
        print(f"  {split:5s} {n:6d} frames ({', '.join(f'{t}: {len(rec.frames(t))}' for t in towns)})")
    # per town, the weathers it holds (a rainify town of one --intensity has one rain folder)
    held = {town: rec.town_weathers(town) for town in rec.towns}
    counts = {w: 0 for w in WEATHERS}
    pairs = {w: 0 for w in RAIN_WEATHERS}
    for town in rec.towns:
        found = {w: len(frame_images(rec.root / town / w)) for w in WEATHERS}
        for w in WEATHERS:
            counts[w] += found[w]
        for w in RAIN_WEATHERS:
            pairs[w] += min(found[w], found["clear"]) if w in held[town] else 0
    print("  images: " + ", ".join(f"{w} {counts[w]}" for w in WEATHERS))
    print("  pairs per rain weather: " + ", ".join(f"{w} {pairs[w]}" for w in RAIN_WEATHERS))
    # recorded angles: what the steering trainer and test need (rainify leaves them out without a log)
    unangled = {t: sum(math.isnan(r.steering_wheel_deg) for r in rec.frames(t)) for t in rec.towns}
    frames = sum(len(rec.frames(t)) for t in rec.towns)
    without = [f"{t}: {n}" for t, n in unangled.items() if n]
    print(
        f"  steering angles: {frames - sum(unangled.values())} of {frames} frames"
        + (f" (frames without one: {', '.join(without)})" if without else "")
    )
    defects = rec.validate(check_images=not args.quick)
    if defects:
        for d in defects[:50]:
            print(f"defect: {d}", file=sys.stderr)
        if len(defects) > 50:
            print(f"... and {len(defects) - 50} more defects", file=sys.stderr)
        print(f"derain data inspect: {len(defects)} defect(s), first: {defects[0]}", file=sys.stderr)
        return 1
    if all(held[t] == WEATHERS for t in rec.towns):
        print("  ok: every frame has all three weathers, sizes agree")
    else:
        listed = "; ".join(f"{t}: {', '.join(held[t])}" for t in rec.towns)
        print(f"  ok: every frame has its town's weathers ({listed}), sizes agree")
    return 0


def _preview(args: argparse.Namespace) -> int:
    from derain.data.preview import contact_sheet

    out = args.out or (args.root / "preview.png")
    contact_sheet(args.root, out, towns=args.towns, frames=args.frames, start=args.start, scale=args.scale)
    print(f"wrote {out}")
    return 0


def _collect_carla(args: argparse.Namespace) -> int:
    from derain.data.carla_collect import CarlaUnavailable, collect

    try:
        collect(
            host=args.host,
            port=args.port,
            town=args.town,
            frames=args.frames,
            out=args.out,
            steering_ratio=args.steering_ratio,
            seed=args.seed,
            timeout=args.timeout,
        )
    except CarlaUnavailable as exc:
        print(f"derain data collect-carla: error: {exc}", file=sys.stderr)
        return 2
    return 0
