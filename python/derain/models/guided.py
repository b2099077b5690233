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

``scale=2`` is He & Sun's fast guided filter (2015): the fit's ``a`` and ``b`` vary slowly, so they are
computed from 2x2-averaged guide and correction on the 128x128 frame (a quarter of the box sums) and
upsampled bilinearly before ``a * input + b`` is formed at full resolution, so the output keeps the
input's full-resolution edges. The radius then counts half-resolution pixels (r = 1: 6x6 input
pixels, close to the full-resolution filter's r = 3). The down- and upsampling are written as
reshapes, slices and weighted sums (exactly ``avg_pool2d`` and ``interpolate(..., "bilinear",
align_corners=False)``), so the export stays in the same few ONNX operators.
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
    if inverse_counts is None:
        inverse_counts = window_inverse_counts(height, width, radius)
    inverse_counts = inverse_counts.to(dtype=x.dtype, device=x.device)
    if torch.onnx.is_in_onnx_export():
        return _box_sum(x, radius) * inverse_counts
    return _BoxMean.apply(x, radius, inverse_counts)


def _box_sum(x: torch.Tensor, radius: int) -> torch.Tensor:
    return _window_sums(_window_sums(x, radius, dim=3), radius, dim=2)


class _BoxMean(torch.autograd.Function):
    """The box mean with its gradient written out: the window sum is symmetric, so the gradient of
    ``sum(x) * inverse`` is ``sum(grad * inverse)``, one more pass of running sums. Autograd through
    the slices and running sums instead zero-fills, flips and negates whole tensors: 43% of the
    filter's time in torch's profiler (batch 10 at 256x256, radius 3); the width-16 training step
    went from 18.3 to 20.6 frames/s with it."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, radius: int, inverse_counts: torch.Tensor) -> torch.Tensor:
        ctx.radius = radius
        ctx.save_for_backward(inverse_counts)
        return _box_sum(x, radius) * inverse_counts

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        (inverse_counts,) = ctx.saved_tensors
        return _box_sum(grad * inverse_counts, ctx.radius), None, None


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


def guided_correction(
    guide: torch.Tensor, correction: torch.Tensor, radius: int, eps: float, scale: int = 1
) -> torch.Tensor:
    """The part of ``correction`` that is, window by window, an affine function of ``guide`` (the
    rainy input), per channel: He et al.'s guided filter with ``correction`` as the filtering input.
    Both are N x C x H x W; a correction of zero stays zero, so the identity stays the identity.
    ``scale=2`` fits the windows on the half-resolution frame (the fast guided filter; H and W even)
    and ``radius`` counts its pixels."""
    if radius < 1:
        raise ValueError(f"guided filter radius must be at least 1, got {radius}")
    if not eps > 0:
        raise ValueError(f"guided filter eps must be positive, got {eps}")
    if scale not in GUIDED_SCALES:
        raise ValueError(f"guided filter scale must be one of {GUIDED_SCALES}, got {scale}")
    if scale == 2 and (int(guide.shape[2]) % 2 or int(guide.shape[3]) % 2):
        raise ValueError(f"guided filter scale 2 needs an even frame size, got {tuple(guide.shape[2:])}")
    channels = int(guide.shape[1])
    # The fit is the same for the guide shifted by a constant; centred on mid-grey its squares and
    # running sums stay small, and the window variances (differences of such means) keep their digits
    # in float32 (uncentred, onnxruntime and PyTorch drifted apart by 1.2e-4 at half resolution).
    guide = guide - 0.5
    small_guide = guide if scale == 1 else downsample2(guide)
    small_correction = correction if scale == 1 else downsample2(correction)
    height, width = int(small_guide.shape[2]), int(small_guide.shape[3])
    inverse = window_inverse_counts(height, width, radius)  # one constant shared by both box means
    # the four window means in one pass (fewer, larger operations for an inference engine)
    stacked = torch.cat(
        [small_guide, small_correction, small_guide * small_correction, small_guide * small_guide], dim=1
    )
    mean_guide, mean_correction, mean_product, mean_square = torch.split(
        box_mean(stacked, radius, inverse), channels, dim=1
    )
    a = (mean_product - mean_guide * mean_correction) / (mean_square - mean_guide * mean_guide + eps)
    b = mean_correction - a * mean_guide
    mean_ab = box_mean(torch.cat([a, b], dim=1), radius, inverse)
    if scale == 2:
        mean_ab = upsample2_bilinear(mean_ab)
    mean_a, mean_b = torch.split(mean_ab, channels, dim=1)
    return mean_a * guide + mean_b


#: The resolutions the fit can run at: 1 = the frame's own, 2 = half (the fast guided filter).
GUIDED_SCALES = (1, 2)


def downsample2(x: torch.Tensor) -> torch.Tensor:
    """Mean of every 2x2 block (``avg_pool2d(x, 2)``), as a reshape and a mean: N x C x H/2 x W/2."""
    n, c, h, w = (int(d) for d in x.shape)
    return x.reshape(n, c, h // 2, 2, w // 2, 2).mean(dim=(3, 5))


def upsample2_bilinear(x: torch.Tensor) -> torch.Tensor:
    """Twice the size, bilinear with half-pixel centres and the edge repeated, exactly
    ``interpolate(x, scale_factor=2, mode="bilinear", align_corners=False)``: along each axis output
    2k is 3/4 of input k and 1/4 of k - 1, output 2k + 1 is 3/4 of k and 1/4 of k + 1."""
    return _upsample2_axis(_upsample2_axis(x, dim=3), dim=2)


def _upsample2_axis(x: torch.Tensor, dim: int) -> torch.Tensor:
    n = int(x.shape[dim])
    before = torch.cat([x.narrow(dim, 0, 1), x.narrow(dim, 0, n - 1)], dim=dim)
    after = torch.cat([x.narrow(dim, 1, n - 1), x.narrow(dim, n - 1, 1)], dim=dim)
    even, odd = 0.75 * x + 0.25 * before, 0.75 * x + 0.25 * after
    shape = list(x.shape)
    shape[dim] = 2 * n
    return torch.stack([even, odd], dim=dim + 1).reshape(shape)
