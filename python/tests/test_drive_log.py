"""`derain data rainify --drive-log`: a car's log joined to its footage, so a rainified real drive has
recorded angles for PilotNet; bad logs are clear errors before (or instead of) a town written."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from test_rainify import clean_folder

from derain.cli import main as cli_main
from derain.data import layout
from derain.data.drive_log import DriveLogError, read_drive_log
from derain.data.rainify import RainifyError, rainify

QUIET = {"log": lambda *_: None}


def write(path, text: str):
    path.write_text(text)
    return path


def test_a_time_keyed_log_is_interpolated_to_each_frame_and_its_segments_hold(tmp_path):
    clean_folder(tmp_path / "drive", frames=4)
    # 10 fps: frames at 0.0, 0.1, 0.2, 0.3 s; the log at its own rate, yaw across the wrap
    log = write(
        tmp_path / "drive.csv",
        "time_s,steering_wheel_deg,yaw_deg,segment,speed_kph\n"
        "0.00,10,170,,50\n"
        "0.15,-20,-170,sharp_turn,51\n"
        "0.30,40,-160,,52\n",
    )
    meta = rainify([tmp_path / "drive"], tmp_path / "out", fps=10, drive_logs=[log], **QUIET)
    recording = layout.Recording.open(tmp_path / "out")
    assert recording.validate() == []
    records = recording.frames("drive")
    assert [r.steering_wheel_deg for r in records] == pytest.approx([10, -10, 0, 40], abs=1e-5)
    assert [r.yaw_deg for r in records] == pytest.approx([170, -176.6667, -166.6667, -160], abs=1e-4)
    assert [r.segment for r in records] == ["straight", "straight", "sharp_turn", "sharp_turn"]
    assert all(math.isnan(r.x) and math.isnan(r.curvature) for r in records)  # not in the log
    assert meta["steering"] is True
    described = meta["sequences"]["drive"]["drive_log"]
    assert described["keyed_by"] == "time_s" and described["file"] == str(log)
    # the town is a steering recording now: PilotNet's frames take it, sharp turns left out on request
    from derain.data.datasets import SteeringFrames

    frames = SteeringFrames(tmp_path / "out", ["drive"], segments=["straight", "gradual_turn"])
    assert frames.angles == pytest.approx([10, -10], abs=1e-5)


def test_a_frame_keyed_log_follows_the_input_frames_that_every_keeps(tmp_path):
    clean_folder(tmp_path / "drive", frames=5)
    rows = "".join(f"{i},{i * 1.5},{i},{-i}\n" for i in range(5))
    log = write(tmp_path / "drive.csv", "frame,steering_wheel_deg,x,y\n" + rows)
    rainify([tmp_path / "drive"], tmp_path / "out", every=2, drive_logs=[log], **QUIET)
    records = layout.Recording.open(tmp_path / "out").frames("drive")
    # output frames 0, 1, 2 are the input's 0, 2, 4
    assert [r.steering_wheel_deg for r in records] == pytest.approx([0.0, 3.0, 6.0])
    assert [(r.x, r.y) for r in records] == [(0, 0), (2, -2), (4, -4)]


def test_frames_the_log_does_not_cover_are_refused_and_the_town_not_written(tmp_path):
    clean_folder(tmp_path / "drive", frames=3)
    out = tmp_path / "out"
    short = write(tmp_path / "short.csv", "time_s,steering_wheel_deg\n0,1\n0.05,2\n")
    with pytest.raises(
        RainifyError, match=r"short\.csv: frame 2 of the input, at 0\.080 s, .*0\.000-0\.050 s"
    ):
        rainify([tmp_path / "drive"], out, fps=25, drive_logs=[short], **QUIET)
    assert not (out / "drive").exists() and not list(out.glob(".drive*"))
    gap = write(tmp_path / "gap.csv", "frame,steering_wheel_deg\n0,1\n1,\n2,3\n")
    with pytest.raises(RainifyError, match=r"gap\.csv: no steering_wheel_deg for frame 1"):
        rainify([tmp_path / "drive"], out, drive_logs=[gap], **QUIET)
    # --max-frames trims the input to what the log covers
    rainify([tmp_path / "drive"], out, fps=25, drive_logs=[short], max_frames=2, **QUIET)
    assert layout.Recording.open(out).meta["towns"] == {"drive": 2}


@pytest.mark.parametrize(
    ("text", "problem"),
    [
        ("steering_wheel_deg\n1\n", "needs a frame or a time_s column"),
        ("time_s,yaw_deg\n0,1\n", "no steering_wheel_deg column"),
        ("time_s,steering_wheel_deg\n", "has no rows"),
        ("time_s,steering_wheel_deg\n0,1\nsoon,2\n", r"line 3: time_s 'soon' is not a number of seconds"),
        ("frame,steering_wheel_deg\n0.5,1\n", "line 2: frame '0.5' is not a whole number"),
        ("frame,steering_wheel_deg\n-1,1\n", "line 2: frame '-1' must be 0 or more"),
        ("time_s,steering_wheel_deg\n0,left\n", "line 2: steering_wheel_deg 'left' is not a number"),
        ("time_s,steering_wheel_deg\n0,inf\n", "line 2: steering_wheel_deg 'inf' is not a finite number"),
        ("time_s,steering_wheel_deg,segment\n0,1,roundabout\n", "line 2: segment 'roundabout' is not one of"),
        ("frame,steering_wheel_deg\n3,1\n3,2\n", "frame 3 appears twice"),
        ("time_s,steering_wheel_deg\n0,\n1,\n", "every steering_wheel_deg cell is empty"),
        ("time_s,steering_wheel_deg,speed_mps\n0,1,-3\n", r"speed_mps '-3' is not in \[0, 60\] m/s"),
    ],
)
def test_malformed_logs_name_the_file_and_the_problem(tmp_path, text, problem):
    path = write(tmp_path / "log.csv", text)
    with pytest.raises(DriveLogError, match=problem) as caught:
        read_drive_log(path)
    assert str(path) in str(caught.value)


def test_a_log_with_a_byte_order_mark_and_spaces_in_its_header_reads(tmp_path):
    path = tmp_path / "log.csv"
    path.write_bytes("\ufefftime_s, steering_wheel_deg\n1, -2.5\n0,0.5\n".encode())
    log = read_drive_log(path)
    assert log.at(0, 0.5)["steering_wheel_deg"] == pytest.approx(-1.0)  # rows sorted by time


@pytest.mark.parametrize("separator", [";", "\t"])
def test_a_spreadsheets_semicolons_or_tabs_separate_the_columns(tmp_path, separator):
    path = write(
        tmp_path / "log.csv", separator.join(["time_s", "steering_wheel_deg"]) + "\n0" + separator + "4\n"
    )
    assert read_drive_log(path).at(0, 0.0)["steering_wheel_deg"] == 4.0
    # with semicolons a spreadsheet writes a decimal comma; with commas "1,5" is two cells
    path = write(tmp_path / "comma.csv", "time_s;steering_wheel_deg\n0;1,5\n0,5;-2,25\n")
    assert read_drive_log(path).at(0, 0.5)["steering_wheel_deg"] == -2.25
    path = write(tmp_path / "tabs.csv", "time_s\tsteering_wheel_deg\n0\t1,5\n")
    with pytest.raises(DriveLogError, match="line 2: steering_wheel_deg '1,5' is not a number"):
        read_drive_log(path)


def test_the_cli_refuses_a_log_count_that_does_not_match_the_inputs_and_a_missing_log(tmp_path, capsys):
    clean_folder(tmp_path / "a", frames=1)
    clean_folder(tmp_path / "b", frames=1)
    log = write(tmp_path / "a.csv", "frame,steering_wheel_deg\n0,1\n")
    argv = ["data", "rainify", "--in", str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(tmp_path / "o")]
    assert cli_main([*argv, "--drive-log", str(log)]) == 1
    assert "--drive-log gives 1 log(s) for 2 input(s)" in capsys.readouterr().err
    assert cli_main([*argv, "--drive-log", str(log), str(tmp_path / "missing.csv")]) == 1
    assert f"{tmp_path / 'missing.csv'}: drive log not found" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()  # nothing written before the logs were read
    assert cli_main([*argv, "--drive-log", str(log), str(log)]) == 0
    assert json.loads((tmp_path / "o" / layout.META_FILE).read_text())["steering"] is True


def test_another_log_makes_another_recording_the_same_log_elsewhere_does_not(tmp_path, capsys):
    clean_folder(tmp_path / "drive", frames=2)
    out = tmp_path / "out"
    log = write(tmp_path / "drive.csv", "frame,steering_wheel_deg\n0,1\n1,2\n")
    rainify([tmp_path / "drive"], out, drive_logs=[log], **QUIET)
    moved = tmp_path / "moved"
    moved.mkdir()
    rainify([tmp_path / "drive"], out, drive_logs=[write(moved / "drive.csv", log.read_text())], **QUIET)
    other = write(tmp_path / "other.csv", "frame,steering_wheel_deg\n0,5\n1,6\n")
    with pytest.raises(RainifyError, match="with other drive_log; pass --overwrite"):
        rainify([tmp_path / "drive"], out, drive_logs=[other], **QUIET)
    with pytest.raises(RainifyError, match="with other drive_log"):
        rainify([tmp_path / "drive"], out, **QUIET)  # dropping the log would drop the angles
    rainify([tmp_path / "drive"], out, drive_logs=[other], overwrite=True, **QUIET)
    records = layout.Recording.open(out).frames("drive")
    assert [r.steering_wheel_deg for r in records] == [5, 6]
    # a recording with one town without a log has no steering for every town
    clean_folder(tmp_path / "plain", frames=1)
    meta = rainify([tmp_path / "plain"], out, **QUIET)
    assert meta["steering"] is False
    assert np.isnan(layout.Recording.open(out).frames("plain")[0].steering_wheel_deg)
    assert cli_main(["data", "inspect", str(out)]) == 0
    assert "steering angles: 2 of 3 frames (frames without one: plain: 1)" in capsys.readouterr().out


def test_a_recordings_own_frames_csv_is_a_drive_log_for_its_clear_frames(tmp_path):
    clean_folder(tmp_path / "town05", frames=3)
    recorded = [
        layout.FrameRecord(i, 0.1 * i, 2.0 * i, -1.0, 90.0, 0.5 * i, 7.0 * i, 0.001 * i, segment)
        for i, segment in enumerate(("straight", "intersection", "gradual_turn"))
    ]
    log = tmp_path / "frames.csv"
    log.write_bytes(layout.frames_csv_bytes(recorded))
    rainify([tmp_path / "town05"], tmp_path / "out", fps=10, drive_logs=[log], **QUIET)
    written = layout.Recording.open(tmp_path / "out").frames("town05")
    for column in ("steering_wheel_deg", "x", "y", "yaw_deg", "road_wheel_deg", "curvature"):
        assert [getattr(r, column) for r in written] == pytest.approx([getattr(r, column) for r in recorded])
    assert [r.segment for r in written] == [r.segment for r in recorded]
    assert (
        layout.Recording.open(tmp_path / "out").meta["sequences"]["town05"]["drive_log"]["keyed_by"]
        == "frame"
    )


def test_a_logged_speed_slants_each_frames_streaks_as_that_constant_speed_would(tmp_path):
    clean_folder(tmp_path / "drive", frames=2)
    log = write(tmp_path / "drive.csv", "frame,steering_wheel_deg,speed_mps\n0,0,0\n1,0,30\n")
    options = {"seed": 2, "intensity": "heavy", **QUIET}
    meta = rainify([tmp_path / "drive"], tmp_path / "logged", drive_logs=[log], **options)
    assert meta["sequences"]["drive"]["drive_log"]["columns"] == ["speed_mps", "steering_wheel_deg"]
    for speed in (0, 30):  # the same drops (the same seed, town and frame), the car at one speed
        rainify([tmp_path / "drive"], tmp_path / f"at{speed}", speed_mps=speed, **options)

    def frame(folder: str, index: int) -> bytes:
        return (tmp_path / folder / "drive" / "heavy_rain" / layout.image_name(index)).read_bytes()

    assert frame("logged", 0) == frame("at0", 0) != frame("at30", 0)
    assert frame("logged", 1) == frame("at30", 1) != frame("at0", 1)


def test_a_time_keyed_log_takes_a_videos_own_frame_rate_and_an_image_folder_needs_fps(tmp_path):
    import cv2

    frames = clean_folder(tmp_path / "drive", frames=3)
    video = tmp_path / "drive.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"FFV1"), 5, (320, 256))
    for rgb in frames:
        writer.write(rgb[..., ::-1])
    writer.release()
    log = write(tmp_path / "log.csv", "time_s,steering_wheel_deg\n0,0\n1,10\n")
    # the video says 5 frames/s: frames at 0, 0.2, 0.4 s (25 would put them at 0, 0.04, 0.08)
    meta = rainify([video], tmp_path / "out", drive_logs=[log], **QUIET)
    assert meta["sequences"]["drive"]["fps"] == pytest.approx(5)
    records = layout.Recording.open(tmp_path / "out").frames("drive")
    assert [r.steering_wheel_deg for r in records] == pytest.approx([0, 2, 4], abs=1e-5)
    assert [r.time_s for r in records] == pytest.approx([0, 0.2, 0.4])
    # an image folder has no rate of its own: a log keyed by time is refused until --fps gives one
    with pytest.raises(RainifyError, match=r"an image folder has no frame rate, and .*log\.csv is keyed by "):
        rainify([tmp_path / "drive"], tmp_path / "out2", drive_logs=[log], **QUIET)
    assert not (tmp_path / "out2").exists()
    rainify([tmp_path / "drive"], tmp_path / "out2", fps=5, drive_logs=[log], **QUIET)
    angles = [r.steering_wheel_deg for r in layout.Recording.open(tmp_path / "out2").frames("drive")]
    assert angles == pytest.approx([0, 2, 4], abs=1e-5)
