"""A synthetic deraining task for trainer tests: smooth scenes with bright streaks, no renderer needed."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from derain.train import Task, image_metrics, make_loss


class StreakPairs(Dataset):
    """``towns`` sequences of ``frames`` 256x256 frames: a slowly moving gradient scene (clear) and the
    same scene with fresh random streaks each frame (rainy), as uint8 dicts like ``PairedFrames``."""

    def __init__(self, towns: int = 2, frames: int = 6, seed: int = 0) -> None:
        rng = np.random.default_rng(seed)
        yy, xx = np.mgrid[0:256, 0:256].astype(np.float32) / 255.0
        self.lengths = [frames] * towns
        self.rainy, self.clear = [], []
        for _ in range(towns):
            colour = rng.uniform(0.2, 0.8, size=3).astype(np.float32)
            for t in range(frames):
                scene = np.stack(
                    [colour[c] * (0.6 + 0.4 * np.sin(3 * xx + 0.05 * t + c) * yy) for c in range(3)]
                )
                rain = scene.copy()
                for _ in range(40):
                    r, c = rng.integers(0, 240), rng.integers(0, 255)
                    rain[:, r : r + 16, c] = 0.9
                self.clear.append(torch.from_numpy((scene.clip(0, 1) * 255).round().astype(np.uint8)))
                self.rainy.append(torch.from_numpy((rain.clip(0, 1) * 255).round().astype(np.uint8)))

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.clear)

    def __getitem__(self, index: int) -> dict:
        return {"rainy": self.rainy[index], "clear": self.clear[index], "index": index}


def streak_task(config: dict, device: torch.device) -> Task:
    from derain.train import _prepare_images

    train = StreakPairs(towns=2, frames=6, seed=0)
    val = StreakPairs(towns=1, frames=4, seed=1)
    return Task(
        train=train,
        val=val,
        test=val,
        loss=make_loss(config.get("loss", "mse")),
        metrics=image_metrics,
        prepare=_prepare_images,
        train_lengths=train.lengths,
    )


def streak_config(out: Path, **overrides) -> dict:
    config = {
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
    config.update(overrides)
    return config
