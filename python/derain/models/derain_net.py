"""The paper's deraining network: a DCGAN discriminator as encoder, a DCGAN generator as decoder,
joined U-Net style at every resolution.

Seferian & Yang grew DCGAN (built for 64x64) to 256x256 by adding two stride-2 stages on each side.
Channel widths double from ``width`` per stage as in DCGAN and stop doubling at ``8 * width`` (DCGAN's
deepest width), which keeps the two extra stages from multiplying the parameter count by 16.

Choices the paper leaves open, made here and stated so that a reader can change them:
- ReLU in the encoder too (the paper says its layers use ReLU "predominantly"; DCGAN's discriminator
  used LeakyReLU). ``encoder_activation="leaky_relu"`` restores DCGAN's choice.
- The 1x1 code has ``code_channels`` channels (DCGAN's latent size, 100) and a sigmoid, no BatchNorm
  (DCGAN's discriminator head has none, and BatchNorm over a 1x1 map degenerates at small batches).
- The skip fusion is ``concat(decoder, encoder) -> 1x1 conv -> BatchNorm -> ReLU`` at 4, 8, ..., 128
  pixels; at 256 the decoder's block is the tanh output itself, so there is nothing to fuse.
- The output is tanh (in [-1, 1]) while targets are in [0, 1]: the network learns to stay in the upper
  half, and the preprocessing contract clamps to [0, 1] before 8-bit conversion.

``residual=True`` is the product variant the service ships (not the paper's network): the head predicts
a correction that is added to the input (``derained = rainy + head(...)``, no tanh) and starts at zero,
so an untrained network is the identity and a trained one can only change what it learnt to change.
The paper's version repaints the whole frame from a 1x1 code and skips; on frames unlike the training
data (a real camera) that repainting made them worse than they came in.

``frames=K`` (K > 1) is the temporal variant: the input is the current rainy frame and the K-1 frames
before it, channel-stacked oldest first (N x 3K x 256 x 256), and the output is the current frame
derained. Rain streaks are new in every frame while the road moves slowly, so the frames before show
what this frame's streaks hide. Only the first convolution sees the extra channels, so a frame costs
about 8% more than the single-frame network at width 16 (0.66 vs 0.61 GFLOPs for K = 3); with ``residual`` the correction is added
to the current (last) frame.

``fusion="gates"`` (with ``residual`` and K > 1) lets the network take pixels from the frames before
instead of only predicting a correction through its stride-2 encoder, which squeezes the window's 36
values of every 2x2 block into ``width`` channels. The head also predicts, per pixel, one gate for each
earlier frame and one for the window's per-pixel median (rain is rarely at the same pixel in most of
the frames, the road behind it is): ``derained = x_K + sum_j g_j (b_j - x_K) + correction``, with
``b_j`` the earlier frames and the median. This is the per-pixel case of the kernel-prediction networks
of burst denoising (Mildenhall et al., 2018). The gates start at zero, so the untrained network is
still the identity on the current frame; the median is a min/max sorting network, plain ONNX Min/Max.

``guided_radius=r`` (with ``residual``) passes the correction through a guided filter guided by the
current rainy frame (``derain.models.guided``): what remains is, in every (2r+1)^2 window, an affine
function of the input (a streak removed in proportion, a veil lifted by a gain and offset), and texture
or halos the network paints where the input has none are dropped. It has no weights, so it can be put
on a trained model; on the held-out real clip it turned the shipped model's SSIM loss on light rain
into a gain. ``guided_scale=2`` fits it on the half-resolution frame (the fast guided filter, a
quarter of the cost).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from derain.models.guided import GUIDED_SCALES, guided_correction

IMAGE_SIZE = 256
#: Spatial sizes of the encoder's stage outputs, from the input side down to the 4x4 map.
STAGE_SIZES = (128, 64, 32, 16, 8, 4)


@dataclass(frozen=True)
class DerainNetConfig:
    width: int = 64
    code_channels: int = 100
    encoder_activation: str = "relu"  # "relu" | "leaky_relu"
    residual: bool = False  # output = input + correction (the product variant), not tanh(...)
    frames: int = 1  # K: the current frame and the K-1 before it, channel-stacked oldest first
    #: how a temporal window is used: "stack" = channel-stacked input only; "gates" = also per-pixel
    #: gates that take pixels from the earlier frames and the window's median (needs residual, K > 1)
    fusion: str = "stack"
    #: r > 0 (with residual): the correction passes the guided filter of ``derain.models.guided``,
    #: guided by the current rainy frame, so only what is locally an affine function of it remains
    guided_radius: int = 0
    guided_eps: float = 3e-5  # the guided filter's flat-window variance, in [0, 1] units squared
    #: the resolution the guided filter fits at: 1 = the frame's, 2 = half (the fast guided filter;
    #: guided_radius then counts half-resolution pixels)
    guided_scale: int = 1

    def __post_init__(self) -> None:
        if self.width < 1:
            raise ValueError(f"DerainNetConfig.width must be >= 1, got {self.width}")
        if self.code_channels < 1:
            raise ValueError(f"DerainNetConfig.code_channels must be >= 1, got {self.code_channels}")
        if not 1 <= self.frames <= 16:
            raise ValueError(f"DerainNetConfig.frames must be in 1..16, got {self.frames}")
        if self.fusion not in ("stack", "gates"):
            raise ValueError(f"DerainNetConfig.fusion must be 'stack' or 'gates', got {self.fusion!r}")
        if self.fusion == "gates" and (self.frames < 2 or not self.residual):
            raise ValueError("DerainNetConfig.fusion='gates' needs residual=True and frames >= 2")
        if self.guided_radius < 0 or self.guided_radius > 16:
            raise ValueError(f"DerainNetConfig.guided_radius must be in 0..16, got {self.guided_radius}")
        if self.guided_radius and not self.residual:
            raise ValueError("DerainNetConfig.guided_radius needs residual=True: it filters the correction")
        if not self.guided_eps > 0:
            raise ValueError(f"DerainNetConfig.guided_eps must be positive, got {self.guided_eps}")
        if self.guided_scale not in GUIDED_SCALES:
            raise ValueError(
                f"DerainNetConfig.guided_scale must be one of {GUIDED_SCALES}, got {self.guided_scale}"
            )
        if self.guided_scale != 1 and not self.guided_radius:
            raise ValueError("DerainNetConfig.guided_scale needs guided_radius > 0")
        if self.encoder_activation not in ("relu", "leaky_relu"):
            raise ValueError(
                f"DerainNetConfig.encoder_activation must be 'relu' or 'leaky_relu', "
                f"got {self.encoder_activation!r}"
            )

    def gate_count(self) -> int:
        """Per-pixel gates the head predicts: one per earlier frame and one for the median."""
        return self.frames if self.fusion == "gates" else 0

    def stage_channels(self) -> list[int]:
        """Channels of each encoder stage (128 px ... 4 px); the decoder mirrors them."""
        return [self.width * min(2**i, 8) for i in range(len(STAGE_SIZES))]


def _activation(name: str) -> nn.Module:
    return nn.LeakyReLU(0.2, inplace=True) if name == "leaky_relu" else nn.ReLU(inplace=True)


class _Fuse(nn.Module):
    """Concatenate a decoder block with the encoder block of the same size and restore its channels."""

    def __init__(self, decoder_channels: int, encoder_channels: int) -> None:
        super().__init__()
        self.mix = nn.Sequential(
            nn.Conv2d(decoder_channels + encoder_channels, decoder_channels, 1, bias=False),
            nn.BatchNorm2d(decoder_channels),
            nn.ReLU(inplace=True),
        )

    def forward(self, decoded: torch.Tensor, encoded: torch.Tensor) -> torch.Tensor:
        return self.mix(torch.cat([decoded, encoded], dim=1))


class DerainNet(nn.Module):
    """Rainy RGB in [0, 1] (N x 3 x 256 x 256, or N x 3K x 256 x 256 for a window of K frames, oldest
    first) -> the current frame derained (tanh range, or input + correction with ``residual``),
    N x 3 x 256 x 256."""

    def __init__(self, config: DerainNetConfig | None = None) -> None:
        super().__init__()
        self.config = config or DerainNetConfig()
        channels = self.config.stage_channels()
        act = self.config.encoder_activation

        encoder: list[nn.Module] = []
        in_channels = 3 * self.config.frames
        for i, out_channels in enumerate(channels):
            layers: list[nn.Module] = [nn.Conv2d(in_channels, out_channels, 4, 2, 1, bias=i == 0)]
            if i > 0:  # no BatchNorm on the encoder's input layer (DCGAN)
                layers.append(nn.BatchNorm2d(out_channels))
            layers.append(_activation(act))
            encoder.append(nn.Sequential(*layers))
            in_channels = out_channels
        self.encoder = nn.ModuleList(encoder)
        self.code = nn.Sequential(nn.Conv2d(channels[-1], self.config.code_channels, 4, 1, 0), nn.Sigmoid())

        # Decoder stage j produces the map of size STAGE_SIZES[-1 - j] (4 px first).
        decoder: list[nn.Module] = [
            nn.Sequential(
                nn.ConvTranspose2d(self.config.code_channels, channels[-1], 4, 1, 0, bias=False),
                nn.BatchNorm2d(channels[-1]),
                nn.ReLU(inplace=True),
            )
        ]
        fuse: list[nn.Module] = [_Fuse(channels[-1], channels[-1])]
        for j in range(len(channels) - 1, 0, -1):
            decoder.append(
                nn.Sequential(
                    nn.ConvTranspose2d(channels[j], channels[j - 1], 4, 2, 1, bias=False),
                    nn.BatchNorm2d(channels[j - 1]),
                    nn.ReLU(inplace=True),
                )
            )
            fuse.append(_Fuse(channels[j - 1], channels[j - 1]))
        self.decoder = nn.ModuleList(decoder)
        self.fuse = nn.ModuleList(fuse)
        # No BatchNorm on the decoder's output layer (DCGAN).
        upsample = nn.ConvTranspose2d(channels[0], 3 + self.config.gate_count(), 4, 2, 1)
        self.head = nn.Sequential(upsample) if self.config.residual else nn.Sequential(upsample, nn.Tanh())
        _init_dcgan(self)
        if self.config.residual:  # start as the identity: the correction is zero until it is learnt
            nn.init.zeros_(upsample.weight)
            nn.init.zeros_(upsample.bias)

    def forward(self, rainy: torch.Tensor) -> torch.Tensor:
        skips = []
        x = rainy
        for stage in self.encoder:
            x = stage(x)
            skips.append(x)
        x = self.code(x)
        for stage, fuse, skip in zip(self.decoder, self.fuse, reversed(skips), strict=True):
            x = fuse(stage(x), skip)
        if not self.config.residual:
            return self.head(x)
        current = rainy[:, -3:]  # the current frame is the window's last
        head = self.head(x)
        if not self.config.gate_count():
            correction = head
        else:
            frames = [rainy[:, 3 * k : 3 * k + 3] for k in range(self.config.frames)]
            bases = frames[:-1] + [window_median(frames)]
            correction = head[:, :3]
            for j, base in enumerate(bases):
                correction = correction + head[:, 3 + j : 4 + j] * (base - current)
        if self.config.guided_radius:
            config = self.config
            correction = guided_correction(
                current, correction, config.guided_radius, config.guided_eps, config.guided_scale
            )
        return current + correction


def window_median(frames: list[torch.Tensor]) -> torch.Tensor:
    """Per-pixel median of the frames (the lower median for an even count), by an odd-even
    transposition sorting network of elementwise min/max, which exports to plain ONNX Min/Max."""
    values = list(frames)
    for round_ in range(len(values)):
        for i in range(round_ % 2, len(values) - 1, 2):
            low, high = torch.minimum(values[i], values[i + 1]), torch.maximum(values[i], values[i + 1])
            values[i], values[i + 1] = low, high
    return values[(len(values) - 1) // 2]


def _init_dcgan(model: nn.Module) -> None:
    """DCGAN's initialisation: conv weights N(0, 0.02), BatchNorm weights N(1, 0.02)."""
    for module in model.modules():
        if isinstance(module, nn.Conv2d | nn.ConvTranspose2d):
            nn.init.normal_(module.weight, 0.0, 0.02)
            if module.bias is not None:
                nn.init.zeros_(module.bias)
        elif isinstance(module, nn.BatchNorm2d):
            nn.init.normal_(module.weight, 1.0, 0.02)
            nn.init.zeros_(module.bias)
