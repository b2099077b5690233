"""`derain train-steering`: train PilotNet on the clear frames of the train towns.

PilotNet predicts the recorded steering-wheel angle (degrees) from the contract's YUV road crop. As
in Bojarski et al. 2016, training frames are augmented with random horizontal shifts, whose label is
corrected by the steering the recording's controller would add for that change of heading, and with
random brightness (``--contrast`` and ``--saturation`` add those, ``--mirror-share`` left-right mirrors
with negated labels, ``--shift-by-speed`` a shift correction at each frame's own speed; all off by
default). It validates on the validation town's clear lane-following frames and reports test MAE on
the test town's (``eval_segments``); the full steering evaluation (segment filter, rainy and derained
conditions) is ``derain experiment steering``. Same run folder, checkpoints, ``--resume`` and torchrun support as
``derain train`` (it is the same loop).

Defaults: 30 epochs, batch 64, Adam lr 1e-3 (betas 0.9/0.999), MSE loss on degrees (``--loss l1``: L1), frames in random
order (the RTRB sampler: PilotNet sees single frames, not pairs).
"""

from __future__ import annotations

import argparse
import math
from typing import Any

import torch

from derain.data.layout import LANE_FOLLOWING_SEGMENTS
from derain.settings import TrainSettings, resolve
from derain.sim.vehicle import heading_gain
from derain.train import (
    Task,
    absolute_paths,
    add_common_arguments,
    extra_train_towns,
    extra_val_towns,
    fit,
    make_loss,
    recorded_meta,
    refuse_other_trainer,
    relocated_recordings,
    saved_config,
)

# Where PilotNet's defaults differ from TrainSettings' (the paper's deraining ones).
STEERING_DEFAULTS: dict[str, Any] = {
    "model": "pilotnet",
    "arch": {},
    "scheme": "rtrb",
    "weather": "clear",
    "epochs": 30,
    "batch_size": 64,
    "lr": 1e-3,
    "beta1": 0.9,
    "beta2": 0.999,
    "cache": "cpu",
    "loss": "mse",
    # PilotNet is 0.05 GFLOPs a frame, so bf16 buys little, and a regression in degrees loses to its
    # 8-bit mantissa: a tiny run trained measurably slower under bf16 autocast than in fp32.
    "precision": "fp32",
    # validated and tested on the frames the steering test scores: at an intersection one late turn
    # costs tens of degrees, and such frames decided which epoch looked best
    "eval_segments": LANE_FOLLOWING_SEGMENTS,
}

# The generator's lane keeping is pure pursuit, road wheel = atan(2 L sin(alpha) / d), with wheelbase
# L = 2.9 m and look-ahead d = 0.9 v: a gain of 2 L / d per radian of heading error. The one constant
# shift correction is the gain at a look-ahead of 13 m (the ~14 m/s cruise); ``--shift-by-speed``
# scales it per frame to that frame's speed (1.6x at a 9 m/s street, 0.8x on an 18 m/s highway).
REFERENCE_SPEED_MS = 13.0 / 0.9
PURE_PURSUIT_GAIN = heading_gain(REFERENCE_SPEED_MS)


def shift_correction_from_meta(meta: dict[str, Any]) -> float:
    """Steering-wheel degrees per pixel of horizontal shift of the 256x256 frame.

    A shift of ``dx`` pixels is close to a change of heading of ``dx / f`` radians, ``f`` the focal
    length in pixels of the contract's square crop resized to 256; the controller answers a heading
    error with ``PURE_PURSUIT_GAIN`` road-wheel radians per radian, times the steering ratio.
    """
    camera = meta.get("camera", {})
    width, height = float(camera.get("width", 384)), float(camera.get("height", 288))
    hfov = math.radians(float(camera.get("hfov_deg", 90.0)))
    side = min(width, height)
    focal_256 = (256 / 2) / (math.tan(hfov / 2) * side / width)
    ratio = float(meta.get("steering_ratio", 14.0))
    return math.degrees(ratio * PURE_PURSUIT_GAIN / focal_256)


