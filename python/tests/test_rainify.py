"""`derain data rainify` and randomised weather: a valid recording, deterministic, streaks that move,
clean frames kept exactly; weather draws inside their ranges."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from derain.cli import main as cli_main
from derain.data import layout
from derain.data.rainify import RainifyError, rainify
from derain.sim import rain
from derain.sim.rainify import CameraModel, rainify_frame, streak_layer


def clean_folder(path, frames: int = 3, size=(320, 256)) -> list[np.ndarray]:
    """A few smooth 'road scene' JPEG frames named 1.jpg .. N.jpg (natural order matters: 10 after 9),
    of the smallest height the model contract takes."""
    path.mkdir(parents=True)
    w, h = size
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    images = []
    for i in range(frames):
        sky = np.stack([150 + 0 * xx, 180 + 0 * xx, 220 + 0 * xx], axis=-1)
        road = np.stack([90 + 0.3 * xx, 90 + 0.3 * xx, 95 + 0.3 * xx], axis=-1) + i
        image = np.where((yy < h / 2)[..., None], sky, road).clip(0, 255).astype(np.uint8)
        Image.fromarray(image).save(path / f"{i + 1}.jpg", quality=95)
        images.append(np.asarray(Image.open(path / f"{i + 1}.jpg").convert("RGB")))
    return images


def test_rainify_writes_a_valid_recording_and_keeps_the_clean_frames(tmp_path):
    inputs = clean_folder(tmp_path / "drive")
    meta = rainify([tmp_path / "drive"], tmp_path / "out", seed=3, log=lambda *_: None)
    recording = layout.Recording.open(tmp_path / "out")
    assert recording.validate() == []
    assert recording.towns == ["drive"] and recording.split_towns("train") == ["drive"]
    assert meta["towns"] == {"drive": 3} and set(recording.weathers) == set(layout.WEATHERS)
    for frame, clean in enumerate(inputs):
        assert np.array_equal(recording.load_image("drive", "clear", frame), clean)
        for weather in ("light_rain", "heavy_rain"):
            assert not np.array_equal(recording.load_image("drive", weather, frame), clean)
    # no steering is known: the columns are empty, and steering refuses the town with a clear error
    records = recording.frames("drive")
    assert np.isnan(records[0].steering_wheel_deg) and records[1].time_s == pytest.approx(0.04)
    from derain.data.datasets import PairedFrames, SteeringFrames

    assert len(PairedFrames(tmp_path / "out", ["drive"], rain="both")) == 6
    with pytest.raises(ValueError, match="no steering angle"):
        SteeringFrames(tmp_path / "out", ["drive"])


def test_a_town_written_again_keeps_its_own_seed_and_only_its_new_frames(tmp_path):
    clean_folder(tmp_path / "drive")
    rainify([tmp_path / "drive"], tmp_path / "out", seed=3, log=lambda *_: None)
    meta = rainify(
        [tmp_path / "drive"], tmp_path / "out", seed=7, max_frames=2, overwrite=True, log=lambda *_: None
    )
    assert meta["sequences"]["drive"]["seed"] == 7 and meta["towns"] == {"drive": 2}
    for weather in layout.WEATHERS:
        assert sorted(p.name for p in (tmp_path / "out" / "drive" / weather).glob("*.png")) == [
            layout.image_name(0),
            layout.image_name(1),
        ]
    assert layout.Recording.open(tmp_path / "out").validate() == []


def test_rainify_is_deterministic_per_seed(tmp_path):
    clean_folder(tmp_path / "drive")
    for name, seed in (("a", 1), ("b", 1), ("c", 2)):
        rainify([tmp_path / "drive"], tmp_path / name, seed=seed, log=lambda *_: None)
    read = lambda n: (tmp_path / n / "drive" / "heavy_rain" / "000001.png").read_bytes()  # noqa: E731
    assert read("a") == read("b")
    assert read("a") != read("c")


def test_streaks_are_new_in_every_frame_and_slant_with_the_speed():
    camera = CameraModel(160, 96, speed_mps=25.0)
    heavy = rain.WEATHER_PRESETS["heavy_rain"]
    a = streak_layer(heavy, camera, np.random.default_rng(1))
    b = streak_layer(heavy, camera, np.random.default_rng(2))
    assert a.max() > 0.2 and b.max() > 0.2
    assert np.corrcoef(a.ravel(), b.ravel())[0, 1] < 0.5, "streaks move between frames"
    # the clear weather has no drops
    assert streak_layer(rain.WEATHER_PRESETS["clear"], camera, np.random.default_rng(1)).max() == 0


def test_heavy_rain_veils_more_than_light_rain():
    camera = CameraModel(128, 72)
    frame = np.zeros((72, 128, 3), np.uint8)
    frame[36:] = 60
    frame[:36] = 200
    frame[50:, 60:68] = 255  # a bright road marking
    contrast = {}
    for name in ("light_rain", "heavy_rain"):
        out = rainify_frame(frame, rain.WEATHER_PRESETS[name], camera, np.random.default_rng(0)).astype(float)
        contrast[name] = out[50:, 60:68].mean() - out[50:, 20:28].mean()
    assert 0 < contrast["heavy_rain"] < contrast["light_rain"] < 195


def test_rain_without_atmosphere_changes_only_the_streaked_pixels(tmp_path):
    """--no-atmosphere: the same drops over the frame's own light (no veil, overcast or wet road)."""
    camera = CameraModel(128, 72)
    frame = np.full((72, 128, 3), 90, np.uint8)
    frame[:36] = 200
    heavy = rain.WEATHER_PRESETS["heavy_rain"]
    sunny = rainify_frame(frame, heavy, camera, np.random.default_rng(0), with_atmosphere=False)
    full = rainify_frame(frame, heavy, camera, np.random.default_rng(0))
    alpha = streak_layer(heavy, camera, np.random.default_rng(0))
    unstreaked = alpha < 1e-4
    assert unstreaked.mean() > 0.2 and (~unstreaked).mean() > 0.05
    assert np.array_equal(sunny[unstreaked], frame[unstreaked]), "the light is left as it was"
    assert not np.array_equal(sunny, frame) and not np.array_equal(full[unstreaked], frame[unstreaked])
    # the option reaches the recording and its meta.json
    clean_folder(tmp_path / "drive")
    meta = rainify([tmp_path / "drive"], tmp_path / "out", with_atmosphere=False, log=lambda *_: None)
    assert meta["sequences"]["drive"]["atmosphere"] is False
    assert (
        cli_main(
            [
                "data",
                "rainify",
                "--in",
                str(tmp_path / "drive"),
                "--out",
                str(tmp_path / "cli"),
                "--no-atmosphere",
            ]
        )
        == 0
    )
    assert (tmp_path / "cli" / "drive" / "heavy_rain" / "000001.png").read_bytes() == (
        tmp_path / "out" / "drive" / "heavy_rain" / "000001.png"
    ).read_bytes()


