"""Metrics against values worked out by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from derain.metrics import IDENTICAL_PSNR, linear_regression, mae, mse, psnr, psnr_text, r2_score, ssim


def test_mse_and_psnr_by_hand():
    x = torch.zeros(1, 1, 2, 2)
    y = torch.tensor([[[[0.5, 0.0], [0.0, 0.5]]]])
    assert mse(x, y).item() == pytest.approx(0.125)
    assert psnr(x, y).item() == pytest.approx(10 * math.log10(8))
    assert mse(np.zeros((3, 4, 4), np.float32), np.ones((3, 4, 4), np.float32)).tolist() == [1.0]


def test_identical_frames_meet_the_cap_and_reports_say_identical():
    frame = torch.rand(1, 3, 256, 256)
    assert psnr(frame, frame).item() == pytest.approx(IDENTICAL_PSNR)
    assert psnr_text(psnr(frame, frame).item()) == "identical"
    # the smallest difference two 8-bit frames can have stays far below the cap, and prints as a number
    other = (frame * 255).round() / 255
    nudged = other.clone()
    nudged[0, 0, 0, 0] += 1 / 255 if nudged[0, 0, 0, 0] < 1 else -1 / 255
    closest = psnr(other, nudged).item()
    assert closest < 102 and psnr_text(closest) == f"{closest:.2f}"


def test_per_image_values_in_a_batch():
    x = torch.zeros(2, 3, 4, 4)
    y = torch.stack([torch.zeros(3, 4, 4), torch.full((3, 4, 4), 0.1)])
    assert mse(x, y).tolist() == pytest.approx([0.0, 0.01])
    assert psnr(x, y)[1].item() == pytest.approx(20.0)


def test_ssim_of_constant_images_by_hand():
    # constant images: variances and covariance vanish, SSIM = (2ab + C1) / (a^2 + b^2 + C1)
    a, b, c1 = 0.2, 0.6, 0.01**2
    x = torch.full((1, 1, 16, 16), a, dtype=torch.float64)
    y = torch.full((1, 1, 16, 16), b, dtype=torch.float64)
    assert ssim(x, y).item() == pytest.approx((2 * a * b + c1) / (a * a + b * b + c1), rel=1e-5)


def test_ssim_is_one_for_identical_images_and_drops_with_noise():
    g = torch.Generator().manual_seed(0)
    x = torch.rand(2, 3, 32, 32, generator=g)
    assert ssim(x, x).tolist() == pytest.approx([1.0, 1.0], abs=1e-5)
    noisy = (x + 0.2 * torch.randn(x.shape, generator=g)).clamp(0, 1)
    assert (ssim(x, noisy) < 0.9).all()


def test_ssim_has_gradients():
    x = torch.rand(1, 3, 16, 16, requires_grad=True)
    (1 - ssim(x, torch.rand(1, 3, 16, 16))).sum().backward()
    assert x.grad is not None and torch.isfinite(x.grad).all()


def test_image_metric_errors():
    with pytest.raises(ValueError, match="differ in shape"):
        mse(torch.zeros(1, 3, 4, 4), torch.zeros(1, 3, 4, 5))
    with pytest.raises(TypeError, match="float"):
        mse(np.zeros((3, 4, 4), np.uint8), np.zeros((3, 4, 4), np.uint8))
    with pytest.raises(ValueError, match="at least 11"):
        ssim(torch.zeros(1, 1, 8, 8), torch.zeros(1, 1, 8, 8))


def test_mae_and_r2_by_hand():
    assert mae([1, 2, 3], [2, 2, 5]) == pytest.approx(1.0)
    # SS_tot = 2, SS_res = 1
    assert r2_score([1, 2, 3], [1, 2, 4]) == pytest.approx(0.5)
    assert r2_score([1, 2, 3], [1, 2, 3]) == 1.0
    assert math.isnan(r2_score([2, 2, 2], [1, 2, 3]))


def test_linear_regression_by_hand():
    fit = linear_regression([0, 1, 2, 3], [1, 3, 5, 7])
    assert (fit.slope, fit.intercept, fit.r2) == pytest.approx((2.0, 1.0, 1.0))
    # dx = (-1, 0, 1), dy = (-1, 1, 0): Sxy = 1, Sxx = 2, Syy = 2
    fit = linear_regression([0, 1, 2], [0, 2, 1])
    assert (fit.slope, fit.intercept, fit.r2) == pytest.approx((0.5, 0.5, 0.25))


def test_steering_metric_errors():
    with pytest.raises(ValueError, match="differ in length"):
        mae([1, 2], [1])
    with pytest.raises(ValueError, match="empty"):
        mae([], [])
    with pytest.raises(ValueError, match="NaN"):
        r2_score([1, float("nan")], [1, 2])
    with pytest.raises(ValueError, match="distinct x"):
        linear_regression([1, 1, 1], [1, 2, 3])


def test_ssim_separable_window_equals_the_2d_gaussian_window():
    """Wang et al.'s SSIM written out with the 11x11 window, against the separable implementation."""
    from torch.nn import functional as F

    torch.manual_seed(0)
    x, y = torch.rand(2, 3, 40, 32), torch.rand(2, 3, 40, 32)
    coords = torch.arange(11, dtype=torch.float32) - 5
    g = torch.exp(-(coords**2) / (2 * 1.5**2))
    g = g / g.sum()
    window = (g[:, None] * g[None, :]).expand(3, 1, 11, 11)

    def blur(t):
        return F.conv2d(t, window, groups=3)

    mu_x, mu_y = blur(x), blur(y)
    var_x, var_y, cov = blur(x * x) - mu_x**2, blur(y * y) - mu_y**2, blur(x * y) - mu_x * mu_y
    c1, c2 = 0.01**2, 0.03**2
    index = ((2 * mu_x * mu_y + c1) * (2 * cov + c2)) / ((mu_x**2 + mu_y**2 + c1) * (var_x + var_y + c2))
    assert torch.allclose(ssim(x, y), index.flatten(1).mean(1), atol=1e-6)
