"""The renderer and generator: determinism, shared geometry across weathers, rain statistics."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

pytest.importorskip("moderngl")

from derain.data.layout import RecordingError  # noqa: E402
from derain.sim.generate import drive_town, generate, rain_rng, render_frame  # noqa: E402
from derain.sim.rain import WEATHER_PRESETS  # noqa: E402
from derain.sim.renderer import HEIGHT, SKY_DEPTH, WIDTH, Renderer, RendererUnavailable, camera_for  # noqa: E402

TOWN, SEED = "town02", 5


@pytest.fixture(scope="module")
def scene():
    try:
        town, states, _ = drive_town(TOWN, 8, SEED, 0.1, 14.0)
        renderer = Renderer(town)
    except RendererUnavailable as exc:  # pragma: no cover - only without EGL
        pytest.skip(str(exc))
    yield renderer, states
    renderer.release()


def _render(renderer, state, weather, drops=True) -> np.ndarray:
    w = WEATHER_PRESETS[weather] if drops else dataclasses.replace(WEATHER_PRESETS[weather], drops=0)
    cam = camera_for(state.x, state.y, state.yaw_deg, state.speed)
    return renderer.render(cam, w, rain_rng(SEED, TOWN, state.frame, weather))[0].astype(np.int16)


def test_same_seed_gives_identical_bytes_and_resume_renders_only_what_is_missing(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    for root in (a, b):
        generate(root, preset="tiny", towns=[TOWN], frames=2, seed=SEED, workers=1, progress=False)
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert len(files) == 1 + 1 + 3 * 2  # meta.json, frames.csv, 2 frames x 3 weathers
    for rel in files:
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    lost = b / TOWN / "light_rain" / "000001.png"
    lost.unlink()
    summary = generate(b, preset="tiny", towns=[TOWN], frames=2, seed=SEED, workers=1, progress=False)
    assert summary.frames_rendered == 1
    assert lost.read_bytes() == (a / TOWN / "light_rain" / "000001.png").read_bytes()


def test_resuming_with_other_settings_is_refused(tmp_path):
    generate(tmp_path, preset="tiny", towns=[TOWN], frames=1, seed=SEED, workers=1, progress=False)
    with pytest.raises(RecordingError, match=f"{tmp_path / 'meta.json'}.*seed"):
        generate(tmp_path, preset="tiny", towns=[TOWN], frames=1, seed=SEED + 1, workers=1, progress=False)


def test_missing_egl_is_reported_by_library_name(monkeypatch):
    import moderngl

    from derain.sim.renderer import create_context

    def no_egl(**kwargs):
        raise RuntimeError("libEGL.so.1: cannot open shared object file")

    monkeypatch.setattr(moderngl, "create_standalone_context", no_egl)
    with pytest.raises(RendererUnavailable, match="libEGL.*Mesa"):
        create_context()


def test_other_seed_gives_other_scene(tmp_path):
    generate(tmp_path / "a", preset="tiny", towns=[TOWN], frames=1, seed=SEED, workers=1, progress=False)
    generate(tmp_path / "b", preset="tiny", towns=[TOWN], frames=1, seed=SEED + 1, workers=1, progress=False)
    rel = f"{TOWN}/clear/000000.png"
    assert (tmp_path / "a" / rel).read_bytes() != (tmp_path / "b" / rel).read_bytes()


def test_weathers_share_geometry(scene):
    renderer, states = scene
    images, depths = render_frame(renderer, states[3], SEED, TOWN, want_depth=True)
    clear_depth = depths["clear"]
    assert clear_depth.shape == (HEIGHT, WIDTH)
    geometry = clear_depth < SKY_DEPTH
    assert 0.3 < geometry.mean() < 0.99  # ground, road and buildings below a visible sky
    for weather in ("light_rain", "heavy_rain"):
        np.testing.assert_array_equal(depths[weather], clear_depth)
        assert images[weather].shape == images["clear"].shape == (HEIGHT, WIDTH, 3)
        assert np.abs(images[weather].astype(int) - images["clear"]).mean() > 10  # the look changes


def test_heavy_rain_covers_more_pixels_with_streaks_than_light(scene):
    renderer, states = scene
    state = states[4]
    covered = {}
    for weather in ("light_rain", "heavy_rain"):
        streaks = np.abs(_render(renderer, state, weather) - _render(renderer, state, weather, drops=False))
        covered[weather] = float((streaks.max(axis=-1) > 8).mean())
    assert covered["light_rain"] > 0.003
    assert covered["heavy_rain"] > 1.8 * covered["light_rain"]


def test_rain_streaks_change_every_frame_while_the_scene_changes_slowly(scene):
    renderer, states = scene

    def relative_change(a: np.ndarray, b: np.ndarray) -> float:
        """Frame-to-frame change measured against the signal's own variation."""
        return float(np.abs(a - b).mean() / (np.abs(a - a.mean()).mean() + 1e-9))

    s0, s1 = states[4], states[5]
    clear = relative_change(_render(renderer, s0, "clear"), _render(renderer, s1, "clear"))
    layers = [
        _render(renderer, s, "heavy_rain") - _render(renderer, s, "heavy_rain", drops=False) for s in (s0, s1)
    ]
    streaks = relative_change(*layers)
    assert streaks > 5 * clear, (streaks, clear)


def test_drops_are_reproducible_per_frame(scene):
    renderer, states = scene
    a = _render(renderer, states[2], "light_rain")
    b = _render(renderer, states[2], "light_rain")
    np.testing.assert_array_equal(a, b)


def test_a_frame_renders_without_its_drops_in_the_same_light(scene):
    renderer, state = scene[0], scene[1][3]
    with_drops, _ = render_frame(renderer, state, SEED, TOWN)
    without, _ = render_frame(renderer, state, SEED, TOWN, drops=False)
    assert np.array_equal(with_drops["clear"], without["clear"])
    for rain in ("light_rain", "heavy_rain"):
        changed = np.any(with_drops[rain] != without[rain], axis=-1)
        assert 0 < changed.mean() < 0.5  # only the streaks' pixels
