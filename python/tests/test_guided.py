"""The guided output: the box means, what the filter keeps and drops, and the network option."""

from __future__ import annotations

import pytest
import torch
from torch.nn import functional as F

from derain.models import DerainNet, DerainNetConfig
from derain.models.guided import box_mean, downsample2, guided_correction, upsample2_bilinear


def naive_box_mean(x: torch.Tensor, radius: int) -> torch.Tensor:
    """The window mean by definition: every pixel's window, cut at the frame's edges."""
    n, c, h, w = x.shape
    out = torch.empty_like(x)
    for i in range(h):
        for j in range(w):
            window = x[..., max(0, i - radius) : i + radius + 1, max(0, j - radius) : j + radius + 1]
            out[..., i, j] = window.mean(dim=(-2, -1))
    return out


@pytest.mark.parametrize("radius", [1, 2, 5])
def test_box_mean_is_the_window_mean_cut_at_the_edges(radius):
    x = torch.rand(2, 3, 13, 17, generator=torch.Generator().manual_seed(radius))
    assert torch.allclose(box_mean(x, radius), naive_box_mean(x, radius), atol=1e-5)


def test_the_box_means_gradient_is_autograds():
    x = torch.rand(1, 2, 9, 11, dtype=torch.float64, generator=torch.Generator().manual_seed(7))
    assert torch.autograd.gradcheck(lambda t: box_mean(t, 2), (x.requires_grad_(True),))


def test_a_zero_correction_stays_zero_and_an_affine_one_is_kept():
    g = torch.Generator().manual_seed(0)
    guide = torch.rand(1, 3, 64, 64, generator=g)
    assert torch.equal(guided_correction(guide, torch.zeros_like(guide), 3, 3e-5), torch.zeros_like(guide))
    # a correction that is a gain and offset of the input (what a veil's removal is) passes as it is
    affine = 0.3 * guide - 0.1
    assert torch.allclose(guided_correction(guide, affine, 3, 3e-5), affine, atol=2e-3)


def test_a_streak_removal_is_kept_and_painted_texture_is_dropped():
    g = torch.Generator().manual_seed(1)
    road = torch.full((1, 3, 64, 64), 0.35)
    rainy = road.clone()
    rainy[..., 10:40, 30:32] = 0.8  # a bright streak over a flat road
    removal = road - rainy  # the correction that takes it away exactly
    kept = guided_correction(rainy, removal, 3, 3e-5)
    assert (rainy + kept - road).abs().max() < 0.05
    # texture where the input has none is not an affine function of the input: it goes
    texture = 0.05 * torch.randn(1, 3, 64, 64, generator=g)
    dropped = guided_correction(road, texture, 3, 3e-5)
    assert dropped.std() < 0.2 * texture.std()


def test_the_filter_is_differentiable_in_the_correction():
    guide = torch.rand(1, 3, 32, 32, generator=torch.Generator().manual_seed(2))
    correction = torch.zeros_like(guide, requires_grad=True)
    F.mse_loss(guided_correction(guide, correction, 2, 1e-4), 0.2 * guide).backward()
    assert correction.grad is not None and correction.grad.abs().sum() > 0


def test_guided_network_starts_as_the_identity_and_checks_its_settings():
    model = DerainNet(DerainNetConfig(width=4, code_channels=8, residual=True, guided_radius=3)).eval()
    x = torch.rand(1, 3, 256, 256, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        assert torch.allclose(model(x), x)
    with pytest.raises(ValueError, match="needs residual"):
        DerainNetConfig(width=4, guided_radius=3)
    with pytest.raises(ValueError, match="guided_radius"):
        DerainNetConfig(width=4, residual=True, guided_radius=-1)
    with pytest.raises(ValueError, match="guided_eps"):
        DerainNetConfig(width=4, residual=True, guided_radius=2, guided_eps=0.0)
    with pytest.raises(ValueError, match="radius"):
        guided_correction(x, x, 0, 1e-4)


def test_the_half_resolution_steps_are_avg_pool_and_bilinear_interpolation():
    x = torch.rand(2, 3, 12, 18, generator=torch.Generator().manual_seed(4))
    assert torch.allclose(downsample2(x), F.avg_pool2d(x, 2), atol=1e-6)
    expected = F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False)
    assert torch.allclose(upsample2_bilinear(x), expected, atol=1e-6)


def test_the_fast_filter_keeps_what_the_full_one_keeps_and_drops_painted_texture():
    g = torch.Generator().manual_seed(5)
    guide = torch.rand(1, 3, 64, 64, generator=g)
    assert torch.equal(
        guided_correction(guide, torch.zeros_like(guide), 1, 3e-5, scale=2), torch.zeros_like(guide)
    )
    affine = 0.3 * guide - 0.1  # a gain and offset of the input, at full resolution, passes
    assert torch.allclose(guided_correction(guide, affine, 1, 3e-5, scale=2), affine, atol=5e-3)
    road = torch.full((1, 3, 64, 64), 0.35)
    texture = 0.05 * torch.randn(1, 3, 64, 64, generator=g)
    assert guided_correction(road, texture, 1, 3e-5, scale=2).std() < 0.2 * texture.std()
    rainy = road.clone()
    rainy[..., 10:40, 30:32] = 0.8  # a two-pixel streak: removed, although the fit runs at half size
    kept = guided_correction(rainy, road - rainy, 1, 3e-5, scale=2)
    assert (rainy + kept - road).abs().max() < 0.1


def test_the_fast_filter_checks_its_scale_and_the_network_option():
    x = torch.rand(1, 3, 16, 15)
    with pytest.raises(ValueError, match="scale must be one of"):
        guided_correction(x, x, 1, 1e-4, scale=3)
    with pytest.raises(ValueError, match="even frame size"):
        guided_correction(x, x, 1, 1e-4, scale=2)
    with pytest.raises(ValueError, match="guided_scale"):
        DerainNetConfig(width=4, residual=True, guided_scale=2)
    model = DerainNet(
        DerainNetConfig(width=4, code_channels=8, residual=True, guided_radius=1, guided_scale=2)
    )
    frame = torch.rand(1, 3, 256, 256, generator=torch.Generator().manual_seed(6))
    with torch.no_grad():
        assert torch.allclose(model.eval()(frame), frame)
