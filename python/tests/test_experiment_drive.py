"""`derain experiment drive`: PilotNet on a drive's rainy frames as they came and derained, against the
car's own log; the same angles as the steering test on the same frames, and clear refusals."""

from __future__ import annotations

import csv
import json

import pytest
from _native_models import export_tiny

from derain.cli import main
from derain.data import layout
from derain.experiments import drive, steering


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    root = tmp_path_factory.mktemp("drive-models")
    return {key: export_tiny(root, key).path for key in ("derain_net", "pilotnet")}


def test_a_drive_gets_the_steering_tests_angles_for_the_same_frames(tiny_recording, models, tmp_path):
    recording = layout.Recording.open(tiny_recording)
    (town,) = recording.split_towns("test")
    argv = ["--derain", str(models["derain_net"]), "--pilotnet", str(models["pilotnet"])]
    assert main([
        "experiment", "steering", "--data", str(tiny_recording), *argv, "--skip-prenet", "--no-progress",
        "--speed-seconds", "0", "--out", str(tmp_path / "steering"),
    ]) == 0  # fmt: skip
    assert main([
        "experiment", "drive", "--in", str(tiny_recording / town / "heavy_rain"), "--town", town,
        "--drive-log", str(tiny_recording / town / layout.FRAMES_FILE), *argv, "--out", str(tmp_path / "drive"),
    ]) == 0  # fmt: skip
    with (tmp_path / "steering" / steering.FRAMES_FILE).open() as f:
        tested = {int(r["frame"]): r for r in csv.DictReader(f)}
    with (tmp_path / "drive" / drive.FRAMES_FILE).open() as f:
        driven = {int(r["frame"]): r for r in csv.DictReader(f)}
    # the steering test keeps the lane-following frames, and so does the drive
    assert driven.keys() == tested.keys() and driven
    for frame, row in driven.items():
        assert float(row["recorded_deg"]) == pytest.approx(float(tested[frame]["recorded_deg"]), abs=1e-4)
        assert float(row["raw_deg"]) == pytest.approx(float(tested[frame]["heavy_rain"]), abs=1e-4)
        assert float(row["derained_deg"]) == pytest.approx(float(tested[frame]["derained_heavy"]), abs=1e-4)
    results = json.loads((tmp_path / "drive" / drive.JSON_FILE).read_text())
    assert results["summary"]["frames"] == len(driven)
    assert results["drives"][0]["keyed_by"] == "frame"
    left_out = sum(1 for r in recording.frames(town) if r.segment in steering.EXCLUDED_SEGMENTS)
    assert sum(results["left_out"].values()) == left_out
    text = (tmp_path / "drive" / drive.REPORT_FILE).read_text()
    assert "## Steering error against the driver" in text and "Derained frame (ours)" in text
    assert (tmp_path / "drive" / drive.FIGURE_FILE).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_summary_on_fixed_numbers():
    frames = [
        drive.DriveFrame("d", i, i / 10, "straight", recorded, raw, derained)
        for i, (recorded, raw, derained) in enumerate([(0.0, 4.0, 1.0), (2.0, 0.0, 2.5), (-1.0, -1.0, -2.0)])
    ]
    s = drive.drive_summary(frames, draws=200)
    assert s["frames"] == 3
    assert s["conditions"]["raw"]["mae_deg"] == pytest.approx(2.0)  # 4, 2, 0
    assert s["conditions"]["derained"]["mae_deg"] == pytest.approx(2.5 / 3)  # 1, 0.5, 1
    assert s["conditions"]["raw"]["mean_error_deg"] == pytest.approx(2 / 3)  # +4, -2, 0
    gain = s["derained_minus_raw_abs_error"]
    assert gain["mean_deg"] == pytest.approx((-3 - 1.5 + 1) / 3)
    assert (gain["frames_better"], gain["frames_worse"]) == (2, 1)
    low, high = gain["interval95"]
    assert -3 <= low <= gain["mean_deg"] <= high <= 1
    with pytest.raises(ValueError, match="no frames"):
        drive.drive_summary([])
    # a straight road's log (one angle throughout) has no R² to give, nor has one frame
    flat = [drive.DriveFrame("d", i, i / 10, "straight", 0.0, 0.5 * i, 0.1) for i in range(3)]
    assert drive.drive_summary(flat, draws=50)["conditions"]["raw"]["r2_vs_recorded"] is None
    one = drive.drive_summary(flat[:1], draws=50)
    assert one["conditions"]["raw"]["r2_vs_recorded"] is None
    assert one["derained_minus_raw_abs_error"]["interval95"] is None
    # several drives: each its own row, and on how many deraining lowered the error
    worse = [drive.DriveFrame("c", i, i / 10, "straight", 0.0, 0.0, 1.0) for i in range(3)]
    three = [
        {"drive": name, "summary": drive.drive_summary(rows, draws=50)}
        for name, rows in (("a", frames), ("b", flat), ("c", worse))
    ]
    table = "\n".join(drive._per_drive(three))
    assert "| a | 3 | 2.000 | 0.833 | -1.167 [" in table and "| c | 3 | 0.000 | 1.000 | +1.000 [" in table
    assert "lowered PilotNet's mean error on 2 of 3 drives" in table
    assert "(too few frames)" in drive.report_markdown(
        {
            "summary": one,
            "drives": [],
            "left_out": {},
            "backend": "rust",
            "jobs": 1,
            "seconds": 1.0,
            "models": {k: {"path": f"{k}.onnx", "provenance": {}} for k in ("derain", "pilotnet")},
        }
    )


def test_bad_drives_are_refused_naming_the_problem(tiny_recording, models, tmp_path, capsys):
    recording = layout.Recording.open(tiny_recording)
    (town,) = recording.split_towns("test")
    frames = tiny_recording / town / "heavy_rain"
    argv = [
        "experiment", "drive", "--in", str(frames), "--derain", str(models["derain_net"]),
        "--pilotnet", str(models["pilotnet"]), "--out", str(tmp_path / "out"),
    ]  # fmt: skip
    short = tmp_path / "short.csv"
    short.write_text("time_s,steering_wheel_deg\n0,1\n0.05,2\n")
    assert main([*argv, "--drive-log", str(short), "--fps", "10"]) == 1
    assert f"{short}: frame 1 of the input, at 0.100 s" in capsys.readouterr().err
    assert main([*argv, "--drive-log", str(short), str(short)]) == 1
    assert "--drive-log gives 2 log(s) for 1 input(s)" in capsys.readouterr().err
    turns = tmp_path / "turns.csv"
    turns.write_text("frame,steering_wheel_deg,segment\n" + "".join(f"{i},1,sharp_turn\n" for i in range(50)))
    assert main([*argv, "--drive-log", str(turns)]) == 1
    assert "no lane-following frames to evaluate (left out: {'sharp_turn':" in capsys.readouterr().err
    assert main([*argv, "--drive-log", str(tmp_path / "missing.csv")]) == 1
    assert "missing.csv: drive log not found" in capsys.readouterr().err
    argv[3] = str(tmp_path / "nowhere")
    assert main([*argv, "--drive-log", str(short), "--fps", "10"]) == 1
    err = capsys.readouterr()
    assert f"{tmp_path / 'nowhere'}: no such folder or video" in err.err and "drive:" not in err.out
    assert not (tmp_path / "out").exists()
