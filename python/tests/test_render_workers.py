"""The parallel render survives a worker process that dies, and says so when every pool does."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from derain.sim.generate import RENDER_ATTEMPTS, _render_in_processes


def _task(root: Path, frames: list[int]) -> tuple:
    # the shape of generate()'s chunks: root, town, frames in town, seed, dt, steering, chunk, random
    return (str(root), "Town01", 100, 0, 0.1, 1.0, frames, False)


def die_once(task) -> int:
    """Renders nothing; the first call in any process exits it, as a crashed driver would."""
    marker = Path(task[0]) / "died"
    if not marker.exists():
        marker.write_text("once")
        os._exit(1)
    return len(task[6])


def always_die(task) -> int:
    os._exit(1)


def test_a_chunk_whose_worker_died_is_rendered_in_a_fresh_pool(tmp_path, capsys):
    tasks = [_task(tmp_path, [i, i + 1]) for i in range(0, 8, 2)]
    done: list[int] = []
    _render_in_processes(tasks, 2, done.append, render=die_once)
    assert sum(done) == 8, done
    assert "in a fresh pool" in capsys.readouterr().out


def test_a_render_whose_workers_always_die_stops_with_a_clear_error(tmp_path):
    tasks = [_task(tmp_path, [0, 1]), _task(tmp_path, [2, 3])]
    with pytest.raises(RuntimeError, match=rf"died in each of {RENDER_ATTEMPTS} process pools.*Town01"):
        _render_in_processes(tasks, 2, lambda _: None, render=always_die)
