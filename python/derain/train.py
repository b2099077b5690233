"""`derain train`: train a deraining network (derain_net or PReNet) on a recording.

Defaults are the paper's (section 4): 100 epochs, batch 10, MSE loss, Adam with lr 2e-4 and betas
(0.5, 0.999), the STRB batching scheme. A run folder gets the resolved config, one metrics row per
epoch (JSONL and CSV), an atomic checkpoint every epoch (``--resume`` continues from it), and at the
end test MSE, PSNR and SSIM in ``summary.json``. Under ``torchrun`` it trains with DDP (gloo on CPU,
nccl on GPU); each rank takes a disjoint share of every epoch's batches. ``--precision auto`` trains
under bfloat16 autocast where the hardware has it (a CPU with AVX512-BF16 or AMX, checked at run time;
CUDA with bf16, else float16 with loss scaling) and in float32 elsewhere; the run's config records
what was used and the CPU's capability. Weights, evaluation on the CPU and exports stay float32. 4-D
inputs and the model are ``channels_last`` on the CPU (oneDNN's native layout). On the CPU a run is
deterministic for a given seed and thread count, and ``--resume`` continues it exactly. After each epoch BatchNorm's
statistics are re-estimated on training batches (``--bn-batches``), so that validation and test
scores of short runs measure the weights, not lagging running averages.

The loop in ``fit`` is shared with ``derain train-steering`` through a small ``Task`` that says which
dataset keys are input and target, the loss, and the evaluation metrics.
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import math
import os
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import DataLoader, Dataset

from derain import checkpoint as run_files
from derain.data.samplers import SCHEMES, SchemeBatchSampler
from derain.files import check_out_folder
from derain.models.derain_net import DerainNetConfig
from derain.models.from_onnx import calibrate_folded_batch_norms, load_onnx_weights, onnx_provenance
from derain.provenance import git_commit, utc_now
from derain.settings import PRECISIONS, RUN_CONFIG_KEYS, TrainSettings, resolve

# The paper's defaults are TrainSettings' own (derain.settings); the one option that is not a setting:
PAPER_WIDTH = 64  # derain_net's base width (DCGAN's); --width folds into the run's arch
LR_FLOOR = 0.05
PRENET_LOSS, PRENET_PATCH = "ssim", 100


# ----------------------------------------------------------------------------------------------------
# The task: what is input, what is target, how to score


@dataclass
class Task:
    """What ``fit`` trains: datasets, the keys of input and target, the loss and evaluation metrics.

    ``metrics(prediction, target)`` returns per-item tensors, summed over a split and averaged.
    ``prepare(batch, device)`` turns a collated batch into float ``(input, target)`` on the device.
    """

    train: Dataset
    val: Dataset
    test: Dataset
    loss: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
    metrics: Callable[[torch.Tensor, torch.Tensor], dict[str, torch.Tensor]]
    prepare: Callable[[dict[str, torch.Tensor], torch.device], tuple[torch.Tensor, torch.Tensor]]
    val_loss_metric: str = "mse"
    metric_names: tuple[str, ...] = ("mse", "psnr", "ssim")
    train_lengths: Sequence[int] = field(default_factory=list)
    #: how many of the train sequences (the last ones) are clear -> clear pairs
    identity_sequences: int = 0
    #: training-only transform of a prepared (input, target) batch, given a seeded generator
    augment: (
        Callable[[torch.Tensor, torch.Tensor, torch.Generator], tuple[torch.Tensor, torch.Tensor]] | None
    ) = None
    #: training-only loss that needs the batch itself, ``(batch, input, output, target)``, in place
    #: of ``loss`` (``--anchor-model``: the teacher's share of the target, :class:`derain.anchor.AnchoredLoss`)
    batch_loss: Callable[[dict[str, Any], torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor] | None = (
        None
    )


def image_metrics(prediction: torch.Tensor, target: torch.Tensor) -> dict[str, torch.Tensor]:
    """Per-frame MSE, PSNR and SSIM of the contract's output: clamped to [0, 1] as the service does."""
    from derain.metrics import mse, psnr, ssim

    y = prediction.float().clamp(0.0, 1.0)
    t = target.float()
    return {"mse": mse(y, t), "psnr": psnr(y, t), "ssim": ssim(y, t)}


#: the ``ssim_l1`` loss's weight on 1 - SSIM (Zhao et al. 2017, "Loss functions for image restoration
#: with neural networks": 0.84 SSIM + 0.16 L1 gave sharper, higher-PSNR restorations than L2 alone)
SSIM_L1_WEIGHT = 0.84
#: the ``mse_ssim`` loss's weight on 1 - SSIM. Measured on product-w16s's outputs (sim heavy and light
#: rain, 256x256): the gradient of 1 - SSIM is 60-85x that of MSE, so ``ssim_l1`` is almost pure
#: structure and loses the smooth regions' brightness (the sky), which MSE holds. At 0.02 the two
#: gradients are about equal, so neither term drowns the other.
MSE_SSIM_WEIGHT = 0.02
LOSSES = ("mse", "ssim", "ssim_l1", "mse_ssim")


