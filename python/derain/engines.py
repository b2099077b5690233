"""One interface over the three ways to run a deraining network: tract (Rust), onnxruntime, PyTorch.

Every engine turns any uint8 camera frame into the derained (256, 256, 3) uint8 frame, and every
one uses the Rust core's contract for the crop, resize and 8-bit conversion, so the engines differ
only in the network's arithmetic. That is what makes one evaluation table per engine comparable.

- ``rust``: ``derain.Derainer`` over an ONNX file (the service's code path, end to end).
- ``onnxruntime``: the same ONNX file in onnxruntime (one intra-op thread unless told otherwise).
- ``torch``: the PyTorch module of a training run folder (``runs/NAME``, see ``derain.checkpoint``).
  The ONNX graph has its BatchNorms folded into the convolutions, so a run folder, not the ONNX file,
  is the faithful source of the PyTorch model.

The rust and onnxruntime engines release the GIL while they compute, so callers may use threads.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Protocol

import numpy as np

BACKENDS = ("rust", "onnxruntime", "torch")


class EngineError(ValueError):
    """A model cannot be run by the chosen engine (wrong kind of file, non-canonical contract)."""


class DerainEngine(Protocol):
    name: str
    #: Whether several Python threads may call ``derain`` at once and actually run in parallel.
    thread_parallel: bool

    def derain(self, frame: np.ndarray) -> np.ndarray:
        """Any uint8 frame (HxW, HxWx{1,3,4}) in, the derained (256, 256, 3) uint8 frame out."""
        ...


class RustEngine:
    name = "rust"
    thread_parallel = True

    def __init__(self, model: str | os.PathLike[str]) -> None:
        from derain import _native

        self._derainer = _native.Derainer(_onnx_file(model, self.name))

    def derain(self, frame: np.ndarray) -> np.ndarray:
        return self._derainer.derain(frame)


class OnnxRuntimeEngine:
    name = "onnxruntime"
    thread_parallel = True

    def __init__(self, model: str | os.PathLike[str], threads: int = 1) -> None:
        import onnxruntime as ort

        path = _onnx_file(model, self.name)
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        try:
            self._session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own untyped errors for unreadable graphs
            raise EngineError(f"onnxruntime cannot load {path}: {exc}") from exc
        _require_canonical_contract(path, self._session.get_modelmeta().custom_metadata_map)
        self._input = self._session.get_inputs()[0].name

    def derain(self, frame: np.ndarray) -> np.ndarray:
        from derain import contract

        tensor = contract.frame_tensor(contract.prepare_frame(frame))[None]
        (output,) = self._session.run(None, {self._input: tensor})
        return contract.output_to_image(output)


class TorchEngine:
    name = "torch"
    # torch runs its own intra-op threads; Python threads on top only contend with them.
    thread_parallel = False

    def __init__(self, run_dir: str | os.PathLike[str], threads: int | None = None) -> None:
        import torch

        from derain.checkpoint import load_model

        run_dir = Path(run_dir)
        if not run_dir.is_dir():
            raise EngineError(
                f"the torch backend needs a training run folder (runs/NAME with checkpoint.pt), not {run_dir}"
            )
        if threads is not None:
            torch.set_num_threads(threads)
        model, _config = load_model(run_dir)
        self._model = model.eval().cpu().float()
        self._torch = torch

    def derain(self, frame: np.ndarray) -> np.ndarray:
        from derain import contract

        tensor = self._torch.from_numpy(contract.frame_tensor(contract.prepare_frame(frame))[None])
        with self._torch.no_grad():
            output = self._model(tensor).numpy()
        return contract.output_to_image(output)


def make_engine(backend: str, model: str | os.PathLike[str], threads: int | None = None) -> DerainEngine:
    """The engine named ``backend`` over ``model`` (an ONNX file, or a run folder for torch)."""
    if backend == "rust":
        return RustEngine(model)
    if backend == "onnxruntime":
        return OnnxRuntimeEngine(model, threads=threads or 1)
    if backend == "torch":
        return TorchEngine(model, threads=threads)
    raise EngineError(f"unknown backend {backend!r}; choose one of {', '.join(BACKENDS)}")


def _onnx_file(model: str | os.PathLike[str], backend: str) -> Path:
    path = Path(model)
    if path.is_dir():
        raise EngineError(f"the {backend} backend needs an ONNX file, but {path} is a folder")
    if not path.exists():
        raise FileNotFoundError(f"model file not found: {path}")
    return path


def _require_canonical_contract(path: Path, metadata: dict[str, str]) -> None:
    """The Python-side engines apply the core's *default* contract; a model exported with another
    one would be fed wrongly, so it is refused (the rust engine reads any valid contract)."""
    from derain import contract

    raw = metadata.get(contract.CONTRACT_KEY)
    if raw is None:
        raise EngineError(f"{path} has no {contract.CONTRACT_KEY} in its ONNX metadata_props")
    import derain

    try:
        canonical = derain.validate_contract_json(raw)
    except derain.ContractError as exc:
        raise EngineError(f"{path}: {exc}") from exc
    if canonical != contract.default_contract_json("derain"):
        raise EngineError(
            f"{path} carries a non-default derain contract; only the rust backend applies it "
            f"(use --backend rust)"
        )