#: PilotNet's losses on degrees: ``mse`` (Bojarski et al.'s) or ``l1``, the absolute error the steering
#: test scores, which does not let the few tens-of-degrees intersection frames outweigh the
#: lane-following frames' few degrees
STEERING_LOSSES = ("mse", "l1")


def steering_loss(name: str | None):
    """PilotNet's training loss by name (None: ``mse``)."""
    if name in (None, "mse"):
        return make_loss("mse")
    if name == "l1":
        return lambda y, t: torch.nn.functional.l1_loss(y.float(), t.float())
    raise ValueError(f"unknown steering loss {name!r}; choose one of {', '.join(STEERING_LOSSES)}")


def steering_metrics(prediction: torch.Tensor, target: torch.Tensor) -> dict[str, torch.Tensor]:
    error = prediction.float().reshape(-1) - target.float().reshape(-1)
    return {"mse": error**2, "mae": error.abs()}


def _prepare_steering(
    batch: dict[str, torch.Tensor], device: torch.device
) -> tuple[torch.Tensor, torch.Tensor]:
    return batch["yuv"].to(device, non_blocking=True), batch["steering"].to(device, non_blocking=True)


def steering_task(settings: TrainSettings, device: torch.device) -> Task:
    from derain.data.datasets import SteeringFrames, open_recording
    from derain.train import is_main

    recording = open_recording(settings.data)
    towns = {s: recording.require_split(s) for s in ("train", "val", "test")}
    common = {"root": settings.data, "weather": settings.weather, "seed": settings.seed}
    more = extra_train_towns(settings)
    train = SteeringFrames(
        towns=towns["train"],
        max_frames_per_town=settings.max_frames_per_town,
        augment=True,
        max_shift=settings.max_shift,
        shift_correction_deg_per_px=settings.shift_correction,
        brightness=tuple(settings.brightness),
        contrast=tuple(settings.contrast),
        saturation=tuple(settings.saturation),
        mirror_share=settings.mirror_share,
        shift_speed_reference=REFERENCE_SPEED_MS if settings.shift_by_speed else None,
        segments=settings.segments,
        more=more,
        **common,
    )
    if settings.cache != "none":
        train.preload(progress=is_main() and settings.progress is not False, workers=settings.workers)
    if "output_scale" not in settings.arch:
        raise ValueError("PilotNet's arch needs its output_scale (steering_config sets it from the labels)")
    held_out = {"max_frames_per_town": settings.max_eval_frames_per_town, "segments": settings.eval_segments}
    val = SteeringFrames(towns=towns["val"], more=extra_val_towns(settings), **held_out, **common)
    if settings.cache != "none":
        # validated every epoch: decoding its PNGs again each time took twice the epoch's training
        val.preload(workers=settings.workers)
    test = SteeringFrames(towns=towns["test"], **held_out, **common)
    return Task(
        train=train,
        val=val,
        test=test,
        loss=steering_loss(settings.loss),
        metrics=steering_metrics,
        prepare=_prepare_steering,
        # --keep-best chooses the epoch by the metric the loss optimises
        val_loss_metric="mae" if settings.loss == "l1" else "mse",
        metric_names=("mae", "mse"),
        train_lengths=[len(train)],
    )


def label_spread(angles: list[float]) -> float:
    """The standard deviation of the training labels (at least 1 degree), for PilotNet's output scale."""
    return (
        max(1.0, round(float(torch.tensor(angles, dtype=torch.float64).std()), 2)) if len(angles) > 1 else 1.0
    )


