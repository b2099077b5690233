"""The contract as the Rust core applies it, against an independent reading of docs/contract.md, the
training pipeline's datasets, and onnxruntime and PyTorch on the same networks.

The reference below is written from the spec with PIL and numpy, not from the Rust code, so a
disagreement means one of the two misreads the contract.
"""

from __future__ import annotations

import numpy as np
import onnxruntime as ort
import pytest
import torch
from _native_models import export_tiny
from PIL import Image

import derain
from derain import contract

FRAME_SHAPES = [(256, 256, 3), (288, 384, 3), (480, 640, 3), (720, 1280, 3), (301, 257, 3), (270, 260)]


def reference_prepare(frame: np.ndarray) -> np.ndarray:
    """docs/contract.md: RGB, centre square (integer-division margins), triangle resize to 256."""
    rgb = np.repeat(frame[..., None], 3, axis=2) if frame.ndim == 2 else frame[..., :3]
    height, width = rgb.shape[:2]
    side = min(width, height)
    left, top = (width - side) // 2, (height - side) // 2
    square = Image.fromarray(np.ascontiguousarray(rgb[top : top + side, left : left + side]))
    # PIL's BILINEAR is a separable triangle filter, widened when downscaling (antialiased).
    return np.asarray(square.resize((256, 256), Image.Resampling.BILINEAR))


def reference_steering_input(frame256: np.ndarray) -> np.ndarray:
    """docs/contract.md: road rows 100..228, resize to 200x66 in 8-bit, full-range BT.601 YUV."""
    road = Image.fromarray(np.ascontiguousarray(frame256[100:228, 0:256]))
    small = np.asarray(road.resize((200, 66), Image.Resampling.BILINEAR)).astype(np.float64)
    r, g, b = small[..., 0], small[..., 1], small[..., 2]
    y = 0.299 * r + 0.587 * g + 0.114 * b
    u = -0.168736 * r - 0.331264 * g + 0.5 * b + 128
    v = 0.5 * r - 0.418688 * g - 0.081312 * b + 128
    return np.stack([y, u, v]).astype(np.float32)


def camera_like(shape, seed):
    """Smooth structure plus noise: closer to a camera frame than pure noise, still random."""
    rng = np.random.default_rng(seed)
    h, w = shape[:2]
    yy, xx = np.mgrid[0:h, 0:w] / max(h, w)
    channels = shape[2] if len(shape) == 3 else 1
    base = np.stack(
        [127 + 100 * np.sin(6 * xx * (c + 1) + 4 * yy + rng.uniform(0, 6)) for c in range(channels)], axis=-1
    )
    noisy = base + rng.normal(0, 20, size=base.shape)
    out = np.clip(noisy, 0, 255).round().astype(np.uint8)
    return out[..., 0] if len(shape) == 2 else out


@pytest.mark.parametrize("shape", FRAME_SHAPES)
def test_prepare_frame_matches_the_spec_within_one_grey_level(shape):
    frame = camera_like(shape, seed=sum(shape))
    ours = contract.prepare_frame(frame).astype(int)
    ref = reference_prepare(frame).astype(int)
    diff = np.abs(ours - ref)
    assert diff.max() <= 1, f"max {diff.max()}, mean {diff.mean():.3f}"


@pytest.mark.parametrize("seed", range(3))
def test_steering_input_matches_the_spec(seed):
    frame = contract.prepare_frame(camera_like((288, 384, 3), seed=seed))
    ours = contract.steering_input(frame)
    ref = reference_steering_input(frame)
    # One grey level of the 8-bit resize moves Y by at most 1 and U, V by at most ~0.6 each.
    np.testing.assert_allclose(ours, ref, atol=1.0 + 1e-3)