def test_random_weather_stays_in_its_ranges_and_is_reproducible():
    for level in ("light", "heavy", "any"):
        draws = [rain.random_weather(np.random.default_rng(s), level) for s in range(200)]
        assert all(rain.weather_within_ranges(w) for w in draws)
        assert rain.random_weather(np.random.default_rng(7), level) == rain.random_weather(
            np.random.default_rng(7), level
        )
        assert len({w.drops for w in draws}) > 50
    light = np.mean([rain.random_weather(np.random.default_rng(s), "light").drops for s in range(100)])
    heavy = np.mean([rain.random_weather(np.random.default_rng(s), "heavy").drops for s in range(100)])
    assert heavy > 1.5 * light
    with pytest.raises(ValueError, match="rain level"):
        rain.random_weather(np.random.default_rng(0), "storm")


def test_bad_inputs_are_clear_errors(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    with pytest.raises(RainifyError, match="no images"):
        rainify([tmp_path / "empty"], tmp_path / "out", log=lambda *_: None)
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "1.jpg").write_bytes(b"not a jpeg")
    assert cli_main(["data", "rainify", "--in", str(tmp_path / "bad"), "--out", str(tmp_path / "o")]) == 1
    assert "1.jpg" in capsys.readouterr().err
    with pytest.raises(RainifyError, match="no such folder or video"):
        rainify([tmp_path / "missing.mp4"], tmp_path / "out", log=lambda *_: None)
    # a missing second input is refused before the first is written
    clean_folder(tmp_path / "good", frames=1)
    with pytest.raises(RainifyError, match="missing.mp4: no such folder or video"):
        rainify([tmp_path / "good", tmp_path / "missing.mp4"], tmp_path / "out", log=lambda *_: None)
    assert not (tmp_path / "out" / "good").exists()
    for fps in (float("nan"), float("inf"), 0.0):
        with pytest.raises(RainifyError, match="--fps must be a positive number"):
            rainify([tmp_path / "bad"], tmp_path / "out", fps=fps, log=lambda *_: None)
    # an existing recording whose meta.json is broken, or JSON but not an object
    for text, problem in (("{not json", "unreadable JSON"), ("[]", "expected a JSON object")):
        (tmp_path / "old").mkdir(exist_ok=True)
        (tmp_path / "old" / "meta.json").write_text(text)
        with pytest.raises(RainifyError, match=f"{tmp_path / 'old' / 'meta.json'}: {problem}"):
            rainify([tmp_path / "bad"], tmp_path / "old", log=lambda *_: None)


