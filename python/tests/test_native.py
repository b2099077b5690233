"""The Rust bindings (derain._native) as Python sees them: types, errors, threads and forks."""

from __future__ import annotations

import ast
import multiprocessing
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from _native_models import export_tiny

import derain
from derain import contract


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    directory = tmp_path_factory.mktemp("native_models")
    return {key: export_tiny(directory, key) for key in ("derain_net", "derain_net_wide", "pilotnet")}


def random_frame(shape, seed=0):
    return np.random.default_rng(seed).integers(0, 256, size=shape, dtype=np.uint8)


def test_the_stub_lists_what_the_module_holds():
    # _native.pyi's __all__ is what type checkers and `from derain import *` believe exists: a
    # function added to the module without its stub (or a stub for one that is gone) fails here
    stub = Path(derain.__file__).with_name("_native.pyi")
    tree = ast.parse(stub.read_text(encoding="utf-8"))
    listed = next(
        ast.literal_eval(node.value)
        for node in tree.body
        if isinstance(node, ast.Assign) and any(getattr(t, "id", None) == "__all__" for t in node.targets)
    )
    held = {name for name in dir(derain._native) if not name.startswith("_")}
    assert sorted(listed) == sorted(held)


# --- the exception classes -------------------------------------------------------------------


def test_exception_hierarchy_is_documented_one():
    assert issubclass(derain.DerainError, RuntimeError)
    assert issubclass(derain.ModelError, derain.DerainError)
    assert issubclass(derain.ContractError, derain.ModelError)
    assert issubclass(derain.InputError, derain.DerainError)
    assert issubclass(derain.ImageError, derain.InputError)
    assert issubclass(derain.InferenceError, derain.DerainError)
    assert derain.ImageError.__module__ == "derain"


# --- contract functions ----------------------------------------------------------------------


@pytest.mark.parametrize(
    "shape",
    [(256, 256, 3), (300, 420, 3), (481, 257, 3), (720, 1280, 3), (260, 300), (300, 260, 1), (400, 300, 4)],
)
def test_prepare_frame_accepts_any_size_and_channel_count(shape):
    out = contract.prepare_frame(random_frame(shape))
    assert out.shape == (256, 256, 3) and out.dtype == np.uint8
    assert out.flags["C_CONTIGUOUS"]


def test_prepare_frame_of_a_256_square_is_the_identity():
    frame = random_frame((256, 256, 3), seed=3)
    np.testing.assert_array_equal(contract.prepare_frame(frame), frame)


def test_grey_and_rgba_become_rgb():
    grey = random_frame((256, 256), seed=1)
    np.testing.assert_array_equal(contract.prepare_frame(grey), np.repeat(grey[..., None], 3, axis=2))
    rgba = random_frame((256, 256, 4), seed=2)
    np.testing.assert_array_equal(contract.prepare_frame(rgba), rgba[..., :3])


def test_strided_views_give_the_same_result_as_copies():
    frame = random_frame((300, 500, 3), seed=4)
    bgr_view = frame[:, :, ::-1]  # what an OpenCV frame flipped to RGB looks like
    crop_view = frame[10:290, 20:480]
    for view in (bgr_view, crop_view):
        assert not view.flags["C_CONTIGUOUS"]
        np.testing.assert_array_equal(contract.prepare_frame(view), contract.prepare_frame(view.copy()))


def test_fortran_ordered_frames_and_tensors_are_read_in_row_major_order(models):
    # a transposed frame's buffer is contiguous column by column: read as rows it was another image
    grey = random_frame((400, 300), seed=11)
    for view in (grey.T, np.asfortranarray(random_frame((300, 400, 3), seed=12))):
        assert view.flags["F_CONTIGUOUS"] and not view.flags["C_CONTIGUOUS"]
        np.testing.assert_array_equal(
            contract.prepare_frame(view), contract.prepare_frame(view.copy(order="C"))
        )
    tensor = contract.frame_tensor(random_frame((256, 256, 3), seed=13))
    np.testing.assert_array_equal(
        contract.output_to_image(np.asfortranarray(tensor)), contract.output_to_image(tensor)
    )
    steerer = derain.Steerer(models["pilotnet"].path)
    yuv = contract.steering_input(random_frame((256, 256, 3), seed=14))[None]
    assert steerer.run_tensor(np.asfortranarray(yuv)) == pytest.approx(steerer.run_tensor(yuv), abs=1e-4)


