"""`derain video` on a short video made on the fly from the generator's test-town frames."""

from __future__ import annotations

import csv

import cv2
import numpy as np
import pytest
from _native_models import export_tiny

import derain
from derain import contract
from derain.cli import main
from derain.data.layout import Recording
from derain.video import FrameSource, VideoError, crop_regions, derain_video

FPS = 12.0


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    directory = tmp_path_factory.mktemp("video_models")
    return export_tiny(directory, "derain_net", seed=5).path, export_tiny(directory, "pilotnet", seed=6).path


@pytest.fixture(scope="module")
def rainy_frames(tiny_recording):
    recording = Recording.open(tiny_recording)
    town = recording.split_towns("test")[0]
    return [recording.load_image(town, "heavy_rain", r.frame) for r in recording.frames(town)]


@pytest.fixture(scope="module")
def rainy_video(rainy_frames, tmp_path_factory):
    """The rainy test-town frames as a lossless (FFV1) video, so decoded frames equal the PNGs."""
    path = tmp_path_factory.mktemp("video_in") / "rainy.mkv"
    height, width = rainy_frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), FPS, (width, height))
    assert writer.isOpened()
    for frame in rainy_frames:
        writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    writer.release()
    return path


def read_video(path):
    capture = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, bgr = capture.read()
        if not ok:
            break
        frames.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    fps = capture.get(cv2.CAP_PROP_FPS)
    capture.release()
    return frames, fps


def read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def run(models, source, out, **kwargs):
    model, steering = models
    return derain_video(source, out, model=model, steering_model=steering, progress=False, **kwargs)


def test_derained_output_equals_the_pipeline(models, rainy_video, rainy_frames, tmp_path):
    out = tmp_path / "derained.mkv"
    summary = run(models, rainy_video, out, layout="derained", overlay=False, workers=2)
    assert summary["frames"] == len(rainy_frames) and not summary["interrupted"]
    frames, fps = read_video(out)
    assert len(frames) == len(rainy_frames)
    assert fps == pytest.approx(FPS)
    rows = read_csv(tmp_path / "derained.csv")
    assert [int(r["frame"]) for r in rows] == list(range(len(rainy_frames)))
    pipeline = derain.Pipeline.load(*models)
    for i, (written, rainy) in enumerate(zip(frames, rainy_frames, strict=True)):
        expected = pipeline.run(rainy)
        np.testing.assert_array_equal(written, expected["derained"])
        for column in ("steering_raw_deg", "steering_derained_deg"):
            assert float(rows[i][column]) == pytest.approx(expected[column], abs=1e-6)
        # the container's own times, at its resolution (Matroska's: 1 ms)
        assert float(rows[i]["timestamp_s"]) == pytest.approx(i / FPS, abs=1e-3)
        assert float(rows[i]["latency_ms"]) > 0


def test_full_frame_output_equals_the_pipelines_whole_frames(models, rainy_video, rainy_frames, tmp_path):
    out = tmp_path / "full.mkv"
    height, width = rainy_frames[0].shape[:2]
    summary = run(models, rainy_video, out, layout="derained", overlay=False, max_frames=3, full_frame=True)
    assert summary["size"] == (width - width % 2, height - height % 2)
    frames, _ = read_video(out)
    pipeline = derain.Pipeline.load(*models)
    rows = read_csv(tmp_path / "full.csv")
    for i, written in enumerate(frames):
        expected = pipeline.run_full(rainy_frames[i])
        assert expected["derained"].shape == rainy_frames[i].shape
        np.testing.assert_array_equal(
            written, expected["derained"][: summary["size"][1], : summary["size"][0]]
        )
        # the angles are the centre square's, as without --full-frame
        assert float(rows[i]["steering_derained_deg"]) == pytest.approx(
            pipeline.run(rainy_frames[i])["steering_derained_deg"], abs=1e-6
        )
    # side by side: the whole derained frame beside the input, at the same height
    summary = run(models, rainy_video, tmp_path / "both.mp4", max_frames=2, full_frame=True)
    panel = max(256, min(512, height - height % 2))
    left = round(width * panel / height)
    assert summary["size"] == (2 * (left + left % 2), panel)


