"""A 2-process torchrun (gloo on the CPU) completes a tiny epoch with uneven rank shares."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

TESTS = Path(__file__).resolve().parent

SCRIPT = """
import sys
from _synthetic import streak_config, streak_task
from derain.train import fit
# 12 frames in batches of 4: rank 0 trains 2 batches, rank 1 one, so DDP's join is exercised
fit(streak_config(sys.argv[1], epochs=1, scheme="strb"), streak_task, resume=False)
"""


def torchrun() -> list[str]:
    exe = Path(sys.executable).with_name("torchrun")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "torch.distributed.run"]


def test_two_process_gloo_run_completes_an_epoch(tmp_path):
    script = tmp_path / "ddp_tiny.py"
    script.write_text(SCRIPT)
    out = tmp_path / "run"
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(TESTS), str(TESTS.parent), env.get("PYTHONPATH", "")])
    env["OMP_NUM_THREADS"] = "1"
    result = subprocess.run(
        [*torchrun(), "--standalone", "--nproc-per-node", "2", str(script), str(out)],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    config = json.loads((out / "config.json").read_text())
    assert config["world_size"] == 2
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert len(rows) == 1 and rows[0]["steps"] == 2  # rank 0's share of 3 batches
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] and summary["test"]["test_mse"] > 0
