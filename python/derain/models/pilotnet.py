"""PilotNet (Bojarski et al. 2016, "End to End Learning for Self-Driving Cars").

Input is the contract's YUV road crop (N x 3 x 66 x 200, values 0..255); the fixed normalisation layer
(``x / 127.5 - 1``) is inside the network so that the exported ONNX takes the contract's values
unchanged. Output is the steering-wheel angle in degrees. ``output_scale`` is a fixed factor on the last
layer (the output-side twin of the input normalisation): steering-wheel angles span tens of degrees,
and a network whose last layer starts near zero needs many Adam steps of ``lr`` size to get there, so
the trainer sets it to the spread of the training labels. The NVIDIA paper names no activation; ReLU is
used here (ELU is the other common choice, ``activation="elu"``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

INPUT_SHAPE = (3, 66, 200)


@dataclass(frozen=True)
class PilotNetConfig:
    activation: str = "relu"  # "relu" | "elu"
    dropout: float = 0.0
    output_scale: float = 1.0

    def __post_init__(self) -> None:
        if self.activation not in ("relu", "elu"):
            raise ValueError(f"PilotNetConfig.activation must be 'relu' or 'elu', got {self.activation!r}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"PilotNetConfig.dropout must be in [0, 1), got {self.dropout}")
        if not self.output_scale > 0:
            raise ValueError(f"PilotNetConfig.output_scale must be positive, got {self.output_scale}")


class PilotNet(nn.Module):
    def __init__(self, config: PilotNetConfig | None = None) -> None:
        super().__init__()
        self.config = config or PilotNetConfig()

        def act() -> nn.Module:
            return nn.ELU(inplace=True) if self.config.activation == "elu" else nn.ReLU(inplace=True)

        self.features = nn.Sequential(
            nn.Conv2d(3, 24, 5, 2),  # 31 x 98
            act(),
            nn.Conv2d(24, 36, 5, 2),  # 14 x 47
            act(),
            nn.Conv2d(36, 48, 5, 2),  # 5 x 22
            act(),
            nn.Conv2d(48, 64, 3),  # 3 x 20
            act(),
            nn.Conv2d(64, 64, 3),  # 1 x 18
            act(),
        )
        self.regressor = nn.Sequential(
            nn.Flatten(),
            nn.Dropout(self.config.dropout),
            nn.Linear(64 * 1 * 18, 100),
            act(),
            nn.Linear(100, 50),
            act(),
            nn.Linear(50, 10),
            act(),
            nn.Linear(10, 1),
        )

    def forward(self, yuv: torch.Tensor) -> torch.Tensor:
        return self.regressor(self.features(yuv / 127.5 - 1.0)) * self.config.output_scale