def test_side_by_side_mp4_keeps_count_and_rate(models, rainy_video, rainy_frames, tmp_path):
    out = tmp_path / "demo.mp4"
    summary = run(models, rainy_video, out, workers=3)
    frames, fps = read_video(out)
    assert len(frames) == len(rainy_frames) == len(read_csv(tmp_path / "demo.csv"))
    assert fps == pytest.approx(FPS)
    height, width = rainy_frames[0].shape[:2]
    panel = max(256, min(512, height - height % 2))
    assert frames[0].shape[0] == panel == summary["size"][1]
    assert frames[0].shape[1] == summary["size"][0] > panel  # the original sits left of the derained


def test_workers_do_not_change_the_order(models, rainy_video, tmp_path):
    one = run(models, rainy_video, tmp_path / "one.mkv", workers=1)
    three = run(models, rainy_video, tmp_path / "three.mkv", workers=3)
    assert one["frames"] == three["frames"]
    for a, b in zip(read_video(tmp_path / "one.mkv")[0], read_video(tmp_path / "three.mkv")[0], strict=True):
        np.testing.assert_array_equal(a, b)
    rows_one, rows_three = read_csv(tmp_path / "one.csv"), read_csv(tmp_path / "three.csv")
    for a, b in zip(rows_one, rows_three, strict=True):
        assert a["steering_derained_deg"] == b["steering_derained_deg"]


def test_ctrl_c_finishes_the_file(models, rainy_video, tmp_path, monkeypatch):
    frames_of = FrameSource.frames

    def interrupted_after_three(self):
        for item in frames_of(self):
            if item[0] == 3:
                raise KeyboardInterrupt
            yield item

    monkeypatch.setattr(FrameSource, "frames", interrupted_after_three)
    out = tmp_path / "cut.mp4"
    summary = run(models, rainy_video, out, workers=2)
    assert summary["interrupted"] and summary["frames"] == 3
    frames, fps = read_video(out)  # the container was closed properly: it plays
    assert len(frames) == 3 == len(read_csv(tmp_path / "cut.csv"))