def test_a_float_tensor_at_an_odd_byte_offset_is_copied_not_a_panic():
    tensor = contract.frame_tensor(random_frame((256, 256, 3), seed=15))
    buffer = np.zeros(tensor.nbytes + 1, np.uint8)
    buffer[1:] = tensor.view(np.uint8).ravel()
    unaligned = np.frombuffer(buffer.data, np.float32, count=tensor.size, offset=1).reshape(tensor.shape)
    assert not unaligned.flags["ALIGNED"]
    np.testing.assert_array_equal(contract.output_to_image(unaligned), contract.output_to_image(tensor))


def test_steering_input_is_yuv_of_the_road_crop():
    grey = np.full((256, 256, 3), 100, dtype=np.uint8)
    yuv = contract.steering_input(grey)
    assert yuv.shape == (3, 66, 200) and yuv.dtype == np.float32
    np.testing.assert_allclose(yuv[0], 100.0, atol=1e-3)
    np.testing.assert_allclose(yuv[1:], 128.0, atol=1e-3)
    # Only rows 100..228 matter: changing the sky leaves the input unchanged.
    frame = random_frame((256, 256, 3), seed=5)
    other_sky = frame.copy()
    other_sky[:100] = 0
    np.testing.assert_array_equal(contract.steering_input(frame), contract.steering_input(other_sky))


def test_frame_tensor_and_output_to_image_round_trip():
    frame = random_frame((256, 256, 3), seed=6)
    tensor = contract.frame_tensor(frame)
    assert tensor.shape == (3, 256, 256) and tensor.dtype == np.float32
    np.testing.assert_allclose(tensor, frame.transpose(2, 0, 1) / 255.0, atol=1e-7)
    np.testing.assert_array_equal(contract.output_to_image(tensor), frame)
    np.testing.assert_array_equal(contract.output_to_image(tensor[None]), frame)
    clamped = contract.output_to_image(np.full((3, 256, 256), 1.5, dtype=np.float32))
    assert (clamped == 255).all()


def test_default_contracts_are_the_documented_ones():
    derain_contract = contract.default_contract("derain")
    steering = contract.default_contract("steering")
    assert derain_contract["input"]["shape"] == [1, 3, 256, 256]
    assert derain_contract["frame"] == {"crop": "center_square", "size": 256, "filter": "triangle"}
    assert steering["road_crop"] == {"top": 100, "left": 0, "height": 128, "width": 256}
    assert steering["input"]["shape"] == [1, 3, 66, 200]
    with pytest.raises(derain.InputError, match="unknown contract kind"):
        contract.default_contract("banana")
    # each bad argument named for what it is (the frames used to be checked before the kind)
    with pytest.raises(derain.InputError, match="unknown contract kind"):
        derain.default_contract_json("banana", 3)
    with pytest.raises(derain.InputError, match="at least 1"):
        derain.default_contract_json("steering", 0)
    with pytest.raises(derain.InputError, match="frames 17"):
        derain.default_contract_json("derain", 17)
    with pytest.raises(derain.InputError, match="only a derain model"):
        derain.default_contract_json("steering", 3)


@pytest.mark.parametrize(
    ("value", "error", "kind", "message"),
    [
        (np.zeros((255, 800, 3), np.uint8), derain.ImageError, "image_too_small", "800x255 is too small"),
        (np.zeros((256, 256, 3), np.float32), derain.InputError, "invalid_input", "dtype uint8"),
        (np.zeros((256, 256, 2), np.uint8), derain.InputError, "invalid_input", "got shape"),
        (np.zeros((2, 256, 256, 3), np.uint8), derain.InputError, "invalid_input", "got shape"),
        ([[1, 2], [3, 4]], derain.InputError, "invalid_input", "numpy uint8 array"),
    ],
)
def test_bad_frames_raise_the_documented_classes(value, error, kind, message):
    with pytest.raises(error, match=message) as info:
        contract.prepare_frame(value)
    assert info.value.kind == kind


def test_prepared_functions_refuse_unprepared_frames():
    with pytest.raises(derain.InputError, match="prepare_frame first"):
        contract.steering_input(np.zeros((256, 256), np.uint8))
    with pytest.raises(derain.InputError):
        contract.frame_tensor(np.zeros((300, 300, 3), np.uint8))
    with pytest.raises(derain.InputError, match="shape"):
        contract.output_to_image(np.zeros((3, 255, 256), np.float32))
    with pytest.raises(derain.InputError, match="float32"):
        contract.output_to_image(np.zeros((3, 256, 256), np.float64))


