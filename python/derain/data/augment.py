"""Photometric augmentation of (rainy, clear) training pairs, so a deraining network learns rain and
not this generator's colours.

Every transform is applied identically to the input and the target: exposure, white balance, a slight
blur, sensor noise and JPEG re-encoding are properties of the camera, not of the rain, so the network
must carry them through unchanged (a real camera's frame comes back in its own colours and grain).
What differs between input and target is then only what the weather did. The draws are a pure
function of the ``torch.Generator`` passed in, which the trainer seeds from ``(seed, epoch, step)``,
so a resumed run sees the same augmentation.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch.nn import functional as F


@dataclass(frozen=True)
class PhotometricAugment:
    """Ranges of each transform; a draw is uniform in a range, per image of the batch.

    ``probability`` is the share of images the camera transform touches at all; the rest pass
    unchanged, so the network also sees the recording's own photometry (what a fixed camera sends)."""

    probability: float = 1.0
    exposure: tuple[float, float] = (0.6, 1.4)  # gain on all channels
    white_balance: float = 0.12  # per-channel gain in 1 +- this
    blur_probability: float = 0.25
    blur_sigma: tuple[float, float] = (0.3, 1.0)  # pixels of the 256x256 frame
    noise_std: tuple[float, float] = (0.0, 0.02)  # Gaussian, in [0, 1] units
    jpeg_probability: float = 0.3
    jpeg_quality: tuple[int, int] = (35, 95)

    def __post_init__(self) -> None:
        for name in ("exposure", "blur_sigma", "noise_std", "jpeg_quality"):
            low, high = getattr(self, name)
            if not 0 <= low <= high:
                raise ValueError(
                    f"PhotometricAugment.{name} must be a range 0 <= low <= high, got {(low, high)}"
                )
        for name in ("probability", "blur_probability", "jpeg_probability"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"PhotometricAugment.{name} must be in [0, 1], got {getattr(self, name)}")
        if not 0.0 <= self.white_balance < 1.0:
            raise ValueError(f"PhotometricAugment.white_balance must be in [0, 1), got {self.white_balance}")
        if self.jpeg_quality[1] > 100:
            raise ValueError(f"PhotometricAugment.jpeg_quality must be at most 100, got {self.jpeg_quality}")


def _uniform(low: float, high: float, n: int, generator: torch.Generator) -> torch.Tensor:
    return low + (high - low) * torch.rand(n, generator=generator)


def _gaussian_kernels(sigmas: torch.Tensor, radius: int = 2) -> torch.Tensor:
    """(N, 1, 2r+1) normalised 1-D Gaussian kernels."""
    x = torch.arange(-radius, radius + 1, dtype=torch.float32)
    k = torch.exp(-(x[None, :] ** 2) / (2 * sigmas[:, None] ** 2))
    return (k / k.sum(dim=1, keepdim=True))[:, None, :]


def blur(images: torch.Tensor, sigmas: torch.Tensor) -> torch.Tensor:
    """Separable Gaussian blur of each (C, H, W) image with its own sigma; edges replicate."""
    n, c, h, w = images.shape
    kernels = _gaussian_kernels(sigmas)
    r = kernels.shape[-1] // 2
    x = images.reshape(1, n * c, h, w)
    weight = kernels.repeat_interleave(c, dim=0)  # (N*C, 1, K)
    x = F.conv2d(F.pad(x, (r, r, 0, 0), mode="replicate"), weight[:, :, None, :], groups=n * c)
    x = F.conv2d(F.pad(x, (0, 0, r, r), mode="replicate"), weight[:, :, :, None], groups=n * c)
    return x.reshape(n, c, h, w)


def jpeg_roundtrip(image: torch.Tensor, quality: int) -> torch.Tensor:
    """A (3, H, W) float image in [0, 1] through 8 bits and JPEG at ``quality``, back to float."""
    import cv2

    array = (image.clamp(0, 1) * 255).round().to(torch.uint8).permute(1, 2, 0).contiguous().numpy()
    ok, encoded = cv2.imencode(".jpg", array, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    decoded = cv2.imdecode(encoded, cv2.IMREAD_UNCHANGED)  # channel order is irrelevant: encoded as is
    return torch.from_numpy(decoded).permute(2, 0, 1).float() / 255.0


def augment_pair(
    rainy: torch.Tensor, clear: torch.Tensor, settings: PhotometricAugment, generator: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """The same camera transform on both float (N, 3, H, W) batches in [0, 1] (CPU tensors).

    ``rainy`` may be a window of K frames per item, (N, 3K, H, W) oldest first (the temporal model):
    every frame of an item's window gets the item's exposure, white balance, blur and JPEG quality
    (one camera), the current frame the target's noise, and the earlier frames noise of their own
    (a sensor's noise is new in every frame).

    Input and target are stacked and transformed as one batch, and only the images drawn for a blur
    or a JPEG pass go through it (at batch 10 this costs about a tenth of a training step)."""
    n, channels = rainy.shape[:2]
    if channels % 3 or clear.shape[1] != 3:
        raise ValueError(
            f"augment_pair needs RGB frames, got input {tuple(rainy.shape)}, target {tuple(clear.shape)}"
        )
    k = channels // 3
    image_shape = clear.shape[1:]
    gains = _uniform(*settings.exposure, n, generator)[:, None] * _uniform(
        1 - settings.white_balance, 1 + settings.white_balance, 3 * n, generator
    ).reshape(n, 3)
    do_blur = torch.rand(n, generator=generator) < settings.blur_probability
    sigmas = _uniform(*settings.blur_sigma, n, generator)
    noise_std = _uniform(*settings.noise_std, n, generator)
    noise = torch.randn(clear.shape, generator=generator) * noise_std[:, None, None, None]
    do_jpeg = torch.rand(n, generator=generator) < settings.jpeg_probability
    qualities = torch.randint(
        settings.jpeg_quality[0], settings.jpeg_quality[1] + 1, (n,), generator=generator
    )
    if settings.probability < 1.0:  # drawn after the rest, so probability 1 keeps the old stream
        untouched = torch.rand(n, generator=generator) >= settings.probability
        gains[untouched] = 1.0
        do_blur &= ~untouched
        noise[untouched] = 0.0
        do_jpeg &= ~untouched
    # Noise of the window's earlier frames, drawn last so a single frame keeps the stream above.
    earlier_noise = torch.randn((k - 1, *clear.shape), generator=generator) * noise_std[:, None, None, None]
    if settings.probability < 1.0:
        earlier_noise[:, untouched] = 0.0

    # (K + 1, N, 3, H, W): the window's frames oldest first, then the target.
    frames = rainy.reshape(n, k, *image_shape).transpose(0, 1)
    stack = torch.cat([frames, clear[None]]) * gains[None, :, :, None, None]
    picked = torch.nonzero(do_blur).flatten()
    if len(picked):
        blurred = blur(stack[:, picked].flatten(0, 1), sigmas[picked].repeat(k + 1))
        stack[:, picked] = blurred.view(k + 1, len(picked), *image_shape)
    stack = (stack + torch.cat([earlier_noise, noise[None], noise[None]])).clamp_(0.0, 1.0)
    for i in torch.nonzero(do_jpeg).flatten().tolist():
        for side in range(k + 1):
            stack[side, i] = jpeg_roundtrip(stack[side, i], int(qualities[i]))
    return stack[:k].transpose(0, 1).reshape(rainy.shape), stack[k]
