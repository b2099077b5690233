"""`derain experiment batching|steering|steering-compare|steering-ceiling|real|temporal|report`: regenerate the paper's tables and figures in reports/.

Importing this module is cheap: the experiments (torch, matplotlib) are imported by the handlers.
"""

from __future__ import annotations

import argparse
from pathlib import Path

SCHEMES = ("stsb", "strb", "rtrb")
BACKENDS = ("rust", "onnxruntime", "torch")


def register(subparsers: argparse._SubParsersAction, name: str = "experiment", help: str = "") -> None:
    parser = subparsers.add_parser(name, help=help, description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="experiment", metavar="EXPERIMENT")
    parser.set_defaults(func=lambda args: parser.print_help() or 2)

    b = commands.add_parser(
        "batching",
        help="Table 1, Figures 8-9: train STSB, STRB and RTRB over seeds and compare",
        description="Train the deraining network with each batching scheme and the same budget over several "
        "seeds (resumable `derain train` runs, results published run by run), then write batching.md with the "
        "paper's Table 1 beside ours, paired tests over seeds and the missing runs named. "
        "Defaults are the paper's budget; pass smaller --epochs/--width/--max-frames-per-town on a CPU.",
    )
    b.add_argument(
        "--data", type=Path, required=True, help="recording folder (made by `derain data generate`)"
    )
    b.add_argument("--out", type=Path, default=Path("reports"), help="report folder (default reports/)")
    b.add_argument(
        "--runs",
        type=Path,
        default=Path("runs/batching"),
        help="run folders go here (default runs/batching/)",
    )
    b.add_argument(
        "--results",
        type=Path,
        default=Path("reports/runs/batching"),
        help="each complete run's small result files go here, to be committed; a run found here is not "
        "trained again (default reports/runs/batching/)",
    )
    b.add_argument(
        "--max-new-runs",
        type=int,
        help="train or resume at most N runs in this invocation, then write the report from what is "
        "complete (default: all)",
    )
    b.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="seeds per scheme (default 0 1 2)")
    b.add_argument("--schemes", nargs="+", choices=SCHEMES, default=list(SCHEMES), help="default all three")
    b.add_argument("--epochs", type=int, default=100, help="epochs per run (default 100, the paper's)")
    b.add_argument("--width", type=int, default=64, help="derain_net base width (default 64, the paper's)")
    b.add_argument("--batch-size", type=int, default=10, help="default 10, the paper's")
    b.add_argument("--rain", choices=["heavy_rain", "light_rain", "both"], default="heavy_rain")
    b.add_argument("--max-frames-per-town", type=int, help="train on the first N frames of each train town")
    b.add_argument("--max-eval-frames-per-town", type=int, help="validate and test on the first N frames")
    b.add_argument(
        "--train-eval-frames-per-town",
        type=int,
        default=40,
        help="score the train split on the first N frames of each train town (default 40)",
    )
    b.add_argument("--device", help="cpu, cuda, cuda:N (default: cuda when present)")
    b.add_argument("--threads", type=int, help="torch CPU threads per run")
    b.add_argument("--workers", type=int, help="data-loader worker processes per run")
    b.add_argument(
        "--cache", choices=["auto", "none", "cpu", "device"], help="the trainer's frame cache (default auto)"
    )
    b.set_defaults(func=_batching)

    s = commands.add_parser(
        "steering",
        help="Table 2, Figures 10-16: PilotNet on clear, rainy and derained test frames; speed table",
        description="Evaluate PilotNet on the test town's lane-following frames (intersections and "
        "sharp turns left out, as the paper did) for clear, light rain, heavy rain, our derained heavy and "
        "light rain and PReNet's derained heavy rain; write steering.md, the figures and speed.json.",
    )
    s.add_argument("--data", type=Path, required=True, help="recording folder")
    s.add_argument("--derain", type=Path, default=Path("models/derain.onnx"), help="our deraining model")
    s.add_argument("--prenet", type=Path, default=Path("models/prenet.onnx"), help="the PReNet baseline")
    s.add_argument(
        "--skip-prenet",
        action="store_true",
        help="leave PReNet's row out: it is the same for every deraining model compared and costs about "
        "7 s a frame on tract, so comparing candidates on many frames runs 40 times faster without it",
    )
    s.add_argument("--pilotnet", type=Path, default=Path("models/pilotnet.onnx"), help="the steering model")
    s.add_argument("--out", type=Path, default=Path("reports"), help="report folder (default reports/)")
    s.add_argument(
        "--backend",
        choices=BACKENDS,
        default="rust",
        help="engine that runs the models (default rust, the service's; torch takes run folders, not ONNX)",
    )
    s.add_argument(
        "--every", type=int, default=1, help="evaluate every K-th lane-following test frame (default 1: all)"
    )
    s.add_argument("--max-frames", type=int, help="then evaluate only the first N of them")
    s.add_argument(
        "--more-test",
        type=Path,
        nargs="+",
        default=[],
        metavar="DATA",
        help="more recordings whose test towns join --data's (e.g. other seeds of the test town: "
        "one route's frames alone rank two steering models by its share of turns)",
    )
    s.add_argument("--jobs", type=int, help="frames evaluated in parallel (default: one per CPU)")
    s.add_argument(
        "--speed-seconds",
        type=float,
        default=3.0,
        help="time budget per engine for the speed table (default 3; 0 skips it)",
    )
    s.add_argument(
        "--bench-core",
        action="store_true",
        help="also time tract's release build with scripts/bench_core.py (cargo bench; slow to build)",
    )
    s.add_argument("--no-progress", action="store_true")
    s.set_defaults(func=_steering)

    real = commands.add_parser(
        "real",
        help="real camera frames: PSNR/SSIM of rainy input vs each model's output (reports/real.md)",
        description="Derain a rainified real clip (made by `derain data rainify`) with each model through the "
        "Rust engine and compare with the clean frames; also rain from a 2-D filter and the clean frame itself.",
    )
    real.add_argument("--data", type=Path, required=True, help="a `derain data rainify` recording")
    real.add_argument(
        "--model",
        dest="models",
        action="append",
        default=[],
        metavar="NAME=FILE",
        help="a deraining ONNX file to compare (repeat; default: shipped=models/derain.onnx)",
    )
    real.add_argument("--out", type=Path, default=Path("reports"), help="report folder (default reports/)")
    real.add_argument("--every", type=int, default=1, help="evaluate one frame in every N")
    real.add_argument("--seed", type=int, default=0, help="seed of the 2-D filter rain")
    real.add_argument(
        "--full-frame",
        action="store_true",
        help="also score every frame at the camera's own size (Derainer.derain_full), as the service returns it",
    )
    real.set_defaults(func=_real)

    d = commands.add_parser(
        "drive",
        help="your own rainy drive and its steering log: PilotNet on the frames as they came and derained",
        description="PilotNet steers on every lane-following frame of a drive (an image folder or a video) "
        "as the camera saw it and derained, each against the angle the car's own log recorded (no clean "
        "frames needed: real rain has none); writes drive.md, drive.json, drive_frames.csv and a figure.",
    )
    d.add_argument("--in", dest="inputs", type=Path, nargs="+", required=True, help="image folders or videos")
    d.add_argument(
        "--drive-log",
        dest="drive_logs",
        type=Path,
        nargs="+",
        required=True,
        metavar="CSV",
        help="each --in's log, in order, as `derain data rainify --drive-log` reads it (docs/data.md)",
    )
    d.add_argument("--town", dest="towns", nargs="+", metavar="NAME", help="each drive's name in the report")
    d.add_argument(
        "--fps", type=float, help="frame rate of the input, for a log keyed by time (default: a video's own)"
    )
    d.add_argument("--every", type=int, default=1, help="evaluate every N-th input frame")
    d.add_argument("--max-frames", type=int, help="stop after N frames per input")
    d.add_argument("--derain", type=Path, default=Path("models/derain.onnx"), help="the deraining model")
    d.add_argument("--pilotnet", type=Path, default=Path("models/pilotnet.onnx"), help="the steering model")
    d.add_argument("--backend", choices=BACKENDS, default="rust", help="engine that runs the models")
    d.add_argument("--jobs", type=int, help="frames evaluated in parallel (default: one per CPU)")
    d.add_argument("--out", type=Path, required=True, help="report folder")
    d.set_defaults(func=_drive)

    sc = commands.add_parser(
        "steering-compare",
        help="two steering reports on the same frames, paired frame by frame (is a candidate better?)",
        description="Pair two `derain experiment steering` runs made on the same frames with different "
        "deraining models: per frame, the candidate's absolute PilotNet error and PSNR minus the base's, "
        "with a bootstrap interval of the mean difference.",
    )
    sc.add_argument("base", type=Path, help="the base report folder or its steering_frames.csv")
    sc.add_argument("candidate", type=Path, help="the candidate's report folder or steering_frames.csv")
    sc.add_argument("--draws", type=int, default=10_000, help="bootstrap draws (default 10,000)")
    sc.add_argument("--seed", type=int, default=0, help="seed of the bootstrap (default 0)")
    sc.add_argument("--out", type=Path, help="also write the table here (markdown)")
    sc.set_defaults(func=_steering_compare)

    c = commands.add_parser(
        "steering-ceiling",
        help="how well one frame can predict the recorded steering angle (from the generator's state)",
        description="Regress the recorded steering angles on the generator's true state (lane offset, heading "
        "error, curvature ahead) on the training towns and score the test towns' lane-following frames: "
        "the error a perfect reader of one frame would make, beside a constant's.",
    )
    c.add_argument("--data", type=Path, required=True, help="a recording made by `derain data generate`")
    c.add_argument(
        "--every", type=int, default=3, help="score one lane-following frame in every N (default 3)"
    )
    c.add_argument("--json", type=Path, help="also write the result as JSON here")
    c.set_defaults(func=_steering_ceiling)

    t = commands.add_parser(
        "temporal",
        help="single-frame vs temporal deraining on the test town (reports/temporal.md)",
        description="Derain every frame of the test town's heavy and light rain with a single-frame and a "
        "temporal model through the Rust engine: PSNR/SSIM, PilotNet MAE, flicker and a side-by-side GIF.",
    )
    t.add_argument("--data", type=Path, required=True, help="recording folder (its test town)")
    t.add_argument("--single", type=Path, required=True, help="single-frame deraining ONNX file")
    t.add_argument(
        "--temporal", type=Path, required=True, help="temporal deraining ONNX file (derain train --frames K)"
    )
    t.add_argument("--pilotnet", type=Path, default=Path("models/pilotnet.onnx"), help="steering ONNX file")
    t.add_argument("--out", type=Path, default=Path("reports"), help="report folder (default reports/)")
    t.add_argument("--no-gif", action="store_true", help="skip the side-by-side GIF")
    t.add_argument(
        "--ceiling",
        action="store_true",
        help="also render the test town's rain again without its drops and derain that with the "
        "single-frame model: the most the frames before can add (a recording of the built-in generator)",
    )
    t.set_defaults(func=_temporal)

    r = commands.add_parser(
        "report",
        help="assemble reports/README.md from batching.json, steering.json, speed.json, "
        "steering_ceiling.json and real.json",
        description="Write README.md in the report folder from the experiments' results files.",
    )
    r.add_argument("--out", type=Path, default=Path("reports"), help="report folder (default reports/)")
    r.set_defaults(func=_report)