def test_road_rows_are_the_rows_pilotnet_reads():
    top, bottom = contract.road_rows()
    assert 0 <= top < bottom <= 256
    frame = contract.prepare_frame(camera_like((288, 384, 3), seed=5))
    reference = contract.steering_input(frame)
    outside = frame.copy()
    outside[:top] = 255 - outside[:top]
    outside[bottom:] = 255 - outside[bottom:]
    np.testing.assert_array_equal(contract.steering_input(outside), reference)
    inside = frame.copy()
    inside[top] = 255 - inside[top]
    inside[bottom - 1] = 255 - inside[bottom - 1]
    assert not np.array_equal(contract.steering_input(inside), reference)


def test_training_datasets_feed_what_the_contract_makes(tiny_recording):
    from derain.data.datasets import PairedFrames
    from derain.data.layout import Recording

    recording = Recording.open(tiny_recording)
    town = recording.split_towns("train")[0]
    dataset = PairedFrames(tiny_recording, [town], rain="heavy_rain", max_frames_per_town=2)
    for index in range(len(dataset)):
        item = dataset[index]
        ref = dataset.refs[index]
        raw = recording.load_image(ref.town, ref.weather, ref.frame)
        expected = contract.prepare_frame(raw)
        np.testing.assert_array_equal(item["rainy"].numpy().transpose(1, 2, 0), expected)
        assert np.abs(reference_prepare(raw).astype(int) - expected.astype(int)).max() <= 1


# --- the network: tract (Rust) against onnxruntime and PyTorch -------------------------------


@pytest.fixture(scope="module")
def tiny_models(tmp_path_factory):
    directory = tmp_path_factory.mktemp("parity_models")
    return {key: export_tiny(directory, key, seed=11) for key in ("derain_net", "prenet", "pilotnet")}


def ort_session(path):
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


@pytest.mark.parametrize("key", ["derain_net", "prenet"])
def test_deraining_networks_agree_across_engines(tiny_models, key):
    model = tiny_models[key]
    derainer = derain.Derainer(model.path)
    session = ort_session(model.path)
    input_name = session.get_inputs()[0].name
    torch.set_num_threads(1)
    for seed, shape in enumerate(FRAME_SHAPES[:4]):
        frame = np.random.default_rng(seed).integers(0, 256, size=shape, dtype=np.uint8)
        x = contract.frame_tensor(contract.prepare_frame(frame))[None]
        rust = derainer.run_tensor(x)
        (onnx_out,) = session.run(None, {input_name: x})
        with torch.no_grad():
            torch_out = model.module(torch.from_numpy(x)).numpy()
        np.testing.assert_allclose(rust, onnx_out, atol=1e-4, rtol=0)
        np.testing.assert_allclose(rust, torch_out, atol=1e-4, rtol=0)
        # After the contract's 8-bit conversion: within one grey level, and the whole Rust path
        # (derain) is exactly its parts.
        ours = derainer.derain(frame).astype(int)
        for other in (onnx_out, torch_out):
            assert np.abs(ours - contract.output_to_image(other).astype(int)).max() <= 1
        np.testing.assert_array_equal(ours, contract.output_to_image(rust))


def test_pilotnet_agrees_across_engines(tiny_models):
    model = tiny_models["pilotnet"]
    steerer = derain.Steerer(model.path)
    session = ort_session(model.path)
    input_name = session.get_inputs()[0].name
    for seed, shape in enumerate(FRAME_SHAPES):
        frame = np.random.default_rng(seed).integers(0, 256, size=shape, dtype=np.uint8)
        yuv = contract.steering_input(contract.prepare_frame(frame))[None]
        rust = steerer.run_tensor(yuv)
        (onnx_out,) = session.run(None, {input_name: yuv})
        with torch.no_grad():
            torch_out = model.module(torch.from_numpy(yuv)).numpy()
        np.testing.assert_allclose(rust, onnx_out, atol=1e-4, rtol=1e-5)
        np.testing.assert_allclose(rust, torch_out, atol=1e-4, rtol=1e-5)
        assert steerer.steer(frame) == pytest.approx(float(rust[0, 0]), abs=1e-6)
