"""One interface over the three ways to run a model: the Rust engine (tract, through the bindings),
onnxruntime, and PyTorch.

A *derainer* maps a prepared (256, 256, 3) uint8 frame to the derained (256, 256, 3) uint8 frame; a
*steerer* maps a prepared frame to the steering-wheel angle in degrees. Preprocessing and the
output's conversion to pixels are the contract's (``derain.contract``, the Rust core's code) for
every backend, so backends differ only in the engine that runs the network.

``rust`` and ``onnxruntime`` load ONNX files; ``torch`` loads a training run folder (its
checkpoint), because an exported graph has BatchNorm folded away and cannot give back the PyTorch
module.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

BACKENDS = ("rust", "onnxruntime", "torch")


class EngineError(RuntimeError):
    """A model could not be loaded by the chosen backend; the message names the file and why."""


@dataclass
class Engine:
    """A loaded model: ``run(frame256) -> output`` plus where it came from."""

    run: Callable[[np.ndarray], Any]
    backend: str
    source: Path
    provenance: dict[str, Any]
    #: a deraining model on a camera frame at its own size (the Rust engine's ``derain_full``)
    run_full: Callable[[np.ndarray], Any] | None = None


def _contract():
    from derain import contract

    return contract


def _check_file(path: Path, backend: str) -> None:
    if path.is_dir():
        raise EngineError(f"{path}: is a folder; --backend {backend} needs an ONNX file")
    if not path.is_file():
        raise EngineError(f"{path}: no such model file")


def read_provenance(path: Path, kind: str, single_frame: bool = False) -> dict[str, Any]:
    """The ONNX file's provenance, after checking its contract is of ``kind`` (and, with
    ``single_frame``, that it reads one frame)."""
    from derain.export import ExportError, read_metadata

    try:
        meta = read_metadata(path)
    except ExportError as exc:
        raise EngineError(str(exc)) from exc
    except Exception as exc:  # onnx raises DecodeError and friends for a file that is not ONNX
        raise EngineError(f"{path}: not a readable ONNX model ({exc})") from exc
    found = meta["contract"].get("kind")
    if found != kind:
        raise EngineError(f"{path}: its contract is for a {found!r} model, but a {kind!r} model is needed")
    if single_frame:
        _require_single_frame(path, int(meta["contract"].get("frames", 1)))
    return meta["provenance"]


def _require_single_frame(source: Path, frames: int) -> None:
    """An engine here maps one frame to one frame: a temporal model (a window of K frames) is
    refused on every backend alike (the Rust engine would run it on the frame repeated K times, and
    the report would not say so); ``derain experiment temporal`` evaluates it on its windows."""
    if frames != 1:
        raise EngineError(
            f"{source}: a temporal model (it reads {frames} consecutive frames); these engines derain "
            "one frame at a time: evaluate it with `derain experiment temporal --temporal`"
        )


# ---------------------------------------------------------------------------------------------- loaders


def load(path: str | os.PathLike, kind: str, backend: str, threads: int | None = None) -> Engine:
    """Load a ``kind`` ('derain' or 'steering') model for ``backend``."""
    if backend not in BACKENDS:
        raise EngineError(f"unknown backend {backend!r}; choose one of {', '.join(BACKENDS)}")
    if kind not in ("derain", "steering"):
        raise EngineError(f"unknown model kind {kind!r}")
    path = Path(path)
    loader = {"rust": _load_rust, "onnxruntime": _load_onnxruntime, "torch": _load_torch}[backend]
    return loader(path, kind, threads)


def _load_rust(path: Path, kind: str, threads: int | None) -> Engine:
    _check_file(path, "rust")
    provenance = read_provenance(path, kind, single_frame=True)
    try:
        from derain import _native
    except ImportError as exc:
        raise EngineError(
            f"--backend rust needs the bindings (derain._native), which are not built: {exc}"
        ) from exc
    cls_name = "Derainer" if kind == "derain" else "Steerer"
    cls = getattr(_native, cls_name, None)
    if cls is None:
        raise EngineError(
            f"derain._native has no {cls_name}: the bindings were built without it; rebuild them "
            "(scripts/setup.sh) or choose --backend onnxruntime"
        )
    try:
        model = cls(str(path))
    except Exception as exc:  # the bindings raise derain.DerainError subclasses with the core's message
        raise EngineError(f"{path}: the Rust engine refused it: {exc}") from exc
    if kind == "derain":
        return Engine(
            lambda frame: np.asarray(model.derain(frame)),
            "rust",
            path,
            provenance,
            run_full=lambda frame: np.asarray(model.derain_full(frame)),
        )
    return Engine(lambda frame: float(model.steer(frame)), "rust", path, provenance)


def onnxruntime_session(path: Path, threads: int = 1):
    """An onnxruntime CPU session on ``path`` with ``threads`` intra-op threads, run sequentially:
    the reference the Rust engine is compared with (one thread unless told), here and in the
    benchmarks."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = int(threads)
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def _load_onnxruntime(path: Path, kind: str, threads: int | None) -> Engine:
    _check_file(path, "onnxruntime")
    provenance = read_provenance(path, kind, single_frame=True)
    try:
        session = onnxruntime_session(path, int(threads or 1))
    except Exception as exc:
        raise EngineError(f"{path}: onnxruntime cannot load it: {exc}") from exc
    input_name = session.get_inputs()[0].name
    contract = _contract()
    if kind == "derain":

        def derain(frame: np.ndarray) -> np.ndarray:
            (out,) = session.run(None, {input_name: contract.frame_tensor(frame)[None]})
            return contract.output_to_image(out)

        return Engine(derain, "onnxruntime", path, provenance)

    def steer(frame: np.ndarray) -> float:
        (out,) = session.run(None, {input_name: contract.steering_input(frame)[None]})
        return float(np.asarray(out).reshape(-1)[0])

    return Engine(steer, "onnxruntime", path, provenance)


def _load_torch(path: Path, kind: str, threads: int | None) -> Engine:
    import torch

    from derain import checkpoint
    from derain.models import model_kind

    if path.suffix == ".onnx" or path.is_file():
        raise EngineError(
            f"{path}: --backend torch needs a training run folder (with {checkpoint.CHECKPOINT}), "
            "not an ONNX file: an exported graph cannot be turned back into the PyTorch module"
        )
    if threads:
        torch.set_num_threads(int(threads))
    try:
        model, state = checkpoint.load_model(path)
    except checkpoint.RunError as exc:
        raise EngineError(str(exc)) from exc
    found = model_kind(state["model"])
    if found != kind:
        raise EngineError(
            f"{path}: holds a {found!r} model ({state['model']}), but a {kind!r} model is needed"
        )
    if kind == "derain":
        _require_single_frame(path, int(state["arch"].get("frames", 1)))
    provenance = {"model": state["model"], "arch": state["arch"], "epochs": state["epoch"], "run": str(path)}
    contract = _contract()
    if kind == "derain":

        @torch.no_grad()
        def derain(frame: np.ndarray) -> np.ndarray:
            x = torch.from_numpy(contract.frame_tensor(frame))[None]
            return contract.output_to_image(model(x).numpy())

        return Engine(derain, "torch", path, provenance)

    @torch.no_grad()
    def steer(frame: np.ndarray) -> float:
        x = torch.from_numpy(np.asarray(contract.steering_input(frame), dtype=np.float32))[None]
        return float(model(x).reshape(-1)[0])

    return Engine(steer, "torch", path, provenance)