def test_randomised_generator_weather_is_per_segment_and_reproducible():
    from derain.sim.generate import segment_ids, segment_weather

    class R:  # a frame record's segment kind is all segment_ids reads
        def __init__(self, segment):
            self.segment = segment

    kinds = ["straight"] * 3 + ["gradual_turn"] * 2 + ["straight"] * 2
    assert segment_ids([R(k) for k in kinds]) == [0, 0, 0, 1, 1, 2, 2]
    a = segment_weather(7, "town01", 3, "heavy_rain")
    assert a == segment_weather(7, "town01", 3, "heavy_rain")
    assert a != segment_weather(7, "town01", 4, "heavy_rain")
    assert rain.weather_within_ranges(a) and a.name == "random_heavy"
    light = segment_weather(7, "town01", 3, "light_rain")
    assert light.drops < a.drops or light.fog_density < a.fog_density


def _images(root) -> dict[str, bytes]:
    """Every file under ``root`` by its relative path, with its bytes."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_a_town_of_the_same_name_from_another_input_is_refused_without_overwrite(tmp_path, capsys):
    # camera folders are often all called frames/: both inputs are town "frames"
    clean_folder(tmp_path / "a" / "frames", frames=2)
    clean_folder(tmp_path / "b" / "frames", frames=2, size=(320, 288))
    out = tmp_path / "out"
    rainify([tmp_path / "a" / "frames"], out, seed=3, log=lambda *_: None)
    before = _images(out)
    with pytest.raises(
        RainifyError, match=f"{out / 'frames'}: .*from {tmp_path / 'a' / 'frames'}.*--overwrite"
    ):
        rainify([tmp_path / "b" / "frames"], out, seed=3, log=lambda *_: None)
    with pytest.raises(RainifyError, match="with other seed.*--overwrite"):
        rainify([tmp_path / "a" / "frames"], out, seed=4, log=lambda *_: None)
    assert _images(out) == before
    # the same command again is allowed (it writes the same bytes)
    rainify([tmp_path / "a" / "frames"], out, seed=3, log=lambda *_: None)
    assert _images(out) == before
    argv = ["data", "rainify", "--in", str(tmp_path / "b" / "frames"), "--out", str(out), "--seed", "3"]
    assert cli_main(argv) == 1
    assert "error:" in capsys.readouterr().err and _images(out) == before
    assert cli_main([*argv, "--overwrite"]) == 0
    recording = layout.Recording.open(out)
    assert recording.meta["sequences"]["frames"]["source"] == str(tmp_path / "b" / "frames")
    assert recording.image_size == (320, 288) and recording.validate() == []
    assert sorted(p.name for p in out.iterdir()) == ["frames", "meta.json"]  # no hidden folder left
    # a folder that is no town of the recording is never replaced
    (out / "other").mkdir()
    clean_folder(tmp_path / "other", frames=1)
    with pytest.raises(RainifyError, match=f"{out / 'other'}: exists but is no town"):
        rainify([tmp_path / "other"], out, overwrite=True, log=lambda *_: None)


def test_the_same_command_runs_again_on_a_town_written_before_its_options_were_all_recorded(tmp_path):
    import json

    clean_folder(tmp_path / "drive", frames=2)
    out = tmp_path / "out"
    rainify([tmp_path / "drive"], out, seed=1, log=lambda *_: None)
    meta_path = out / layout.META_FILE
    meta = json.loads(meta_path.read_text())
    for key in ("fps", "max_frames"):  # what a recording made before these were kept holds
        del meta["sequences"]["drive"][key]
    meta_path.write_text(json.dumps(meta))
    rainify([tmp_path / "drive"], out, seed=1, log=lambda *_: None)  # the documented command again
    with pytest.raises(RainifyError, match="with other seed"):
        rainify([tmp_path / "drive"], out, seed=2, log=lambda *_: None)


def test_an_interrupted_rewrite_leaves_the_town_as_it_was(tmp_path, monkeypatch):
    import derain.sim.rainify as sim_rainify

    clean_folder(tmp_path / "drive", frames=3)
    out = tmp_path / "out"
    rainify([tmp_path / "drive"], out, log=lambda *_: None)
    before = _images(out)
    # the same command again, on footage replaced since, interrupted at the second frame's rain
    for i, path in enumerate(sorted((tmp_path / "drive").iterdir())):
        Image.fromarray(np.full((256, 320, 3), 40 * i, np.uint8)).save(path, quality=95)
    real, calls = sim_rainify.rainify_frame, []

    def interrupted(*args, **kwargs):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(sim_rainify, "rainify_frame", interrupted)
    with pytest.raises(KeyboardInterrupt):
        rainify([tmp_path / "drive"], out, log=lambda *_: None)
    assert _images(out) == before, "the old town is whole: no new frame mixed in, no partial folder left"
    monkeypatch.setattr(sim_rainify, "rainify_frame", real)
    # a run killed outright leaves its hidden folder: the next run clears it
    (out / ".drive.partial" / "clear").mkdir(parents=True)
    rainify([tmp_path / "drive"], out, log=lambda *_: None)
    assert sorted(p.name for p in out.iterdir()) == ["drive", "meta.json"]
    recording = layout.Recording.open(out)
    assert recording.validate() == []
    assert recording.load_image("drive", "clear", 2).mean() == pytest.approx(80, abs=1)


def test_towns_of_different_intensities_share_one_recording(tmp_path, capsys):
    for name in ("light", "heavy", "mixed"):
        clean_folder(tmp_path / name, frames=2)
    out = tmp_path / "out"
    rainify([tmp_path / "light"], out, intensity="light", log=lambda *_: None)
    # one light-only town: inspect says which weathers it has, preview shows them
    assert cli_main(["data", "inspect", str(out)]) == 0
    report = capsys.readouterr().out
    assert "all three weathers" not in report and "light: clear, light_rain" in report
    assert "pairs per rain weather: light_rain 2, heavy_rain 0" in report
    assert (
        cli_main(["data", "preview", str(out), "--out", str(tmp_path / "light.png"), "--scale", "0.25"]) == 0
    )
    with Image.open(tmp_path / "light.png") as sheet:
        assert sheet.size == (2 * 80, 2 * 64)
    rainify([tmp_path / "heavy"], out, intensity="heavy", log=lambda *_: None)
    meta = rainify([tmp_path / "mixed"], out, intensity="random", log=lambda *_: None)
    assert (
        meta["weathers"]["light_rain"] == "per sequence" and meta["weathers"]["heavy_rain"] == "per sequence"
    )
    recording = layout.Recording.open(out)
    assert recording.validate() == []
    assert recording.town_weathers("light") == ("clear", "light_rain")
    assert recording.town_weathers("heavy") == ("clear", "heavy_rain")
    assert recording.town_weathers("mixed") == layout.WEATHERS
    assert cli_main(["data", "inspect", str(out)]) == 0
    assert "pairs per rain weather: light_rain 4, heavy_rain 4" in capsys.readouterr().out
    assert cli_main(["data", "preview", str(out), "--out", str(tmp_path / "all.png"), "--frames", "1"]) == 0
    # a town's missing rain frame is still a defect
    (out / "heavy" / "heavy_rain" / "000001.png").unlink()
    assert any("heavy_rain/000001.png: missing" in d for d in layout.Recording.open(out).validate())


def test_frames_the_model_contract_refuses_are_refused_before_writing(tmp_path, capsys):
    clean_folder(tmp_path / "small", frames=1, size=(200, 112))
    with pytest.raises(RainifyError, match=r"1.jpg: a 200x112 frame is refused by the model contract.*256"):
        rainify([tmp_path / "small"], tmp_path / "out", log=lambda *_: None)
    assert not (tmp_path / "out").exists()
    # an upscale that fits is fine; a huge --width is refused before a pixel is resized
    meta = rainify([tmp_path / "small"], tmp_path / "out", width=480, log=lambda *_: None)
    assert meta["camera"] == {"width": 480, "height": 269}
    argv = ["data", "rainify", "--in", str(tmp_path / "small"), "--out", str(tmp_path / "big")]
    assert cli_main([*argv, "--width", "100000"]) == 1
    err = capsys.readouterr().err
    assert "after --width 100000" in err and "exceeds the limit" in err and "Traceback" not in err
    assert not (tmp_path / "big").exists()
    # every frame must have the first one's size
    clean_folder(tmp_path / "mixed", frames=2)
    Image.fromarray(np.zeros((288, 320, 3), np.uint8)).save(tmp_path / "mixed" / "2.jpg")
    with pytest.raises(RainifyError, match=r"2.jpg: frame is 320x288, the first was 320x256"):
        rainify([tmp_path / "mixed"], tmp_path / "out2", log=lambda *_: None)


def test_hidden_files_are_skipped_and_bad_options_named(tmp_path, capsys):
    inputs = clean_folder(tmp_path / "drive", frames=2)
    (tmp_path / "drive" / "._1.jpg").write_bytes(b"\x00\x05\x16\x07 macOS resource fork")
    meta = rainify([tmp_path / "drive"], tmp_path / "out", log=lambda *_: None)
    assert meta["towns"] == {"drive": 2}
    assert np.array_equal(layout.Recording.open(tmp_path / "out").load_image("drive", "clear", 1), inputs[1])
    with pytest.raises(RainifyError, match="--lens-drops must be 0 or more, got -2"):
        rainify([tmp_path / "drive"], tmp_path / "o", lens_drops=-2, log=lambda *_: None)
    (tmp_path / "file").write_text("not a folder")
    argv = ["data", "rainify", "--in", str(tmp_path / "drive"), "--out", str(tmp_path / "file")]
    assert cli_main(argv) == 1
    assert f"--out {tmp_path / 'file'}: is a file, not a folder" in capsys.readouterr().err


def test_town_names_each_input_and_bad_names_are_refused(tmp_path, capsys):
    clean_folder(tmp_path / "a" / "frames", frames=1)
    clean_folder(tmp_path / "b" / "frames", frames=1)
    inputs = [tmp_path / "a" / "frames", tmp_path / "b" / "frames"]
    with pytest.raises(
        RainifyError, match=r"share a town name \(\['frames', 'frames'\]\); name them with --town"
    ):
        rainify(inputs, tmp_path / "out", log=lambda *_: None)
    meta = rainify(inputs, tmp_path / "out", towns=["drive_a", "drive_b"], log=lambda *_: None)
    assert meta["towns"] == {"drive_a": 1, "drive_b": 1}
    assert layout.Recording.open(tmp_path / "out").validate() == []
    argv = ["data", "rainify", "--in", *map(str, inputs), "--out", str(tmp_path / "o2")]
    assert cli_main([*argv, "--town", "one"]) == 1
    assert "--town gives 1 name(s) for 2 input(s)" in capsys.readouterr().err
    assert cli_main([*argv, "--town", "one", "Two/"]) == 1
    assert "--town 'Two/': a town's name is lower-case letters, digits and _" in capsys.readouterr().err
    assert not (tmp_path / "o2").exists()


def test_worker_processes_write_the_same_bytes_as_one(tmp_path):
    clean_folder(tmp_path / "drive", frames=5)
    for name, workers in (("one", 1), ("two", 2)):
        rainify([tmp_path / "drive"], tmp_path / name, seed=4, workers=workers, log=lambda *_: None)
    one, two = (
        {p.relative_to(tmp_path / n): p.read_bytes() for p in (tmp_path / n).rglob("*") if p.is_file()}
        for n in ("one", "two")
    )
    assert one.keys() == two.keys() and len(one) == 5 * 3 + 2  # three weathers, frames.csv, meta.json
    assert all(one[k] == two[k] for k in one if k.name != layout.META_FILE)
    with pytest.raises(RainifyError, match="--workers must be at least 1"):
        rainify([tmp_path / "drive"], tmp_path / "three", workers=0, log=lambda *_: None)
