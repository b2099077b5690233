"""A loss that asks the deraining network to keep what the steering network reads.

Pixel losses spend their effort where the frame differs most (the sky, bright streaks), and two
derained frames at the same PSNR can steer PilotNet differently: the candidates fine-tuned on real
footage were better on every image number and still steered 0.03-0.05° worse on the simulator's
rain. ``derain train --steering-weight W`` adds, to the pixel loss, the frozen PilotNet's reading of
the derained frame against its reading of the clear one: each convolution's activations (squared
error over the clear frame's own energy, so every layer counts alike whatever its scale) and the
steering angle (in units of the network's output scale). It needs no steering labels, so it works on
real footage and on clear→clear pairs alike. (Johnson et al.'s perceptual loss, with the task's own
network as the feature extractor.)

The steering network sees the frame through the steering contract: the road crop, a triangle-filter
resize to 66×200 and BT.601 YUV. :func:`steering_input` is the differentiable twin of the core's
``steering_input`` (``derain.contract.steering_input``); the training needs gradients through it,
the core does not, and ``tests/test_steering_loss.py`` holds the two together.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

#: full-range BT.601 RGB -> YUV on 0..255 values (the core's ``Contract::steering_input``)
_YUV = torch.tensor(
    [
        [0.299, 0.587, 0.114],
        [-0.168736, -0.331264, 0.5],
        [0.5, -0.418688, -0.081312],
    ]
)
_YUV_OFFSET = torch.tensor([0.0, 128.0, 128.0])


class SteeringLossError(ValueError):
    """The steering model for the loss cannot be used (and says which file and why)."""


def steering_input(frames: torch.Tensor) -> torch.Tensor:
    """PilotNet's input for prepared frames (N×3×256×256 RGB on 0..1), differentiably: the road crop,
    resized with the triangle (antialiased bilinear) filter to the contract's input size, as planar
    YUV on 0..255. The core rounds the resized crop to 8 bits; this keeps the fractions."""
    from derain import contract

    steering = contract.default_contract("steering")
    crop = steering["road_crop"]
    _, _, height, width = steering["input"]["shape"]
    road = frames[
        ..., crop["top"] : crop["top"] + crop["height"], crop["left"] : crop["left"] + crop["width"]
    ]
    resized = nn.functional.interpolate(
        road.float() * 255.0, size=(height, width), mode="bilinear", antialias=True, align_corners=False
    ).clamp(0.0, 255.0)
    matrix, offset = _YUV.to(resized.device), _YUV_OFFSET.to(resized.device)
    return torch.einsum("yc,nchw->nyhw", matrix, resized) + offset[:, None, None]


def load_pilotnet(path: str | Path) -> nn.Module:
    """The exported steering model at ``path`` as a frozen PyTorch PilotNet in eval mode."""
    from derain.models.from_onnx import OnnxWeightsError, load_onnx_weights, onnx_provenance
    from derain.models.pilotnet import PilotNet, PilotNetConfig

    path = Path(path)
    if not path.is_file():
        raise SteeringLossError(f"{path}: no such steering model (--steering-model)")
    try:
        provenance = onnx_provenance(path)
    except OnnxWeightsError as exc:
        raise SteeringLossError(str(exc)) from exc
    if provenance.get("model") != "pilotnet":
        raise SteeringLossError(f"{path}: is a {provenance.get('model')!r} model, not a PilotNet")
    arch = dict(provenance.get("arch") or {})
    model = PilotNet(PilotNetConfig(**arch))
    try:
        load_onnx_weights(model, path)
    except OnnxWeightsError as exc:
        raise SteeringLossError(str(exc)) from exc
    model.eval()
    for parameter in model.parameters():
        parameter.requires_grad_(False)
    return model


class SteeringFeatureLoss(nn.Module):
    """The frozen steering network's disagreement between a derained frame and the clear frame:
    the mean over its convolutions of ``|f(y) - f(t)|² / |f(t)|²`` plus the squared steering error in
    output-scale units, each term averaged over the batch."""

    def __init__(self, pilotnet: nn.Module) -> None:
        super().__init__()
        self.pilotnet = pilotnet

    def readings(self, frames: torch.Tensor) -> list[torch.Tensor]:
        """Every convolution's activations and, last, the steering angle over the output scale."""
        x = steering_input(frames) / 127.5 - 1.0
        readings = []
        for layer in self.pilotnet.features:
            x = layer(x)
            if not isinstance(layer, nn.Conv2d):  # after each activation
                readings.append(x)
        readings.append(self.pilotnet.regressor(x))  # the angle over the output scale
        return readings

    def forward(self, derained: torch.Tensor, clear: torch.Tensor) -> torch.Tensor:
        self.pilotnet.eval()  # no dropout: the judge's own reading, whatever mode the caller is in
        with torch.no_grad():
            targets = self.readings(clear.float())
        outputs = self.readings(derained.float())
        terms = []
        for out, target in zip(outputs[:-1], targets[:-1], strict=True):
            energy = target.pow(2).mean() + 1e-6
            terms.append((out - target).pow(2).mean() / energy)
        features = torch.stack(terms).mean()
        angle = (outputs[-1] - targets[-1]).pow(2).mean()
        return features + angle


def with_steering_loss(pixel_loss, steering: SteeringFeatureLoss, weight: float):
    """``pixel_loss(y, t) + weight · steering(y, t)``: the training loss of ``--steering-weight``;
    ``steering`` is already on the batches' device (``train.training_loss`` puts it there)."""

    def loss(y: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return pixel_loss(y, t) + weight * steering(y, t)

    return loss
