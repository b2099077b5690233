"""ONNX export with the preprocessing contract and provenance in ``metadata_props``.

An exported file is only written once onnxruntime reproduces PyTorch's output within ``PARITY_ATOL``,
so a model that ships is known to compute what was trained. ``derain export RUN --out FILE`` exports
a training run's checkpoint; ``export_onnx`` is the function behind it (and behind test fixtures).
"""

from __future__ import annotations

import argparse
import io
import json
import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from derain.contract import CONTRACT_KEY, PROVENANCE_KEY
from derain.files import atomic_write_bytes
from derain.models import model_config, model_frames, model_kind, model_name
from derain.provenance import git_commit, utc_now

OPSET = 17
PARITY_ATOL = 1e-4


class ExportError(RuntimeError):
    """The model could not be exported, or its ONNX output disagrees with PyTorch's."""


def load_default_contract(kind: str, frames: int = 1) -> dict[str, Any]:
    """The canonical contract from the Rust core (through the bindings); ``frames`` > 1 for a
    temporal deraining model."""
    try:
        from derain import contract as contract_module
    except ImportError as exc:  # the native module has not been built
        raise ExportError(
            "derain.contract is not available (build the native module with `maturin develop` in "
            f"python/), or pass the contract explicitly: {exc}"
        ) from exc
    return contract_module.default_contract(kind, frames)


def check_output_file(path: str | os.PathLike[str]) -> None:
    """Refuses an ``--out`` that is a folder, before any model is loaded or traced (the rename at the
    end of the write would fail, and name only a temporary file)."""
    if Path(path).is_dir():
        raise ExportError(
            f"--out {os.fspath(path)} is a folder; name the ONNX file to write (e.g. {Path(path) / 'model.onnx'})"
        )


def _input_spec(contract: dict[str, Any]) -> tuple[str, tuple[int, ...], str, tuple[int, ...]]:
    try:
        spec_in, spec_out = contract["input"], contract["output"]
        return spec_in["name"], tuple(spec_in["shape"]), spec_out["name"], tuple(spec_out["shape"])
    except (KeyError, TypeError) as exc:
        raise ExportError(f"malformed contract, missing input/output name or shape: {exc!r}") from exc


def _example_input(kind: str, shape: tuple[int, ...], seed: int) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    x = torch.rand(shape, generator=generator)
    return x * 255.0 if kind == "steering" else x  # the contract's input range


def export_onnx(
    model: nn.Module,
    kind: str,
    path: str | os.PathLike[str],
    provenance: dict[str, Any],
    check: bool = True,
    contract: dict[str, Any] | None = None,
    parity_inputs: int = 2,
) -> dict[str, Any]:
    """Write ``model`` as ONNX to ``path`` (atomically) with contract and provenance metadata.

    ``contract`` defaults to the Rust core's canonical contract for ``kind``. ``provenance`` gets
    ``model``, ``arch``, ``commit`` and ``created`` filled in when absent. With ``check`` the file is
    written only if onnxruntime matches PyTorch within ``PARITY_ATOL`` on ``parity_inputs`` random
    inputs; otherwise ``ExportError`` is raised. Returns a report: the path, the max abs difference,
    the provenance written.
    """
    check_output_file(path)
    if kind not in ("derain", "steering"):
        raise ExportError(f"unknown contract kind {kind!r}; expected 'derain' or 'steering'")
    if contract is not None and not isinstance(contract, dict):
        raise ExportError(f"a contract is a JSON object, got {type(contract).__name__}")
    expected_kind = model_kind(model_name(model))
    if kind != expected_kind:
        raise ExportError(f"{model_name(model)} is a {expected_kind!r} model, not {kind!r}")
    frames = model_frames(model)
    contract = contract if contract is not None else load_default_contract(kind, frames)
    if int(contract.get("frames", 1)) != frames:
        raise ExportError(
            f"{model_name(model)} reads {frames} frame(s), but the contract says {contract.get('frames', 1)}"
        )
    if contract.get("kind") != kind:
        raise ExportError(f"contract kind {contract.get('kind')!r} does not match export kind {kind!r}")
    input_name, shape, output_name, output_shape = _input_spec(contract)

    provenance = dict(provenance)
    provenance.setdefault("model", model_name(model))
    provenance.setdefault("arch", model_config(model))
    provenance.setdefault("commit", git_commit())
    provenance.setdefault("created", utc_now())

    model = model.eval().cpu().float()
    example = _example_input(kind, shape, seed=0)
    with torch.no_grad():
        reference_out = model(example)
    if tuple(reference_out.shape) != output_shape:
        raise ExportError(
            f"{model_name(model)} outputs shape {tuple(reference_out.shape)}, but the contract says "
            f"{output_shape}"
        )

    buffer = io.BytesIO()
    with torch.no_grad(), warnings.catch_warnings():
        # The TorchScript exporter (dynamo=False) is deprecated but makes the plain static graph the
        # parity checks here and in the Rust core are written against; silence its notice.
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(
            model,
            (example,),
            buffer,
            input_names=[input_name],
            output_names=[output_name],
            opset_version=OPSET,
            dynamo=False,
            do_constant_folding=True,
        )

    import onnx

    proto = onnx.load_from_string(buffer.getvalue())
    for key, value in ((CONTRACT_KEY, contract), (PROVENANCE_KEY, provenance)):
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, json.dumps(value, sort_keys=True)
    proto.producer_name = "derain"
    onnx.checker.check_model(proto)
    data = proto.SerializeToString()

    max_diff = None
    if check:
        max_diff = _parity(model, data, kind, shape, input_name, parity_inputs, (example, reference_out))
        if max_diff > PARITY_ATOL:
            raise ExportError(
                f"onnxruntime disagrees with PyTorch by {max_diff:.3g} (limit {PARITY_ATOL}); "
                f"{os.fspath(path)} was not written"
            )
    atomic_write_bytes(Path(path), data)
    return {"path": os.fspath(path), "max_abs_diff": max_diff, "provenance": provenance, "contract": contract}