def test_validate_contract_json_uses_the_core_rules():
    canonical = contract.default_contract_json("derain")
    assert derain.validate_contract_json(canonical) == canonical
    with pytest.raises(derain.ContractError, match="unknown version 7") as info:
        derain.validate_contract_json(canonical.replace('"version":1', '"version":7'))
    assert info.value.kind == "malformed_contract"


# --- engines ---------------------------------------------------------------------------------


def test_derainer_runs_any_frame_and_agrees_with_its_parts(models):
    derainer = derain.Derainer(models["derain_net"].path)
    frame = random_frame((300, 420, 3), seed=7)
    out = derainer.derain(frame)
    assert out.shape == (256, 256, 3) and out.dtype == np.uint8
    prepared = contract.prepare_frame(frame)
    np.testing.assert_array_equal(derainer.prepare(frame), prepared)
    network = derainer.run_tensor(contract.frame_tensor(prepared)[None])
    assert network.shape == (1, 3, 256, 256) and network.dtype == np.float32
    np.testing.assert_array_equal(out, contract.output_to_image(network))


def test_derain_full_returns_the_frame_at_its_own_size(models, tmp_path):
    identity = derain.Derainer(export_tiny(tmp_path, "derain_residual").path)
    yy, xx = np.mgrid[0:300, 0:640]
    frame = np.stack([xx % 256, (yy * 3) % 256, (xx + 2 * yy) % 200 + 30], axis=-1).astype(np.uint8)
    frame[::7, ::5] = 255  # thin bright marks, finer than the contract's frame holds
    out = identity.derain_full(frame)
    assert out.shape == frame.shape and out.dtype == np.uint8
    # a network that changes nothing leaves the camera's pixels as they were, detail included
    difference = np.abs(out.astype(int) - frame.astype(int))
    assert difference.mean() < 1.0 and np.percentile(difference, 99) <= 3
    # tall frames, grey frames; a frame the contract refuses is refused here too
    assert identity.derain_full(frame.transpose(1, 0, 2)).shape == (640, 300, 3)
    assert identity.derain_full(frame[..., 0]).shape == (300, 640, 3)
    with pytest.raises(derain.ImageError, match="too small"):
        identity.derain_full(frame[:200])
    with pytest.raises(derain.ImageError):
        derain.Derainer(models["derain_net"].path, max_pixels=100_000).derain_full(frame)
    repainting = derain.Derainer(models["derain_net"].path).derain_full(frame)
    assert repainting.shape == frame.shape and not np.array_equal(repainting, frame)
    assert derain.FULL_FRAME_GUIDE_RADIUS >= 1 and 0 < derain.FULL_FRAME_GUIDE_EPS < 1e-2


def test_both_vector_widths_compute_the_same(models):
    # the direct convolution loops laid out for AVX2's 8 lanes and AVX-512's 16 (two AVX2
    # registers per vector on a CPU without AVX-512): the same networks within float rounding
    assert derain.direct_vectors() in (
        "AVX-512 (16 lanes)",
        "AVX2 + FMA (8 lanes)",
        "none (tract's lowering)",
    )
    assert derain.tract_kernels() in (
        "tract's default kernels",
        "tract's 256-bit FMA kernels (its AVX-512 ones off)",
        "tract's default kernels (AVX-512, kept on this full-width AVX-512 CPU)",
    )
    tensor = contract.frame_tensor(random_frame((256, 256, 3), seed=9))[None]
    yuv = contract.steering_input(random_frame((256, 256, 3), seed=10))[None]
    for key, engine, x in (("derain_net_wide", derain.Derainer, tensor), ("pilotnet", derain.Steerer, yuv)):
        outputs = [engine(models[key].path, vector_lanes=lanes).run_tensor(x) for lanes in (8, 16)]
        np.testing.assert_allclose(outputs[0], outputs[1], rtol=0, atol=1e-4)
        np.testing.assert_allclose(engine(models[key].path).run_tensor(x), outputs[0], rtol=0, atol=1e-4)
    with pytest.raises(derain.InputError, match="vector_lanes must be 8 or 16, not 4"):
        derain.Derainer(models["derain_net"].path, vector_lanes=4)
    # the documented InputError, not pyo3's OverflowError or TypeError
    for bad in (-1, 2**70, 8.0, "8"):
        with pytest.raises(derain.InputError, match="vector_lanes"):
            derain.Steerer(models["pilotnet"].path, vector_lanes=bad)


