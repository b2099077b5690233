"""Image and steering metrics as pure functions.

Image metrics take float images in [0, 1] as torch tensors (N x C x H x W or C x H x W) or numpy
arrays of the same layout, and return one number per image (a tensor of shape N) so that callers can
average over a split as they see fit. SSIM is differentiable, so it doubles as a training loss.
Steering metrics take 1-D sequences of angles in degrees.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch.nn import functional as F

ArrayLike = torch.Tensor | np.ndarray

#: SSIM constants of Wang et al. 2004 for a data range of 1.
SSIM_K1, SSIM_K2, SSIM_WINDOW, SSIM_SIGMA = 0.01, 0.03, 11, 1.5


def _as_batch(x: ArrayLike) -> torch.Tensor:
    t = torch.as_tensor(x)
    if not t.is_floating_point():
        raise TypeError(f"image metrics need float images in [0, 1], got dtype {t.dtype}")
    if t.dim() == 3:
        t = t.unsqueeze(0)
    if t.dim() != 4:
        raise ValueError(f"expected an image of shape (C, H, W) or (N, C, H, W), got {tuple(t.shape)}")
    return t


def _pair(a: ArrayLike, b: ArrayLike) -> tuple[torch.Tensor, torch.Tensor]:
    x, y = _as_batch(a), _as_batch(b)
    if x.shape != y.shape:
        raise ValueError(f"images differ in shape: {tuple(x.shape)} vs {tuple(y.shape)}")
    return x, y.to(x.dtype)


def mse(a: ArrayLike, b: ArrayLike) -> torch.Tensor:
    """Mean squared error per image."""
    x, y = _pair(a, b)
    return ((x - y) ** 2).flatten(1).mean(dim=1)


#: The smallest MSE :func:`psnr` divides by, so that identical images get a finite number.
PSNR_MSE_FLOOR = 1e-12

#: What :func:`psnr` gives two identical images in [0, 1] (its MSE floor): a cap, not a measurement.
#: Two 8-bit frames that differ in one value of one pixel already score below 102 dB at 256x256.
IDENTICAL_PSNR = -10.0 * math.log10(PSNR_MSE_FLOOR)


def psnr(a: ArrayLike, b: ArrayLike, data_range: float = 1.0, eps: float = PSNR_MSE_FLOOR) -> torch.Tensor:
    """Peak signal-to-noise ratio in dB per image (identical images are capped by ``eps``)."""
    return 10.0 * torch.log10(data_range**2 / mse(a, b).clamp_min(eps))


def psnr_text(value: float, digits: int = 2) -> str:
    """A PSNR for a report's table: "identical" where :func:`psnr` met its cap."""
    return "identical" if value >= IDENTICAL_PSNR - 1e-6 else f"{value:.{digits}f}"


#: How the reports' PSNR and SSIM are defined, said once for every report that prints them.
SCORES_DEFINED = (
    "the mean over the frames of each frame's PSNR (dB, data range 1) and SSIM (Wang et al. 2004: an "
    f"{SSIM_WINDOW}×{SSIM_WINDOW} Gaussian window, σ {SSIM_SIGMA}, valid positions, each RGB channel, "
    "averaged)"
)

#: What a report's `identical` (:func:`psnr_text`) means.
IDENTICAL_DEFINED = "`identical`: the frame is the clean one, bit for bit (its PSNR has no bound)"


def _gaussian_taps(size: int, sigma: float, like: torch.Tensor) -> torch.Tensor:
    """The normalised 1-D Gaussian whose outer product with itself is SSIM's 2-D window."""
    coords = torch.arange(size, dtype=like.dtype, device=like.device) - (size - 1) / 2
    g = torch.exp(-(coords**2) / (2 * sigma**2))
    return g / g.sum()


