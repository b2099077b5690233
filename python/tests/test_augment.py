"""Photometric augmentation: one camera transform on input and target, reproducible, within range."""

from __future__ import annotations

import pytest
import torch

from derain.data.augment import PhotometricAugment, augment_pair, blur

torch.set_num_threads(1)


def pair(n: int = 4) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    clear = torch.rand(n, 3, 32, 32, generator=g) * 0.8
    return clear.clone(), clear


def test_identical_inputs_stay_identical_and_in_range():
    rainy, clear = pair()
    a, b = augment_pair(
        rainy,
        clear,
        PhotometricAugment(jpeg_probability=1.0, blur_probability=1.0),
        torch.Generator().manual_seed(1),
    )
    assert torch.equal(a, b), "a clear -> clear pair stays an identity pair"
    assert a.min() >= 0 and a.max() <= 1
    assert not torch.allclose(a, clear, atol=1e-3)


def test_same_generator_same_draw_and_other_seed_other_draw():
    rainy, clear = pair()
    settings = PhotometricAugment()
    first = augment_pair(rainy, clear, settings, torch.Generator().manual_seed(5))
    again = augment_pair(rainy, clear, settings, torch.Generator().manual_seed(5))
    other = augment_pair(rainy, clear, settings, torch.Generator().manual_seed(6))
    assert torch.equal(first[0], again[0]) and torch.equal(first[1], again[1])
    assert not torch.equal(first[0], other[0])


def test_the_difference_between_input_and_target_is_kept_up_to_the_camera_gain():
    rainy, clear = pair()
    rainy[:, :, 10:20, 5] = 1.0  # a streak
    settings = PhotometricAugment(
        blur_probability=0.0,
        noise_std=(0.0, 0.0),
        jpeg_probability=0.0,
        exposure=(0.5, 0.5),
        white_balance=0.0,
    )
    a, b = augment_pair(rainy, clear, settings, torch.Generator().manual_seed(0))
    assert torch.allclose(a - b, (rainy - clear) * 0.5, atol=1e-6)


def test_blur_keeps_a_constant_image_and_smooths_an_edge():
    flat = torch.full((2, 3, 16, 16), 0.4)
    assert torch.allclose(blur(flat, torch.tensor([0.5, 1.0])), flat, atol=1e-6)
    edge = torch.zeros(1, 3, 16, 16)
    edge[..., 8:] = 1.0
    out = blur(edge, torch.tensor([1.0]))
    assert 0.0 < float(out[0, 0, 0, 7]) < 0.5 < float(out[0, 0, 0, 8]) < 1.0


def test_bad_ranges_are_refused():
    with pytest.raises(ValueError, match="exposure"):
        PhotometricAugment(exposure=(1.4, 0.6))
    with pytest.raises(ValueError, match="jpeg_probability"):
        PhotometricAugment(jpeg_probability=1.5)


def test_a_share_below_one_leaves_the_other_images_exactly_as_recorded():
    rainy, clear = pair(64)
    rainy = rainy * 0.9  # a pair that differs, so a transform shows on both sides
    a, b = augment_pair(
        rainy,
        clear,
        PhotometricAugment(probability=0.5, noise_std=(0.01, 0.02)),
        torch.Generator().manual_seed(3),
    )
    kept = [i for i in range(64) if torch.equal(a[i], rainy[i]) and torch.equal(b[i], clear[i])]
    assert 16 <= len(kept) <= 48, len(kept)  # about half untouched, the rest transformed
    nothing = augment_pair(
        rainy, clear, PhotometricAugment(probability=0.0), torch.Generator().manual_seed(3)
    )
    assert torch.equal(nothing[0], rainy) and torch.equal(nothing[1], clear)
    with pytest.raises(ValueError, match="probability"):
        PhotometricAugment(probability=1.5)


def test_a_window_gets_one_camera_and_its_target_the_current_frames_noise():
    settings = PhotometricAugment(blur_probability=0.5, jpeg_probability=0.0, noise_std=(0.01, 0.02))
    generator = torch.Generator().manual_seed(3)
    frame = torch.rand(4, 3, 16, 16, generator=generator) * 0.5 + 0.25
    window = torch.cat([frame, frame, frame], dim=1)  # three identical frames
    a, b = augment_pair(window, frame.clone(), settings, torch.Generator().manual_seed(9))
    assert a.shape == (4, 9, 16, 16) and b.shape == (4, 3, 16, 16)
    assert torch.equal(a[:, 6:], b)  # the current frame: the target's transform and noise
    earlier, current = a[:, :3], a[:, 6:]
    assert not torch.equal(earlier, current)  # noise of its own
    assert (earlier - current).abs().mean() < 0.05  # ... but the same gain and blur
    single = augment_pair(frame.clone(), frame.clone(), settings, torch.Generator().manual_seed(9))
    assert torch.equal(single[1], b)  # a window draws the single frame's stream first
    with pytest.raises(ValueError, match="RGB frames"):
        augment_pair(torch.zeros(1, 4, 8, 8), torch.zeros(1, 3, 8, 8), settings, generator)
