"""A synthetic deraining task for trainer tests: smooth scenes with bright streaks, no renderer needed."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from derain.settings import TrainSettings
from derain.train import Task, image_metrics, make_loss


class StreakPairs(Dataset):
    """``towns`` sequences of ``frames`` 256x256 frames: a slowly moving gradient scene (clear) and the
    same scene with fresh random streaks each frame (rainy), as uint8 dicts like ``PairedFrames``."""

    def __init__(self, towns: int = 2, frames: int = 6, seed: int = 0, size: int = 256) -> None:
        rng = np.random.default_rng(seed)
        yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / (size - 1)
        self.lengths = [frames] * towns
        self.rainy, self.clear = [], []
        for _ in range(towns):
            colour = rng.uniform(0.2, 0.8, size=3).astype(np.float32)
            for t in range(frames):
                scene = np.stack(
                    [colour[c] * (0.6 + 0.4 * np.sin(3 * xx + 0.05 * t + c) * yy) for c in range(3)]
                )
                rain = scene.copy()
                for _ in range(40 * size // 256 + 4):
                    r, c = rng.integers(0, size - size // 16), rng.integers(0, size)
                    rain[:, r : r + size // 16, c] = 0.9
                self.clear.append(torch.from_numpy((scene.clip(0, 1) * 255).round().astype(np.uint8)))
                self.rainy.append(torch.from_numpy((rain.clip(0, 1) * 255).round().astype(np.uint8)))

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.clear)

    def __getitem__(self, index: int) -> dict:
        return {"rainy": self.rainy[index], "clear": self.clear[index], "index": index}


def streak_task(settings: TrainSettings, device: torch.device, size: int = 256) -> Task:
    from derain.train import _prepare_images

    train = StreakPairs(towns=2, frames=6, seed=0, size=size)
    val = StreakPairs(towns=1, frames=4, seed=1, size=size)
    return Task(
        train=train,
        val=val,
        test=val,
        loss=make_loss(settings.loss or "mse"),
        metrics=image_metrics,
        prepare=_prepare_images,
        train_lengths=train.lengths,
    )


def streak_config(out: Path, **overrides) -> TrainSettings:
    settings = {
        "out": str(out),
        "model": "derain_net",
        "arch": {"width": 4},
        "scheme": "strb",
        "epochs": 1,
        "batch_size": 4,
        "lr": 2e-4,
        "beta1": 0.5,
        "beta2": 0.999,
        "loss": "mse",
        "seed": 0,
        "device": "cpu",
        "workers": 0,
        "threads": 1,
        "progress": False,
        "count_flops": False,
    }
    settings.update(overrides)
    return TrainSettings.from_dict(settings)


class BarAngles(Dataset):
    """YUV road crops with one bright vertical bar; the steering angle is the bar's offset from the
    centre, so PilotNet can learn it in a few steps."""

    def __init__(self, frames: int = 32, seed: int = 0) -> None:
        rng = np.random.default_rng(seed)
        self.yuv, self.angle = [], []
        for _ in range(frames):
            column = int(rng.integers(10, 190))
            image = np.full((3, 66, 200), 60.0, np.float32)
            image[0, :, column : column + 8] = 230.0
            self.yuv.append(torch.from_numpy(image))
            self.angle.append(torch.tensor([(column - 100) / 4.0]))

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.yuv)

    def __getitem__(self, index: int) -> dict:
        return {"yuv": self.yuv[index], "steering": self.angle[index], "index": index}


def bar_task(settings: TrainSettings, device: torch.device) -> Task:
    from derain.train_steering import _prepare_steering, steering_metrics

    train, val = BarAngles(32, seed=0), BarAngles(8, seed=1)
    return Task(
        train=train,
        val=val,
        test=val,
        loss=lambda y, t: torch.nn.functional.mse_loss(y, t),
        metrics=steering_metrics,
        prepare=_prepare_steering,
        metric_names=("mae", "mse"),
        train_lengths=[len(train)],
    )


class WithIdentity(Dataset):
    """``StreakPairs`` followed by its clear frames as clear -> clear sequences."""

    def __init__(self, source: StreakPairs) -> None:
        self.source = source
        self.lengths = source.lengths + source.lengths
        self.identity_sequences = len(source.lengths)

    def set_epoch(self, epoch: int) -> None:
        self.source.set_epoch(epoch)

    def __len__(self) -> int:
        return 2 * len(self.source)

    def __getitem__(self, index: int) -> dict:
        n = len(self.source)
        item = self.source[index % n]
        if index >= n:
            item = {"rainy": item["clear"], "clear": item["clear"], "index": index}
        return item


def identity_streak_task(settings: TrainSettings, device: torch.device) -> Task:
    from derain.data.augment import PhotometricAugment, augment_pair

    task = streak_task(settings, device)
    train = WithIdentity(task.train)
    task.train, task.train_lengths, task.identity_sequences = train, train.lengths, train.identity_sequences
    settings = PhotometricAugment()
    task.augment = lambda x, t, g: augment_pair(x, t, settings, g)
    return task


def trained_looking_net(seed: int, arch: dict | None = None) -> torch.nn.Module:
    """A small derain_net (width 4, residual unless ``arch`` says otherwise) whose BatchNorms have
    non-trivial statistics and affine parameters and whose residual head is non-zero, as a trained
    one's are: exporting folds real values, and blending two of them changes the output."""
    from derain.models import build_model

    torch.manual_seed(seed)
    net = build_model("derain_net", arch or {"width": 4, "residual": True})
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.2, 0.2)
                m.running_var.uniform_(0.5, 2.0)
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.1, 0.1)
        # the residual head starts at zero (the identity); give it weights so the tests see it
        for p in net.head.parameters():
            p.normal_(0, 0.05)
    return net.eval()