def _folder_option(path: Path | None, flag: str) -> None:
    """A folder option refused before any work when it names a file (it failed only when the
    results were written, after every frame or run)."""
    from derain.files import check_out_folder

    if path is not None:
        check_out_folder(path, flag)


def _batching(args: argparse.Namespace) -> int:
    from derain.experiments.batching import Budget, run_batching

    budget = Budget(
        epochs=args.epochs,
        width=args.width,
        seeds=list(args.seeds),
        schemes=list(dict.fromkeys(args.schemes)),
        batch_size=args.batch_size,
        rain=args.rain,
        max_frames_per_town=args.max_frames_per_town,
        max_eval_frames_per_town=args.max_eval_frames_per_town,
        train_eval_frames_per_town=args.train_eval_frames_per_town,
        device=args.device,
        threads=args.threads,
        workers=args.workers,
        cache=args.cache,
    )
    for path, flag in ((args.out, "--out"), (args.runs, "--runs"), (args.results, "--results")):
        _folder_option(path, flag)
    run_batching(
        args.data, args.out, args.runs, budget, results_root=args.results, max_new_runs=args.max_new_runs
    )
    return 0


def _check_out_and_jobs(args: argparse.Namespace) -> None:
    """The frame-evaluating commands' --out and --jobs, refused before any model loads."""
    _folder_option(args.out, "--out")
    if args.jobs is not None and args.jobs < 1:
        raise ValueError(f"--jobs must be at least 1, got {args.jobs}")