def steering_config(args: dict[str, Any], saved: dict[str, Any] | None) -> TrainSettings:
    from derain.data.datasets import SteeringFrames, open_recording, recording_meta
    from derain.provenance import git_commit, utc_now

    args = dict(args)
    dropout = args.pop("dropout", None)  # travels in the architecture, not as a setting of its own
    if saved is not None:
        refuse_other_trainer(saved, args["out"], "train-steering")
        args, saved = relocated_recordings(args, saved)
    settings = resolve(args, STEERING_DEFAULTS, saved)
    if saved is not None:
        if dropout is not None and float(dropout) != float(settings.arch.get("dropout", 0.0)):
            raise ValueError(
                f"cannot change a resumed run's settings: --dropout {dropout} "
                f"(run has {settings.arch.get('dropout', 0.0)})"
            )
        return settings
    settings = absolute_paths(settings)
    if settings.cache == "device":
        settings = settings.replace(cache="cpu")  # augmentation runs on the CPU; frames stay there
    meta = recording_meta(settings.data)
    if settings.shift_correction is None:
        settings = settings.replace(shift_correction=shift_correction_from_meta(meta))
    # PilotNet's output scale: the spread of the training labels, read once from frames.csv
    towns = open_recording(settings.data).require_split("train")
    more = extra_train_towns(settings)
    labels = SteeringFrames(
        settings.data,
        towns,
        weather=settings.weather,
        max_frames_per_town=settings.max_frames_per_town,
        segments=settings.segments,
        more=more,
    ).angles
    arch = {**settings.arch, "output_scale": label_spread(labels)}
    if dropout is not None:
        arch["dropout"] = float(dropout)
    return recorded_meta(settings).replace(arch=arch, commit=git_commit(), started=utc_now())


def register(subparsers: argparse._SubParsersAction, name: str, help: str) -> None:
    parser = subparsers.add_parser(name, help=help, description=__doc__.splitlines()[0])
    add_common_arguments(parser)
    parser.add_argument("--weather", choices=["clear", "light_rain", "heavy_rain"], help="default clear")
    parser.add_argument("--max-shift", type=int, help="largest horizontal shift in pixels (default 8)")
    parser.add_argument(
        "--shift-correction",
        type=float,
        help="steering-wheel degrees per pixel of shift (default: from meta)",
    )
    parser.add_argument(
        "--contrast",
        type=float,
        nargs=2,
        metavar=("LOW", "HIGH"),
        help="scale each frame's contrast about its mean by a factor drawn in [LOW, HIGH] "
        "(default 1 1: off; e.g. 0.6 1.4 so that PilotNet does not read contrast as a turn)",
    )
    parser.add_argument(
        "--saturation",
        type=float,
        nargs=2,
        metavar=("LOW", "HIGH"),
        help="scale each frame's saturation about each pixel's grey by a factor in [LOW, HIGH] "
        "(default 1 1: off)",
    )
    parser.add_argument(
        "--mirror-share",
        type=float,
        help="share of training frames mirrored left-right with the label negated (default 0: off)",
    )
    parser.add_argument(
        "--shift-by-speed",
        action="store_const",
        const=True,
        help="scale the shift correction per frame to the controller's gain at that frame's speed "
        "(from frames.csv positions) instead of one constant",
    )
    parser.add_argument(
        "--loss",
        choices=STEERING_LOSSES,
        help="mse (default, Bojarski et al.) or l1 (the absolute error the steering test scores)",
    )
    parser.add_argument(
        "--segments",
        type=lambda text: [s for s in text.split(",") if s],
        help="train only on these segment kinds, comma-separated (default: all), e.g. straight,gradual_turn",
    )
    parser.add_argument("--cache", choices=["cpu", "none"], help="decode the train frames once (default cpu)")
    parser.add_argument(
        "--dropout", type=float, help="dropout before PilotNet's dense layers (default 0: none)"
    )
    parser.add_argument(
        "--extra-data",
        nargs="+",
        help="more recordings whose train towns join training (more roads; validation and test stay "
        "on --data's towns unless --validate-extra)",
    )
    parser.add_argument(
        "--validate-extra",
        dest="extra_validation",
        action="store_const",
        const=True,
        help="the --extra-data recordings' val towns join validation (a steadier choice of epoch with "
        "--keep-best); testing stays on --data's test towns",
    )
    parser.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    from derain.train import _cli_values

    values = _cli_values(args)
    settings = steering_config(values, saved_config(args))
    fit(settings, steering_task, resume=args.resume)
    return 0
