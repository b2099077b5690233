"""`derain experiment real` on a tiny rainified clip: the table, the do-no-harm marks, the figures."""

from __future__ import annotations

import json

import numpy as np
import pytest
from _native_models import export_tiny
from test_rainify import clean_folder

from derain.cli import main as cli_main
from derain.data.rainify import rainify
from derain.experiments.real import streak_filter_rain


def test_streak_filter_rain_adds_bright_slanted_streaks():
    clean = np.full((64, 64, 3), 80, np.uint8)
    rainy = streak_filter_rain(clean, np.random.default_rng(0))
    assert rainy.shape == clean.shape and rainy.dtype == np.uint8
    assert rainy.max() > 120  # streaks are brighter than the scene
    assert np.array_equal(rainy, streak_filter_rain(clean, np.random.default_rng(0)))


def test_real_report_scores_inputs_and_models(tmp_path):
    clean_folder(tmp_path / "clip", frames=3, size=(320, 256))
    rainify([tmp_path / "clip"], tmp_path / "rec", split="test", log=lambda *_: None)
    identity = export_tiny(tmp_path, "derain_residual")
    paper = export_tiny(tmp_path, "derain_net")
    out = tmp_path / "reports"
    args = ["experiment", "real", "--data", str(tmp_path / "rec"), "--out", str(out)]
    args += ["--model", f"identity={identity.path}", "--model", f"paper={paper.path}"]
    assert cli_main(args) == 0
    results = json.loads((out / "real.json").read_text())
    scores = results["scores"]
    assert results["frames"] == 3 and set(scores) == {"light_rain", "heavy_rain", "streak_filter", "clear"}
    # an identity model returns every input as it came: its scores are the input's
    for rain, row in scores.items():
        assert row["identity"]["psnr"] == row["input"]["psnr"], rain
    assert scores["clear"]["identity"]["psnr"] >= 100  # identical frames (PSNR capped)
    assert scores["clear"]["paper"]["psnr"] < 40  # an untrained repainting network changes the frame
    text = (out / "real.md").read_text()
    assert "| heavy rain (rainify, our physics) |" in text and "✗" in text
    assert (out / "real_grid_heavy_rain.png").is_file()
    assert "camera's own size" not in text
    assert cli_main([*args[:6], "--model", "oops"]) == 1
    # at the camera's own size too: the identity model still gives back the input's scores
    assert cli_main([*args, "--full-frame"]) == 0
    full = json.loads((out / "real.json").read_text())["full_frame"]
    assert full["sizes"] == ["320x256"] and full["frames"] == 3
    assert set(full["scores"]) == set(scores)
    for rain, row in full["scores"].items():
        if rain != "clear":
            assert row["identity"]["psnr"] == pytest.approx(row["input"]["psnr"], abs=0.5), rain
    assert full["scores"]["clear"]["identity"]["psnr"] > 40  # the guided fit's rounding, no more
    assert full["scores"]["clear"]["paper"]["psnr"] < 40
    assert "## At the camera's own size (320x256)" in (out / "real.md").read_text()


def test_a_clip_whose_towns_hold_different_rain_scores_each_rain_over_its_own_frames(tmp_path):
    out_rec = tmp_path / "rec"
    for name, intensity, frames in (("light", "light", 2), ("heavy", "heavy", 3)):
        clean_folder(tmp_path / name, frames=frames, size=(320, 256))
        rainify([tmp_path / name], out_rec, split="test", intensity=intensity, log=lambda *_: None)
    identity = export_tiny(tmp_path, "derain_residual")
    out = tmp_path / "reports"
    args = [
        "experiment",
        "real",
        "--data",
        str(out_rec),
        "--out",
        str(out),
        "--model",
        f"identity={identity.path}",
    ]
    assert cli_main(args) == 0
    results = json.loads((out / "real.json").read_text())
    assert results["frames"] == 5
    assert results["frames_per_rain"] == {"light_rain": 2, "heavy_rain": 3, "streak_filter": 5, "clear": 5}
    # the identity model's scores are the input's, each rain's mean over its own frames
    for rain, row in results["scores"].items():
        assert row["identity"]["psnr"] == row["input"]["psnr"], rain
    text = (out / "real.md").read_text()
    assert "| light rain (rainify, our physics), 2 frames |" in text
    assert "| heavy rain (rainify, our physics), 3 frames |" in text
    assert (out / "real_grid_heavy_rain.png").is_file()