def ssim(
    a: ArrayLike,
    b: ArrayLike,
    data_range: float = 1.0,
    window: int = SSIM_WINDOW,
    sigma: float = SSIM_SIGMA,
) -> torch.Tensor:
    """Structural similarity per image (Wang et al. 2004): an 11x11 Gaussian window with sigma 1.5,
    valid positions only, averaged over positions and channels. Differentiable.

    The Gaussian window is separable, so each of the five local averages is a column pass then a row
    pass (22 taps a pixel instead of 121), all five in one depthwise convolution each way: the same
    numbers (within 1e-7), and a training loss's forward + backward at batch 10 of 256x256 takes half
    the time of the 2-D window's (580-630 against 1160-1240 ms on one core of a 2-core Intel Xeon,
    measured beside a training run, so slow in absolute terms)."""
    x, y = _pair(a, b)
    if min(x.shape[-2:]) < window:
        raise ValueError(f"SSIM needs images of at least {window}x{window}, got {tuple(x.shape[-2:])}")
    channels = x.shape[1]
    g = _gaussian_taps(window, sigma, x)
    # channels_last: ATen's depthwise convolution on the CPU ran the blur alone 1.6x faster (fwd + bwd)
    stacked = torch.cat([x, y, x * x, y * y, x * y], dim=1).contiguous(memory_format=torch.channels_last)
    groups = stacked.shape[1]
    blurred = F.conv2d(stacked, g.view(1, 1, window, 1).expand(groups, 1, window, 1), groups=groups)
    blurred = F.conv2d(blurred, g.view(1, 1, 1, window).expand(groups, 1, 1, window), groups=groups)
    mu_x, mu_y, xx, yy, xy = blurred.split(channels, dim=1)

    c1, c2 = (SSIM_K1 * data_range) ** 2, (SSIM_K2 * data_range) ** 2
    var_x = xx - mu_x**2
    var_y = yy - mu_y**2
    cov = xy - mu_x * mu_y
    index = ((2 * mu_x * mu_y + c1) * (2 * cov + c2)) / ((mu_x**2 + mu_y**2 + c1) * (var_x + var_y + c2))
    return index.flatten(1).mean(dim=1)


def _vector(values: Sequence[float] | np.ndarray, name: str) -> np.ndarray:
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    if v.size == 0:
        raise ValueError(f"{name} is empty")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{name} contains NaN or infinite values")
    return v


def _vectors(a, b) -> tuple[np.ndarray, np.ndarray]:
    x, y = _vector(a, "first sequence"), _vector(b, "second sequence")
    if x.shape != y.shape:
        raise ValueError(f"sequences differ in length: {x.size} vs {y.size}")
    return x, y


def mae(predicted: Sequence[float] | np.ndarray, truth: Sequence[float] | np.ndarray) -> float:
    """Mean absolute error, e.g. of steering angles in degrees."""
    x, y = _vectors(predicted, truth)
    return float(np.mean(np.abs(x - y)))


def r2_score(truth: Sequence[float] | np.ndarray, predicted: Sequence[float] | np.ndarray) -> float:
    """Coefficient of determination of ``predicted`` as a prediction of ``truth``: 1 - SS_res / SS_tot.
    NaN when ``truth`` is constant."""
    y, p = _vectors(truth, predicted)
    ss_tot = float(np.sum((y - y.mean()) ** 2))
    if ss_tot == 0.0:
        return math.nan
    return 1.0 - float(np.sum((y - p) ** 2)) / ss_tot


@dataclass(frozen=True)
class LinearFit:
    """Least-squares line ``y = slope * x + intercept`` and its R² (the squared Pearson correlation)."""

    slope: float
    intercept: float
    r2: float


def r_squared(x: Sequence[float] | np.ndarray, y: Sequence[float] | np.ndarray) -> np.ndarray:
    """R² of the least-squares line of ``y`` on ``x`` (the squared Pearson correlation) along the
    last axis: of one sample, or of a stack of bootstrap resamples at once; NaN where ``y`` (or
    ``x``) does not vary."""
    xv, yv = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    dx, dy = xv - xv.mean(axis=-1, keepdims=True), yv - yv.mean(axis=-1, keepdims=True)
    sxx, syy, sxy = np.sum(dx * dx, axis=-1), np.sum(dy * dy, axis=-1), np.sum(dx * dy, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return sxy * sxy / (sxx * syy)


def linear_regression(x: Sequence[float] | np.ndarray, y: Sequence[float] | np.ndarray) -> LinearFit:
    """Ordinary least squares of ``y`` on ``x``; the paper's regression plots put the clear-frame
    prediction on ``y`` and the rainy or derained prediction on ``x``."""
    xv, yv = _vectors(x, y)
    dx, dy = xv - xv.mean(), yv - yv.mean()
    sxx, sxy = float(np.sum(dx * dx)), float(np.sum(dx * dy))
    if sxx == 0.0:
        raise ValueError("linear regression needs at least two distinct x values")
    slope = sxy / sxx
    intercept = float(yv.mean()) - slope * float(xv.mean())
    return LinearFit(slope=slope, intercept=intercept, r2=float(r_squared(xv, yv)))
