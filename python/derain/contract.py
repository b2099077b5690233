"""The preprocessing contract from Python: the Rust core's one definition, reached through the bindings.

Training, export, evaluation and the service must turn a camera frame into network input in exactly
the same way, so nothing here re-implements the contract (docs/contract.md); every function calls
``derain._native``, the code the service runs. The functions release the GIL and keep no global
state, so they are safe in threads and in forked DataLoader workers.

Errors are the engine's exception classes (``derain.InputError``, ``derain.ImageError``, ...; all
subclasses of ``derain.DerainError``, itself a ``RuntimeError``), carrying the core's message.
"""

from __future__ import annotations

import json
from typing import Any, Literal

import numpy as np

try:
    from derain import _native
except ImportError as exc:  # pragma: no cover - only before the bindings are built
    raise ImportError(
        "derain's Rust bindings (derain._native) are not built; run `maturin develop` in python/ "
        "or `pip install -e python` from the repository root"
    ) from exc

#: The ONNX ``metadata_props`` key holding the contract JSON.
CONTRACT_KEY = "derain.contract"
#: The ONNX ``metadata_props`` key holding the provenance JSON.
PROVENANCE_KEY = "derain.provenance"

ContractKind = Literal["derain", "steering"]


def default_contract(kind: ContractKind, frames: int = 1) -> dict[str, Any]:
    """The canonical contract of a deraining or steering model, as the exporter writes it;
    ``frames`` > 1 is a temporal deraining model's (a window of that many frames, oldest first)."""
    return json.loads(default_contract_json(kind, frames))


def default_contract_json(kind: ContractKind, frames: int = 1) -> str:
    """The canonical contract as the exact JSON string the core writes and parses."""
    return _native.default_contract_json(kind, frames)


def road_rows() -> tuple[int, int]:
    """The rows of a prepared 256x256 frame that PilotNet reads (the steering contract's road
    crop), as ``(top, bottom)``, bottom exclusive: ``frame[top:bottom]``."""
    crop = default_contract("steering")["road_crop"]
    return int(crop["top"]), int(crop["top"]) + int(crop["height"])


def prepare_frame(frame: np.ndarray) -> np.ndarray:
    """A camera frame (uint8 HxW, HxWx1, HxWx3 RGB or HxWx4 RGBA, any size at least 256 on its
    short side) centre-cropped and resized to the contract's (256, 256, 3) uint8 RGB frame."""
    return _native.prepare_frame(frame)


def steering_input(frame256: np.ndarray) -> np.ndarray:
    """PilotNet's input for a prepared (256, 256, 3) uint8 frame: the road crop resized to 66x200
    and converted to full-range BT.601 YUV, as float32 of shape (3, 66, 200) on 0..255."""
    return _native.steering_input(frame256)


def frame_tensor(frame256: np.ndarray) -> np.ndarray:
    """The deraining network's input for a prepared frame: float32 (3, 256, 256) RGB in [0, 1]."""
    return _native.frame_tensor(frame256)


def output_to_image(output: np.ndarray) -> np.ndarray:
    """The deraining network's output ((3, 256, 256) or (1, 3, 256, 256) float32) as the contract's
    8-bit frame: round(clamp(y, 0, 1) * 255), (256, 256, 3) uint8."""
    return _native.output_to_image(output)
