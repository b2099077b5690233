"""PReNet (Ren et al. 2019, "Progressive Image Deraining Networks"), the paper's baseline.

Six recurrent stages share one set of weights. Each stage convolves the rainy image concatenated with
the current estimate, updates a convolutional LSTM, runs five residual blocks at 32 channels and maps
back to RGB as a residual on the rainy input. About 169k parameters, as in the original. Input and
output are RGB in [0, 1] (the contract clamps the output).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F


@dataclass(frozen=True)
class PReNetConfig:
    stages: int = 6
    channels: int = 32
    residual_blocks: int = 5

    def __post_init__(self) -> None:
        for name in ("stages", "channels", "residual_blocks"):
            if getattr(self, name) < 1:
                raise ValueError(f"PReNetConfig.{name} must be >= 1, got {getattr(self, name)}")


class PReNet(nn.Module):
    def __init__(self, config: PReNetConfig | None = None) -> None:
        super().__init__()
        self.config = config or PReNetConfig()
        c = self.config.channels
        self.entry = nn.Sequential(nn.Conv2d(6, c, 3, 1, 1), nn.ReLU(inplace=True))
        # One convolution for the four LSTM gates (input, forget, cell, output) equals four separate ones.
        self.gates = nn.Conv2d(2 * c, 4 * c, 3, 1, 1)
        self.residual = nn.ModuleList(
            nn.Sequential(
                nn.Conv2d(c, c, 3, 1, 1),
                nn.ReLU(inplace=True),
                nn.Conv2d(c, c, 3, 1, 1),
                nn.ReLU(inplace=True),
            )
            for _ in range(self.config.residual_blocks)
        )
        self.exit = nn.Conv2d(c, 3, 3, 1, 1)

    def forward(self, rainy: torch.Tensor) -> torch.Tensor:
        c = self.config.channels
        estimate = rainy
        # The LSTM state starts at zero. Rather than materialising zero tensors (which an ONNX export
        # would bake in as frame-sized constants), the first stage uses only the gate weights that
        # see the entry features, and drops the forget term.
        hidden: torch.Tensor | None = None
        cell: torch.Tensor | None = None
        for _ in range(self.config.stages):
            x = self.entry(torch.cat([rainy, estimate], dim=1))
            if hidden is None or cell is None:
                gates = F.conv2d(x, self.gates.weight[:, :c], self.gates.bias, padding=1)
            else:
                gates = self.gates(torch.cat([x, hidden], dim=1))
            i, f, g, o = torch.split(gates, c, dim=1)
            update = torch.sigmoid(i) * torch.tanh(g)
            cell = update if cell is None else torch.sigmoid(f) * cell + update
            hidden = torch.sigmoid(o) * torch.tanh(cell)
            x = hidden
            for block in self.residual:
                x = torch.relu(block(x) + x)
            estimate = self.exit(x) + rainy
        return estimate
