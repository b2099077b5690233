"""`derain eval` through each engine on a tiny recording."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from _native_models import export_tiny

import derain
from derain import contract
from derain.checkpoint import save_checkpoint
from derain.cli import main
from derain.data.layout import Recording
from derain.evaluate import evaluate
from derain.models import model_config, model_name


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A tiny derain_net as an ONNX file and as the run folder it came from."""
    directory = tmp_path_factory.mktemp("eval_models")
    model = export_tiny(directory, "derain_net", seed=3)
    run = directory / "run"
    state = {
        "model": model_name(model.module),
        "arch": model_config(model.module),
        "state_dict": model.module.state_dict(),
        "epoch": 1,
    }
    save_checkpoint(run, state)
    return model.path, run


def test_backends_agree_and_metrics_are_the_ones_of_the_frames(tiny_recording, tiny):
    onnx_path, run = tiny
    torch.set_num_threads(1)
    reports = {
        "rust": evaluate(onnx_path, tiny_recording, "test", backend="rust", limit=2, progress=False),
        "onnxruntime": evaluate(
            onnx_path, tiny_recording, "test", backend="onnxruntime", limit=2, progress=False
        ),
        "torch": evaluate(run, tiny_recording, "test", backend="torch", limit=2, progress=False),
    }
    towns = Recording.open(tiny_recording).split_towns("test")
    for report in reports.values():
        assert report["frames"] == 2 * len(towns)
        assert set(report["groups"]) == {f"{town}/heavy_rain" for town in towns}
    rust = reports["rust"]["overall"]
    for other in ("onnxruntime", "torch"):
        theirs = reports[other]["overall"]
        # The engines agree within one grey level per pixel, so their scores nearly coincide.
        assert theirs["derained"]["psnr"] == pytest.approx(rust["derained"]["psnr"], abs=0.05)
        assert theirs["derained"]["ssim"] == pytest.approx(rust["derained"]["ssim"], abs=2e-3)
        assert theirs["rainy"] == rust["rainy"]

    # Recompute one frame's PSNR by hand from the engine's output.
    recording = Recording.open(tiny_recording)
    town = towns[0]
    record = recording.frames(town)[0]
    derainer = derain.Derainer(onnx_path)
    derained = derainer.derain(recording.load_image(town, "heavy_rain", record.frame))
    clear = contract.prepare_frame(recording.load_image(town, "clear", record.frame))
    mse = np.mean((derained / 255.0 - clear / 255.0) ** 2)
    by_hand = 10 * np.log10(1 / mse)
    one = evaluate(onnx_path, tiny_recording, "test", backend="rust", limit=1, progress=False)
    assert one["groups"][f"{town}/heavy_rain"]["derained"]["psnr"] == pytest.approx(by_hand, abs=1e-3)


def test_cli_prints_a_table_and_writes_json(tiny_recording, tiny, tmp_path, capsys):
    onnx_path, _ = tiny
    out = tmp_path / "report.json"
    code = main(
        [
            "eval",
            "--model",
            str(onnx_path),
            "--data",
            str(tiny_recording),
            "--split",
            "test",
            "--limit",
            "1",
            "--rain",
            "both",
            "--json",
            str(out),
            "--no-progress",
        ]
    )
    assert code == 0
    text = capsys.readouterr().out
    assert "overall" in text and "PSNR" in text and "backend rust" in text
    report = json.loads(out.read_text())
    assert {g.split("/")[1] for g in report["groups"]} == {"heavy_rain", "light_rain"}


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--model", "{missing}"], "no such model file"),
        (["--data", "{missing}"], "does not exist"),
        (["--backend", "torch"], "run folder"),
        (["--backend", "rust", "--model", "{run}"], "is a folder"),
        (["--backend", "onnxruntime", "--model", "{run}"], "is a folder"),
        (["--limit", "0"], "--limit"),
        # the report never replaces what it scores, nor waits for the end to find a folder
        (["--json", "{model}"], "would replace the model"),
        (["--json", "{data}/meta.json"], "lies in the recording"),
        (["--json", "{tmp}"], "a folder, not a file"),
    ],
)
def test_cli_errors_name_the_problem(tiny_recording, tiny, tmp_path, capsys, args, message):
    onnx_path, run = tiny
    base = {"--model": str(onnx_path), "--data": str(tiny_recording)}
    it = iter(args)
    for flag, value in zip(it, it, strict=True):
        base[flag] = value.format(
            missing=tmp_path / "nope", run=run, model=onnx_path, data=tiny_recording, tmp=tmp_path
        )
    argv = ["eval", "--no-progress"] + [x for kv in base.items() for x in kv]
    model_bytes, meta = onnx_path.read_bytes(), (tiny_recording / "meta.json").read_bytes()
    assert main(argv) == 1
    assert message in capsys.readouterr().err
    assert onnx_path.read_bytes() == model_bytes and (tiny_recording / "meta.json").read_bytes() == meta


def test_a_frame_the_contract_refuses_is_named(tiny_recording, tiny, tmp_path, capsys):
    import shutil

    import cv2

    data = shutil.copytree(tiny_recording, tmp_path / "rec")
    meta = json.loads((data / "meta.json").read_text())
    del meta["camera"]  # no size to check against: the contract is what refuses the frame
    (data / "meta.json").write_text(json.dumps(meta))
    town = Recording.open(data).split_towns("test")[0]
    small = Recording.open(data).image_path(town, "heavy_rain", 1)
    for weather in ("heavy_rain", "clear"):  # a pair of one size, below the contract's
        cv2.imwrite(str(Recording.open(data).image_path(town, weather, 1)), np.zeros((100, 100, 3), np.uint8))
    onnx_path, _ = tiny
    assert main(["eval", "--no-progress", "--model", str(onnx_path), "--data", str(data)]) == 1
    err = capsys.readouterr().err
    assert f"{small}:" in err and "too small" in err


def test_both_rains_score_the_rain_each_town_of_a_mixed_recording_holds(tmp_path):
    from test_rainify import clean_folder

    from derain.data.layout import RecordingError
    from derain.data.rainify import rainify

    rec = tmp_path / "rec"
    for name, intensity in (("light", "light"), ("heavy", "heavy")):
        clean_folder(tmp_path / name, frames=2)
        rainify([tmp_path / name], rec, split="test", intensity=intensity, log=lambda *_: None)
    model = export_tiny(tmp_path, "derain_residual").path
    report = evaluate(model, rec, "test", rain="both", progress=False)
    assert report["frames"] == 4
    with pytest.raises(RecordingError, match="light: no heavy_rain frames"):
        evaluate(model, rec, "test", rain="heavy_rain", progress=False)
