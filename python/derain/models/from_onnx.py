"""An exported model's weights back in its PyTorch module, so a shipped ONNX file can be fine-tuned.

``derain train --init-from models/derain.onnx`` starts from the model the service runs, on your own
recordings, when its run folder (the checkpoint) is not at hand. The file's provenance names the
network and its config; every weight the exporter kept under its module name is copied as it is.

The exporter folds a ``BatchNorm`` that follows a ``Conv`` into the convolution (weights
``W·γ/σ``, bias ``β − μ·γ/σ``), so those BatchNorms' own parameters are gone from the file. The
convolution gets the folded weights and its BatchNorm becomes ``x + bias`` in eval mode; then
:func:`calibrate_folded_batch_norms` gives each such BatchNorm the mean and spread of its input on
real frames, so that in training mode too (batch statistics) it starts as ``x + bias``, and the
fine-tuning starts from the exported model's outputs instead of from a renormalised network.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn


class OnnxWeightsError(ValueError):
    """The ONNX file cannot give this module its weights (and says which file and why)."""


def onnx_provenance(path: Path) -> dict[str, Any]:
    """The provenance an exported model carries (network, config, data, training budget)."""
    from derain.export import read_metadata

    try:
        return read_metadata(path)["provenance"]
    except Exception as exc:  # ExportError (no metadata), onnx's DecodeError, OSError, bad JSON
        raise OnnxWeightsError(f"{path}: no provenance to fine-tune from ({exc})") from exc


def load_onnx_weights(model: nn.Module, path: Path) -> list[str]:
    """Copies the weights of the ONNX file at ``path`` into ``model`` (same network and config);
    returns the names of the BatchNorms whose statistics say nothing of their input (those the
    export folded into a convolution, set here to neutral statistics, and a blend's: see
    :func:`neutral_batch_norms`), which :func:`calibrate_folded_batch_norms` then fits to data."""
    import onnx
    from onnx import numpy_helper

    proto = onnx.load(str(path), load_external_data=False)
    arrays = {t.name: numpy_helper.to_array(t) for t in proto.graph.initializer}
    # The exporter stores equal tensors once and names the others as Identity nodes of it: a blend
    # (`derain interpolate`, the shipped model of 2026-12-22) has every BatchNorm's statistics at
    # mean 0 and variance 1 - eps, the same tensors in every layer of a width.
    for node in proto.graph.node:
        if node.op_type == "Identity" and node.input and node.input[0] in arrays:
            arrays.setdefault(node.output[0], arrays[node.input[0]])
    state = model.state_dict()
    new: dict[str, torch.Tensor] = {}

    def put(key: str, value: np.ndarray) -> None:
        if tuple(state[key].shape) != tuple(value.shape):
            raise OnnxWeightsError(
                f"{path}: {key} has shape {tuple(value.shape)}, this model's {tuple(state[key].shape)}"
            )
        new[key] = torch.from_numpy(np.array(value)).to(state[key].dtype)  # a writable copy

    for key in state:
        if key in arrays:
            put(key, arrays[key])

    modules = dict(model.named_modules())
    for node in proto.graph.node:
        if node.op_type != "Conv" or len(node.input) < 2 or node.input[1] not in arrays:
            continue
        conv_name = _module_name(node.name)
        if conv_name is None or f"{conv_name}.weight" in new:
            continue
        bn_name = _successor(conv_name)
        conv, bn = modules.get(conv_name), modules.get(bn_name)
        if not isinstance(conv, nn.Conv2d) or not isinstance(bn, nn.BatchNorm2d):
            raise OnnxWeightsError(
                f"{path}: node {node.name} matches no convolution + BatchNorm of this model"
            )
        put(f"{conv_name}.weight", arrays[node.input[1]])
        bias = arrays[node.input[2]] if len(node.input) > 2 and node.input[2] in arrays else None
        channels = bn.num_features
        bias = np.zeros(channels, np.float32) if bias is None else bias
        if conv.bias is not None:  # the folded bias belongs to the BatchNorm's shift below
            new[f"{conv_name}.bias"] = torch.zeros_like(state[f"{conv_name}.bias"])
        # eval mode: (x - 0) / sqrt(1 - eps + eps) * 1 + bias = x + bias
        put(f"{bn_name}.weight", np.ones(channels, np.float32))
        put(f"{bn_name}.bias", bias.astype(np.float32))
        put(f"{bn_name}.running_mean", np.zeros(channels, np.float32))
        put(f"{bn_name}.running_var", np.full(channels, 1.0 - bn.eps, np.float32))

    missing = [k for k in state if k not in new and not k.endswith("num_batches_tracked")]
    if missing:
        raise OnnxWeightsError(
            f"{path}: holds no weights for {', '.join(missing[:5])}{' ...' if len(missing) > 5 else ''}"
        )
    model.load_state_dict({**state, **new})
    # the folded ones were given neutral statistics above, so this finds them with a blend's
    return neutral_batch_norms(model)


def neutral_batch_norms(model: nn.Module) -> list[str]:
    """The BatchNorms whose running statistics are the neutral mean 0, variance 1 - eps that
    ``derain interpolate`` writes (its blend keeps each BatchNorm as the affine map ``weight · x +
    bias`` it computes in eval mode). Their statistics say nothing of their input: in training mode,
    normalised by the batch's own, such a network computes something else entirely, so they are
    calibrated to data, as the folded ones (which :func:`load_onnx_weights` gives these statistics)
    are. No BatchNorm fitted to data has exactly these."""
    names = []
    for name, module in model.named_modules():
        if isinstance(module, nn.modules.batchnorm._BatchNorm) and module.track_running_stats:
            neutral_var = torch.full_like(module.running_var, 1.0 - module.eps)
            if not module.running_mean.any() and torch.equal(module.running_var, neutral_var):
                names.append(name)
    return names


@torch.no_grad()
def calibrate_folded_batch_norms(model: nn.Module, folded: list[str], batches: Iterable[torch.Tensor]) -> int:
    """Gives each named BatchNorm (a folded one, ``x + bias`` in eval mode, or a blend's, ``scale · x
    + shift``) its input's per-channel mean and spread over ``batches`` as running statistics, and
    the scale and shift that keep its eval-mode map exactly what it was, so that in training mode
    (normalised by the batch) it computes about the same. Returns the frames seen."""
    modules = dict(model.named_modules())
    sums: dict[str, list[torch.Tensor]] = {name: [] for name in folded}
    hooks = [
        modules[name].register_forward_pre_hook(
            lambda _m, args, name=name: sums[name].append(_channel_moments(args[0]))
        )
        for name in folded
    ]
    was_training = model.training
    model.eval()
    frames = 0
    try:
        for batch in batches:
            model(batch)
            frames += batch.shape[0]
    finally:
        for hook in hooks:
            hook.remove()
        model.train(was_training)
    if frames == 0:
        return 0
    for name in folded:
        bn = modules[name]
        moments = torch.stack(sums[name]).mean(0)
        mean, var = moments[0], (moments[1] - moments[0] ** 2).clamp_min(bn.eps * 4)
        # the eval-mode map before, x · scale + shift (a folded one: scale 1, shift its bias)
        scale = bn.weight.detach() * (bn.running_var + bn.eps).rsqrt()
        shift = bn.bias.detach() - bn.running_mean * scale
        bn.running_mean.copy_(mean)
        bn.running_var.copy_(var - bn.eps)
        bn.weight.copy_(scale * var.sqrt())
        bn.bias.copy_(shift + scale * mean)
    return frames


def _channel_moments(x: torch.Tensor) -> torch.Tensor:
    """Per-channel E[x] and E[x²] of an N×C×H×W batch, as a 2×C tensor."""
    x = x.float()
    return torch.stack([x.mean((0, 2, 3)), (x * x).mean((0, 2, 3))])


def _module_name(node_name: str) -> str | None:
    """The module a node came from, from the exporter's scopes: ``/encoder.1/encoder.1.0/Conv`` ->
    ``encoder.1.0``, ``/fuse.5/mix/mix.0/Conv`` -> ``fuse.5.mix.0`` (a container's children are
    named after it, a submodule's relative to its parent)."""
    scopes = [p for p in node_name.split("/") if p][:-1]
    path: list[str] = []
    for scope in scopes:
        if path and scope.startswith(path[-1] + "."):
            path[-1] = scope
        else:
            path.append(scope)
    return ".".join(path) or None


def _successor(module_name: str) -> str:
    """The next module of the same ``nn.Sequential``: ``encoder.1.0`` -> ``encoder.1.1``."""
    head, _, index = module_name.rpartition(".")
    return f"{head}.{int(index) + 1}" if index.isdigit() else f"{module_name}.1"