def make_loss(
    name: str, road_weight: float | None = None
) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
    """The training loss by name: ``mse`` (the paper's), ``ssim`` (PReNet's own, 1 - SSIM) or
    ``ssim_l1``, which weighs structure (1 - SSIM, blind to the 5-pixel border its window cannot
    centre on) and per-pixel error (L1, which covers that border) as Zhao et al. did, or
    ``mse_ssim``: MSE plus a structure term weighted so that both pull about equally.
    ``road_weight`` (``mse`` only): :func:`road_weighted_mse`."""
    if road_weight is not None:
        if name != "mse":
            raise ValueError(f"a road weight applies to the mse loss only, not {name!r}")
        return road_weighted_mse(road_weight)
    if name == "mse":
        return lambda y, t: nn.functional.mse_loss(y.float(), t.float())
    if name == "ssim":
        from derain.metrics import ssim

        return lambda y, t: 1.0 - ssim(y.float(), t.float()).mean()
    if name == "ssim_l1":
        from derain.metrics import ssim

        def ssim_l1(y: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            y, t = y.float(), t.float()
            structure = 1.0 - ssim(y, t).mean()
            return SSIM_L1_WEIGHT * structure + (1.0 - SSIM_L1_WEIGHT) * nn.functional.l1_loss(y, t)

        return ssim_l1
    if name == "mse_ssim":
        from derain.metrics import ssim

        def mse_ssim(y: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            y, t = y.float(), t.float()
            structure = 1.0 - ssim(y, t).mean()
            return nn.functional.mse_loss(y, t) + MSE_SSIM_WEIGHT * structure

        return mse_ssim
    raise ValueError(f"unknown loss {name!r}; choose one of {', '.join(LOSSES)}")


#: the steering model ``--steering-weight`` reads with when ``--steering-model`` is not given
DEFAULT_STEERING_MODEL = "models/pilotnet.onnx"


def training_loss(
    settings: TrainSettings, device: torch.device | str = "cpu", steering=None
) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
    """The deraining run's training loss: the pixel loss (:func:`make_loss`) and, with
    ``--steering-weight``, the frozen steering model's disagreement (:mod:`derain.steering_loss`),
    placed once on ``device``, where the batches are. ``steering`` is that frozen model when the
    caller has it already (``--anchor-steering-weight`` reads the same one), else it is loaded."""
    pixel = make_loss(settings.loss, settings.road_weight)
    if settings.steering_weight is None:
        return pixel
    from derain.steering_loss import with_steering_loss

    if steering is None:
        steering = frozen_steering_loss(settings, device)
    return with_steering_loss(pixel, steering, settings.steering_weight)


def frozen_steering_loss(settings: TrainSettings, device: torch.device | str):
    """The frozen steering model (``--steering-model``, default :data:`DEFAULT_STEERING_MODEL`) as
    a :class:`derain.steering_loss.SteeringFeatureLoss` on ``device``: what ``--steering-weight``
    and ``--anchor-steering-weight`` weigh."""
    from derain.steering_loss import SteeringFeatureLoss, load_pilotnet

    model = load_pilotnet(settings.steering_model or DEFAULT_STEERING_MODEL)
    return SteeringFeatureLoss(model).to(device)


def road_weighted_mse(road_weight: float) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
    """MSE over (N, C, 256, 256) frames in which the rows PilotNet reads (the steering contract's
    road crop, rows 100-227 by default) count ``road_weight`` times the others. The row weights
    are divided by their mean, so weight 1 is exactly the MSE and the loss keeps its scale (and the
    learning rate its meaning). Why: on the simulator the steering judge sees only those rows, and
    candidates closer to the clear frame overall have been further from it there."""
    from derain import contract

    top, bottom = contract.road_rows()
    size = contract.default_contract("derain")["frame"]["size"]
    rows = torch.ones(size)
    rows[top:bottom] = float(road_weight)
    rows = rows / rows.mean()

    def loss(y: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        if y.shape[-2] != size:
            raise ValueError(f"the road-weighted loss needs {size}-row frames, got {tuple(y.shape)}")
        error = (y.float() - t.float()) ** 2
        return (error * rows.to(error.device)[:, None]).mean()

    return loss


def _prepare_images(
    batch: dict[str, torch.Tensor], device: torch.device
) -> tuple[torch.Tensor, torch.Tensor]:
    from derain.data.datasets import to_unit_float

    rainy = to_unit_float(batch["rainy"].to(device, non_blocking=True))
    clear = to_unit_float(batch["clear"].to(device, non_blocking=True))
    return rainy, clear


def extra_train_towns(settings: TrainSettings) -> list[tuple[str, list[str]]]:
    """--extra-data: more recordings (e.g. rainified real footage) whose train towns join training."""
    from derain.data.datasets import open_recording
    from derain.data.layout import RecordingError

    more = []
    for root in settings.extra_data:
        try:
            towns = open_recording(root).require_split("train")
        except RecordingError as exc:
            raise ValueError(f"--extra-data {root}: {exc}") from exc
        more.append((root, towns))
    return more


def extra_val_towns(settings: TrainSettings) -> list[tuple[str, list[str]]]:
    """--validate-extra: the val towns of the --extra-data recordings that have them (a recording of
    train towns only adds none); refused when none has any, since validation would not change."""
    from derain.data.datasets import open_recording

    if not settings.extra_validation:
        return []
    more = [
        (root, towns) for root in settings.extra_data if (towns := open_recording(root).split_towns("val"))
    ]
    if not more:
        raise ValueError(
            "--validate-extra: none of the --extra-data recordings has val towns "
            f"({', '.join(settings.extra_data)})"
        )
    return more


def derain_task(settings: TrainSettings, device: torch.device) -> Task:
    from derain.data.datasets import CachedPairs, PairedFrames, open_recording

    recording = open_recording(settings.data)
    splits = {s: recording.require_split(s) for s in ("train", "val", "test")}

    more = extra_train_towns(settings)

    def pairs(split: str, limit: int | None, patch: int | None, identity: bool = False) -> PairedFrames:
        extra = more if split == "train" else ()
        return PairedFrames(
            settings.data,
            splits[split],
            settings.rain,
            limit,
            patch,
            settings.seed,
            identity=identity,
            more=extra,
            frames=settings.frames,
        )

    identity = float(settings.identity_share or 0.0) > 0
    train = pairs("train", settings.max_frames_per_town, settings.patch_size, identity)
    val = pairs("val", settings.max_eval_frames_per_town, None)
    test = pairs("test", settings.max_eval_frames_per_town, None)
    if settings.cache != "none":
        cache_device = device if settings.cache == "device" else torch.device("cpu")
        progress = is_main() and settings.progress is not False
        train = CachedPairs(train, cache_device, progress=progress, workers=settings.workers)
        val = CachedPairs(val, "cpu", progress=progress, workers=settings.workers)  # evaluated every epoch
    augment = None
    if settings.augment:
        from derain.data.augment import PhotometricAugment, augment_pair

        camera = PhotometricAugment(probability=float(settings.augment_share))

        def augment(x: torch.Tensor, target: torch.Tensor, generator: torch.Generator):
            a, b = augment_pair(x.cpu(), target.cpu(), camera, generator)
            return a.to(x.device), b.to(x.device)

    # One frozen PilotNet for both steering terms: loaded once, one copy on the device.
    steering = None
    if settings.steering_weight is not None or settings.anchor_steering_weight is not None:
        steering = frozen_steering_loss(settings, device)
    loss = training_loss(settings, device, steering)
    batch_loss = None
    if settings.anchor_model is not None:
        batch_loss = anchored_loss(settings, train, loss, device, steering)

    return Task(
        train=train,
        val=val,
        test=test,
        loss=loss,
        metrics=image_metrics,
        prepare=_prepare_images,
        train_lengths=train.lengths,
        identity_sequences=train.identity_sequences,
        augment=augment,
        batch_loss=batch_loss,
    )


def anchored_loss(settings: TrainSettings, train: Dataset, pixel_loss, device: torch.device, steering=None):
    """``--anchor-model``'s loss (:class:`derain.anchor.AnchoredLoss`) over the training items;
    ``steering`` is the frozen PilotNet ``--anchor-steering-weight`` weighs (loaded if not given)."""
    from derain.anchor import AnchoredLoss, anchored_items, load_teacher

    teacher = load_teacher(settings.anchor_model, settings.arch).to(device)
    if settings.channels_last:
        teacher = teacher.to(memory_format=torch.channels_last)
    if settings.anchor_steering_weight is None:
        steering = None
    elif steering is None:
        steering = frozen_steering_loss(settings, device)
    share = 1.0 if settings.anchor_share is None else settings.anchor_share
    weight = settings.anchor_steering_weight or 0.0
    return AnchoredLoss(teacher, anchored_items(train), share, pixel_loss, steering, weight)


# ----------------------------------------------------------------------------------------------------
# Distributed and device set-up


def is_main() -> bool:
    return not (dist.is_available() and dist.is_initialized()) or dist.get_rank() == 0


def world() -> tuple[int, int]:
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def select_device(name: str | None) -> torch.device:
    if name in (None, "auto"):
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise RuntimeError(f"--device {name}: CUDA is not available on this machine")
    device = torch.device(name)
    if device.type == "cuda" and "LOCAL_RANK" in os.environ:
        device = torch.device("cuda", int(os.environ["LOCAL_RANK"]))
    return device


def init_distributed(device: torch.device) -> bool:
    """Join the process group that ``torchrun`` describes in the environment, if any."""
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1 or dist.is_initialized():
        return dist.is_initialized()
    if device.type == "cuda":
        torch.cuda.set_device(device)
    dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    return True


def _all_sum(values: list[float], device: torch.device) -> list[float]:
    if not (dist.is_available() and dist.is_initialized()):
        return values
    t = torch.tensor(values, dtype=torch.float64, device=device)
    dist.all_reduce(t)
    return t.tolist()


def cpu_capability() -> dict[str, Any]:
    """What this CPU offers torch: its model name, the vector ISA its kernels use, bf16 and AMX.

    ``bf16`` means native bfloat16 arithmetic (AVX512-BF16 or AMX). oneDNN also reports bf16
    support on plain AVX-512 (``bf16_emulated``), where it converts in software: measured on a
    2-core Intel Xeon with AVX-512 and no AVX512-BF16, derain_net width 16 trained at 17.4 frames/s
    in bf16 + channels_last against 32.1 in fp32 (``scripts/bench_training.py``), so emulation is
    never chosen."""
    from derain.experiments.speed import cpu_name

    info: dict[str, Any] = {"name": cpu_name(), "isa": torch.backends.cpu.get_cpu_capability()}
    try:
        info["bf16_emulated"] = bool(
            torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported()
        )
    except (AttributeError, RuntimeError):
        info["bf16_emulated"] = False
    probe = getattr(torch.cpu, "_is_avx512_bf16_supported", None)
    amx = getattr(torch.cpu, "_is_amx_tile_supported", None) or getattr(
        torch._C._cpu, "_is_amx_tile_supported", None
    )
    info["amx"] = bool(amx()) if amx is not None else False
    native = bool(probe()) if probe is not None else False
    info["bf16"] = info["bf16_emulated"] and (native or info["amx"])
    return info


def resolve_precision(requested: str, device: torch.device) -> str:
    """The precision a run trains in: ``bf16``, ``fp16`` (CUDA without bf16) or ``fp32``.

    ``auto`` takes bf16 where the hardware has it and falls back to fp32 (CPU) or fp16 (CUDA);
    an explicit ``bf16`` on a CPU without it is refused rather than run slowly in emulation."""
    if requested not in PRECISIONS:
        raise ValueError(f"unknown precision {requested!r}; choose one of {list(PRECISIONS)}")
    if requested == "fp32":
        return "fp32"
    if device.type == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else ("fp16" if requested == "auto" else "fp32")
    has_bf16 = cpu_capability()["bf16"]
    if requested == "bf16" and not has_bf16:
        raise ValueError(
            "--precision bf16: this CPU has no bfloat16 support (AVX512-BF16 or AMX); use auto or fp32"
        )
    return "bf16" if has_bf16 else "fp32"


def autocast(device: torch.device, precision: str):
    """Mixed precision for the forward pass; fp32 runs plain."""
    if precision == "bf16":
        return torch.autocast(device.type, dtype=torch.bfloat16)
    if precision == "fp16":
        return torch.autocast(device.type, dtype=torch.float16)
    return contextlib.nullcontext()


def device_description(device: torch.device) -> str:
    """``cpu``, or ``cuda:N`` with the GPU's name, for config.json and the reports."""
    if device.type != "cuda":
        return device.type
    index = device.index if device.index is not None else torch.cuda.current_device()
    return f"cuda:{index} {torch.cuda.get_device_name(index)}"


def eval_precision(settings: TrainSettings, device: torch.device) -> str:
    """Evaluation measures the float32 model that is exported; on CUDA it keeps the training autocast."""
    return (settings.precision_used or "fp32") if device.type == "cuda" else "fp32"


def to_layout(x: torch.Tensor, settings: TrainSettings) -> torch.Tensor:
    if settings.channels_last and x.dim() == 4:
        return x.contiguous(memory_format=torch.channels_last)
    return x


def learning_rate(settings: TrainSettings, progress: float) -> float:
    """The learning rate at ``progress`` (0 at the first step, 1 after the last) of the whole run."""
    if settings.lr_schedule == "constant":
        return settings.lr
    if settings.lr_schedule == "cosine":
        floor = LR_FLOOR * settings.lr
        return floor + (settings.lr - floor) * 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))
    raise ValueError(f"unknown lr schedule {settings.lr_schedule!r}; choose constant or cosine")


def epochs_within_budget(requested: int, done: int, left_s: float, epoch_s: float) -> int:
    """How many epochs a run under a time budget should have in all, after ``done`` of them, with
    ``left_s`` seconds of the budget left and the last epoch having taken ``epoch_s``: as many as
    the rest holds at that pace, at most ``requested``, never fewer than ``done`` (no time left:
    the run ends now). The last epoch's pace rather than the mean, since the first epoch of a
    cached run also decodes every frame."""
    if epoch_s <= 0 or not math.isfinite(left_s):
        return max(done, requested)
    more = max(0, int(left_s // epoch_s))
    return max(done, min(requested, done + more))


def batch_generator(settings: TrainSettings, epoch: int, step: int) -> torch.Generator:
    """The augmentation's random stream for one step, a pure function of (seed, epoch, step)."""
    return torch.Generator().manual_seed(int(settings.seed) * 1_000_003 + epoch * 100_003 + step)


# ----------------------------------------------------------------------------------------------------
# Batches


def train_batches(task: Task, sampler: SchemeBatchSampler, workers: int, device: torch.device) -> Iterator:
    """This rank's batches of the current epoch: gathered from the cache or loaded by workers."""
    if hasattr(task.train, "batch"):
        for indices in sampler:
            yield task.train.batch(indices)
        return
    loader = DataLoader(
        task.train,
        batch_sampler=sampler,
        num_workers=workers,
        pin_memory=device.type == "cuda",
        persistent_workers=False,  # fresh workers each epoch see the dataset's set_epoch
    )
    yield from loader


def eval_batches(dataset: Dataset, batch_size: int, workers: int, device: torch.device) -> Iterator:
    rank, size = world()
    n = len(dataset)
    batches = [list(range(i, min(i + batch_size, n))) for i in range(0, n, batch_size)][rank::size]
    if not batches:
        return iter(())
    return iter(
        DataLoader(dataset, batch_sampler=batches, num_workers=workers, pin_memory=device.type == "cuda")
    )


@torch.no_grad()
def evaluate(
    model: nn.Module, task: Task, dataset: Dataset, settings: TrainSettings, device: torch.device
) -> dict:
    """Mean of the task's per-item metrics over a split (all ranks together)."""
    model.eval()
    names: list[str] = []
    sums: list[float] = []
    count = 0
    for batch in eval_batches(dataset, settings.batch_size, settings.loader_workers or 0, device):
        x, target = task.prepare(batch, device)
        with autocast(device, eval_precision(settings, device)):
            y = model(to_layout(x, settings))
        scores = task.metrics(y.float(), target)
        if not names:
            names = sorted(scores)
            sums = [0.0] * len(names)
        for i, name in enumerate(names):
            sums[i] += float(scores[name].double().sum())
        count += x.shape[0]
    if not names:  # this rank had no batch; still join the reduction
        names = sorted(task.metric_names)
        sums = [0.0] * len(names)
    totals = _all_sum([*sums, float(count)], device)
    total_count = totals[-1]
    if total_count == 0:
        raise ValueError("evaluation split is empty")
    return {name: totals[i] / total_count for i, name in enumerate(names)}


# ----------------------------------------------------------------------------------------------------
# The loop


def fit(
    settings: TrainSettings, make_task: Callable[[TrainSettings, torch.device], Task], resume: bool
) -> dict:
    """Train ``settings.model`` on the task, one checkpoint per epoch; returns the summary."""
    from derain.models import build_model, flops_per_frame, parameter_count

    if not isinstance(settings, TrainSettings):  # a plain mapping (tests, scripts)
        settings = TrainSettings.from_dict(settings)
    run_dir = Path(settings.out)
    device = select_device(settings.device)
    distributed = init_distributed(device)
    rank, world_size = world()
    if settings.threads:
        torch.set_num_threads(int(settings.threads))
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = True
    workers = settings.workers
    if workers is None:
        workers = min(4, max(0, (os.cpu_count() or 1) // max(1, world_size) - 1))
    settings = settings.replace(
        precision_used=resolve_precision(settings.precision or "auto", device),
        channels_last=bool(settings.channels_last) and device.type == "cpu",
        cpu=cpu_capability(),
        device_used=device_description(device),
        torch_threads=torch.get_num_threads(),
        loader_workers=workers,
    )

    task = make_task(settings, device)
    torch.manual_seed(settings.seed)
    model = build_model(settings.model, settings.arch).to(device)
    if settings.channels_last:
        model = model.to(memory_format=torch.channels_last)
    optimizer = make_optimizer(model, settings)
    use_scaler = settings.precision_used == "fp16"
    scaler = torch.amp.GradScaler("cuda", enabled=use_scaler)
    start_epoch = 0
    folded_norms: list[str] = []
    if resume:
        state = run_files.load_checkpoint(run_dir, map_location=device)
        checkpoint_path = run_dir / run_files.CHECKPOINT
        if state["model"] != settings.model or not same_weights(state["arch"], settings.arch):
            raise run_files.RunError(
                f"{checkpoint_path} holds {state['model']} {state['arch']}, but {run_dir / run_files.CONFIG} "
                f"says {settings.model} {settings.arch}: the checkpoint is not this run's"
            )
        if "optimizer" not in state:
            raise run_files.RunError(
                f"{checkpoint_path} has no optimiser state (weights only, such as a best.pt): it cannot be resumed"
            )
        if settings.epochs < int(state["epoch"]):
            raise ValueError(
                f"--epochs {settings.epochs}: {run_dir} has trained {state['epoch']} epochs already; "
                "ask for at least that many (more extends the run)"
            )
        # with --ema the checkpoint's state_dict is the average; the optimiser's own weights beside it
        model.load_state_dict(state.get("live_state_dict") or state["state_dict"])
        optimizer.load_state_dict(state["optimizer"])
        if state.get("scaler"):
            scaler.load_state_dict(state["scaler"])
        start_epoch = int(state["epoch"])
        if is_main():
            run_files.settle_for_resume(run_dir, state, keep_best=bool(settings.keep_best))
            if settings.epochs > start_epoch:
                run_files.mark_unfinished(run_dir, settings.epochs)
    else:
        if settings.init_from and Path(settings.init_from).suffix == ".onnx":
            # fine-tuning an exported model (e.g. the shipped one): its provenance names the network
            folded_norms, settings = init_from_onnx(model, settings)
        elif settings.init_from:
            # fine-tuning: start from another run's weights (same architecture), fresh optimiser
            # a run folder gives the weights it is used with (best.pt with --keep-best, as export
            # takes); a .pt file is taken as it is
            origin = Path(settings.init_from)
            folder, name = (origin.parent, origin.name) if origin.is_file() else (origin, None)
            name = name or run_files.kept_weights(folder)
            source = run_files.load_checkpoint(folder, map_location=device, name=name)
            if source.get("model") != settings.model or not same_weights(source.get("arch"), settings.arch):
                raise ValueError(
                    f"--init-from {settings.init_from}: it holds {source.get('model')} {source.get('arch')}, "
                    f"this run trains {settings.model} {settings.arch}"
                )
            note_weightless_changes(settings.init_from, source.get("arch"), settings.arch)
            model.load_state_dict(source["state_dict"])
            # the parent's cost travels with this run, so the model card can state the whole budget
            parent_config = run_files.read_json(folder / run_files.CONFIG)
            settings = settings.replace(
                init_budget=run_files.training_budget(parent_config, run_files.read_metrics(folder))
            )
        if is_main():
            run_dir.mkdir(parents=True, exist_ok=True)
    if is_main():
        counted = build_model(settings.model, settings.arch)
        flops = flops_per_frame(counted) if settings.count_flops else None
        settings = settings.replace(
            parameters=parameter_count(model), flops_per_frame=flops, world_size=world_size
        )
        run_files.write_json(run_dir / run_files.CONFIG, settings.to_dict())
        print(
            f"{settings.model} {settings.arch}: {settings.parameters:,} parameters"
            + (f", {flops / 1e9:.2f} GFLOPs per frame" if flops else "")
            + f"; device {device} ({settings.precision_used}, {settings.cpu['isa']}), "
            + f"world size {world_size}, run folder {run_dir}"
        )

    sampler = SchemeBatchSampler(
        task.train_lengths,
        settings.scheme,
        settings.batch_size,
        settings.seed,
        identity_sequences=task.identity_sequences,
        identity_share=float(settings.identity_share or 0.0),
    )
    if folded_norms:
        frames = calibrate_folded_batch_norms(
            model,
            folded_norms,
            _prepared_batches(task, sampler, settings, device, int(settings.bn_batches or 20)),
        )
        if is_main():
            print(
                f"--init-from {settings.init_from}: {len(folded_norms)} folded or blended BatchNorms fitted on {frames} frames"
            )
    averaged = make_averaged(model, settings)
    if averaged is not None and resume:
        averaged.module.load_state_dict(state["state_dict"])
        averaged.n_averaged.fill_(int(state.get("ema_updates", 1)))
    # what is validated, saved as the run's weights and exported: the average with --ema
    kept_model = averaged.module if averaged is not None else model
    train_model: nn.Module = model
    if distributed:
        train_model = nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None
        )

    # keep_best: the lowest validation loss so far (a resumed run reads it from its metrics)
    best_val = (
        min(
            (float(r["val_loss"]) for r in run_files.read_metrics(run_dir) if r.get("val_loss") is not None),
            default=math.inf,
        )
        if resume and is_main()
        else math.inf
    )
    # --time-budget: this invocation's epochs (each with its validation) and the final test must fit
    budget_s = settings.time_budget_min * 60.0 if settings.time_budget_min else None
    requested = settings.epochs_requested or settings.epochs
    loop_started = time.perf_counter()
    epoch = start_epoch
    while epoch < settings.epochs:
        epoch_started = time.perf_counter()
        sampler.set_epoch(epoch)
        task.train.set_epoch(epoch)
        row = train_epoch(train_model, task, sampler, optimizer, scaler, settings, device, epoch, averaged)
        row["bn_batches"] = recalibrate_batchnorm(kept_model, task, sampler, settings, device)
        val_started = time.perf_counter()
        val = evaluate(kept_model, task, task.val, settings, device)
        row.update({f"val_{k}": v for k, v in val.items()})
        row["val_loss"] = val[task.val_loss_metric]
        epoch += 1
        if budget_s is not None:
            now = time.perf_counter()
            # the ranks agree on one plan: the mean of their clocks (all_reduce gives each the same)
            elapsed, epoch_s, val_s = (
                v / world_size
                for v in _all_sum([now - loop_started, now - epoch_started, now - val_started], device)
            )
            # keep one validation's time for the test at the end
            planned = epochs_within_budget(requested, epoch, budget_s - elapsed - val_s, epoch_s)
            if planned != settings.epochs:
                settings = settings.replace(epochs=planned, epochs_requested=requested)
                if is_main():
                    run_files.write_json(run_dir / run_files.CONFIG, settings.to_dict())
                    print(
                        f"--time-budget {settings.time_budget_min:g} min: {planned} epochs in all "
                        f"(of {requested}; {elapsed / 60:.1f} min gone, {epoch_s:.0f} s per epoch)"
                    )
        if is_main():
            run_files.save_checkpoint(
                run_dir,
                {
                    "model": settings.model,
                    "arch": settings.arch,
                    "state_dict": kept_model.state_dict(),
                    "optimizer": optimizer.state_dict(),
                    "scaler": scaler.state_dict() if use_scaler else None,
                    "epoch": epoch,
                    "settings": settings,
                    # the epoch's row, for a resume after a run killed before it reached metrics.jsonl
                    "metrics_row": row,
                    **(
                        {"live_state_dict": model.state_dict(), "ema_updates": int(averaged.n_averaged)}
                        if averaged is not None
                        else {}
                    ),
                },
            )
            run_files.append_metrics(run_dir, row)
            print(_format_row(row))
            if settings.keep_best and row["val_loss"] < best_val:
                best_val = row["val_loss"]
                run_files.save_best(
                    run_dir,
                    {
                        "model": settings.model,
                        "arch": settings.arch,
                        "state_dict": kept_model.state_dict(),
                        "epoch": epoch,
                    },
                )
        if distributed:
            dist.barrier()

    kept: dict[str, Any] = {}
    if settings.keep_best:
        if distributed:
            dist.barrier()  # rank 0 has written best.pt
        best = run_files.load_checkpoint(run_dir, map_location=device, name=run_files.BEST)
        kept_model.load_state_dict(best["state_dict"])
        kept = {"kept_epoch": int(best["epoch"])}
    test = evaluate(kept_model, task, task.test, settings, device)
    rows = run_files.read_metrics(run_dir) if is_main() else []
    summary = {
        "complete": True,
        "epochs": settings.epochs,
        **({"epochs_requested": requested, "time_budget_min": settings.time_budget_min} if budget_s else {}),
        **kept,
        "final": rows[-1] if rows else {},
        "test": {f"test_{k}": v for k, v in test.items()},
        "finished": utc_now(),
    }
    if is_main():
        run_files.write_json(run_dir / run_files.SUMMARY, summary)
        print("test: " + ", ".join(f"{k} {v:.5g}" for k, v in summary["test"].items()))
    if distributed:
        dist.barrier()
        dist.destroy_process_group()
    return summary


def make_optimizer(model: nn.Module, settings: TrainSettings) -> torch.optim.Optimizer:
    """The paper's Adam, or AdamW (decoupled weight decay) when ``weight_decay`` is set."""
    betas = (settings.beta1, settings.beta2)
    if settings.weight_decay > 0:
        return torch.optim.AdamW(
            model.parameters(), lr=settings.lr, betas=betas, weight_decay=settings.weight_decay
        )
    return torch.optim.Adam(model.parameters(), lr=settings.lr, betas=betas)


def make_averaged(model: nn.Module, settings: TrainSettings):
    """With ``settings.ema``, an exponential moving average of the weights (and buffers), updated
    after every step (torch's ``AveragedModel``); else None. At a CPU budget the last epoch's weights
    jump from epoch to epoch (PilotNet's validation MAE by 1-2 deg), so ``--keep-best`` chooses among
    noisy snapshots; the average is the steadier model to validate, keep and export."""
    if settings.ema is None:
        return None
    from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

    return AveragedModel(model, multi_avg_fn=get_ema_multi_avg_fn(settings.ema), use_buffers=True)


def train_epoch(
    model, task, sampler, optimizer, scaler, settings, device, epoch, averaged=None
) -> dict[str, Any]:
    from torch.distributed.algorithms.join import Join
    from tqdm import tqdm

    model.train()
    distributed = isinstance(model, nn.parallel.DistributedDataParallel)
    loss_sum, frames, steps, wait, augment_s = 0.0, 0, 0, 0.0, 0.0
    steps_per_epoch = len(sampler)
    total_steps = max(1, steps_per_epoch * settings.epochs)
    started = time.perf_counter()
    bar = tqdm(
        total=len(sampler),
        desc=f"epoch {epoch + 1}/{settings.epochs}",
        unit="step",
        disable=not is_main() or not settings.progress,
        leave=False,
    )
    # Ranks may hold one batch more than others; Join lets the finished ones shadow the all-reduce.
    with Join([model]) if distributed else contextlib.nullcontext():
        batches = train_batches(task, sampler, settings.loader_workers or 0, device)
        while True:
            t0 = time.perf_counter()
            batch = next(batches, None)
            wait += time.perf_counter() - t0
            if batch is None:
                break
            x, target = task.prepare(batch, device)
            if task.augment is not None:
                t0 = time.perf_counter()
                x, target = task.augment(x, target, batch_generator(settings, epoch, steps))
                augment_s += time.perf_counter() - t0
            x, target = to_layout(x, settings), to_layout(target, settings)
            lr = learning_rate(settings, (epoch * steps_per_epoch + steps) / total_steps)
            for group in optimizer.param_groups:
                group["lr"] = lr
            optimizer.zero_grad(set_to_none=True)
            with autocast(device, settings.precision_used):
                y = model(x)
            if task.batch_loss is not None:
                loss = task.batch_loss(batch, x, y, target)
            else:
                loss = task.loss(y, target)
            if not torch.isfinite(loss):
                raise FloatingPointError(
                    f"loss became {loss.item()} at epoch {epoch + 1}, step {steps + 1}: training diverged "
                    "(a lower --lr, or fp32 with --precision fp32, usually helps)"
                )
            scaler.scale(loss).backward()
            scaler.step(optimizer)
            scaler.update()
            if averaged is not None:
                averaged.update_parameters(model.module if distributed else model)
            loss_sum += float(loss.detach()) * x.shape[0]
            frames += x.shape[0]
            steps += 1
            bar.update(1)
            bar.set_postfix(loss=f"{loss_sum / frames:.4g}")
    bar.close()
    elapsed = time.perf_counter() - started
    loss_total, frame_total = _all_sum([loss_sum, float(frames)], device)
    return {
        "epoch": epoch + 1,
        "train_loss": loss_total / max(frame_total, 1.0),
        "steps": steps,
        "frames": int(frame_total),
        "epoch_s": round(elapsed, 3),
        "steps_per_s": round(steps / elapsed, 4) if elapsed else math.nan,
        "frames_per_s": round(frames / elapsed, 3) if elapsed else math.nan,
        "data_wait_s": round(wait, 3),
        "augment_s": round(augment_s, 3),
        "lr": lr if steps else settings.lr,
    }


#: Architecture settings that hold no weights: a model may be fine-tuned with them changed.
WEIGHTLESS_ARCH = ("guided_radius", "guided_eps", "guided_scale")


def same_weights(arch: Any, other: Any) -> bool:
    """Whether two architectures have the same weights (they differ at most in ``WEIGHTLESS_ARCH``)."""
    # as config.json holds them: a checkpoint's tuples equal the config's lists
    arch, other = json.loads(json.dumps(arch)), json.loads(json.dumps(other))
    if not isinstance(arch, dict) or not isinstance(other, dict):
        return arch == other
    strip = lambda a: {k: v for k, v in a.items() if k not in WEIGHTLESS_ARCH}  # noqa: E731
    return strip(arch) == strip(other)


def weightless_changes(source: Any, arch: Any) -> str | None:
    """How a run's guided output (the ``WEIGHTLESS_ARCH`` settings, defaults filled in) differs from
    that of the model it starts from, in words (``None`` when it is the same): allowed, since it holds
    no weights, but easy to do by mistake, such as fine-tuning the guided shipped model without its
    guided output."""
    defaults = {key: getattr(DerainNetConfig, key) for key in WEIGHTLESS_ARCH}

    def guided(a: Any) -> dict[str, Any] | None:
        if not isinstance(a, dict) or not a.get("guided_radius"):
            return None  # no guided output: the other settings mean nothing
        return {key: a.get(key, defaults[key]) for key in WEIGHTLESS_ARCH}

    def words(g: dict[str, Any] | None) -> str:
        return "none" if g is None else ", ".join(f"{k.removeprefix('guided_')} {v:g}" for k, v in g.items())

    before, after = guided(source), guided(arch)
    return None if before == after else f"guided output {words(before)} -> {words(after)}"


def note_weightless_changes(init_from: str, source: Any, arch: Any) -> None:
    changed = weightless_changes(source, arch)
    if changed and is_main():
        print(
            f"note: --init-from {init_from} and this run differ in what holds no weights ({changed}), so the "
            "fine-tune goes on; to keep the source's architecture, pass its --guided-* flags",
            flush=True,
        )


@torch.no_grad()
def init_from_onnx(model: nn.Module, settings: TrainSettings) -> tuple[list[str], TrainSettings]:
    """Loads an exported model's weights into ``model`` (``--init-from FILE.onnx``); returns the
    BatchNorms to fit to data (those the export had folded away and those of a blend, with neutral
    statistics), and the settings with the file's training budget."""
    path = Path(settings.init_from or "")
    if not path.is_file():
        raise ValueError(f"--init-from {path}: no such file")
    provenance = onnx_provenance(path)
    if provenance.get("model") != settings.model or not same_weights(provenance.get("arch"), settings.arch):
        raise ValueError(
            f"--init-from {path}: it holds {provenance.get('model')} {provenance.get('arch')}, "
            f"this run trains {settings.model} {settings.arch}"
        )
    note_weightless_changes(str(path), provenance.get("arch"), settings.arch)
    folded = load_onnx_weights(model, path)
    return folded, settings.replace(init_budget=provenance.get("training"))


def _prepared_batches(task: Task, sampler, settings: TrainSettings, device: torch.device, limit: int):
    """The first ``limit`` training batches' inputs, as the model reads them."""
    batches = train_batches(task, sampler, settings.loader_workers or 0, device)
    try:
        for batch in itertools.islice(batches, limit):  # no batch loaded past the last one used
            x, _ = task.prepare(batch, device)
            yield to_layout(x, settings)
    finally:
        if hasattr(batches, "close"):
            batches.close()  # stop the loader's workers early


def recalibrate_batchnorm(
    model: nn.Module, task: Task, sampler, settings: TrainSettings, device: torch.device
) -> int:
    """Recompute BatchNorm's running statistics with the epoch's final weights ("precise BN",
    Wu & Johnson 2021) over the first ``bn_batches`` training batches; returns the batches used.

    The running averages that training keeps (momentum 0.1) trail weights that Adam moves fast: after
    a short run, eval-mode outputs were measured at 3.5x the MSE of train-mode ones on the same frames
    (0.183 vs 0.054, derain_net width 16 after 40 steps), recalibration brought them to 0.051. At the
    paper's 100 epochs the lag is small; at a CPU budget it would decide Table 1. Under DDP the ranks'
    statistics are averaged so every rank evaluates and saves the same model.
    """
    norms = [m for m in model.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    limit = int(settings.bn_batches or 0)
    if not norms or limit <= 0:
        return 0
    momenta = [m.momentum for m in norms]
    for m in norms:
        m.reset_running_stats()
        m.momentum = None  # cumulative average over the recalibration batches
    model.train()
    used = 0
    for x in _prepared_batches(task, sampler, settings, device, limit):
        with autocast(device, settings.precision_used):
            model(x)
        used += 1
    for m, momentum in zip(norms, momenta, strict=True):
        m.momentum = momentum
    if dist.is_available() and dist.is_initialized():
        world_size = dist.get_world_size()
        for m in norms:
            for buffer in (m.running_mean, m.running_var):
                dist.all_reduce(buffer)
                buffer.div_(world_size)
    model.eval()
    return used


def _format_row(row: dict[str, Any]) -> str:
    keys = ["train_loss", "val_loss", "val_psnr", "val_ssim", "val_mae"]
    parts = [f"{k} {row[k]:.5g}" for k in keys if k in row]
    return (
        f"epoch {row['epoch']}: "
        + ", ".join(parts)
        + f" ({row['epoch_s']:.1f} s, {row['steps_per_s']:.2f} steps/s, data wait {row['data_wait_s']:.1f} s)"
    )


# ----------------------------------------------------------------------------------------------------
# Configuration and the CLI


def absolute_paths(settings: TrainSettings) -> TrainSettings:
    """A new run's --data, --extra-data, --init-from and the models its losses read
    (--steering-model, --anchor-model) as absolute paths, so that ``--resume`` of its config.json
    works from any working directory."""

    def absolute(path: str | None) -> str | None:
        return None if path is None else str(Path(path).resolve())

    return settings.replace(
        data=absolute(settings.data),
        extra_data=tuple(str(absolute(p)) for p in settings.extra_data),
        init_from=absolute(settings.init_from),
        steering_model=absolute(settings.steering_model),
        anchor_model=absolute(settings.anchor_model),
    )


def recorded_meta(settings: TrainSettings) -> TrainSettings:
    """A new run's settings with the meta.json of its --data and --extra-data recordings, which a
    resume compares a moved recording against."""
    from derain.data.datasets import recording_meta

    extra = []
    for root in settings.extra_data:
        try:
            extra.append(recording_meta(root))
        except (OSError, ValueError) as exc:
            raise ValueError(f"--extra-data {root}: {exc}") from exc
    return settings.replace(data_meta=recording_meta(settings.data), extra_data_meta=tuple(extra) or None)


def refuse_other_trainer(saved: dict[str, Any], out: str, command: str) -> None:
    """A resumed run must be one ``command`` trains: PilotNet's runs are ``train-steering``'s, the
    deraining networks' ``train``'s (the other loop would fail on its shapes or its arch)."""
    model = saved.get("model")
    trainer = "train-steering" if model == "pilotnet" else "train"
    if trainer != command:
        raise ValueError(
            f"{out} is a {model} run, made by `derain {trainer}`: resume it with `derain {trainer} --resume`"
        )


def relocated_recordings(
    values: dict[str, Any], saved: dict[str, Any]
) -> tuple[dict[str, Any], dict[str, Any]]:
    """On ``--resume``: the command line's --data and --extra-data in place of the run's saved paths
    where they are the same data (a recording moved, or a run made with a relative path resumed
    from elsewhere), so that they are not refused as a change of settings; other data is refused,
    naming what differs. Without them, a saved recording that is not there is refused, naming the
    flag that says where it is now."""
    values, saved = dict(values), dict(saved)
    config = Path(values["out"]) / run_files.CONFIG
    data = values.get("data")
    if data is not None:
        data = str(Path(data).resolve())
        require_same_recording("--data", data, saved.get("data_meta"), saved.get("data"), config)
        saved["data"] = data
    elif not Path(saved["data"]).is_dir():
        raise ValueError(
            f"{config}: the run's recording {saved['data']} does not exist (from {Path.cwd()}); "
            "pass --data with where it is now"
        )
    before = list(saved.get("extra_data") or [])
    extra = values.get("extra_data")
    if extra is not None:
        extra = [str(Path(root).resolve()) for root in extra]
        if len(extra) != len(before):
            raise ValueError(
                f"--extra-data: the run trained with {len(before)} extra recording(s) "
                f"({', '.join(before) or 'none'}), got {len(extra)}"
            )
        metas = list(saved.get("extra_data_meta") or [None] * len(before))
        for root, old, meta in zip(extra, before, metas, strict=True):
            require_same_recording("--extra-data", root, meta, old, config)
        saved["extra_data"] = extra
    elif missing := [root for root in before if not Path(root).is_dir()]:
        raise ValueError(
            f"{config}: the run's extra recording(s) {', '.join(missing)} do not exist (from {Path.cwd()}); "
            "pass --extra-data with where they are now"
        )
    values["data"] = values["extra_data"] = None
    return values, saved


def require_same_recording(flag: str, root: str, meta: Any, saved_root: str | None, config: Path) -> None:
    """Refuses ``root`` unless it is the same data as the run's recording, whose meta.json ``meta``
    the run recorded (or, for a run that recorded none, the one still at ``saved_root``)."""
    from derain.data.datasets import recording_identity, recording_meta

    if meta is None:
        if saved_root is None or not Path(saved_root).is_dir():
            raise ValueError(
                f"{flag} {root}: {config} records no meta.json of the run's recording {saved_root}, and "
                "it is not there to compare with, so this cannot be told to be the same data"
            )
        meta = recording_meta(saved_root)
    given = recording_meta(root)
    if not isinstance(given, dict) or not isinstance(meta, Mapping):
        raise ValueError(f"{flag} {root}: its meta.json or the run's is not a JSON object")
    mine, theirs = recording_identity(given), recording_identity(dict(meta))
    differ = [f"{key} {mine[key]!r} (run has {theirs[key]!r})" for key in theirs if mine[key] != theirs[key]]
    if differ:
        raise ValueError(f"{flag} {root} is not the recording this run trained on: {'; '.join(differ)}")


def derain_config(args: dict[str, Any], saved: dict[str, Any] | None) -> TrainSettings:
    """``derain train``'s settings: the paper's defaults, the options given, the model's arch."""
    args = dict(args)
    width = args.pop("width", None)
    if saved is not None:
        refuse_other_trainer(saved, args["out"], "train")
        if width is not None and width != saved.get("arch", {}).get("width"):
            raise ValueError(
                f"cannot change a resumed run's settings: --width {width} (run has {saved.get('arch')})"
            )
        args, saved = relocated_recordings(args, saved)
        return resolve(args, {}, saved)
    settings = absolute_paths(resolve(args, {}, None))
    if settings.scheme not in SCHEMES:
        raise ValueError(f"unknown scheme {settings.scheme!r}; choose one of {list(SCHEMES)}")
    if settings.model == "derain_net":
        if settings.patch_size not in (None, 256):
            raise ValueError(
                "--patch-size applies to prenet only: derain_net's 1x1 code needs the whole 256x256 frame"
            )
        arch: dict[str, Any] = {"width": int(width if width is not None else PAPER_WIDTH)}
        if settings.residual:
            arch["residual"] = True
        if settings.frames > 1:
            arch["frames"] = settings.frames
        if settings.fusion == "gates":
            arch["fusion"] = "gates"
        if settings.guided_radius:
            arch["guided_radius"] = int(settings.guided_radius)
            default_eps = DerainNetConfig.guided_eps  # the one default, the network's own
            arch["guided_eps"] = float(
                settings.guided_eps if settings.guided_eps is not None else default_eps
            )
            if settings.guided_scale and settings.guided_scale != 1:
                arch["guided_scale"] = int(settings.guided_scale)
        settings = settings.replace(arch=arch, loss=settings.loss or "mse")
        steering = settings.steering_weight is not None or settings.anchor_steering_weight is not None
        if steering and settings.steering_model is None:
            # recorded as used, as an absolute path like the rest (a resume from elsewhere finds it)
            settings = settings.replace(steering_model=str(Path(DEFAULT_STEERING_MODEL).resolve()))
    elif settings.model == "prenet":
        if settings.residual:
            raise ValueError("--residual applies to derain_net only")
        if settings.frames > 1:
            raise ValueError("--frames applies to derain_net only (PReNet derains one frame)")
        if width is not None:
            raise ValueError("--width applies to derain_net only (PReNet's width is fixed at 32 channels)")
        settings = settings.replace(
            arch={}, loss=settings.loss or PRENET_LOSS, patch_size=settings.patch_size or PRENET_PATCH
        )
    else:
        raise ValueError(f"`derain train` trains derain_net or prenet, not {settings.model!r}")
    return recorded_meta(settings).replace(commit=git_commit(), started=utc_now())


def add_common_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments every training command shares (defaults are None: 'not given', see settings.resolve)."""
    parser.add_argument("--data", type=Path, help="recording folder (required unless --resume)")
    parser.add_argument("--out", type=Path, required=True, help="run folder (runs/NAME)")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    parser.add_argument(
        "--epochs", type=int, help="epochs in total (extend a resumed run with a larger value)"
    )
    parser.add_argument(
        "--time-budget",
        dest="time_budget_min",
        type=float,
        metavar="MINUTES",
        help="fit this invocation's epochs and the final test into MINUTES: after each epoch the run "
        "gets the epochs the rest holds at that epoch's pace (at most --epochs; a cosine schedule "
        "ends with them); the first epoch always runs",
    )
    parser.add_argument("--batch-size", type=int)
    parser.add_argument("--lr", type=float)
    parser.add_argument("--seed", type=int)
    parser.add_argument("--max-frames-per-town", type=int, help="train on the first N frames of each town")
    parser.add_argument(
        "--max-eval-frames-per-town", type=int, help="validate and test on the first N frames"
    )
    parser.add_argument("--device", help="cpu, cuda, cuda:N (default: cuda when present)")
    parser.add_argument(
        "--workers",
        type=int,
        help="data-loader worker processes of every loader, the frame cache included (0 = load in this process; default: from the CPU count)",
    )
    parser.add_argument("--threads", type=int, help="torch CPU threads")
    parser.add_argument(
        "--bn-batches",
        type=int,
        help="training batches that re-estimate BatchNorm statistics after each epoch (default 20; 0 = off)",
    )
    parser.add_argument(
        "--no-amp", dest="amp", action="store_const", const=False, help="same as --precision fp32"
    )
    parser.add_argument(
        "--precision",
        choices=PRECISIONS,
        help="auto (default): bf16 autocast where the CPU/GPU has it, else fp32 (fp16 on older GPUs)",
    )
    parser.add_argument(
        "--no-channels-last",
        dest="channels_last",
        action="store_const",
        const=False,
        help="keep NCHW tensors on the CPU (default: channels_last, faster with oneDNN)",
    )
    parser.add_argument(
        "--lr-schedule",
        choices=["constant", "cosine"],
        help="constant (default, the paper's) or cosine decay",
    )
    parser.add_argument("--no-progress", dest="progress", action="store_const", const=False)
    parser.add_argument(
        "--weight-decay", type=float, help="AdamW's decoupled weight decay (default 0: the paper's Adam)"
    )
    parser.add_argument(
        "--ema",
        type=float,
        metavar="DECAY",
        help="validate, keep and export an exponential moving average of the weights with this decay "
        "per step (e.g. 0.998; default: off, the optimiser's own weights)",
    )
    parser.add_argument(
        "--keep-best",
        action="store_const",
        const=True,
        help="test, evaluate and export the epoch with the lowest validation loss (best.pt), not the last",
    )


def register(subparsers: argparse._SubParsersAction, name: str, help: str) -> None:
    parser = subparsers.add_parser(name, help=help, description=__doc__.splitlines()[0])
    add_common_arguments(parser)
    parser.add_argument("--model", choices=["derain_net", "prenet"], help="default derain_net")
    parser.add_argument("--width", type=int, help="derain_net base width (default 64, DCGAN's)")
    parser.add_argument("--scheme", choices=SCHEMES, help="batching scheme (default strb)")
    parser.add_argument(
        "--rain",
        choices=["heavy_rain", "light_rain", "both"],
        help="rainy weather paired with clear frames (default heavy_rain; both = each frame twice, or once in a town of one rain)",
    )
    parser.add_argument(
        "--loss",
        choices=LOSSES,
        help="default mse (derain_net), ssim (prenet); ssim_l1 = 0.84 (1 - SSIM) + 0.16 L1 (Zhao et al.); "
        "mse_ssim = MSE + 0.02 (1 - SSIM), the two gradients about equal",
    )
    parser.add_argument(
        "--road-weight",
        type=float,
        help="weigh the MSE on the rows PilotNet reads (the steering contract's road crop) this many "
        "times the rest of the frame (normalised: 1 = plain MSE)",
    )
    parser.add_argument(
        "--steering-weight",
        type=float,
        help="add W times the frozen steering model's disagreement between the derained and the clear "
        "frame (its activations and angle; no steering labels needed) to the pixel loss",
    )
    parser.add_argument(
        "--steering-model",
        help="the exported PilotNet --steering-weight and --anchor-steering-weight read with "
        f"(default {DEFAULT_STEERING_MODEL})",
    )
    parser.add_argument(
        "--anchor-model",
        help="a frozen deraining model (usually the --init-from file) whose output joins the target on "
        "--data's rainy frames: fine-tune on --extra-data while keeping the simulator behaviour",
    )
    parser.add_argument(
        "--anchor-share",
        type=float,
        help="the teacher's share B of those targets, (1 - B) clear + B teacher(rainy), in (0, 1] (default 1)",
    )
    parser.add_argument(
        "--anchor-steering-weight",
        type=float,
        help="add W times the frozen PilotNet's disagreement between the output and the teacher's "
        "output on those frames alone (for a network that cannot match the teacher's pixels)",
    )
    parser.add_argument(
        "--residual",
        action="store_const",
        const=True,
        help="derain_net's product variant: output = input + a learnt correction (identity at start)",
    )
    parser.add_argument(
        "--frames",
        type=int,
        help="K > 1: the temporal variant, whose input is the current frame and the K-1 before it "
        "(default 1: one frame)",
    )
    parser.add_argument(
        "--fusion",
        choices=["stack", "gates"],
        help="how a temporal model uses its window: stack = channel-stacked input (default); gates = "
        "also per-pixel gates that take pixels from the earlier frames and their median (needs --residual)",
    )
    parser.add_argument(
        "--guided-radius",
        type=int,
        help="with --residual: pass the correction through a guided filter of this radius, guided by "
        "the rainy input, so it keeps only what is locally an affine function of the frame (default 0: off)",
    )
    parser.add_argument(
        "--guided-eps",
        type=float,
        help="the guided filter's flat-window variance, [0, 1] units squared (default 3e-5)",
    )
    parser.add_argument(
        "--guided-scale",
        type=int,
        help="with --guided-radius: 2 fits the filter on the half-resolution frame (the fast guided "
        "filter, a quarter of its cost; the radius then counts half-resolution pixels); default 1",
    )
    parser.add_argument(
        "--init-from",
        help="start from the final weights of this run folder, or of an exported model FILE.onnx (fine-tuning)",
    )
    parser.add_argument(
        "--extra-data",
        nargs="+",
        help="more recordings whose train towns join training (e.g. `derain data rainify` of real footage)",
    )
    parser.add_argument(
        "--identity-share",
        type=float,
        help="share of every epoch that is clear -> clear pairs (default 0; the product model uses 0.2)",
    )
    parser.add_argument(
        "--augment",
        action="store_const",
        const=True,
        help="photometric augmentation (exposure, white balance, blur, noise, JPEG) on input and target",
    )
    parser.add_argument(
        "--augment-share",
        type=float,
        help="with --augment, the share of training images transformed (default 1; the rest pass as recorded)",
    )
    parser.add_argument("--patch-size", type=int, help="train on random square patches (default: prenet 100)")
    parser.add_argument(
        "--cache",
        choices=["auto", "none", "cpu", "device"],
        help="decode the train frames once into memory (auto = cpu; device = on the GPU)",
    )
    parser.set_defaults(func=_main)


def _cli_values(args: argparse.Namespace) -> dict[str, Any]:
    values = {k: v for k, v in vars(args).items() if k not in ("func", "command", "resume")}
    if values.get("data") is not None:
        values["data"] = str(values["data"])
    values["out"] = str(values["out"])
    return values


def saved_config(args: argparse.Namespace) -> dict[str, Any] | None:
    out = Path(args.out)
    # refused before any data loads, and before a run writes into what is not a run folder
    check_out_folder(out, noun="run folder")
    if (out / "meta.json").exists():
        raise ValueError(
            f"--out {out} is a recording (it holds meta.json), not a run folder; choose another --out"
        )
    has_checkpoint = (out / run_files.CHECKPOINT).exists()
    config_path = out / run_files.CONFIG
    if args.resume:
        if not has_checkpoint:
            raise FileNotFoundError(f"--resume: {out / run_files.CHECKPOINT} does not exist")
        config = run_files.read_json(config_path)
        TrainSettings.from_dict(config, source=str(config_path), required=RUN_CONFIG_KEYS)  # its types
        return config
    # A folder with any trained epoch in it is a run, also without its checkpoint (a --keep-best run
    # whose checkpoint.pt was deleted is still exportable); a config alone is a run that never
    # finished an epoch, and a new run may take its place.
    metrics = out / run_files.METRICS_JSONL
    trained = [
        name for name in (run_files.CHECKPOINT, run_files.BEST, run_files.SUMMARY) if (out / name).exists()
    ] + [run_files.METRICS_JSONL] * (metrics.is_file() and metrics.stat().st_size > 0)
    if trained:
        raise ValueError(
            f"{out} already holds a run ({', '.join(trained)}); pass --resume to continue it or choose another --out"
        )
    if config_path.exists():
        # a config alone is a run that never finished an epoch; any other config.json is not ours
        try:
            TrainSettings.from_dict(
                run_files.read_json(config_path), source=str(config_path), required=RUN_CONFIG_KEYS
            )
        except (run_files.RunError, ValueError) as exc:
            raise ValueError(
                f"--out {out} holds a {run_files.CONFIG} that is not a training run's ({exc}); "
                "choose another --out"
            ) from exc
    if args.data is None:
        raise ValueError("--data is required for a new run")
    return None


def _main(args: argparse.Namespace) -> int:
    values = _cli_values(args)
    saved = saved_config(args)
    settings = derain_config(values, saved)
    if settings.cache == "auto":
        settings = settings.replace(cache="cpu")
    fit(settings, derain_task, resume=args.resume)
    return 0