def _steering(args: argparse.Namespace) -> int:
    from derain.experiments.steering import run_steering

    # EngineError and RecordingError are RuntimeError / ValueError: `derain` prints them and exits 1.
    _check_out_and_jobs(args)
    run_steering(
        args.data,
        args.derain,
        None if args.skip_prenet else args.prenet,
        args.pilotnet,
        args.out,
        backend=args.backend,
        max_frames=args.max_frames,
        every=args.every,
        jobs=args.jobs,
        more_test=args.more_test,
        speed_seconds=args.speed_seconds,
        bench_core=args.bench_core,
        progress=not args.no_progress,
    )
    return 0


def _real(args: argparse.Namespace) -> int:
    import sys

    from derain.experiments.real import run_real

    _folder_option(args.out, "--out")
    models = {}
    for spec in args.models or ["shipped=models/derain.onnx"]:
        name, sep, path = spec.partition("=")
        if not sep or not name or not path:
            raise ValueError(f"--model {spec!r}: expected NAME=FILE")
        if name in models:
            raise ValueError(f"--model {spec!r}: the name {name!r} is given twice")
        models[name] = Path(path)
    command = (
        "derain experiment real " + " ".join(sys.argv[3:]) if len(sys.argv) > 3 else "derain experiment real"
    )
    run_real(
        args.data,
        models,
        args.out,
        every=args.every,
        seed=args.seed,
        command=command,
        full_frame=args.full_frame,
    )
    return 0


