"""The three networks, built by name from a plain config dict so checkpoints can rebuild them.

``build_model("derain_net", {"width": 32})`` is how the trainer, export and tests make a model; the
config dict is what checkpoints and ONNX provenance record.
"""

from __future__ import annotations

from dataclasses import asdict, fields
from typing import Any

import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from derain.models.derain_net import DerainNet, DerainNetConfig
from derain.models.pilotnet import INPUT_SHAPE as PILOTNET_INPUT_SHAPE
from derain.models.pilotnet import PilotNet, PilotNetConfig
from derain.models.prenet import PReNet, PReNetConfig

__all__ = [
    "DerainNet",
    "DerainNetConfig",
    "MODELS",
    "PReNet",
    "PReNetConfig",
    "PilotNet",
    "PilotNetConfig",
    "build_model",
    "flops_per_frame",
    "input_shape",
    "model_config",
    "model_frames",
    "model_kind",
    "model_name",
    "parameter_count",
]

# name -> (config class, module class, contract kind)
MODELS: dict[str, tuple[type, type[nn.Module], str]] = {
    "derain_net": (DerainNetConfig, DerainNet, "derain"),
    "prenet": (PReNetConfig, PReNet, "derain"),
    "pilotnet": (PilotNetConfig, PilotNet, "steering"),
}


def build_model(name: str, config: dict[str, Any] | None = None) -> nn.Module:
    """Make a model by name; unknown names or config keys are refused with the valid ones listed."""
    if name not in MODELS:
        raise ValueError(f"unknown model {name!r}; choose one of {sorted(MODELS)}")
    config_cls, model_cls, _ = MODELS[name]
    config = dict(config or {})
    known = {f.name for f in fields(config_cls)}
    unknown = sorted(set(config) - known)
    if unknown:
        raise ValueError(f"unknown {name} config keys {unknown}; valid keys are {sorted(known)}")
    return model_cls(config_cls(**config))


def model_name(model: nn.Module) -> str:
    for name, (_, model_cls, _) in MODELS.items():
        if isinstance(model, model_cls):
            return name
    raise ValueError(f"{type(model).__name__} is not one of derain's models {sorted(MODELS)}")


def model_config(model: nn.Module) -> dict[str, Any]:
    return asdict(model.config)


def model_frames(model: nn.Module) -> int:
    """How many consecutive frames the model reads (K of the temporal variant; 1 for the others)."""
    return int(getattr(model.config, "frames", 1))


def model_kind(name: str) -> str:
    """The preprocessing contract's kind for a model: 'derain' or 'steering'."""
    if name not in MODELS:
        raise ValueError(f"unknown model {name!r}; choose one of {sorted(MODELS)}")
    return MODELS[name][2]


def input_shape(kind: str) -> tuple[int, int, int]:
    """The per-frame input shape (C, H, W) of a contract kind."""
    if kind == "derain":
        return (3, 256, 256)
    if kind == "steering":
        return PILOTNET_INPUT_SHAPE
    raise ValueError(f"unknown contract kind {kind!r}; expected 'derain' or 'steering'")


def parameter_count(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def flops_per_frame(model: nn.Module, shape: tuple[int, ...] | None = None) -> int:
    """Floating-point operations (a multiply-add counts as 2) of one forward pass on one frame,
    counted by torch's FlopCounterMode (convolutions and matmuls; elementwise ops are not counted).

    Counted on a copy on the ``meta`` device, so nothing is computed (PReNet's 128 GFLOPs would take
    seconds on a CPU)."""
    name = model_name(model)
    if shape is None:
        channels, height, width = input_shape(model_kind(name))
        shape = (channels * model_frames(model), height, width)
    with torch.device("meta"):
        copy = build_model(name, model_config(model)).eval()
    counter = FlopCounterMode(display=False)
    with torch.no_grad(), counter:
        copy(torch.zeros((1, *shape), device="meta"))
    return int(counter.get_total_flops())
