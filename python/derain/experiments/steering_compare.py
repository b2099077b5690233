"""Two steering reports compared frame by frame: is a candidate deraining model really better?

``derain experiment steering`` writes every frame's predictions and PSNRs to ``steering_frames.csv``.
Two such files made on the same frames (the same recording, ``--every`` and PilotNet) differ only
in the deraining model, so each frame pairs them: the candidate's absolute steering error minus the
base's, and its PSNR minus the base's, with a bootstrap interval of the mean difference. An interval
that contains 0 means the 84 or so frames cannot tell the two apart.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

from derain.experiments.steering import CONDITIONS, FRAMES_FILE, IMAGES

#: the rows that depend on the deraining model (the others are the same PilotNet on the same frames)
MODEL_CONDITIONS = ("derained_heavy", "derained_light", "derained_clear")
MODEL_IMAGES = ("derained_heavy", "derained_light", "derained_clear")
#: PilotNet on the recorded frames: the same in both reports when the steering model is the same
STEERING_ONLY = ("clear", "light_rain", "heavy_rain")


def read_frames(path: str | Path) -> list[dict[str, str]]:
    """The rows of a ``steering_frames.csv`` (or of the one in a report folder)."""
    path = Path(path)
    if path.is_dir():
        path = path / FRAMES_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist (made by `derain experiment steering --out ...`)")
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    needed = {
        "town",
        "frame",
        "recorded_deg",
        *STEERING_ONLY,
        *MODEL_CONDITIONS,
        *(f"{i}_psnr" for i in MODEL_IMAGES),
    }
    missing = sorted(needed - set(rows[0] if rows else ()))
    if not rows or missing:
        raise ValueError(
            f"{path}: not a steering frames file" + (f" (no {', '.join(missing)})" if missing else "")
        )
    return rows


def compare(
    base: list[dict[str, str]], candidate: list[dict[str, str]], draws: int = 10_000, seed: int = 0
) -> dict[str, Any]:
    """Per model-dependent condition and image: both means and the paired difference (candidate -
    base) with its 95% bootstrap interval. Refuses files whose frames or recorded angles differ."""
    from derain.experiments.stats import bootstrap_interval

    def key(row):
        return row["town"], int(row["frame"])

    base_by = {key(r): r for r in base}
    cand_by = {key(r): r for r in candidate}
    if set(base_by) != set(cand_by):
        only = sorted(set(base_by) ^ set(cand_by))[:3]
        raise ValueError(f"the two files hold different frames (e.g. {only}): run both on the same frames")
    keys = sorted(base_by)
    for k in keys:
        if abs(float(base_by[k]["recorded_deg"]) - float(cand_by[k]["recorded_deg"])) > 1e-3:
            raise ValueError(f"frame {k}: the recorded angles differ: not the same recording")
        # the rows no deraining model touches must agree, or the steering models differ
        for c in STEERING_ONLY:
            if abs(float(base_by[k][c]) - float(cand_by[k][c])) > 1e-2:
                raise ValueError(
                    f"frame {k}: PilotNet's {c} predictions differ ({base_by[k][c]} vs {cand_by[k][c]}): "
                    "the two reports used different steering models, so their deraining rows do not pair"
                )

    def summary(name: str, values_base: list[float], values_cand: list[float], lower_is_better: bool):
        diffs = [c - b for b, c in zip(values_base, values_cand, strict=True)]
        better = sum(1 for d in diffs if (d < 0 if lower_is_better else d > 0))
        return {
            "name": name,
            "base": sum(values_base) / len(values_base),
            "candidate": sum(values_cand) / len(values_cand),
            "mean_diff": sum(diffs) / len(diffs),
            "interval95": bootstrap_interval(diffs, draws=draws, seed=seed),
            "candidate_better_in": better,
            "lower_is_better": lower_is_better,
        }

    def abs_error(row, condition):
        return abs(float(row[condition]) - float(row["recorded_deg"]))

    rows = []
    for c in MODEL_CONDITIONS:
        rows.append(
            summary(
                f"PilotNet absolute error (deg): {CONDITIONS[c]}",
                [abs_error(base_by[k], c) for k in keys],
                [abs_error(cand_by[k], c) for k in keys],
                lower_is_better=True,
            )
        )
    for i in MODEL_IMAGES:
        rows.append(
            summary(
                f"PSNR (dB): {IMAGES[i][0]}",
                [float(base_by[k][f"{i}_psnr"]) for k in keys],
                [float(cand_by[k][f"{i}_psnr"]) for k in keys],
                lower_is_better=False,
            )
        )
    return {"frames": len(keys), "draws": draws, "seed": seed, "rows": rows}


def compare_markdown(result: dict[str, Any], base_name: str, candidate_name: str) -> str:
    lines = [
        f"Paired over {result['frames']} frames, candidate `{candidate_name}` minus base `{base_name}`; "
        f"95% percentile bootstrap interval of the mean difference ({result['draws']:,} draws, seed "
        f"{result['seed']}).",
        "",
        "| | base | candidate | difference [95% interval] | frames where the candidate is better |",
        "|---|---:|---:|---:|---:|",
    ]
    for row in result["rows"]:
        interval = row["interval95"]
        span = "" if interval is None else f" [{interval[0]:+.3f}, {interval[1]:+.3f}]"
        verdict = ""
        if interval is not None:
            lower, upper = interval
            better = upper < 0 if row["lower_is_better"] else lower > 0
            worse = lower > 0 if row["lower_is_better"] else upper < 0
            verdict = " better" if better else " worse" if worse else ""
        lines.append(
            f"| {row['name']} | {row['base']:.3f} | {row['candidate']:.3f} | "
            f"{row['mean_diff']:+.3f}{span}{verdict} | {row['candidate_better_in']} of {result['frames']} |"
        )
    lines += ["", "better / worse: the interval excludes 0; no word: these frames cannot tell the two apart."]
    return "\n".join(lines) + "\n"
