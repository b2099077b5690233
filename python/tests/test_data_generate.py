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


def test_leftover_temporary_files_are_removed_on_resume(tmp_path, capsys):
    out = tmp_path / "rec"
    args = ["data", "generate", "--preset", "tiny", "--towns", TOWN, "--frames", "1", "--workers", "1"]
    assert main([*args, "--out", str(out)]) == 0
    # what derain.files.atomic_write leaves when a run is killed mid-write
    leftovers = [
        out / TOWN / "clear" / ".000000.png.0123456789abcdef.tmp.png",
        out / TOWN / ".frames.csv.0123456789abcdef.tmp.csv",
        out / ".meta.json.0123456789abcdef.tmp.json",
    ]
    for path in leftovers:
        path.write_bytes(b"half written")
    sidecar = out / TOWN / "clear" / "._000000.png"  # not ours: left alone
    sidecar.write_bytes(b"macOS")
    assert main(["data", "inspect", str(out)]) == 0
    assert "images: clear 1, light_rain 1, heavy_rain 1" in capsys.readouterr().out
    assert main([*args, "--out", str(out)]) == 0  # every frame done: nothing rendered again
    assert not any(p.exists() for p in leftovers) and sidecar.exists()


def test_bad_meta_workers_and_out_are_refused_naming_them(tmp_path, capsys):
    args = ["data", "generate", "--preset", "tiny", "--towns", TOWN, "--frames", "1"]
    out = tmp_path / "rec"
    out.mkdir()
    (out / "meta.json").write_text("[]")
    assert main([*args, "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert f"{out / 'meta.json'}: expected a JSON object" in err and "Traceback" not in err
    assert main([*args, "--workers", "-1", "--out", str(tmp_path / "new")]) == 1
    assert "--workers must be 0 (every core) or more, not -1" in capsys.readouterr().err
    assert not (tmp_path / "new").exists()
    (tmp_path / "file").write_text("not a folder")
    for target in (tmp_path / "file", tmp_path / "file" / "rec"):
        assert main([*args, "--out", str(target)]) == 1
        assert f"--out {target}: " in capsys.readouterr().err