def test_info_is_a_dict_with_contract_and_provenance(models):
    derainer = derain.Derainer(models["derain_net"].path)
    info = derainer.info()
    assert info["kind"] == "derain"
    assert info["input_shape"] == [1, 3, 256, 256]
    assert info["contract"] == contract.default_contract("derain")
    assert info["provenance"]["scheme"] == "test"
    assert info["path"] == str(models["derain_net"].path) == str(derainer.path)
    assert "Derainer(" in repr(derainer)


def test_steerer_and_pipeline(models):
    steerer = derain.Steerer(models["pilotnet"].path)
    derainer = derain.Derainer(models["derain_net"].path)
    frame = random_frame((288, 384, 3), seed=8)
    angle = steerer.steer(frame)
    assert isinstance(angle, float)
    yuv = contract.steering_input(contract.prepare_frame(frame))
    np.testing.assert_allclose(steerer.run_tensor(yuv[None])[0, 0], angle, rtol=1e-6, atol=1e-6)

    pipeline = derain.Pipeline(derainer, steerer)
    result = pipeline.run(frame)
    np.testing.assert_array_equal(result["derained"], derainer.derain(frame))
    assert result["steering_raw_deg"] == pytest.approx(angle, abs=1e-6)
    assert result["steering_derained_deg"] == pytest.approx(steerer.steer(result["derained"]), abs=1e-6)
    assert set(result["timings"]) == {"preprocess", "derain", "steer_derained", "steer_raw", "total"}
    assert result["timings"]["total"] >= result["timings"]["derain"] >= 0.0

    loaded = derain.Pipeline.load(models["derain_net"].path, models["pilotnet"].path)
    np.testing.assert_array_equal(loaded.run(frame)["derained"], result["derained"])
    assert loaded.derainer.info()["kind"] == "derain" and loaded.steerer.info()["kind"] == "steering"


def test_model_errors_are_documented_classes(models, tmp_path):
    with pytest.raises(derain.ModelError, match="not found") as info:
        derain.Derainer(tmp_path / "missing.onnx")
    assert info.value.kind == "model_not_found"

    garbage = tmp_path / "garbage.onnx"
    garbage.write_bytes(b"this is not a protobuf")
    with pytest.raises(derain.ModelError, match="garbage.onnx") as info:
        derain.Derainer(garbage)
    assert info.value.kind == "not_onnx"

    with pytest.raises(derain.ModelError, match="steering model") as info:
        derain.Derainer(models["pilotnet"].path)
    assert info.value.kind == "wrong_model_kind"
    with pytest.raises(derain.ModelError, match="derain model"):
        derain.Steerer(models["derain_net"].path)
    with pytest.raises(derain.ModelError):
        derain.Pipeline.load(models["pilotnet"].path, models["derain_net"].path)

    import onnx

    proto = onnx.load(models["derain_net"].path)
    del proto.metadata_props[:]
    bare = tmp_path / "no_contract.onnx"
    onnx.save(proto, bare)
    with pytest.raises(derain.ContractError, match="no_contract.onnx") as info:
        derain.Derainer(bare)
    assert info.value.kind == "missing_contract"


def test_input_errors_from_engines(models):
    derainer = derain.Derainer(models["derain_net"].path, max_pixels=300 * 300)
    with pytest.raises(derain.ImageError, match="exceeds the limit") as info:
        derainer.derain(np.zeros((301, 300, 3), np.uint8))
    assert info.value.kind == "image_too_large"
    with pytest.raises(derain.ImageError, match="too small"):
        derainer.derain(np.zeros((100, 100, 3), np.uint8))
    with pytest.raises(derain.InputError, match="shape"):
        derainer.run_tensor(np.zeros((1, 3, 66, 200), np.float32))
    with pytest.raises(derain.InputError, match="max_pixels"):
        derain.Derainer(models["derain_net"].path, max_pixels=0)
    for bad in (-1, 2**70, 1.5):
        with pytest.raises(derain.InputError, match="max_pixels must be a positive whole number"):
            derain.Derainer(models["derain_net"].path, max_pixels=bad)
        with pytest.raises(derain.InputError, match="max_pixels"):
            derain.decode_image(b"", max_pixels=bad)


def test_a_huge_broadcast_view_is_refused_before_its_pixels_are_copied(models):
    # 30 GB as numpy claims it, a few bytes in memory: copied first, it aborted the process
    huge = np.broadcast_to(np.zeros((1, 1, 3), np.uint8), (100_000, 100_000, 3))
    derainer = derain.Derainer(models["derain_net"].path)
    steerer = derain.Steerer(models["pilotnet"].path)
    pipeline = derain.Pipeline(derainer, steerer)
    for call in (derainer.derain, derainer.prepare, steerer.steer, pipeline.run, derain.prepare_frame):
        with pytest.raises(derain.ImageError, match="100000x100000 .* exceeds the limit") as info:
            call(huge)
        assert info.value.kind == "image_too_large"


