"""The steering ceiling: the generator's state read back, the regression, and refusals."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from derain.data.layout import Recording
from derain.experiments.steering_ceiling import (
    GROUPS,
    LOOK_AHEAD_M,
    CeilingError,
    TownState,
    ceiling,
    design,
    run,
    town_state,
)


def _synthetic(town: str, rng: np.random.Generator, n: int = 60, noise: float = 0.0) -> TownState:
    curvature = rng.normal(0, 0.01, (n, len(LOOK_AHEAD_M)))
    offset, heading, speed = rng.normal(0, 0.2, n), rng.normal(0, 0.01, n), rng.uniform(5, 15, n)
    angle = 300 * curvature[:, 2] + 10 * offset + rng.normal(0, noise, n)
    return TownState(town, np.arange(n), np.ones(n, bool), curvature, offset, heading, speed, angle)


def test_the_state_is_the_recordings_own(tiny_recording):
    recording = Recording.open(tiny_recording)
    town = recording.meta["splits"]["test"][0]
    frames = recording.frames(town)
    state = town_state(town, len(frames), recording.meta)
    np.testing.assert_allclose(state.steering_deg, [f.steering_wheel_deg for f in frames], atol=1e-4)
    assert state.curvature.shape == (len(frames), len(LOOK_AHEAD_M))
    assert np.all(np.abs(state.heading_error_rad) < np.pi)


def test_a_label_linear_in_what_the_frame_shows_is_found_exactly():
    rng = np.random.default_rng(0)
    result = ceiling([_synthetic("a", rng), _synthetic("b", rng)], [_synthetic("c", rng)])
    assert result["mae_deg"]["geometry"] < 1e-9  # the label is linear in curvature and offset
    assert result["mae_deg"]["curvature"] > 0.5  # the offset's share is missing
    assert result["mae_deg"]["constant (training median)"] > result["mae_deg"]["curvature"]
    assert set(result["mae_deg"]) == {"constant (training median)", *GROUPS}


def test_only_lane_following_frames_are_scored_and_every_picks_them():
    rng = np.random.default_rng(1)
    test = _synthetic("c", rng, n=30, noise=1.0)
    kept = np.zeros(30, bool)
    kept[:20] = True
    test = TownState(**{**test.__dict__, "lane_following": kept})
    assert ceiling([_synthetic("a", rng)], [test])["test_frames"] == 20
    assert ceiling([_synthetic("a", rng)], [test], every=3)["test_frames"] == 7
    with pytest.raises(ValueError, match="every"):
        ceiling([_synthetic("a", rng)], [test], every=0)
    with pytest.raises(CeilingError, match="no lane-following"):
        ceiling(
            [_synthetic("a", rng)], [TownState(**{**test.__dict__, "lane_following": ~np.ones(30, bool)})]
        )


def test_groups_grow_and_unknown_groups_are_refused():
    state = _synthetic("a", np.random.default_rng(2), n=5)
    widths = [design(state, g).shape[1] for g in GROUPS]
    assert widths == sorted(widths) and widths[0] == 1 + len(LOOK_AHEAD_M)
    with pytest.raises(ValueError, match="unknown feature group"):
        design(state, "pixels")


def test_run_writes_json_and_refuses_other_generators(tiny_recording, tmp_path, capsys):
    out = tmp_path / "ceiling.json"
    result = run(tiny_recording, every=1, json_out=out)
    assert json.loads(out.read_text())["mae_deg"] == result["mae_deg"]
    assert "| constant (training median) |" in capsys.readouterr().out
    other = tmp_path / "other"
    shutil.copytree(tiny_recording, other)
    meta = json.loads((other / "meta.json").read_text())
    (other / "meta.json").write_text(json.dumps({**meta, "generator": "carla"}))
    with pytest.raises(CeilingError, match="not this project's generator"):
        run(other)
