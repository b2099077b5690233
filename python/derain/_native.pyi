"""Type stubs for ``derain._native``, the Rust engine (derain-core) built by maturin.

Import it through the package (``from derain import Pipeline``); the native module is private.

Frames are numpy ``uint8`` arrays of shape (H, W) grey, (H, W, 1), (H, W, 3) RGB or (H, W, 4)
RGBA (alpha dropped), of any size whose short side is at least 256 (the contract's frame). OpenCV
frames are BGR: convert them with ``cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)`` first. Strided views
are accepted (gathered into a copy); results own their buffers.

Every call copies its input while holding the GIL, then runs the engine with the GIL released, so
Python threads run inference in parallel. Objects are immutable and safe to share across threads;
nothing keeps global state, so forked workers (PyTorch DataLoader) are safe.

Exceptions (all carry the core's message and a stable ``kind`` string, e.g. ``"image_too_small"``)::

    RuntimeError
     └── DerainError           anything the engine refuses or fails at
          ├── ModelError       model file missing/unreadable/not ONNX/wrong kind for its role
          │    └── ContractError   derain.contract missing, malformed, or disagreeing with the graph
          ├── InputError       a frame or tensor of the wrong type, dtype or shape
          │    └── ImageError  too small for the crop, too many pixels, corrupt, unsupported format
          └── InferenceError   tract failed while running the network
"""

import os
from pathlib import Path
from typing import Any, Literal, TypedDict, final

import numpy as np
import numpy.typing as npt

# What the module holds at run time; the underscored types below exist only for type checkers.
__all__ = [
    "DerainError",
    "ModelError",
    "ContractError",
    "InputError",
    "ImageError",
    "InferenceError",
    "default_contract_json",
    "validate_contract_json",
    "prepare_frame",
    "steering_input",
    "frame_tensor",
    "output_to_image",
    "decode_image",
    "decode_and_prepare",
    "direct_vectors",
    "tract_kernels",
    "FULL_FRAME_GUIDE_RADIUS",
    "FULL_FRAME_GUIDE_EPS",
    "Derainer",
    "Steerer",
    "Pipeline",
]

_Frame = npt.NDArray[np.uint8]
_Tensor = npt.NDArray[np.float32]
_StrPath = str | os.PathLike[str]

#: The guided filter ``Derainer.derain_full`` carries the network's correction to the camera's
#: pixels with: its windows' radius at the contract's frame, and its regulariser (values in [0, 1]).
FULL_FRAME_GUIDE_RADIUS: int
FULL_FRAME_GUIDE_EPS: float

class DerainError(RuntimeError):
    kind: str

class ModelError(DerainError): ...
class ContractError(ModelError): ...
class InputError(DerainError): ...
class ImageError(InputError): ...
class InferenceError(DerainError): ...

def default_contract_json(kind: Literal["derain", "steering"], frames: int = 1) -> str:
    """The canonical contract (docs/contract.md) as the JSON the exporter embeds; ``frames`` > 1
    is a temporal derain model's (input (1, 3 * frames, 256, 256), frames oldest first).

    Raises InputError for an unknown kind, frames 0 or past the largest window (16), or a steering
    model with frames > 1."""

def validate_contract_json(json: str) -> str:
    """Parses and validates contract JSON with the core's rules; returns its canonical JSON.

    Raises ContractError naming the problem."""

def decode_image(data: bytes, max_pixels: int | None = None) -> _Frame:
    """PNG or JPEG bytes decoded by the engine (the service's decoder: JPEG through libjpeg-turbo,
    the library Pillow uses) to an (H, W, 3) uint8 RGB array; grey and RGBA are converted.

    Raises ImageError for corrupt, unsupported or empty data, or more than ``max_pixels`` pixels
    (default: the engine's limit, an 8K frame), InputError for a ``max_pixels`` that is not a positive whole number."""

def decode_and_prepare(data: bytes, max_pixels: int | None = None) -> _Frame:
    """PNG or JPEG bytes to the prepared (256, 256, 3) uint8 frame the way the service takes a frame
    in: only a JPEG's centre square is decoded, then cropped and resized once; the pixels equal
    ``prepare_frame(decode_image(data))``.

    Raises ImageError as ``decode_image`` and ``prepare_frame`` do (corrupt or unsupported data,
    too many pixels, a short side below 256), InputError for a ``max_pixels`` that is not a positive whole number."""

def prepare_frame(frame: _Frame) -> _Frame:
    """Centre crop to a square and triangle resize to (256, 256, 3) uint8 RGB.

    Raises ImageError if the short side is below 256 or the frame exceeds the default pixel
    limit, InputError for a non-uint8 array or an unsupported shape."""

def steering_input(frame256: _Frame) -> _Tensor:
    """PilotNet's input for a prepared (256, 256, 3) frame: road crop rows 100..228, resize to
    66x200, full-range BT.601 YUV on 0..255; float32 of shape (3, 66, 200)."""

def frame_tensor(frame256: _Frame) -> _Tensor:
    """The deraining network's input for a prepared frame: float32 (3, 256, 256), RGB / 255."""

def direct_vectors() -> str:
    """Which vectors the core's direct convolution loops use on this CPU by default: "AVX-512 (16
    lanes)", "AVX2 + FMA (8 lanes)" or "none (tract's lowering)" (``DERAIN_DIRECT_AVX512=0`` turns
    AVX-512 off)."""