def test_image_folders_and_globs_are_videos_too(models, rainy_frames, tmp_path):
    folder = tmp_path / "frames"
    folder.mkdir()
    for i, frame in enumerate(rainy_frames[:3]):
        cv2.imwrite(str(folder / f"{i:06d}.png"), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    (folder / "notes.txt").write_text("not a frame")
    summary = run(models, folder, tmp_path / "folder.mkv", fps=5, layout="derained")
    assert summary["frames"] == 3 and summary["fps_in"] == 5
    summary = run(models, str(folder / "00000[01].png"), tmp_path / "glob.gif")
    assert summary["frames"] == 2
    from PIL import Image

    with Image.open(tmp_path / "glob.gif") as gif:
        assert gif.n_frames == 2


def test_an_image_folder_plays_in_number_order_and_a_refused_first_frame_is_named(models, tmp_path):
    from derain.video import VideoError, open_source

    folder = tmp_path / "numbered"
    folder.mkdir()
    for i in (1, 2, 10):
        cv2.imwrite(str(folder / f"{i}.png"), np.full((300, 400, 3), i, np.uint8))
    source = open_source(folder)
    assert [source.describe(i) for i in range(3)] == [str(folder / f"{i}.png") for i in (1, 2, 10)]
    source.close()
    small = tmp_path / "small"
    small.mkdir()
    cv2.imwrite(str(small / "0.png"), np.zeros((120, 160, 3), np.uint8))
    with pytest.raises(VideoError, match=f"{small / '0.png'}: .*too small"):
        run(models, small, tmp_path / "out.mp4")


def test_hidden_files_in_an_image_folder_are_not_frames(tmp_path):
    from derain.video import open_source

    folder = tmp_path / "copied"
    folder.mkdir()
    cv2.imwrite(str(folder / "1.png"), np.full((300, 400, 3), 9, np.uint8))
    (folder / "._1.png").write_bytes(b"\x00\x05\x16\x07 macOS resource fork")
    source = open_source(folder)
    assert source.count == 1 and len(list(source.frames())) == 1
    source.close()


def test_a_frame_refused_mid_run_is_named_and_the_frames_before_it_are_kept(
    models, rainy_frames, tmp_path, capsys
):
    folder = tmp_path / "frames"
    folder.mkdir()
    for i, frame in enumerate(rainy_frames[:4]):
        cv2.imwrite(str(folder / f"{i:06d}.png"), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    small = folder / "000002.png"
    cv2.imwrite(str(small), np.zeros((100, 100, 3), np.uint8))
    out = tmp_path / "cut.mkv"
    assert cli(models, folder, "--out", out, "--workers", "1") == 1
    err = capsys.readouterr().err
    assert f"{small}:" in err and "too small" in err and "the 2 frames before it" in err
    frames, _ = read_video(out)  # the container was closed properly: it plays
    assert len(frames) == 2 == len(read_csv(out.with_suffix(".csv")))


def test_crop_regions_are_the_contract_crop():
    frame = np.random.default_rng(0).integers(0, 256, size=(301, 517, 3), dtype=np.uint8)
    regions = crop_regions(517, 301, contract.default_contract("derain")["frame"],
                           contract.default_contract("steering")["road_crop"])  # fmt: skip
    left, top, right, bottom = regions["square"]
    assert right - left == bottom - top == 301
    np.testing.assert_array_equal(
        contract.prepare_frame(frame[top:bottom, left:right]), contract.prepare_frame(frame)
    )
    x0, y0, x1, y1 = regions["road"]
    assert (x0, x1) == (left, right) and y0 == pytest.approx(100 * 301 / 256) and y1 < bottom


# --- bad input -------------------------------------------------------------------------------


def cli(models, *args):
    model, steering = models
    return main(["video", *map(str, args), "--model", str(model), "--steering-model", str(steering),
                 "--no-progress"])  # fmt: skip


def test_missing_input(models, tmp_path, capsys):
    assert cli(models, tmp_path / "nope.mp4", "--out", tmp_path / "o.mp4") == 1
    assert "nope.mp4 does not exist" in capsys.readouterr().err
    assert not (tmp_path / "o.mp4").exists()


def test_input_opencv_cannot_open(models, tmp_path, capsys):
    bogus = tmp_path / "bogus.mp4"
    bogus.write_bytes(b"definitely not a video" * 10)
    assert cli(models, bogus, "--out", tmp_path / "o.mp4") == 1
    err = capsys.readouterr().err
    assert "bogus.mp4" in err and ("cannot open" in err or "no frames" in err)
    assert not (tmp_path / "o.mp4").exists()


def test_input_without_frames(models, tmp_path, capsys):
    empty_video = tmp_path / "empty.avi"
    writer = cv2.VideoWriter(str(empty_video), cv2.VideoWriter_fourcc(*"MJPG"), FPS, (320, 240))
    writer.release()
    empty_folder = tmp_path / "empty"
    empty_folder.mkdir()
    for source in (empty_video, empty_folder):
        assert cli(models, source, "--out", tmp_path / "o.mp4") == 1
        err = capsys.readouterr().err
        assert str(source) in err and ("no frames" in err or "cannot open" in err)
    assert not (tmp_path / "o.mp4").exists()


@pytest.mark.parametrize("target", ["missing_dir/out.mp4", "a_file/out.mp4", "out.webm", "out_dir"])
def test_unwritable_output_is_refused_before_work(models, rainy_video, tmp_path, capsys, target, monkeypatch):
    (tmp_path / "a_file").write_text("a file, not a folder")
    (tmp_path / "out_dir").mkdir()
    calls = []
    monkeypatch.setattr(FrameSource, "frames", lambda self: calls.append(1) or iter(()))
    assert cli(models, rainy_video, "--out", tmp_path / target) == 1
    assert str(tmp_path / target) in capsys.readouterr().err
    assert not calls  # refused before a frame was read


def test_bad_model_and_small_frames_fail_before_writing(models, rainy_video, tmp_path, capsys):
    model, steering = models
    args = ["--model", tmp_path / "none.onnx", "--steering-model", steering, "--no-progress"]
    code = main(["video", str(rainy_video), "--out", str(tmp_path / "o.mp4"), *map(str, args)])
    assert code == 1 and "none.onnx" in capsys.readouterr().err
    small = tmp_path / "small.mkv"
    writer = cv2.VideoWriter(str(small), cv2.VideoWriter_fourcc(*"FFV1"), FPS, (320, 200))
    writer.write(np.zeros((200, 320, 3), np.uint8))
    writer.release()
    assert cli(models, small, "--out", tmp_path / "o2.mp4") == 1
    assert "too small" in capsys.readouterr().err
    assert not (tmp_path / "o.mp4").exists() and not (tmp_path / "o2.mp4").exists()


def test_an_infinite_rate_is_refused(models, rainy_video, tmp_path, capsys):
    # it hung OpenCV's writer for good, beyond Ctrl-C
    assert cli(models, rainy_video, "--out", tmp_path / "o.mp4", "--fps", "inf") == 1
    assert "--fps must be a positive finite number, got inf" in capsys.readouterr().err


def test_existing_outputs_are_kept_unless_overwrite_and_the_input_never_replaced(
    models, rainy_video, tmp_path, capsys
):
    import os

    clip = tmp_path / "drive.mkv"
    clip.write_bytes(rainy_video.read_bytes())
    own_csv = tmp_path / "drive.csv"
    own_csv.write_text("time,speed\n0,12\n")  # the clip's own log, where the default CSV would go
    assert cli(models, clip, "--out", tmp_path / "drive.avi", "--max-frames", "2") == 1
    assert f"CSV {own_csv} exists; pass --overwrite" in capsys.readouterr().err
    assert own_csv.read_text() == "time,speed\n0,12\n" and not (tmp_path / "drive.avi").exists()
    out = tmp_path / "out.mkv"
    assert cli(models, clip, "--out", out, "--max-frames", "2") == 0
    assert cli(models, clip, "--out", out, "--max-frames", "1") == 1
    assert f"output {out} exists" in capsys.readouterr().err
    assert cli(models, clip, "--out", out, "--max-frames", "1", "--overwrite") == 0
    assert len(read_csv(tmp_path / "out.csv")) == 1
    os.link(clip, tmp_path / "linked.mkv")  # the same file under another name
    before = clip.read_bytes()
    assert cli(models, clip, "--out", tmp_path / "linked.mkv", "--overwrite") == 1
    assert "would overwrite the input" in capsys.readouterr().err and clip.read_bytes() == before


def test_a_truncated_video_is_an_error_and_its_decoded_frames_are_kept(models, tmp_path, capsys):
    whole = tmp_path / "whole.mkv"
    writer = cv2.VideoWriter(str(whole), cv2.VideoWriter_fourcc(*"FFV1"), FPS, (320, 256))
    for i in range(30):
        writer.write(np.full((256, 320, 3), 8 * i, np.uint8))
    writer.release()
    cut = tmp_path / "cut.mkv"
    cut.write_bytes(whole.read_bytes()[: whole.stat().st_size // 2])
    out = tmp_path / "out.mkv"
    assert cli(models, cut, "--out", out) == 1
    err = capsys.readouterr().err
    assert "the video ended after" in err and "of the 30 frames its header gives" in err
    frames, _ = read_video(out)  # what was decoded is there, and plays
    assert 0 < len(frames) < 29 and len(frames) == len(read_csv(tmp_path / "out.csv"))
    assert f"the {len(frames)} frames are in {out}" in err


def test_an_unreadable_image_mid_folder_keeps_the_frames_before_it(models, rainy_frames, tmp_path, capsys):
    folder = tmp_path / "frames"
    folder.mkdir()
    for i, frame in enumerate(rainy_frames[:4]):
        cv2.imwrite(str(folder / f"{i:06d}.png"), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    broken = folder / "000002.png"
    broken.write_bytes(b"not a png")
    out = tmp_path / "cut.mkv"
    assert cli(models, folder, "--out", out, "--workers", "2") == 1
    err = capsys.readouterr().err
    assert f"cannot read image {broken}" in err and "the 2 frames before it" in err
    frames, _ = read_video(out)
    assert len(frames) == 2 == len(read_csv(out.with_suffix(".csv")))


def test_gif_frame_delays_keep_the_clips_rate_in_hundredths_of_a_second(tmp_path):
    from derain.video import FrameSink, gif_durations

    # 30 frames/s: delays of 30 and 40 ms whose running sum stays within 5 ms of i / 30 s
    delays = gif_durations(30, 30.0)
    assert set(delays) == {30, 40} and sum(delays) == 1000
    assert all(abs(sum(delays[:i]) - i * 1000 / 30) <= 5 for i in range(31))
    assert gif_durations(4, 10.0) == [100] * 4 and gif_durations(3, 120.0) == [20] * 3
    sink = FrameSink(tmp_path / "clip.gif", 30.0, (8, 8))
    for i in range(9):  # frames that differ, so Pillow keeps each one
        sink.write(np.full((8, 8, 3), 20 * i, np.uint8))
    sink.close()
    from PIL import Image

    with Image.open(tmp_path / "clip.gif") as gif:
        read = []
        for frame in range(gif.n_frames):
            gif.seek(frame)
            read.append(gif.info["duration"])
    assert sum(read) == 300 and read == gif_durations(9, 30.0)


def test_a_drive_log_puts_the_drivers_angle_on_the_gauge_in_the_csv_and_the_summary(
    models, rainy_video, rainy_frames, tmp_path
):
    n = len(rainy_frames)
    # keyed by time at the video's own rate; the last frame is past the log's end
    log = tmp_path / "log.csv"
    log.write_text("time_s,steering_wheel_deg\n0,10\n" + f"{(n - 2) / FPS},{-10}\n")
    summary = run(models, rainy_video, tmp_path / "logged.mkv", layout="derained", drive_log=log)
    plain = run(models, rainy_video, tmp_path / "plain.mkv", layout="derained")
    rows = read_csv(tmp_path / "logged.csv")
    recorded = [float(r["recorded_deg"]) if r["recorded_deg"] else None for r in rows]
    # joined at the container's own times (Matroska's: 1 ms), interpolated along the log
    expected = [10 - 20 * float(r["timestamp_s"]) / ((n - 2) / FPS) for r in rows[:-1]]
    assert recorded[:-1] == pytest.approx(expected, abs=1e-6) and recorded[-1] is None
    assert "recorded_deg" not in read_csv(tmp_path / "plain.csv")[0]
    assert (summary["logged_frames"], summary["unlogged_frames"]) == (n - 1, 1)
    for key, column in (("mae_raw_deg", "steering_raw_deg"), ("mae_derained_deg", "steering_derained_deg")):
        errors = [abs(float(r[column]) - a) for r, a in zip(rows, recorded, strict=True) if a is not None]
        assert summary[key] == pytest.approx(sum(errors) / len(errors), abs=1e-6)
    logged, _ = read_video(tmp_path / "logged.mkv")
    unlogged, _ = read_video(tmp_path / "plain.mkv")
    assert not np.array_equal(logged[0], unlogged[0])  # the driver's needle and number are drawn
    assert "mae_raw_deg" not in plain


def test_a_drive_log_is_refused_before_any_frame_where_it_cannot_be_joined(models, rainy_frames, tmp_path):
    folder = tmp_path / "frames"
    folder.mkdir()
    for i, frame in enumerate(rainy_frames[:2]):
        cv2.imwrite(str(folder / f"{i}.png"), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    log = tmp_path / "log.csv"
    log.write_text("time_s,steering_wheel_deg\n0,1\n1,2\n")
    with pytest.raises(
        VideoError, match="an image sequence has no frame rate, and .*log.csv is keyed by time_s"
    ):
        run(models, folder, tmp_path / "o.mp4", drive_log=log)
    log.write_text("time_s,wheel\n0,1\n")
    with pytest.raises(VideoError, match="no steering_wheel_deg column"):
        run(models, folder, tmp_path / "o.mp4", drive_log=log)
    assert not (tmp_path / "o.mp4").exists()


def test_a_drive_log_that_covers_no_frame_is_said_so(models, rainy_video, tmp_path, capsys):
    log = tmp_path / "later.csv"
    log.write_text("time_s,steering_wheel_deg\n100,1\n200,2\n")  # a clock time, not from the first frame
    model, steering = models
    argv = ["video", str(rainy_video), "--out", str(tmp_path / "o.mkv"), "--model", str(model)]
    argv += ["--steering-model", str(steering), "--drive-log", str(log), "--no-progress", "--max-frames", "2"]
    assert main(argv) == 0
    assert "later.csv: no frame of the 2 written has a steering reading in it" in capsys.readouterr().err
    rows = read_csv(tmp_path / "o.csv")
    assert [r["recorded_deg"] for r in rows] == ["", ""]
