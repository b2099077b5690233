"""Two steering reports compared frame by frame: is a candidate deraining model really better?

``derain experiment steering`` writes every frame's predictions and PSNRs to ``steering_frames.csv``.
Two such files made on the same frames (the same recording, ``--every`` and PilotNet) differ only
in the deraining model, so each frame pairs them: the candidate's absolute steering error minus the
base's, and its PSNR minus the base's, with a bootstrap interval of the mean difference. An interval
that contains 0 means the 84 or so frames cannot tell the two apart.

Two more views, because one draw of the test town has ranked deraining models by its own turns: the R²
of the clear-frame predictions on each derained condition's (the paper's Figures 15-16 number, how
closely PilotNet on derained frames follows PilotNet on clear ones), with a bootstrap over the same
frame pairs; and the steering rows town by town, so a reader sees whether one draw (``--more-test``
folders) decides the pooled difference. Consecutive frames are not independent, so a per-frame
interval is narrower than the truth; draws that disagree in sign say more than any one interval.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

from derain.experiments.steering import CONDITIONS, FRAMES_FILE, IMAGES

#: the rows that depend on the deraining model (the others are the same PilotNet on the same frames)
MODEL_CONDITIONS = ("derained_heavy", "derained_light", "derained_clear")
MODEL_IMAGES = ("derained_heavy", "derained_light", "derained_clear")
#: PilotNet on the recorded frames: the same in both reports when the steering model is the same
STEERING_ONLY = ("clear", "light_rain", "heavy_rain")
#: conditions whose R² of the clear-frame predictions on theirs is compared (the paper's two)
R2_CONDITIONS = ("derained_heavy", "derained_light")


def r_squared_difference(
    clear, base, candidate, draws: int, seed: int
) -> tuple[float, tuple[float, float] | None]:
    """The candidate's R² (clear on its predictions) minus the base's, and the 95% percentile interval
    of that difference over frame resamples (the same frames drawn for both: the pairs stay pairs)."""
    import numpy as np

    from derain.experiments.stats import bootstrap_statistic_interval
    from derain.metrics import r_squared

    clear, base, candidate = (np.asarray(v, dtype=np.float64) for v in (clear, base, candidate))
    diff = float(r_squared(candidate, clear) - r_squared(base, clear))
    interval = bootstrap_statistic_interval(
        lambda picks: r_squared(candidate[picks], clear[picks]) - r_squared(base[picks], clear[picks]),
        clear.size,
        draws=draws,
        seed=seed,
    )
    return diff, interval


def measured_model(path: str | Path) -> str | None:
    """Which deraining model a report folder's frames were measured with, from the ``steering.json``
    beside them (``None`` without one): a comparison names it, since a folder such as ``reports/``
    is measured again whenever another model ships."""
    path = Path(path)
    results = (path if path.is_dir() else path.parent) / "steering.json"
    try:
        derain = json.loads(results.read_text())["models"]["derain"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if not isinstance(derain, dict) or not derain.get("path"):
        return None
    provenance = derain.get("provenance")
    provenance = provenance if isinstance(provenance, dict) else {}
    facts = [f"run {provenance['run']}" if provenance.get("run") else None, provenance.get("created")]
    described = ", ".join(f for f in facts if f)
    return f"`{derain.get('path')}`" + (f" ({described})" if described else "")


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
    from derain.metrics import r_squared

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
    clear = [float(base_by[k]["clear"]) for k in keys]
    for c in R2_CONDITIONS:
        base_values = [float(base_by[k][c]) for k in keys]
        cand_values = [float(cand_by[k][c]) for k in keys]
        diff, interval = r_squared_difference(clear, base_values, cand_values, draws, seed)
        rows.append(
            {
                "name": f"R² of clear on {CONDITIONS[c]} predictions",
                "base": float(r_squared(base_values, clear)),
                "candidate": float(r_squared(cand_values, clear)),
                "mean_diff": diff,
                "interval95": interval,
                "candidate_better_in": None,
                "lower_is_better": False,
            }
        )
    by_town = []
    for town in sorted({k[0] for k in keys}):
        mine = [k for k in keys if k[0] == town]
        town_clear = [float(base_by[k]["clear"]) for k in mine]
        entry: dict[str, Any] = {"town": town, "frames": len(mine)}
        for c in R2_CONDITIONS:
            entry[c] = summary(
                CONDITIONS[c],
                [abs_error(base_by[k], c) for k in mine],
                [abs_error(cand_by[k], c) for k in mine],
                lower_is_better=True,
            )
            entry[f"{c}_r2"] = {
                "base": float(r_squared([float(base_by[k][c]) for k in mine], town_clear)),
                "candidate": float(r_squared([float(cand_by[k][c]) for k in mine], town_clear)),
            }
        by_town.append(entry)
    return {"frames": len(keys), "draws": draws, "seed": seed, "rows": rows, "by_town": by_town}


def _interval_text(interval: tuple[float, float] | None, digits: int = 3) -> str:
    """' [-0.012, +0.034]', or '' without an interval."""
    return "" if interval is None else f" [{interval[0]:+.{digits}f}, {interval[1]:+.{digits}f}]"


def _verdict(row: dict[str, Any]) -> str:
    """' better' / ' worse' where the interval excludes 0, else ''."""
    interval = row["interval95"]
    if interval is None:
        return ""
    lower, upper = interval
    better = upper < 0 if row["lower_is_better"] else lower > 0
    worse = lower > 0 if row["lower_is_better"] else upper < 0
    return " better" if better else " worse" if worse else ""


def compare_markdown(
    result: dict[str, Any],
    base_name: str,
    candidate_name: str,
    base_model: str | None = None,
    candidate_model: str | None = None,
) -> str:
    lines = [
        f"Paired over {result['frames']} frames, candidate `{candidate_name}` minus base `{base_name}`; "
        f"95% percentile bootstrap interval of the mean difference ({result['draws']:,} draws, seed "
        f"{result['seed']}).",
        "",
    ]
    if base_model or candidate_model:
        lines += [
            f"- base: deraining model {base_model or 'not recorded'}",
            f"- candidate: deraining model {candidate_model or 'not recorded'}",
            "",
        ]
    lines += [
        "| | base | candidate | difference [95% interval] | frames where the candidate is better |",
        "|---|---:|---:|---:|---:|",
    ]
    for row in result["rows"]:
        digits = 4 if row["candidate_better_in"] is None else 3  # R² differences are small numbers
        span = _interval_text(row["interval95"], digits)
        count = (
            "—"
            if row["candidate_better_in"] is None
            else f"{row['candidate_better_in']} of {result['frames']}"
        )
        lines.append(
            f"| {row['name']} | {row['base']:.{digits}f} | {row['candidate']:.{digits}f} | "
            f"{row['mean_diff']:+.{digits}f}{span}{_verdict(row)} | {count} |"
        )
    lines += ["", "better / worse: the interval excludes 0; no word: these frames cannot tell the two apart."]
    by_town = result.get("by_town") or []
    if len(by_town) > 1:
        lines += [
            "",
            "Town by town (each `--more-test` draw apart): PilotNet's absolute error, candidate minus base, "
            "with its interval over that town's frames, and each side's R² of clear on the derained predictions.",
            "",
            "| test town | frames | derained heavy: error difference | R² base / candidate | "
            "derained light: error difference | R² base / candidate |",
            "|---|---:|---:|---:|---:|---:|",
        ]
        for town in by_town:
            cells = []
            for c in R2_CONDITIONS:
                row, r2 = town[c], town[f"{c}_r2"]
                cells.append(f"{row['mean_diff']:+.3f}{_interval_text(row['interval95'])}{_verdict(row)}")
                cells.append(f"{r2['base']:.3f} / {r2['candidate']:.3f}")
            lines.append(f"| {town['town']} | {town['frames']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
