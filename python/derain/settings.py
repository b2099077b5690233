"""Every setting of a training run, with its default, in one place: :class:`TrainSettings`.

``derain train`` and ``derain train-steering`` resolve their command line into one frozen
``TrainSettings`` (the paper's defaults, or PilotNet's, then the options given, or a resumed run's
saved settings); the training loop reads nothing else, ``config.json`` is its ``to_dict()``, and the
ONNX provenance is made from that file. Fields under "resolved" are not options: the loop fills them
in when a run starts (the precision the hardware allowed, the CPU, the model's size, the data's
metadata), so a run folder records what actually ran.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

PRECISIONS = ("auto", "bf16", "fp32")
LR_SCHEDULES = ("constant", "cosine")
#: settings a run may change when it is resumed: where and how fast it runs, not what it learns
MACHINE_SETTINGS = frozenset(
    {"device", "workers", "threads", "progress", "cache", "precision", "channels_last", "time_budget_min"}
)
#: keys older run folders wrote that no setting carries any more (read and dropped)
LEGACY_KEYS = frozenset({"amp", "width"})
#: keys every run's config.json has held: without them a resume would train on defaults, not the run's
RUN_CONFIG_KEYS = ("model", "data", "epochs")


@dataclass(frozen=True)
class TrainSettings:
    """One training run's settings. Defaults are the paper's (section 4) for the deraining network;
    ``derain train-steering`` starts from :data:`derain.train_steering.STEERING_DEFAULTS` instead."""

    # -- what to train, on what, where the run folder is
    out: str = ""
    data: str | None = None
    model: str = "derain_net"  # derain_net | prenet | pilotnet
    #: the architecture's arguments: derain_net {"width", "residual"}, PilotNet {"output_scale"}
    arch: Mapping[str, Any] = field(default_factory=dict)
    extra_data: tuple[str, ...] = ()  # more recordings whose train towns join training
    #: the --extra-data recordings' val towns join validation too (PilotNet: one town's 200 frames
    #: are too few to choose an epoch by; their test towns never join)
    extra_validation: bool = False
    init_from: str | None = None  # start from a run folder's final weights or an exported .onnx (fine-tuning)

    # -- the optimisation (the paper: 100 epochs, batch 10, Adam 2e-4, betas 0.5/0.999, MSE)
    epochs: int = 100
    #: > 0: fit this invocation's epochs into this many minutes (derain.train.epochs_within_budget):
    #: after each epoch the run's epochs become what the rest of the budget holds at that epoch's
    #: pace, at most the epochs asked for, so a cosine schedule still ends; None = the epochs alone
    time_budget_min: float | None = None
    batch_size: int = 10
    lr: float = 2e-4
    beta1: float = 0.5
    beta2: float = 0.999
    lr_schedule: str = "constant"  # the paper's; cosine decays to LR_FLOOR x lr over the run
    loss: str | None = None  # mse (derain_net) | ssim (PReNet's own) | ssim_l1 | mse_ssim; resolved per model
    #: > 0: the MSE counts the rows PilotNet reads (the steering contract's road crop) this many
    #: times the rest of the frame, normalised so the loss keeps MSE's scale; None = every row alike
    road_weight: float | None = None
    #: > 0: add this many times the frozen steering model's disagreement between the derained and
    #: the clear frame (derain.steering_loss) to the pixel loss; None = the pixel loss alone
    steering_weight: float | None = None
    #: the exported PilotNet that --steering-weight reads with (None: models/pilotnet.onnx)
    steering_model: str | None = None
    #: a frozen deraining model whose output joins the target on the --data recording's rainy frames
    #: (derain.anchor: keep what the parent does on the simulator while learning the other data)
    anchor_model: str | None = None
    #: the teacher's share of those targets, (0, 1]: (1 - B) clear + B teacher(rainy); None = 1
    anchor_share: float | None = None
    #: > 0: add this many times the frozen steering model's disagreement between the output and the
    #: teacher's output on those frames alone (--steering-model reads); None = the pixel loss alone
    anchor_steering_weight: float | None = None
    seed: int = 0
    scheme: str = "strb"  # batching scheme: stsb | strb | rtrb
    bn_batches: int = 20  # training batches that re-estimate BatchNorm statistics after each epoch
    weight_decay: float = 0.0  # > 0: AdamW's decoupled weight decay (0 = the paper's plain Adam)
    #: decay of an exponential moving average of the weights, which is then what is validated,
    #: kept and exported (e.g. 0.998); None = the optimiser's own weights (the paper's)
    ema: float | None = None
    #: keep the weights of the epoch with the lowest validation loss (``best.pt``) and test and export
    #: those; False keeps the last epoch's (the paper's)
    keep_best: bool = False

    # -- the deraining data
    rain: str = "heavy_rain"  # heavy_rain | light_rain | both (each frame twice)
    patch_size: int | None = None  # random square patches (PReNet: 100); None = whole frames
    max_frames_per_town: int | None = None
    max_eval_frames_per_town: int | None = None
    identity_share: float = 0.0  # share of clear -> clear pairs in every epoch ("do no harm")
    augment: bool = False  # photometric augmentation, the same on input and target
    augment_share: float = 1.0  # share of training images the augmentation touches
    residual: bool = False  # derain_net's product variant: output = input + correction
    frames: int = 1  # K > 1: the temporal variant, input = the current frame and the K-1 before it
    #: how the temporal variant uses its window: stack (input channels only) | gates (also per-pixel
    #: gates over the earlier frames and their median; needs --residual); None = stack
    fusion: str | None = None
    #: r > 0: the residual correction passes a guided filter of radius r guided by the rainy input
    #: (derain.models.guided); None = off
    guided_radius: int | None = None
    guided_eps: float | None = None  # the guided filter's flat-window variance (None: DerainNetConfig's)
    #: the resolution the guided filter fits at (1 = full, 2 = half: the fast guided filter); None = 1
    guided_scale: int | None = None

    # -- the steering data (PilotNet)
    weather: str = "clear"
    max_shift: int = 8  # largest horizontal shift in pixels of the augmentation
    shift_correction: float | None = None  # steering degrees per pixel of shift; from meta.json
    brightness: tuple[float, float] = (0.6, 1.4)
    contrast: tuple[float, float] = (1.0, 1.0)  # factor about the frame's mean; (1, 1) = off
    saturation: tuple[float, float] = (1.0, 1.0)  # factor about each pixel's grey; (1, 1) = off
    #: share of training frames mirrored left-right with the label negated (0 = off)
    mirror_share: float = 0.0
    #: scale the shift correction per frame to the recording controller's gain at that frame's speed
    shift_by_speed: bool = False
    segments: tuple[str, ...] | None = None  # only these segment kinds; None = all
    #: validate and test only on these segment kinds (PilotNet: the lane-following frames the
    #: steering test scores); None = every frame
    eval_segments: tuple[str, ...] | None = None

    # -- the machine (may change on --resume)
    device: str | None = None  # cpu | cuda | cuda:N; None = cuda when present
    #: data-loader processes of every loader (epochs, evaluation, the frame cache); None = each
    #: resolved from the CPU count (the epochs' beside the training step, the cache's on every
    #: core up to 8)
    workers: int | None = None
    threads: int | None = None  # torch CPU threads; None = torch's default
    cache: str = "auto"  # decode the train frames once: auto (= cpu) | none | cpu | device
    precision: str = "auto"  # auto | bf16 | fp32
    channels_last: bool = True  # oneDNN's native layout on the CPU
    progress: bool = True
    count_flops: bool = True  # count the model's FLOPs for config.json (tests skip it)

    # -- resolved when the run starts (recorded in config.json, never given)
    precision_used: str | None = None
    cpu: Mapping[str, Any] | None = None
    #: where the steps ran: "cpu", or the GPU's name ("cuda:0 NVIDIA H100 ..."): ``cpu`` describes
    #: only the host, which on a GPU machine is not what trained
    device_used: str | None = None
    torch_threads: int | None = None
    loader_workers: int | None = None  # the epoch and evaluation loaders' processes (--workers, or resolved)
    world_size: int | None = None
    parameters: int | None = None
    flops_per_frame: int | None = None
    data_meta: Mapping[str, Any] | None = None
    #: the --extra-data recordings' meta.json, in order: a resume may name them where they are now
    extra_data_meta: tuple[Mapping[str, Any], ...] | None = None
    init_budget: Mapping[str, Any] | None = None  # what the --init-from weights had cost
    epochs_requested: int | None = None  # the epochs asked for, where --time-budget changed ``epochs``
    commit: str | None = None
    started: str | None = None

    def replace(self, **changes: Any) -> TrainSettings:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """What ``config.json`` holds (JSON types: tuples become lists)."""
        return {f.name: _plain(getattr(self, f.name)) for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(
        cls, values: Mapping[str, Any], source: str | None = None, required: tuple[str, ...] = ()
    ) -> TrainSettings:
        """Settings from ``config.json`` or the command line; refuses keys no setting has, values of
        the wrong type and missing ``required`` keys, naming ``source`` (the file) and the key: a
        hand-edited config fails here, not as a TypeError deep in the training loop."""
        where = f"{source}: " if source else ""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - names - LEGACY_KEYS)
        if unknown:
            raise ValueError(f"{where}unknown training settings: {', '.join(unknown)}")
        missing = [key for key in required if values.get(key) is None]
        if missing:
            raise ValueError(
                f"{where}no {', '.join(repr(k) for k in missing)}: not a training run's settings"
            )
        given = {k: v for k, v in values.items() if k in names}
        hints = _field_types()
        for name, value in given.items():
            if not _fits(hints[name], value):
                raise ValueError(f"{where}{name!r} must be {_words(hints[name])}, got {value!r}")
        if values.get("amp") is False and "precision" not in values:  # runs made before --precision
            given["precision"] = "fp32"
        for name in (
            "extra_data",
            "extra_data_meta",
            "segments",
            "eval_segments",
            "brightness",
            "contrast",
            "saturation",
        ):
            if isinstance(given.get(name), list):
                given[name] = tuple(given[name])
        return cls(**given)

    def check(self) -> None:
        """Refuse settings no run can use, naming the option."""
        minimum = {"epochs": 1, "batch_size": 2, "max_frames_per_town": 1, "max_eval_frames_per_town": 1}
        minimum |= {
            "frames": 1,
            "patch_size": 11,
            "workers": 0,
            "threads": 1,
            "seed": 0,
            "max_shift": 0,
            "bn_batches": 0,
        }
        for key, low in minimum.items():
            value = getattr(self, key)
            if value is not None and value < low:
                raise ValueError(f"--{_option(key)} must be at least {low}, got {value}")
        if self.patch_size is not None and self.patch_size > 256:
            raise ValueError(
                f"--patch-size must be at most 256 (the contract's frame), got {self.patch_size}"
            )
        if self.frames > 16:
            raise ValueError(f"--frames must be at most 16, got {self.frames}")
        if self.fusion is not None:
            if self.fusion not in ("stack", "gates"):
                raise ValueError(f"--fusion must be stack or gates, got {self.fusion!r}")
            if self.frames < 2:
                raise ValueError("--fusion applies to the temporal variant only (--frames 2 or more)")
            if self.fusion == "gates" and not self.residual:
                raise ValueError("--fusion gates needs --residual: the gates blend into the current frame")
        if self.guided_radius is not None:
            if not 0 <= self.guided_radius <= 16:
                raise ValueError(f"--guided-radius must be in 0..16, got {self.guided_radius}")
            if self.guided_radius and not self.residual:
                raise ValueError("--guided-radius needs --residual: the guided filter acts on the correction")
        if self.guided_eps is not None and not self.guided_eps > 0:
            raise ValueError(f"--guided-eps must be positive, got {self.guided_eps}")
        if self.guided_eps is not None and not self.guided_radius:
            raise ValueError("--guided-eps applies with --guided-radius only")
        if self.guided_scale is not None:
            if self.guided_scale not in (1, 2):
                raise ValueError(f"--guided-scale must be 1 or 2, got {self.guided_scale}")
            if not self.guided_radius:
                raise ValueError("--guided-scale applies with --guided-radius only")
        for name in ("contrast", "saturation"):
            low, high = getattr(self, name)
            if not 0 < low <= high:
                raise ValueError(f"--{name} must be a range 0 < LOW <= HIGH, got {low} {high}")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ValueError(f"--lr must be a positive number, got {self.lr}")
        if self.shift_correction is not None and not math.isfinite(self.shift_correction):
            # a NaN label correction would surface only as a diverged loss, blamed on --lr
            raise ValueError(f"--shift-correction must be a finite number, got {self.shift_correction}")
        if self.time_budget_min is not None and not self.time_budget_min > 0:
            raise ValueError(f"--time-budget must be positive (minutes), got {self.time_budget_min}")
        if self.road_weight is not None:
            if not 0 < self.road_weight <= 100:
                raise ValueError(f"--road-weight must be in (0, 100], got {self.road_weight}")
            if self.model != "derain_net" or self.loss not in (None, "mse"):
                raise ValueError("--road-weight weighs derain_net's MSE loss only (--loss mse)")
            if self.patch_size is not None:
                raise ValueError("--road-weight needs whole frames: the road crop's rows, not --patch-size")
        if self.steering_weight is not None:
            if not 0 < self.steering_weight <= 100:
                raise ValueError(f"--steering-weight must be in (0, 100], got {self.steering_weight}")
            if self.model != "derain_net":
                raise ValueError("--steering-weight trains derain_net only")
            if self.patch_size is not None:
                raise ValueError(
                    "--steering-weight needs whole frames: the road crop's rows, not --patch-size"
                )
        elif self.steering_model is not None and self.anchor_steering_weight is None:
            raise ValueError(
                "--steering-model applies with --steering-weight or --anchor-steering-weight only"
            )
        if self.anchor_model is not None:
            if self.model != "derain_net":
                raise ValueError("--anchor-model trains derain_net only")
            if self.patch_size not in (None, 256):
                raise ValueError("--anchor-model needs whole frames, the teacher's input, not --patch-size")
            if self.anchor_share is not None and not 0.0 < self.anchor_share <= 1.0:
                raise ValueError(f"--anchor-share must be in (0, 1], got {self.anchor_share}")
            weight = self.anchor_steering_weight
            if weight is not None and not 0 < weight <= 100:
                raise ValueError(f"--anchor-steering-weight must be in (0, 100], got {weight}")
        elif self.anchor_share is not None or self.anchor_steering_weight is not None:
            raise ValueError("--anchor-share and --anchor-steering-weight apply with --anchor-model only")
        if not 0.0 <= self.weight_decay < 1.0:
            raise ValueError(f"--weight-decay must be in [0, 1), got {self.weight_decay}")
        if not 0.0 <= self.identity_share < 1.0:
            raise ValueError(f"--identity-share must be in [0, 1), got {self.identity_share}")
        if self.ema is not None and not 0.0 < self.ema < 1.0:
            raise ValueError(f"--ema must be in (0, 1), got {self.ema}")
        if not 0.0 <= self.mirror_share <= 1.0:
            raise ValueError(f"--mirror-share must be in [0, 1], got {self.mirror_share}")
        if not 0.0 <= self.augment_share <= 1.0:
            raise ValueError(f"--augment-share must be in [0, 1], got {self.augment_share}")
        if self.extra_validation and not self.extra_data:
            raise ValueError("--validate-extra needs --extra-data: it validates on their val towns too")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"--lr-schedule must be constant or cosine, got {self.lr_schedule!r}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"--precision must be one of {list(PRECISIONS)}, got {self.precision!r}")


def resolve(
    args: Mapping[str, Any], defaults: Mapping[str, Any], saved: Mapping[str, Any] | None
) -> TrainSettings:
    """The settings of a run: CLI values (None = not given) over ``defaults``, or over the saved
    settings of a resumed run, where only ``epochs`` (to extend it) and the machine settings may
    change; a conflicting value is refused rather than silently ignored."""
    args = _precision_of_no_amp(args)
    if saved is not None:
        conflicts = [
            f"--{_option(k)} {v} (run has {saved.get(k)})"
            for k, v in args.items()
            if v is not None
            and k not in MACHINE_SETTINGS | {"epochs", "out"}
            and k in saved
            and _plain(saved.get(k)) != _plain(v)
        ]
        if conflicts:
            raise ValueError(f"cannot change a resumed run's settings: {', '.join(conflicts)}")
        merged = dict(saved)
        # The run continues where it is now: a copied or moved run folder trains in place, not in
        # the folder its config was first written to.
        merged.update(
            {k: v for k, v in args.items() if k in MACHINE_SETTINGS | {"epochs", "out"} and v is not None}
        )
        if args.get("epochs") is not None:
            merged["epochs_requested"] = None  # a new ask replaces what a time budget had shortened
        elif args.get("time_budget_min") is not None and saved.get("epochs_requested") is not None:
            # a new budget counts from this invocation (README): it fits the epochs first asked for,
            # not the ones the last budget left, or the resume would have nothing to train
            merged["epochs"] = saved["epochs_requested"]
            merged["epochs_requested"] = None
    else:
        merged = dict(defaults)
        merged.update({k: v for k, v in args.items() if v is not None})
    settings = TrainSettings.from_dict(merged)
    settings.check()
    return settings


def _precision_of_no_amp(args: Mapping[str, Any]) -> Mapping[str, Any]:
    """``--no-amp`` (``amp`` False) is ``--precision fp32``: translated here, so that a resumed run,
    which takes only the machine settings from the command line, honours it too."""
    if args.get("amp") is not False:
        return args
    if args.get("precision") not in (None, "fp32"):
        raise ValueError(f"--no-amp is --precision fp32; it cannot go with --precision {args['precision']}")
    return {**{k: v for k, v in args.items() if k != "amp"}, "precision": "fp32"}


@functools.cache
def _field_types() -> dict[str, Any]:
    return typing.get_type_hints(TrainSettings)


def _fits(hint: Any, value: Any) -> bool:
    """Whether ``value`` (as JSON gives it) fits the type ``hint``: a list fits a tuple, an integer a
    float, but true is no integer."""
    origin, parts = typing.get_origin(hint), typing.get_args(hint)
    if hint is Any:
        return True
    if origin in (types.UnionType, typing.Union):
        return any(_fits(part, value) for part in parts)
    if hint is type(None):
        return value is None
    if hint is bool:
        return isinstance(value, bool)
    if hint in (int, float):
        return isinstance(value, int | float if hint is float else int) and not isinstance(value, bool)
    if hint is str:
        return isinstance(value, str)
    if origin is Mapping:
        return isinstance(value, Mapping)
    if origin is tuple:
        if not isinstance(value, list | tuple):
            return False
        if parts[-1] is Ellipsis:
            return all(_fits(parts[0], item) for item in value)
        return len(value) == len(parts) and all(_fits(p, v) for p, v in zip(parts, value, strict=True))
    raise TypeError(f"no check for settings of type {hint}")  # a new field's type: teach _fits


def _words(hint: Any) -> str:
    """The type ``hint`` in words, for an error message."""
    origin, parts = typing.get_origin(hint), typing.get_args(hint)
    if origin in (types.UnionType, typing.Union):
        return " or ".join(_words(part) for part in parts)
    if origin is tuple:
        item = {str: "strings", float: "numbers", int: "integers"}.get(parts[0], "objects")
        return f"a list of {item}" if parts[-1] is Ellipsis else f"a list of {len(parts)} {item}"
    names = {type(None): "null", bool: "true or false", int: "an integer", float: "a number", str: "a string"}
    return names.get(hint, "an object")


def _option(key: str) -> str:
    return key.replace("_", "-")


def _plain(value: Any) -> Any:
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    if isinstance(value, Mapping):
        return {k: _plain(v) for k, v in value.items()}
    return value
