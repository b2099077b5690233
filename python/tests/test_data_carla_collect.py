"""The CARLA collector's pure parts (no server, no carla package needed)."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

from derain.cli import main as derain_main
from derain.data import carla_collect as cc
from derain.data.layout import WEATHERS, Recording


def _circle_drive(
    n: int, clockwise: bool, radius: float = 100.0, speed: float = 10.0
) -> list[cc.DriveSample]:
    """A car on a circle in CARLA's frame (y right, yaw clockwise = a right turn when increasing)."""
    out = []
    for i in range(n):
        a = speed * 0.1 * i / radius
        yaw = np.degrees(a) if clockwise else -np.degrees(a)
        out.append(
            cc.DriveSample(
                x=radius * np.sin(a),
                y=radius * (1 - np.cos(a)) * (1 if clockwise else -1),
                yaw_deg=yaw,
                speed_mps=speed,
                road_wheel_deg=5.0 if clockwise else -5.0,
                in_junction=False,
            )
        )
    return out


@pytest.mark.parametrize("clockwise", [True, False])
def test_records_from_drive_keep_steering_and_curvature_signs(clockwise):
    records = cc.records_from_drive(_circle_drive(30, clockwise), dt=0.1, steering_ratio=15.0)
    sign = 1 if clockwise else -1
    assert [r.frame for r in records] == list(range(30))
    for r in records[3:-3]:
        assert r.curvature == pytest.approx(sign / 100.0, rel=0.05)
        assert r.steering_wheel_deg == pytest.approx(15.0 * r.road_wheel_deg)
        assert np.sign(r.road_wheel_deg) == sign
        assert r.segment == "gradual_turn"
    # CARLA's left-handed frame is mirrored into the layout's (y north, yaw counter-clockwise)
    assert records[10].y == pytest.approx(-_circle_drive(30, clockwise)[10].y)


def test_segment_classification():
    assert cc.classify_segment(0.0, False) == "straight"
    assert cc.classify_segment(1 / 200, False) == "gradual_turn"
    assert cc.classify_segment(-1 / 20, False) == "sharp_turn"
    assert cc.classify_segment(0.0, True) == "intersection"


def test_map_names_and_bad_towns():
    assert cc.carla_map_name("town05") == "Town05"
    assert cc.carla_map_name("town10") == "Town10"
    with pytest.raises(ValueError, match="town99"):
        cc.carla_map_name("town99")


def test_weather_settings_cover_the_layout():
    assert set(cc.WEATHER_SETTINGS) == set(WEATHERS)
    assert (
        cc.WEATHER_SETTINGS["heavy_rain"]["precipitation"]
        > cc.WEATHER_SETTINGS["light_rain"]["precipitation"]
    )
    assert cc.WEATHER_SETTINGS["clear"]["precipitation"] == 0


def test_write_recording_reads_back(tmp_path):
    records = cc.records_from_drive(_circle_drive(5, True), 0.1, 14.0)
    h, w = cc.CAMERA["height"], cc.CAMERA["width"]
    images = {
        wth: [np.full((h, w, 3), 10 * i + k, np.uint8) for i in range(5)] for k, wth in enumerate(WEATHERS)
    }
    cc.write_recording(tmp_path, "town05", records, images, cc.collector_meta("town05", 5, 14.0, 0, "0.9.15"))
    rec = Recording.open(tmp_path)
    assert rec.split_towns("test") == ["town05"]
    assert rec.validate() == []
    assert rec.load_image("town05", "light_rain", 3)[0, 0, 0] == 31
    with pytest.raises(ValueError, match="heavy_rain: 4 images for 5 frames"):
        cc.write_recording(
            tmp_path / "x", "town05", records, {**images, "heavy_rain": images["heavy_rain"][:4]}, {}
        )


@pytest.mark.skipif(importlib.util.find_spec("carla") is not None, reason="the carla package is installed")
def test_collect_without_carla_exits_with_a_clear_message(tmp_path, capsys):
    code = derain_main(["data", "collect-carla", "--town", "town05", "--frames", "3", "--out", str(tmp_path)])
    assert code != 0
    err = capsys.readouterr().err
    assert "carla" in err and "not installed" in err
    assert not any(tmp_path.iterdir())


def test_towns_collected_one_per_call_are_all_kept(tmp_path):
    """collect-carla takes one --town per call: each call adds its town to meta.json."""
    h, w = cc.CAMERA["height"], cc.CAMERA["width"]
    for town, n in (("town05", 3), ("town02", 2)):
        records = cc.records_from_drive(_circle_drive(n, True), 0.1, 14.0)
        images = {wth: [np.full((h, w, 3), 7, np.uint8)] * n for wth in WEATHERS}
        cc.write_recording(tmp_path, town, records, images, cc.collector_meta(town, n, 14.0, 0, "0.9.15"))
    rec = Recording.open(tmp_path)
    assert rec.meta["towns"] == {"town02": 2, "town05": 3}
    assert rec.split_towns("test") == ["town05"] and rec.split_towns("val") == ["town02"]
    assert rec.validate() == []


@pytest.mark.parametrize(
    ("existing", "problem"),
    [
        ({"generator": "derain.sim", "towns": {"town01": 4}}, "is a recording of 'derain.sim'"),
        ("steering_ratio", "was written with a different steering_ratio"),
        ([], "expected a JSON object"),
        ("{not json", "unreadable JSON"),
    ],
)
def test_a_recording_of_another_generator_or_settings_is_refused(tmp_path, existing, problem, capsys):
    import json

    meta_path = tmp_path / "meta.json"
    if existing == "steering_ratio":
        existing = cc.collector_meta("town05", 1, 16.0, 0, "0.9.15")
    meta_path.write_text(existing if isinstance(existing, str) else json.dumps(existing))
    before = meta_path.read_bytes()
    records = cc.records_from_drive(_circle_drive(1, True), 0.1, 14.0)
    images = {wth: [np.zeros((cc.CAMERA["height"], cc.CAMERA["width"], 3), np.uint8)] for wth in WEATHERS}
    with pytest.raises(ValueError, match=f"{meta_path}: {problem}"):
        cc.write_recording(tmp_path, "town02", records, images, cc.collector_meta("town02", 1, 14.0, 0, "x"))
    assert meta_path.read_bytes() == before and not (tmp_path / "town02").exists()
    if importlib.util.find_spec("carla") is None:  # refused before the server is asked
        code = derain_main(
            ["data", "collect-carla", "--town", "town02", "--frames", "1", "--out", str(tmp_path)]
        )
        err = capsys.readouterr().err
        assert code == 1 and f"{meta_path}" in err and "not installed" not in err, err
