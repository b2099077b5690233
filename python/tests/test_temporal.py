"""The temporal deraining model end to end in Python: export with K in the contract, the Rust
engine's windows and per-stream history against PyTorch, and `derain experiment temporal`."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest
import torch

import derain
from derain import contract
from derain.export import export_onnx, read_metadata
from derain.models import build_model


def _temporal_model(seed: int = 0, frames: int = 3) -> torch.nn.Module:
    """A tiny temporal model whose head is not zero, so the frames before change the output."""
    torch.manual_seed(seed)
    model = build_model("derain_net", {"width": 4, "code_channels": 8, "residual": True, "frames": frames})
    with torch.no_grad():
        for p in model.head.parameters():
            p.copy_(0.05 * torch.randn(p.shape))
    return model.eval()


@pytest.fixture(scope="module")
def temporal_onnx(tmp_path_factory):
    model = _temporal_model()
    path = tmp_path_factory.mktemp("temporal") / "temporal.onnx"
    export_onnx(model, "derain", path, {"scheme": "test"}, parity_inputs=1)
    return model, path


@pytest.fixture(scope="module")
def pilotnet_onnx(tmp_path_factory):
    torch.manual_seed(1)
    path = tmp_path_factory.mktemp("pilot") / "pilotnet.onnx"
    export_onnx(build_model("pilotnet", {}).eval(), "steering", path, {"scheme": "test"}, parity_inputs=1)
    return path


def frames(count: int, size=(256, 256), seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, size=(*size, 3), dtype=np.uint8) for _ in range(count)]


def torch_derain(model, window: list[np.ndarray]) -> np.ndarray:
    x = np.concatenate([contract.frame_tensor(contract.prepare_frame(f)) for f in window])[None]
    with torch.no_grad():
        return model(torch.from_numpy(x)).numpy()


def test_the_export_carries_the_window_and_the_rust_engine_matches_torch(temporal_onnx):
    model, path = temporal_onnx
    meta = read_metadata(path)
    assert meta["contract"]["frames"] == 3 and meta["contract"]["input"]["shape"] == [1, 9, 256, 256]
    assert meta["contract"] == contract.default_contract("derain", frames=3)
    derainer = derain.Derainer(path)
    assert derainer.frames == 3
    window = frames(3, seed=4)
    expected = torch_derain(model, window)
    tensor = np.concatenate([contract.frame_tensor(f) for f in window])[None]
    assert np.abs(derainer.run_tensor(tensor) - expected).max() <= 1e-4
    got = derainer.derain_window(window).astype(int)
    assert np.abs(got - contract.output_to_image(expected).astype(int)).max() <= 1
    # a frame alone is its own window, repeated; and the frames before do change the output
    np.testing.assert_array_equal(derainer.derain(window[-1]), derainer.derain_window([window[-1]] * 3))
    assert not np.array_equal(derainer.derain(window[-1]), derainer.derain_window(window))
    with pytest.raises(derain.InputError, match="windows of 3 consecutive frames, got 2"):
        derainer.derain_window(window[:2])
    with pytest.raises(derain.InputError, match="list of frames"):
        derainer.derain_window(5)
    # a window is read no further than one frame past its length: an endless one is refused too
    with pytest.raises(derain.InputError, match="windows of 3 consecutive frames, got more than 3"):
        derainer.derain_window(itertools.repeat(window[0]))
    with pytest.raises(derain.InputError, match="only a derain model"):
        derain.default_contract_json("steering", 2)


def test_a_pipeline_keeps_one_streams_history_until_reset_or_a_new_size(temporal_onnx, pilotnet_onnx):
    _, path = temporal_onnx
    pipeline = derain.Pipeline.load(path, pilotnet_onnx)
    assert pipeline.frames == 3
    stream = frames(5, seed=2)
    for i, frame in enumerate(stream):
        result = pipeline.run_stream(frame)
        window = [stream[0] if j < 0 else stream[j] for j in range(i - 2, i + 1)]
        np.testing.assert_array_equal(result["derained"], pipeline.run_window(window)["derained"])
        assert result["history_reset"] is None
    pipeline.reset()
    alone = pipeline.run_stream(stream[3])
    np.testing.assert_array_equal(alone["derained"], pipeline.run(stream[3])["derained"])
    other_camera = frames(1, size=(300, 400), seed=9)[0]
    assert pipeline.run_stream(other_camera)["history_reset"] == "size_changed"
    assert pipeline.run(stream[0])["history_reset"] is None


def test_flicker_and_windows_helpers():
    from derain.experiments.temporal import flicker, windows

    still = [np.full((4, 4, 3), 7, np.uint8)] * 3
    assert flicker(still) == 0.0
    moving = [np.zeros((2, 2, 3), np.uint8), np.full((2, 2, 3), 10, np.uint8)]
    assert flicker(moving) == 10.0
    seq = [np.full((1, 1, 3), v, np.uint8) for v in range(4)]
    assert [[int(f[0, 0, 0]) for f in w] for w in windows(seq, 3)] == [
        [0, 0, 0],
        [0, 0, 1],
        [0, 1, 2],
        [1, 2, 3],
    ]


def test_the_temporal_experiment_writes_its_report_and_numbers(
    tiny_recording, temporal_onnx, pilotnet_onnx, tmp_path
):
    from derain.experiments.temporal import run_temporal

    torch.manual_seed(3)
    single = tmp_path / "single.onnx"
    export_onnx(
        build_model("derain_net", {"width": 4, "residual": True}).eval(),
        "derain",
        single,
        {},
        parity_inputs=1,
    )
    out = tmp_path / "report"
    results = run_temporal(
        tiny_recording,
        single,
        temporal_onnx[1],
        pilotnet_onnx,
        out,
        "test",
        ceiling=True,
        log=lambda *_: None,
    )
    data = json.loads((out / "temporal.json").read_text())
    for name in ("single", "temporal"):
        for key in ("psnr_heavy", "ssim_heavy", "mae_heavy_deg", "flicker", "psnr_light", "mae_light_deg"):
            assert np.isfinite(data[name][key]), (name, key)
    # the single model is the identity at initialisation: it returns the rainy input unchanged
    assert data["single"]["psnr_heavy"] == pytest.approx(data["inputs"]["psnr_heavy"], abs=1e-9)
    assert data["temporal"]["frames_per_window"] == 3 and results["frames"] == data["frames"]
    # the ceiling: the drop-free twins are other frames than the rainy ones, and the identity model
    # returns them unchanged
    ceiling = data["ceiling"]
    assert np.isfinite(ceiling["psnr_heavy_drops"]) and ceiling["psnr_heavy_drops"] > 15
    assert ceiling["psnr_heavy_single_without_drops"] == pytest.approx(ceiling["psnr_heavy_without_drops"])
    assert ceiling["clear_rerender_min_psnr_db"] is None or ceiling["clear_rerender_min_psnr_db"] >= 50
    text = (out / "temporal.md").read_text()
    assert "temporal, K = 3" in text and "temporal_heavy_rain.gif" in text
    assert "The ceiling: the same rain without its drops" in text
    assert (out / "temporal_heavy_rain.gif").stat().st_size > 0
    with pytest.raises(ValueError, match="needs a temporal model"):
        run_temporal(tiny_recording, single, single, pilotnet_onnx, out, "test", log=lambda *_: None)


def test_the_rain_is_rendered_again_without_its_drops_and_checked_against_the_recording(
    tiny_recording, tmp_path
):
    import shutil

    from derain.data.layout import Recording
    from derain.experiments.temporal_ceiling import check_matches_recording, render_without_drops

    recording = Recording.open(tiny_recording)
    twins = render_without_drops(recording, "town05", ("heavy_rain",))
    assert len(twins["clear"]) == len(twins["heavy_rain"]) == len(recording.frames("town05"))
    for frame, (clear, twin) in enumerate(zip(twins["clear"], twins["heavy_rain"], strict=True)):
        assert np.array_equal(clear, recording.load_image("town05", "clear", frame))  # deterministic
        rainy = recording.load_image("town05", "heavy_rain", frame)
        assert not np.array_equal(twin, rainy)  # the drops are gone ...
        assert np.abs(twin.astype(int) - rainy.astype(int)).mean() < 10  # ... and nothing else changed
    assert check_matches_recording(recording, "town05", twins["clear"]) == np.inf
    with pytest.raises(ValueError, match="another generator version"):
        check_matches_recording(recording, "town05", [255 - c for c in twins["clear"]])
    # a recording the built-in generator did not make is refused, naming its meta.json
    other = tmp_path / "other"
    shutil.copytree(tiny_recording, other)
    meta = json.loads((other / "meta.json").read_text())
    (other / "meta.json").write_text(json.dumps({**meta, "generator": "carla"}))
    with pytest.raises(ValueError, match="meta.json.*only the built-in generator"):
        render_without_drops(Recording.open(other), "town05", ("heavy_rain",))


def test_the_drops_error_budget():
    from derain.experiments.temporal import drop_bound_db, drop_share

    assert drop_share(30.0, 20.0) == pytest.approx(0.1)  # 1e-3 of 1e-2
    assert drop_bound_db(30.0, 20.0) == pytest.approx(-10 * np.log10(0.9))
    assert drop_bound_db(20.0, 20.0) == float("inf")  # the drops are all of the error


def test_the_temporal_experiment_pools_each_mae_over_the_lane_following_frames():
    from derain.experiments.temporal import pool_town_scores

    # town a: 10 frames, 1 lane-following at 10 deg; town b: 10 frames, 9 at 0 deg; town c: none
    chunks = [
        (10, 1, {"frames_per_window": 3, "psnr_heavy": 20.0, "mae_heavy_deg": 10.0}),
        (10, 9, {"frames_per_window": 3, "psnr_heavy": 30.0, "mae_heavy_deg": 0.0}),
        (20, 0, {"frames_per_window": 3, "psnr_heavy": 40.0, "mae_heavy_deg": float("nan")}),
    ]
    pooled = pool_town_scores(chunks)
    assert pooled["mae_heavy_deg"] == pytest.approx(1.0)  # 10 deg on 1 of the 10 lane frames
    assert pooled["psnr_heavy"] == pytest.approx((10 * 20 + 10 * 30 + 20 * 40) / 40)
    assert pooled["frames_per_window"] == 3


def test_the_temporal_experiment_refuses_a_test_town_without_angles_before_evaluating(
    tiny_recording, temporal_onnx, pilotnet_onnx, tmp_path
):
    from _recordings import copy_without_test_angles

    from derain.experiments.temporal import run_temporal

    data = tmp_path / "data"
    csv_path = copy_without_test_angles(tiny_recording, data)  # footage without angles
    single = tmp_path / "single.onnx"
    export_onnx(build_model("derain_net", {"width": 4, "residual": True}).eval(), "derain", single, {})
    with pytest.raises(ValueError, match=f"{csv_path}: no steering angle"):
        run_temporal(
            data, single, temporal_onnx[1], pilotnet_onnx, tmp_path / "out", "test", log=lambda *_: None
        )
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("backend", ["rust", "onnxruntime"])
def test_the_one_frame_engines_refuse_a_temporal_onnx_model_on_both_onnx_backends(temporal_onnx, backend):
    from derain.experiments.engines import EngineError, load

    with pytest.raises(EngineError, match="a temporal model \\(it reads 3 consecutive frames\\)"):
        load(temporal_onnx[1], "derain", backend)


def test_the_torch_engine_refuses_a_temporal_run_folder(temporal_onnx, tmp_path):
    from derain.checkpoint import save_checkpoint
    from derain.experiments.engines import EngineError, load
    from derain.models import model_config, model_name

    model = temporal_onnx[0]
    run = tmp_path / "run"
    state = {
        "model": model_name(model),
        "arch": model_config(model),
        "state_dict": model.state_dict(),
        "epoch": 1,
    }
    save_checkpoint(run, state)
    with pytest.raises(EngineError, match="a temporal model \\(it reads 3 consecutive frames\\)"):
        load(run, "derain", "torch")
