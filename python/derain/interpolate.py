"""Blend a fine-tuned model with the model it was fine-tuned from, weight by weight (WiSE-FT).

``derain interpolate BASE TUNED --alpha A --out FILE.onnx`` writes the network whose every weight is
``(1 - A) · base + A · tuned``. Fine-tuning on new footage (your own camera, rain of another kind)
gains there and tends to lose a little of what the base model did well; because a fine-tuned network
stays in its base's basin, the straight line between the two passes through models that keep most of
both (Wortsman et al., "Robust fine-tuning of zero-shot models", CVPR 2022). ``A`` = 0 is the base,
1 the fine-tuned model; the blend is exported and checked against onnxruntime like any run.

Both inputs are ONNX files made by ``derain export`` or training run folders, of the same network
with the same weights (they may differ in weightless settings such as the guided output's radius;
the blend takes TUNED's). BatchNorm is blended as the per-channel affine map it computes in eval
mode (scale ``γ/σ``, shift ``β − μ·γ/σ``), not as its four tensors one by one: the blend of two
BatchNorms is then exactly the blend of what they do to a feature map.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any

import torch
from torch import nn

from derain.models import build_model, model_kind


class InterpolateError(ValueError):
    """The two models cannot be blended (and the message names the file and the reason)."""


def load_any(path: Path) -> tuple[nn.Module, dict[str, Any], dict[str, Any] | None]:
    """The model at ``path`` (an exported ONNX file or a finished run folder) in eval mode, its
    provenance, and the contract the file carries (None for a run folder)."""
    path = Path(path)
    if path.is_dir():
        from derain.checkpoint import load_run_for_export

        model, provenance = load_run_for_export(path)
        return model.eval(), provenance, None
    if not path.is_file():
        raise InterpolateError(f"{path}: no such ONNX file or run folder")
    from derain.export import read_metadata
    from derain.models.from_onnx import load_onnx_weights, onnx_provenance

    provenance = onnx_provenance(path)
    try:
        model = build_model(provenance["model"], provenance.get("arch"))
    except (KeyError, TypeError, ValueError) as exc:
        raise InterpolateError(
            f"{path}: its provenance names no network this package builds ({exc})"
        ) from exc
    # a BatchNorm the export folded into its convolution comes back as ``x + bias`` in eval mode
    load_onnx_weights(model, path)
    return model.eval(), provenance, read_metadata(path)["contract"]


@torch.no_grad()
def batch_norms_as_affine(model: nn.Module) -> nn.Module:
    """Rewrites every BatchNorm of ``model`` (in place) so that its eval-mode output, unchanged, is
    ``x · weight + bias`` with neutral running statistics (mean 0, variance 1 − eps)."""
    for module in model.modules():
        if isinstance(module, nn.modules.batchnorm._BatchNorm) and module.track_running_stats:
            if not module.affine:
                raise InterpolateError(f"a BatchNorm without affine parameters cannot be blended ({module})")
            weight = module.weight * module.running_var.add(module.eps).rsqrt()
            bias = module.bias - module.running_mean * weight
            module.weight.copy_(weight)
            module.bias.copy_(bias)
            module.running_mean.zero_()
            module.running_var.fill_(1.0 - module.eps)
    return model


@torch.no_grad()
def blend_weights(base: nn.Module, tuned: nn.Module, alpha: float) -> nn.Module:
    """``tuned`` with every floating-point weight replaced by ``(1 - alpha) · base + alpha · tuned``
    (both rewritten by :func:`batch_norms_as_affine` first); returns ``tuned``."""
    _check_alpha(alpha)
    base_state = batch_norms_as_affine(base).state_dict()
    tuned_state = batch_norms_as_affine(tuned).state_dict()
    if base_state.keys() != tuned_state.keys():
        only = sorted(base_state.keys() ^ tuned_state.keys())
        raise InterpolateError(f"the two networks' weights differ: {', '.join(only[:5])}")
    blended = {}
    for key, value in tuned_state.items():
        other = base_state[key]
        if other.shape != value.shape:
            raise InterpolateError(
                f"{key} has shape {tuple(other.shape)} in the base, {tuple(value.shape)} tuned"
            )
        blended[key] = torch.lerp(other, value, alpha) if value.is_floating_point() else value
    tuned.load_state_dict(blended)
    return tuned.eval()


def interpolate(
    base_path: Path, tuned_path: Path, alpha: float, out: Path, check: bool = True
) -> dict[str, Any]:
    """Blends the two models and exports the result to ``out``; returns the export's report."""
    from derain.export import check_output_file, export_onnx
    from derain.train import same_weights

    _check_alpha(alpha)  # before the two models are loaded
    check_output_file(out)
    base, base_provenance, base_contract = load_any(base_path)
    tuned, provenance, contract = load_any(tuned_path)
    if base_provenance.get("model") != provenance.get("model") or not same_weights(
        base_provenance.get("arch"), provenance.get("arch")
    ):
        raise InterpolateError(
            f"{base_path} holds {base_provenance.get('model')} {base_provenance.get('arch')}, "
            f"{tuned_path} holds {provenance.get('model')} {provenance.get('arch')}: not the same weights"
        )
    if base_contract is not None and contract is not None and base_contract != contract:
        raise InterpolateError(f"{base_path} and {tuned_path} carry different preprocessing contracts")
    model = blend_weights(base, tuned, alpha)
    provenance = {
        **{k: v for k, v in provenance.items() if k not in ("commit", "created", "metrics")},
        "run": f"{provenance.get('run')} blended with {base_provenance.get('run')}",
        "interpolation": {
            "alpha": alpha,
            "base": os.fspath(base_path),
            "base_run": base_provenance.get("run"),
            "base_arch": base_provenance.get("arch"),
            "tuned": os.fspath(tuned_path),
            "tuned_run": provenance.get("run"),
        },
    }
    kind = model_kind(provenance["model"])
    return export_onnx(model, kind, out, provenance, check=check, contract=contract or base_contract)


def _check_alpha(alpha: float) -> None:
    if not 0.0 <= alpha <= 1.0:  # NaN too
        raise InterpolateError(f"--alpha must be in [0, 1], got {alpha}")


def register(subparsers: argparse._SubParsersAction, name: str, help: str) -> None:
    parser = subparsers.add_parser(name, help=help, description=__doc__.splitlines()[0])
    parser.add_argument(
        "base", type=Path, help="the model fine-tuning started from (ONNX file or run folder)"
    )
    parser.add_argument("tuned", type=Path, help="the fine-tuned model (ONNX file or run folder)")
    parser.add_argument(
        "--alpha", type=float, required=True, help="share of the fine-tuned weights: 0 = base, 1 = tuned"
    )
    parser.add_argument("--out", type=Path, required=True, help="ONNX file to write")
    parser.add_argument("--no-check", action="store_true", help="skip the onnxruntime parity check")
    parser.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    report = interpolate(args.base, args.tuned, args.alpha, args.out, check=not args.no_check)
    diff = report["max_abs_diff"]
    checked = f"onnxruntime parity {diff:.2e}" if diff is not None else "parity not checked"
    print(f"wrote {report['path']} (alpha {args.alpha}: {report['provenance']['run']}, {checked})")
    return 0
