"""The steering-feature loss: its differentiable road crop against the core's, its PilotNet against
the exported file, and what the loss is zero and non-zero on."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from derain import contract
from derain.export import export_onnx
from derain.models import build_model
from derain.settings import TrainSettings
from derain.steering_loss import (
    SteeringFeatureLoss,
    SteeringLossError,
    load_pilotnet,
    steering_input,
    with_steering_loss,
)


def _frames(count: int, seed: int = 0) -> np.ndarray:
    """Prepared 256x256 RGB frames with road-like structure: smooth gradients, edges and noise."""
    rng = np.random.default_rng(seed)
    rows, cols = np.mgrid[0:256, 0:256].astype(np.float32)
    frames = []
    for _ in range(count):
        base = 110 + 60 * np.sin(cols / rng.uniform(9, 30)) * (rows > 120) + 0.3 * rows
        edges = 70.0 * ((cols + rng.uniform(-40, 40) - rows * 0.5) % 64 < 6)
        noise = rng.normal(0, 12, (256, 256, 3))
        rgb = (base + edges)[..., None] * np.array([0.9, 1.0, 1.1]) + noise
        frames.append(np.clip(rgb, 0, 255).astype(np.uint8))
    return np.stack(frames)


def _unit(frames: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(frames).permute(0, 3, 1, 2).float() / 255.0


@pytest.fixture(scope="module")
def pilotnet_file(tmp_path_factory):
    torch.manual_seed(3)
    module = build_model("pilotnet", {"output_scale": 20.0}).eval()
    path = tmp_path_factory.mktemp("steer") / "pilotnet.onnx"
    provenance = {"model": "pilotnet", "arch": {"output_scale": 20.0}}
    export_onnx(module, "steering", path, provenance, parity_inputs=1)
    return path, module


def test_the_differentiable_road_crop_matches_the_cores_within_its_8_bit_rounding():
    frames = _frames(3)
    core = np.stack([contract.steering_input(f).reshape(3, 66, 200) for f in frames])
    ours = steering_input(_unit(frames)).numpy()
    assert ours.shape == core.shape
    difference = np.abs(ours - core)
    # the core rounds the resized crop to 8 bits (at most 0.5 per channel, up to ~0.6 after YUV)
    assert difference.max() < 1.5
    assert difference.mean() < 0.35


def test_the_loaded_pilotnet_is_the_exported_one(pilotnet_file):
    path, module = pilotnet_file
    loaded = load_pilotnet(path)
    x = steering_input(_unit(_frames(2, seed=1)))
    with torch.no_grad():
        torch.testing.assert_close(loaded(x), module(x), rtol=1e-5, atol=1e-5)
    assert all(not p.requires_grad for p in loaded.parameters())


def test_the_loss_is_zero_on_the_clear_frame_and_grows_with_the_rain(pilotnet_file):
    loss = SteeringFeatureLoss(load_pilotnet(pilotnet_file[0]))
    clear = _unit(_frames(2, seed=2))
    generator = torch.Generator().manual_seed(0)
    streaks = (torch.rand(clear.shape[0], 1, 256, 256, generator=generator) > 0.97).float()
    light, heavy = (clear + 0.3 * streaks).clamp(0, 1), (clear + 0.8 * streaks).clamp(0, 1)
    assert loss(clear, clear).item() == pytest.approx(0.0, abs=1e-9)
    assert 0 < loss(light, clear).item() < loss(heavy, clear).item()


def test_the_loss_sends_gradients_to_the_derained_frame_only_on_the_road_rows(pilotnet_file):
    loss = SteeringFeatureLoss(load_pilotnet(pilotnet_file[0]))
    clear = _unit(_frames(1, seed=4))
    derained = (clear + 0.05 * torch.randn_like(clear)).clamp(0, 1).requires_grad_(True)
    pixel = lambda y, t: torch.nn.functional.mse_loss(y, t)  # noqa: E731
    total = with_steering_loss(pixel, loss, weight=0.5)(derained, clear)
    total.backward()
    top, bottom = contract.road_rows()
    steering_part = derained.grad.clone()
    derained.grad = None
    pixel(derained, clear).backward()
    only_steering = steering_part - derained.grad
    assert only_steering[..., top:bottom, :].abs().sum() > 0
    assert only_steering[..., :top, :].abs().max() < 1e-12  # rows PilotNet never reads
    assert only_steering[..., bottom:, :].abs().max() < 1e-12


def test_a_missing_or_wrong_steering_model_is_refused_with_its_name(tmp_path):
    with pytest.raises(SteeringLossError, match="no-such.onnx"):
        load_pilotnet(tmp_path / "no-such.onnx")
    derain_file = tmp_path / "derain.onnx"
    module = build_model("derain_net", {"width": 4, "code_channels": 8}).eval()
    export_onnx(module, "derain", derain_file, {"model": "derain_net"}, parity_inputs=1)
    with pytest.raises(SteeringLossError, match="not a PilotNet"):
        load_pilotnet(derain_file)


@pytest.mark.parametrize(
    "settings, message",
    [
        ({"steering_weight": 0.0}, "--steering-weight must be in"),
        ({"steering_weight": 0.1, "model": "prenet"}, "derain_net only"),
        ({"steering_weight": 0.1, "patch_size": 100}, "whole frames"),
        ({"steering_model": "models/pilotnet.onnx"}, "--steering-model applies with --steering-weight or"),
    ],
)
def test_steering_settings_that_cannot_work_are_refused(settings, message):
    with pytest.raises(ValueError, match=message):
        TrainSettings(out="runs/x", **settings).check()


def test_the_training_loss_adds_the_weighted_steering_term_to_the_pixel_loss(pilotnet_file):
    from derain.train import training_loss

    path = str(pilotnet_file[0])
    clear = _unit(_frames(2, seed=5))
    derained = (clear + 0.1 * torch.randn_like(clear)).clamp(0, 1)
    plain = training_loss(TrainSettings(loss="mse"))(derained, clear)
    with_steering = training_loss(TrainSettings(loss="mse", steering_weight=0.5, steering_model=path))
    steering = SteeringFeatureLoss(load_pilotnet(path))(derained, clear)
    assert plain.item() == pytest.approx(torch.nn.functional.mse_loss(derained, clear).item())
    assert with_steering(derained, clear).item() == pytest.approx(
        plain.item() + 0.5 * steering.item(), rel=1e-5
    )