def _drive(args: argparse.Namespace) -> int:
    from derain.experiments.drive import run_drive

    _check_out_and_jobs(args)
    run_drive(
        args.inputs,
        args.drive_logs,
        args.out,
        args.derain,
        args.pilotnet,
        towns=args.towns,
        fps=args.fps,
        every=args.every,
        max_frames=args.max_frames,
        backend=args.backend,
        jobs=args.jobs,
    )
    return 0


def _steering_compare(args: argparse.Namespace) -> int:
    from derain.experiments.steering_compare import compare, compare_markdown, measured_model, read_frames

    if args.draws < 1:
        raise ValueError(f"--draws must be at least 1, got {args.draws}")
    result = compare(read_frames(args.base), read_frames(args.candidate), draws=args.draws, seed=args.seed)
    text = compare_markdown(
        result,
        str(args.base),
        str(args.candidate),
        measured_model(args.base),
        measured_model(args.candidate),
    )
    print(text, end="")
    if args.out is not None:
        args.out.write_text(text)
    return 0


def _steering_ceiling(args: argparse.Namespace) -> int:
    from derain.experiments.steering_ceiling import run

    run(args.data, every=args.every, json_out=args.json)
    return 0


def _temporal(args: argparse.Namespace) -> int:
    import sys

    from derain.experiments.temporal import run_temporal

    _folder_option(args.out, "--out")
    command = "derain experiment temporal " + " ".join(sys.argv[3:])
    run_temporal(
        args.data,
        args.single,
        args.temporal,
        args.pilotnet,
        args.out,
        command,
        gif=not args.no_gif,
        ceiling=args.ceiling,
    )
    return 0


def _report(args: argparse.Namespace) -> int:
    from derain.experiments.report import write_readme

    path = write_readme(args.out)
    print(f"wrote {path}")
    return 0
