"""The guided output: a deraining correction kept to what is a local affine function of the input.

A residual deraining network returns ``input + correction``. On real camera frames the correction
measured on the held-out clip carried structure the input does not have: fine texture and ringing,
learnt from the simulator, where a clear frame is sharper and sunnier than its rainy twin. It raised
PSNR while SSIM fell below the rainy input's (0.887 against 0.920 on light rain). Low-passing the
correction showed where the harm was (sigma 4: the same PSNR, SSIM 0.922), but would also leave rain
streaks, which are fine structure.

He, Sun & Tang's guided filter (2010, 2013) separates the two: within every window of
``(2r + 1)^2`` pixels it fits the correction as ``a * input + b`` per channel and keeps only that
fit, averaged over the windows covering a pixel. What rain does is of that form: a streak over a flat
road is input structure the correction removes in proportion (``a`` near -1 on it), a veil or wet road
is a smooth gain and offset; texture the correction paints where the input has none, or halos beside
its edges, is not, and goes. ``eps`` is the variance below which a window counts as flat (its ``a``
shrinks towards 0 and only the window's mean correction remains).

Every step is a box mean (running sums along each axis and a constant count map) or elementwise
arithmetic, so the filter exports as plain ONNX (CumSum, Slice, Concat, Split, Mul, Div, Add). It is
not free: at radius 3 on the 256x256 frame it took the width-16 network from 22 to 32-35 ms a frame in
tract (one thread). It has no weights: it can be put on an already trained model and trained
through (it is differentiable in the correction).
"""

from __future__ import annotations

import torch


def box_mean(x: torch.Tensor, radius: int, inverse_counts: torch.Tensor | None = None) -> torch.Tensor:
    """Mean over the (2r + 1) x (2r + 1) window around every pixel, the window cut at the frame's
    edges (He et al.'s normalisation: the box sum over the pixels inside, divided by their count);
    same size. Sums are differences of running sums along each axis, O(1) per pixel whatever the
    radius, and built from slices and concatenations, no padding: in tract a CumSum, a Slice and a
    Concat cost a fraction of a Pad (measured on 12 channels of 256x256: 0.7-1.5 ms against 6.5),
    and AveragePool or depthwise convolutions made the whole network 3.6x or 1.8x slower."""
    height, width = int(x.shape[2]), int(x.shape[3])  # constants in the exported graph
    x = _window_sums(x, radius, dim=3)
    x = _window_sums(x, radius, dim=2)
    if inverse_counts is None:
        inverse_counts = window_inverse_counts(height, width, radius)
    return x * inverse_counts.to(dtype=x.dtype, device=x.device)


def window_inverse_counts(height: int, width: int, radius: int) -> torch.Tensor:
    """1 / (pixels of each window inside the frame), H x W: one constant (multiplying by a row and a
    column vector instead broadcasts slowly in tract)."""
    return _inverse_counts(height, radius)[:, None] * _inverse_counts(width, radius)[None, :]


def _window_sums(x: torch.Tensor, radius: int, dim: int) -> torch.Tensor:
    """Sum over positions i - r .. i + r (those inside) along ``dim``: S[min(i + r, n - 1)] minus
    S[i - r - 1] (0 before the start), S the running sum."""
    n = int(x.shape[dim])
    running = torch.cumsum(x, dim=dim)
    last = running.narrow(dim, n - 1, 1)
    if radius >= n:
        return last.expand_as(running).contiguous()
    upper = torch.cat([running.narrow(dim, radius, n - radius)] + [last] * radius, dim=dim)
    head = running.narrow(dim, 0, radius + 1) * 0.0
    lower = torch.cat([head, running.narrow(dim, 0, n - radius - 1)], dim=dim)
    return upper - lower


def _inverse_counts(size: int, radius: int) -> torch.Tensor:
    """1 / (positions of each window inside an axis of ``size``); a window's pixel count is the
    product of its row and column counts."""
    positions = torch.arange(size)
    inside = torch.clamp(positions + radius, max=size - 1) - torch.clamp(positions - radius, min=0) + 1
    return 1.0 / inside.float()


def guided_correction(guide: torch.Tensor, correction: torch.Tensor, radius: int, eps: float) -> torch.Tensor:
    """The part of ``correction`` that is, window by window, an affine function of ``guide`` (the
    rainy input), per channel: He et al.'s guided filter with ``correction`` as the filtering input.
    Both are N x C x H x W; a correction of zero stays zero, so the identity stays the identity."""
    if radius < 1:
        raise ValueError(f"guided filter radius must be at least 1, got {radius}")
    if not eps > 0:
        raise ValueError(f"guided filter eps must be positive, got {eps}")
    channels = int(guide.shape[1])
    inverse = window_inverse_counts(int(guide.shape[2]), int(guide.shape[3]), radius)  # shared constant
    # the four window means in one pass (fewer, larger operations for an inference engine)
    means = box_mean(
        torch.cat([guide, correction, guide * correction, guide * guide], dim=1), radius, inverse
    )
    mean_guide, mean_correction, mean_product, mean_square = torch.split(means, channels, dim=1)
    a = (mean_product - mean_guide * mean_correction) / (mean_square - mean_guide * mean_guide + eps)
    b = mean_correction - a * mean_guide
    mean_a, mean_b = torch.split(box_mean(torch.cat([a, b], dim=1), radius, inverse), channels, dim=1)
    return mean_a * guide + mean_b
