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


def clean_folder(path, frames: int = 3, size=(96, 64)) -> list[np.ndarray]:
    """A few smooth 'road scene' JPEG frames named 1.jpg .. N.jpg (natural order matters: 10 after 9)."""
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
    meta = rainify([tmp_path / "drive"], tmp_path / "out", seed=7, max_frames=2, log=lambda *_: None)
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
    for fps in (float("nan"), float("inf"), 0.0):
        with pytest.raises(RainifyError, match="--fps a positive number"):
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
