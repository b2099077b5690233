"""Tiny random-initialised models of the real architectures, exported once per test session.

Shared by the binding, parity, evaluation and video tests: each exports through
``derain.export.export_onnx`` (which embeds the Rust core's contract), so the files are exactly what
a trained run would ship, only small.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from derain.export import export_onnx
from derain.models import build_model

#: Architectures small enough for tests on two cores; same graph shapes as the shipped models.
TINY_CONFIGS: dict[str, tuple[str, str, dict]] = {
    "derain_net": ("derain", "derain_net", {"width": 4, "code_channels": 8}),
    "derain_net_wide": ("derain", "derain_net", {"width": 16, "code_channels": 16}),
    "prenet": ("derain", "prenet", {"stages": 2, "channels": 8, "residual_blocks": 1}),
    "pilotnet": ("steering", "pilotnet", {}),
    # the product variant at initialisation: exactly the identity
    "derain_residual": ("derain", "derain_net", {"width": 4, "code_channels": 8, "residual": True}),
}


@dataclass
class TinyModel:
    path: Path
    module: torch.nn.Module
    kind: str


def export_tiny(directory: Path, key: str, seed: int = 0) -> TinyModel:
    kind, name, config = TINY_CONFIGS[key]
    torch.manual_seed(seed)
    module = build_model(name, config).eval()
    path = directory / f"{key}.onnx"
    export_onnx(module, kind, path, {"scheme": "test", "seed": seed}, parity_inputs=1)
    return TinyModel(path=path, module=module, kind=kind)