def _parity(
    model: nn.Module,
    data: bytes,
    kind: str,
    shape: tuple[int, ...],
    input_name: str,
    n: int,
    first: tuple[torch.Tensor, torch.Tensor],
) -> float:
    """Largest absolute difference between onnxruntime and PyTorch over ``n`` random inputs, the
    first of them the export's example (whose PyTorch output is already known)."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    session = ort.InferenceSession(data, options, providers=["CPUExecutionProvider"])
    worst = 0.0
    for seed in range(max(1, n)):
        if seed == 0:
            x, expected = first
        else:
            x = _example_input(kind, shape, seed=seed)
            with torch.no_grad():
                expected = model(x)
        (got,) = session.run(None, {input_name: x.numpy()})
        worst = max(worst, float(np.max(np.abs(got - expected.numpy()))))
    return worst


def read_metadata(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The contract and provenance of an exported file, parsed: ``{"contract": ..., "provenance": ...}``."""
    import onnx

    proto = onnx.load(os.fspath(path), load_external_data=False)
    props = {p.key: p.value for p in proto.metadata_props}
    out = {}
    for name, key in (("contract", CONTRACT_KEY), ("provenance", PROVENANCE_KEY)):
        if key not in props:
            raise ExportError(f"{os.fspath(path)} has no {key} metadata")
        out[name] = json.loads(props[key])
    return out


def export_run(run_dir: Path, out: Path, check: bool = True, contract: dict | None = None) -> dict[str, Any]:
    """Export the model of a training run folder (its final checkpoint) with the run's provenance."""
    from derain.checkpoint import load_run_for_export

    model, provenance = load_run_for_export(run_dir)
    kind = model_kind(model_name(model))
    return export_onnx(model, kind, out, provenance, check=check, contract=contract)


def register(subparsers: argparse._SubParsersAction, name: str, help: str) -> None:
    parser = subparsers.add_parser(name, help=help, description=__doc__.splitlines()[0])
    parser.add_argument(
        "run", type=Path, help="training run folder (made by `derain train` or `train-steering`)"
    )
    parser.add_argument("--out", type=Path, required=True, help="ONNX file to write")
    parser.add_argument("--no-check", action="store_true", help="skip the onnxruntime parity check")
    parser.add_argument(
        "--contract", type=Path, help="contract JSON file to embed (default: the Rust core's canonical one)"
    )
    parser.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    contract = None
    if args.contract is not None:
        try:
            contract = json.loads(args.contract.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ValueError(f"cannot read contract {args.contract}: {exc}") from exc
        if not isinstance(contract, dict):
            raise ValueError(
                f"contract {args.contract}: expected a JSON object, got {type(contract).__name__}"
            )
    check_output_file(args.out)
    report = export_run(args.run, args.out, check=not args.no_check, contract=contract)
    diff = report["max_abs_diff"]
    checked = f"onnxruntime parity {diff:.2e}" if diff is not None else "parity not checked"
    print(f"wrote {report['path']} ({report['provenance']['model']}, {checked})")
    return 0
