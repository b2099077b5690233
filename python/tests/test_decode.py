"""`derain.decode_image`: encoded frames through the engine's decoder, against Pillow's."""

from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image

import derain


def camera_like(height: int, width: int) -> np.ndarray:
    """Gradients, hard edges and noise: what makes a JPEG decoder's rounding show."""
    y, x = np.mgrid[0:height, 0:width]
    edge = (((x // 13) + (y // 11)) % 2) * 60
    noise = np.random.default_rng(0).integers(0, 24, size=(height, width))
    rgb = np.stack([40 + x % 151, 30 + (3 * y) % 181 + edge, 200 - (x + y) % 97 + noise // 2], axis=-1)
    return np.clip(rgb, 0, 255).astype(np.uint8)


def encode(array: np.ndarray, fmt: str, **options) -> bytes:
    out = io.BytesIO()
    Image.fromarray(array).save(out, format=fmt, **options)
    return out.getvalue()


@pytest.mark.parametrize("subsampling", [0, 2])  # 4:4:4 and 4:2:0 (what cameras send)
@pytest.mark.parametrize("quality", [75, 95])
def test_jpeg_decodes_as_pillow_decodes_it(quality, subsampling):
    """Training reads JPEG recordings through Pillow; the service decodes the same bytes here.

    Both are libjpeg-turbo (accurate integer IDCT, smooth chroma upsampling), so the pixels agree
    to a level; the image crate's decoder, used before, differed by up to several levels."""
    data = encode(camera_like(180, 320), "JPEG", quality=quality, subsampling=subsampling)
    ours = derain.decode_image(data)
    pillows = np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))
    assert ours.shape == pillows.shape == (180, 320, 3)
    assert ours.dtype == np.uint8
    difference = np.abs(ours.astype(int) - pillows.astype(int))
    assert difference.max() <= 1, f"max {difference.max()}, mean {difference.mean():.4f}"


def test_png_and_grey_come_back_as_rgb():
    frame = camera_like(64, 96)
    assert np.array_equal(derain.decode_image(encode(frame, "PNG")), frame)
    grey = derain.decode_image(encode(frame[..., 1], "JPEG", quality=90))
    assert grey.shape == (64, 96, 3)
    assert np.array_equal(grey[..., 0], grey[..., 2])


@pytest.mark.parametrize(
    ("data", "kind"),
    [
        (b"", "unsupported_format"),
        (b"not an image at all", "unsupported_format"),
        (encode(camera_like(64, 64), "JPEG")[:300], "corrupt_image"),
    ],
)
def test_bad_bytes_raise_image_error_with_kind(data, kind):
    with pytest.raises(derain.ImageError) as info:
        derain.decode_image(data)
    assert info.value.kind == kind


def test_pixel_limit_is_checked_from_the_header():
    data = encode(camera_like(64, 64), "JPEG")
    with pytest.raises(derain.ImageError) as info:
        derain.decode_image(data, max_pixels=64 * 63)
    assert info.value.kind == "image_too_large"
    with pytest.raises(derain.InputError):
        derain.decode_image(data, max_pixels=0)


@pytest.mark.parametrize(("height", "width"), [(720, 1280), (600, 400), (256, 256)])
def test_decode_and_prepare_is_the_prepared_whole_decode(height, width):
    """The service's way in decodes only a JPEG's centre square; the frame it prepares is the one
    a whole decode and ``prepare_frame`` give, pixel for pixel, for wide, tall and square frames."""
    data = encode(camera_like(height, width), "JPEG", quality=90, subsampling=2)
    prepared = derain.decode_and_prepare(data)
    assert prepared.shape == (256, 256, 3) and prepared.dtype == np.uint8
    assert np.array_equal(prepared, derain.prepare_frame(derain.decode_image(data)))
    png = encode(camera_like(height, width), "PNG")
    assert np.array_equal(derain.decode_and_prepare(png), derain.prepare_frame(derain.decode_image(png)))


def test_decode_and_prepare_refuses_what_cannot_be_a_frame():
    with pytest.raises(derain.ImageError) as info:
        derain.decode_and_prepare(b"not an image at all")
    assert info.value.kind == "unsupported_format"
    with pytest.raises(derain.ImageError) as info:
        derain.decode_and_prepare(encode(camera_like(200, 320), "JPEG"))
    assert info.value.kind == "image_too_small"
    with pytest.raises(derain.ImageError) as info:
        derain.decode_and_prepare(encode(camera_like(300, 300), "JPEG"), max_pixels=300 * 299)
    assert info.value.kind == "image_too_large"
