"""`derain data generate`'s options, through the CLI (rendering in this process: no renderer of
another test module may be alive here, since a new GL context would take over its current one)."""

from __future__ import annotations

import json

import pytest

from derain.cli import main

TOWN = "town02"


def test_fps_sets_the_camera_step_and_bad_rates_are_refused(tmp_path, capsys):
    out = tmp_path / "fast"
    args = ["data", "generate", "--preset", "tiny", "--towns", TOWN, "--frames", "2", "--workers", "1"]
    assert main([*args, "--fps", "30", "--out", str(out)]) == 0
    meta = json.loads((out / "meta.json").read_text())
    assert meta["dt_s"] == pytest.approx(1 / 30)
    times = [float(line.split(",")[1]) for line in (out / TOWN / "frames.csv").read_text().splitlines()[1:]]
    assert times[1] - times[0] == pytest.approx(1 / 30, abs=1e-3)
    assert main([*args, "--fps", "0", "--out", str(tmp_path / "bad")]) == 2
    assert "--fps must be between 0.5 and 120" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()
    for ratio in ("nan", "inf", "0"):
        assert main([*args, "--steering-ratio", ratio, "--out", str(tmp_path / "bad")]) == 1
        assert "steering ratio must be a positive number" in capsys.readouterr().err
    assert main([*args, "--seed=-1", "--out", str(tmp_path / "bad")]) == 1
    assert "--seed must be 0 or more, not -1" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()
