"""Statistics that can carry a claim about training schemes compared over seeds.

Pure functions on plain numbers (no run folders, no torch), so each is tested on cases with a known
answer. Seeds pair runs: the same seed gives every scheme the same initial weights and the same data
order where the scheme allows it, so scheme differences are judged per seed (a paired t-test) rather
than between two clouds of independent runs.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Mapping, Sequence
from typing import Any

ALPHA = 0.05  # the level at which the reports call a difference "supported"


def interval95(values: Sequence[float]) -> tuple[float, float] | None:
    """The 95% confidence interval of the mean (Student's t over ``n - 1`` degrees of freedom); None
    for fewer than two values, where there is no spread to build it from."""
    from scipy import stats

    clean = [float(v) for v in values]
    if len(clean) < 2:
        return None
    mean = statistics.fmean(clean)
    half = stats.t.ppf(0.975, len(clean) - 1) * statistics.stdev(clean) / math.sqrt(len(clean))
    return mean - half, mean + half


def paired_comparison(a: Mapping[int, float], b: Mapping[int, float]) -> dict[str, Any]:
    """Scheme ``a`` against scheme ``b`` on the seeds both ran: mean of ``a - b``, its 95% interval,
    the two-sided paired t-test's p-value, and in how many seeds ``a`` was lower.

    ``p`` is None with fewer than two common seeds, and 0 or 1 when every difference is the same
    (no spread: the t statistic is infinite or undefined)."""
    from scipy import stats

    seeds = sorted(set(a) & set(b))
    diffs = [float(a[s]) - float(b[s]) for s in seeds]
    out: dict[str, Any] = {
        "seeds": seeds,
        "n": len(seeds),
        "mean_diff": statistics.fmean(diffs) if diffs else None,
        "lower_in": sum(1 for d in diffs if d < 0),
        "interval95": interval95(diffs),
        "t": None,
        "p": None,
    }
    if len(diffs) >= 2:
        scale = max(abs(d) for d in diffs)
        if statistics.pstdev(diffs) <= 1e-9 * scale or scale == 0.0:  # the same difference in every seed
            out["p"] = 1.0 if scale == 0.0 else 0.0
        else:
            result = stats.ttest_rel([float(a[s]) for s in seeds], [float(b[s]) for s in seeds])
            out["t"], out["p"] = float(result.statistic), float(result.pvalue)
    return out


def supported(comparison: Mapping[str, Any], alpha: float = ALPHA) -> bool:
    """Whether a paired comparison separates the two schemes at level ``alpha``."""
    return comparison.get("p") is not None and comparison["p"] < alpha


def curve_spread(curves: Sequence[Sequence[float]]) -> dict[str, float | None]:
    """How unstable one scheme's training is, from its per-epoch validation curves (one per seed).

    - ``seed_spread``: mean over epochs of the standard deviation across seeds divided by the mean
      across seeds (how much the seed decides the curve; None with one seed);
    - ``roughness``: mean over seeds and epochs of ``|v[e] - v[e-1]| / v[e-1]`` (how much the curve
      jumps from one epoch to the next; None with one epoch).
    Curves are cut to the shortest one."""
    if not curves:
        return {"seed_spread": None, "roughness": None}
    length = min(len(c) for c in curves)
    cut = [[float(v) for v in c[:length]] for c in curves]
    spread = None
    if len(cut) >= 2 and length:
        per_epoch = []
        for e in range(length):
            column = [c[e] for c in cut]
            mean = statistics.fmean(column)
            per_epoch.append(statistics.stdev(column) / mean if mean else 0.0)
        spread = statistics.fmean(per_epoch)
    jumps = [abs(c[e] - c[e - 1]) / c[e - 1] for c in cut for e in range(1, length) if c[e - 1]]
    return {"seed_spread": spread, "roughness": statistics.fmean(jumps) if jumps else None}


def bootstrap_statistic_interval(
    statistic, n: int, draws: int = 10_000, seed: int = 0, level: float = 0.95
) -> tuple[float, float] | None:
    """The percentile bootstrap interval of ``statistic(picks)``, where ``picks`` is a
    ``(draws, n)`` array of indices drawn with replacement from ``range(n)`` by a seeded generator
    (so a report repeats) and ``statistic`` returns one value per row; resamples it gives no finite
    value for are left out. None for fewer than two items, or no finite value at all."""
    import numpy as np

    if n < 2:
        return None
    if draws < 1:
        raise ValueError(f"draws must be at least 1, got {draws}")
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")
    rng = np.random.default_rng(seed)
    values = np.asarray(statistic(rng.integers(0, n, size=(draws, n))), dtype=np.float64)
    values = values[np.isfinite(values)]
    if values.size == 0:
        return None
    tail = (1.0 - level) / 2.0
    return float(np.quantile(values, tail)), float(np.quantile(values, 1.0 - tail))


def bootstrap_interval(
    values: Sequence[float], draws: int = 10_000, seed: int = 0, level: float = 0.95
) -> tuple[float, float] | None:
    """The percentile bootstrap interval of the mean of ``values`` (resampled with replacement,
    ``draws`` times, from a seeded generator so a report repeats); None for fewer than two values.

    For paired per-frame differences (one model's error minus another's on the same frames), where
    no normal shape can be assumed: steering errors have heavy tails at the turns."""
    import numpy as np

    clean = np.asarray([float(v) for v in values], dtype=np.float64)
    return bootstrap_statistic_interval(
        lambda picks: clean[picks].mean(axis=1), clean.size, draws=draws, seed=seed, level=level
    )