def tract_kernels() -> str:
    """Which of tract's matrix kernels this process runs (the core's policy, applied once per
    process as a model load would): "tract's default kernels", "tract's 256-bit FMA kernels (its
    AVX-512 ones off)" or "tract's default kernels (AVX-512, kept on this full-width AVX-512 CPU)"
    (``DERAIN_TRACT_AVX512=1`` or ``TRACT_CPU_ISA`` keep tract's own choice)."""

def output_to_image(output: _Tensor) -> _Frame:
    """A deraining output, (3, 256, 256) or (1, 3, 256, 256) float32, as (256, 256, 3) uint8:
    round(clamp(y, 0, 1) * 255)."""

class _ModelInfo(TypedDict):
    name: str
    path: str
    kind: Literal["derain", "steering"]
    input_name: str
    input_shape: list[int]
    output_name: str
    output_shape: list[int]
    contract: dict[str, Any]
    provenance: Any

class _Timings(TypedDict):
    preprocess: float
    derain: float
    steer_derained: float
    steer_raw: float
    total: float

class _PipelineResult(TypedDict):
    derained: _Frame
    steering_derained_deg: float
    steering_raw_deg: float
    timings: _Timings
    #: ``run_stream`` only: why the stream's history started over at this frame
    #: ("size_changed", "out_of_order"), else None
    history_reset: str | None

@final
class Derainer:
    """A deraining ONNX model (derain_net or PReNet) loaded with tract and checked against its
    contract. Raises ModelError/ContractError at load time; a steering model is refused."""

    def __init__(
        self, path: _StrPath, *, max_pixels: int | None = None, vector_lanes: int | None = None
    ) -> None:
        """``vector_lanes``: the direct convolution loops' lanes per vector, 8 (AVX2) or 16 (AVX-512);
        None is this CPU's default (``direct_vectors()``). ``max_pixels``: the largest frame taken,
        in pixels (default: the engine's limit). Raises InputError for any other ``vector_lanes`` or a
        ``max_pixels`` that is not a positive whole number."""
    @property
    def path(self) -> Path: ...
    def derain(self, frame: _Frame) -> _Frame:
        """Any frame in, the derained (256, 256, 3) uint8 frame out (a temporal model sees the
        frame alone, repeated as its window)."""
    def derain_full(self, frame: _Frame) -> _Frame:
        """Any frame in, the derained frame at its own size out, (H, W, 3) uint8: each square of
        its short side through the network, the correction carried to the camera's pixels by a
        guided filter. Raises ImageError for a frame whose short side is below the contract's
        size or that is over ``max_pixels``."""
    def derain_window(self, frames: list[_Frame]) -> _Frame:
        """The last of ``frames`` consecutive frames (oldest first, ``self.frames`` of them)
        derained with the ones before; each is prepared by the contract. Raises InputError for a
        window of the wrong length."""
    @property
    def frames(self) -> int:
        """How many consecutive frames the model reads: 1, or K for a temporal model."""
    def prepare(self, frame: _Frame) -> _Frame:
        """The contract's crop and resize under this model's pixel limit."""
    def run_tensor(self, tensor: _Tensor) -> _Tensor:
        """The raw network: the contract's input, (1, 3, 256, 256) (or (3, 256, 256); (1, 3K, 256, 256)
        for a temporal model) float32 in, (1, 3, 256, 256) out."""
    def info(self) -> _ModelInfo: ...

@final
class Steerer:
    """A steering ONNX model (PilotNet); a deraining model is refused."""

    def __init__(
        self, path: _StrPath, *, max_pixels: int | None = None, vector_lanes: int | None = None
    ) -> None:
        """``vector_lanes`` as for Derainer."""
    @property
    def path(self) -> Path: ...
    def steer(self, frame: _Frame) -> float:
        """The steering-wheel angle in degrees (positive = right) for any frame."""
    def run_tensor(self, tensor: _Tensor) -> _Tensor:
        """The raw network: (1, 3, 66, 200) (or (3, 66, 200)) YUV float32 in, (1, 1) out."""
    def info(self) -> _ModelInfo: ...

@final
class Pipeline:
    """Derain, then steer on the derained frame and on the raw frame.

    Raises ContractError if the two models' frames do not fit together."""

    def __init__(self, derainer: Derainer, steerer: Steerer) -> None: ...
    @staticmethod
    def load(model: _StrPath, steering_model: _StrPath, *, max_pixels: int | None = None) -> Pipeline: ...
    @property
    def derainer(self) -> Derainer: ...
    @property
    def steerer(self) -> Steerer: ...
    def run(self, frame: _Frame) -> _PipelineResult:
        """One frame alone (a temporal model sees it repeated as its window)."""
    def run_full(self, frame: _Frame) -> _PipelineResult:
        """``run`` with ``derained`` at the frame's own size, (H, W, 3) uint8
        (``Derainer.derain_full``); both angles still read the contract's centre square."""
    def run_stream(self, frame: _Frame) -> _PipelineResult:
        """The next frame of this pipeline's stream: a temporal model derains it with the frames
        ``run_stream`` was given before; a new frame size starts the stream over."""
    def run_window(self, frames: list[_Frame]) -> _PipelineResult:
        """An explicit window of consecutive frames, oldest first, ``frames`` long."""
    def reset(self) -> None:
        """Forget the stream ``run_stream`` has seen; the next frame starts a new one."""
    @property
    def frames(self) -> int:
        """How many consecutive frames the deraining model reads."""