# --- threads and forks -----------------------------------------------------------------------


def _progress_inside_calls(call, calls: int) -> int:
    """How many of ``calls`` long native calls a spinning Python thread made progress in the middle
    of. While a call holds the GIL no other Python thread can run, so the spinner's timestamps can
    only fall near a call's edges (the interpreter switches threads between bytecodes, every
    switch interval, set tiny here); a released GIL lets it stamp throughout."""
    stamps: list[float] = []
    stop = threading.Event()

    def spin() -> None:
        while not stop.is_set():
            stamps.append(time.perf_counter())
            for _ in range(200):
                pass

    previous = sys.getswitchinterval()
    sys.setswitchinterval(0.0005)
    spinner = threading.Thread(target=spin, daemon=True)
    spinner.start()
    try:
        windows = []
        for _ in range(calls):
            start = time.perf_counter()
            call()
            end = time.perf_counter()
            third = (end - start) / 3
            windows.append((start + third, end - third))
    finally:
        stop.set()
        spinner.join()
        sys.setswitchinterval(previous)
    stamped = np.asarray(stamps)
    return sum(bool(((stamped > lo) & (stamped < hi)).any()) for lo, hi in windows)


def test_the_gil_is_released_during_inference_and_preprocessing(models):
    derainer = derain.Derainer(models["derain_net_wide"].path)
    frame = random_frame((720, 1280, 3), seed=9)
    # The frame's copy into the core runs under the GIL, before the detached crop and resize; with
    # an RGB frame the copy can take most of the call (a fresh 36 MB buffer's page faults), so the
    # middle of the call falls in the copy. A grey frame is a third of the bytes to copy, and the
    # core's detached work (the crop made RGB, then resized) dominates the call.
    big = random_frame((2000, 2000), seed=10)
    assert _progress_inside_calls(lambda: derainer.derain(frame), calls=6) >= 4
    assert _progress_inside_calls(lambda: contract.prepare_frame(big), calls=6) >= 4


def test_the_detector_sees_a_call_that_holds_the_gil():
    """The check above must be able to fail: numpy's sort of an object array compares in C with
    the GIL held throughout, so the spinner cannot stamp inside it."""
    values = np.array([str(i) for i in range(300_000)], dtype=object)
    assert _progress_inside_calls(lambda: np.sort(values), calls=6) <= 2


def test_two_threads_share_one_derainer(models):
    derainer = derain.Derainer(models["derain_net"].path)
    frames = [random_frame((300, 400, 3), seed=s) for s in range(8)]
    expected = [derainer.derain(f) for f in frames]
    results: dict[int, np.ndarray] = {}

    def work(indices):
        for i in indices:
            results[i] = derainer.derain(frames[i])

    threads = [threading.Thread(target=work, args=(range(k, 8, 2),)) for k in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for i, want in enumerate(expected):
        np.testing.assert_array_equal(results[i], want)


def _child_work(args):
    model_path, seed = args
    frame = random_frame((300, 400, 3), seed=seed)
    prepared = contract.prepare_frame(frame)
    yuv = contract.steering_input(prepared)
    derained = derain.Derainer(model_path).derain(frame)
    return prepared, yuv, derained


def test_safe_in_forked_workers(models):
    path = models["derain_net"].path
    # Use the engine in the parent first: a fork must not inherit a half-held lock or a pool.
    parent = [_child_work((path, s)) for s in range(3)]
    context = multiprocessing.get_context("fork")
    with context.Pool(2) as pool:
        children = pool.map(_child_work, [(path, s) for s in range(3)])
    for mine, theirs in zip(parent, children, strict=True):
        for a, b in zip(mine, theirs, strict=True):
            np.testing.assert_array_equal(a, b)


def test_torch_dataloader_workers_use_the_contract():
    import torch
    from torch.utils.data import DataLoader, Dataset

    class Frames(Dataset):
        def __len__(self):
            return 4

        def __getitem__(self, index):
            frame = random_frame((288, 384, 3), seed=index)
            return torch.from_numpy(contract.steering_input(contract.prepare_frame(frame)))

    loader = DataLoader(Frames(), batch_size=2, num_workers=2, multiprocessing_context="fork")
    batches = torch.cat(list(loader))
    expected = torch.stack([Frames()[i] for i in range(4)])
    torch.testing.assert_close(batches, expected, rtol=0, atol=0)
