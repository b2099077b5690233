"""``batching.md``: the batching experiment's results dict in words and tables.

Every sentence that makes a claim is chosen by the numbers: an ordering of two schemes is called
supported only when the paired t-test over seeds gives p < 0.05, and the report says which runs of
the asked budget are still missing.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from derain.experiments import paper, stats
from derain.experiments.batching import (
    FIG_CONSECUTIVE,
    FIG_CURVES,
    FIG_SINGLE,
    METRICS,
    PAIRS,
    SPLITS,
    figure_seeds_text,
    ranking,
)

DIGITS = {"mse": ".4f", "loss": ".4f", "psnr": ".2f", "ssim": ".3f"}


def _spec(metric: str) -> str:
    return DIGITS.get(metric.rsplit("_", 1)[-1], ".4g")


def _fmt(stat: dict[str, Any], metric: str) -> str:
    spec = _spec(metric)
    if stat["std"] is None:
        return f"{stat['mean']:{spec}}"
    return f"{stat['mean']:{spec}} ± {stat['std']:{spec}}"


def _interval(stat: dict[str, Any], metric: str) -> str:
    interval = stat.get("interval95")
    if not interval:
        return "—"
    spec = _spec(metric)
    return f"[{interval[0]:{spec}}, {interval[1]:{spec}}]"


def _p(value: float | None) -> str:
    if value is None:
        return "—"
    if value == 0.0:
        return "0 (the same difference in every seed)"
    return f"{value:.3f}" if value >= 0.001 else "< 0.001"


def _metric_words(metric: str) -> str:
    split, name = metric.rsplit("_", 1)
    return f"{'validation' if split == 'val' else split} {name.upper()}"


def _plural(n: int, word: str) -> str:
    return f"{n} {word}{'' if n == 1 else 's'}"


def _count(value: Any) -> str:
    return f"{value:,}" if isinstance(value, int) else "?"


def _budget_lines(results: dict[str, Any]) -> list[str]:
    budget, runs = results["budget"], results["runs"]
    seeds = budget["seeds"]
    precisions = sorted({r.get("precision", "fp32") for r in runs})
    frames = sum(r.get("frames_seen", 0) for r in runs)
    return [
        "## Budget",
        "",
        f"- Data: `{results['data']}`, preset `{results['data_preset']}` "
        f"({results['frames']['train']} train pairs from {len(results['towns']['train'])} towns, "
        f"{results['frames']['val']} validation pairs ({', '.join(results['towns']['val'])}), "
        f"{results['frames']['test']} test pairs ({', '.join(results['towns']['test'])}); "
        f"rain `{budget['rain']}`).",
        f"- Per run: {_plural(budget['epochs'], 'epoch')}, batch {budget['batch_size']}, "
        f"derain_net width {budget['width']} (the paper's network, not the product variant; "
        f"{_count(results.get('parameters'))} parameters"
        + (
            f", {results['flops_per_frame'] / 1e9:.2f} GFLOPs per frame"
            if results.get("flops_per_frame")
            else ""
        )
        + "), MSE loss, Adam lr 2e-4, betas (0.5, 0.999) (the paper's optimiser settings); "
        f"precision {', '.join(precisions)} (bf16 autocast where the hardware has it; the trainer's "
        "validation and test in fp32 on a CPU, in the training precision on a GPU; the train-split "
        "scores in fp32).",
        f"- Seeds {', '.join(str(s) for s in seeds)} for each of "
        f"{', '.join(s.upper() for s in budget['schemes'])}: {len(runs)} of "
        f"{len(seeds) * len(budget['schemes'])} runs complete, {frames:,} frame updates in all.",
        f"- Training time: {results['train_seconds'] / 3600:.2f} h in total over the complete runs (sum of "
        "the trainer's epoch times, frame caching and evaluation not included), on "
        f"{', '.join(results.get('machines') or [results['machine']])}; the last invocation took "
        f"{results['wall_seconds'] / 60:.1f} min.",
        f"- Each run's result files are in `{results.get('results', 'the run folders')}/<scheme>-s<seed>/` "
        "(config, per-epoch metrics, summary, train-split scores).",
        "- Train-split scores are measured in eval mode on the first "
        f"{results['train_eval_frames_per_town']} frames of each train town; validation scores are the "
        "last epoch's; test scores are the trainer's final test evaluation.",
        f"- The paper: {paper.SETUP['epochs']} epochs, width {paper.SETUP['width']}, "
        f"{paper.SETUP['train_pairs']:,} train pairs, {paper.SETUP['data']}, on {paper.SETUP['hardware']}.",
        "",
    ]


def _missing_lines(results: dict[str, Any]) -> list[str]:
    missing = results.get("missing") or []
    if not missing:
        return []
    return [
        f"**Incomplete: {len(missing)} run{'s' if len(missing) > 1 else ''} of this budget "
        f"{'are' if len(missing) > 1 else 'is'} missing: {', '.join(missing)}.** The tables below are "
        "built from the complete runs only; the same command trains the missing ones and rebuilds this "
        "report.",
        "",
    ]


def comparison_sentence(pair: str, comparison: dict[str, Any], metric: str = "test_mse") -> str:
    """One pair of schemes in words: which is lower, by how much, and whether the seeds support it."""
    a, b = (s.upper() for s in pair.split("-"))
    n = comparison["n"]
    if n < 2:
        return f"{a} vs {b}: {n} common seed{'s' if n != 1 else ''}, too few for a paired test."
    diff = comparison["mean_diff"]
    lower, higher = (a, b) if diff < 0 else (b, a)
    wins = comparison["lower_in"] if diff < 0 else n - comparison["lower_in"]
    text = (
        f"{lower} has the lower {_metric_words(metric)} than {higher} by {abs(diff):.5f} on average "
        f"({wins} of {n} seeds; paired t-test p = {_p(comparison['p'])})"
    )
    if stats.supported(comparison):
        return text + f": supported at the {stats.ALPHA:.0%} level."
    return text + f": not supported, the seeds do not separate {a} and {b}."


def _spread_words(seeds_per_scheme: dict[str, int]) -> str:
    """What the ± of Table 1 means, with the number of complete seeds of each scheme when they differ
    (a table still filling run by run)."""
    counts = set(seeds_per_scheme.values())
    if not counts or max(counts) < 2:
        return "one seed, so no spread"
    if len(counts) == 1:
        return f"mean ± sample standard deviation over {counts.pop()} seeds"
    each = ", ".join(f"{scheme.upper()} {n}" for scheme, n in sorted(seeds_per_scheme.items()))
    return f"mean ± sample standard deviation over the complete seeds of each scheme ({each})"


def batching_markdown(results: dict[str, Any]) -> str:
    """``batching.md`` from the results dict ``run_batching`` writes (also ``batching.json``)."""
    summary = results["summary"]
    runs = results["runs"]
    spread = _spread_words({scheme: int(stat["test_mse"]["n"]) for scheme, stat in summary.items()})
    lines = [
        "# Batching schemes: Table 1 and Figures 8-9 on our data",
        "",
        "Generated by `derain experiment batching`; every number below is measured, none typed.",
        "",
        *_missing_lines(results),
        *_budget_lines(results),
        f"## Table 1: MSE, ours ({spread}) beside the paper's",
        "",
        "| Scheme | Train loss (ours) | Train loss (paper) | Validation MSE (ours) | Validation (paper) "
        "| Test MSE (ours) | Test (paper) |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for scheme, stat in summary.items():
        p = paper.TABLE1_MSE[scheme]
        lines.append(
            f"| {scheme.upper()} | {_fmt(stat['train_loss'], 'train_loss')} | {p['train']:.4f} | "
            f"{_fmt(stat['val_mse'], 'val_mse')} | {p['val']:.4f} | {_fmt(stat['test_mse'], 'test_mse')} | "
            f"{p['test']:.4f} |"
        )
    lines += [
        "",
        "Train loss is the mean training-mode MSE of the last epoch, as the paper reports it.",
        "",
        "## All scores (MSE, PSNR in dB, SSIM; contract output clamped to [0, 1])",
        "",
        "| Scheme | " + " | ".join(f"{s} {m.upper()}" for s in SPLITS for m in METRICS) + " |",
        "|---|" + "---:|" * (len(SPLITS) * len(METRICS)),
    ]
    for scheme, stat in summary.items():
        cells = [_fmt(stat[f"{s}_{m}"], f"{s}_{m}") for s in SPLITS for m in METRICS]
        lines.append(f"| {scheme.upper()} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "95% intervals of the mean over seeds (Student's t):",
        "",
        "| Scheme | Seeds | Test MSE | Test PSNR | Test SSIM |",
        "|---|---:|---:|---:|---:|",
    ]
    for scheme, stat in summary.items():
        lines.append(
            f"| {scheme.upper()} | {stat['test_mse']['n']} | {_interval(stat['test_mse'], 'test_mse')} | "
            f"{_interval(stat['test_psnr'], 'test_psnr')} | {_interval(stat['test_ssim'], 'test_ssim')} |"
        )
    ours = ranking(summary)
    compared = results.get("comparisons") or {}
    lines += [
        "",
        "## Which orderings the seeds support",
        "",
        f"- Ranking by mean test MSE, ours: {' < '.join(s.upper() for s in ours)} (best first); "
        f"the paper's: {' < '.join(s.upper() for s in paper.TABLE1_RANKING)}.",
    ]
    for a, b in PAIRS:
        pair = f"{a}-{b}"
        if pair in compared:
            lines.append(f"- {comparison_sentence(pair, compared[pair]['test_mse'])}")
    if compared:
        lines += [
            "",
            "Paired over seeds (same seed = same initial weights and the same shuffling stream): the mean "
            "difference first − second, its 95% interval, and the two-sided paired t-test.",
            "",
            "| Pair | Metric | Seeds | Mean difference | 95% interval | p | First lower in |",
            "|---|---|---:|---:|---:|---:|---:|",
        ]
        for pair, metrics in compared.items():
            for metric, c in metrics.items():
                spec = _spec(metric)
                diff = "—" if c["mean_diff"] is None else f"{c['mean_diff']:+{spec}}"
                interval = (
                    "—"
                    if not c["interval95"]
                    else f"[{c['interval95'][0]:+{spec}}, {c['interval95'][1]:+{spec}}]"
                )
                lines.append(
                    f"| {pair.replace('-', ' − ').upper()} | {metric} | {c['n']} | {diff} | {interval} | "
                    f"{_p(c['p'])} | {c['lower_in']} of {c['n']} |"
                )
    stability = results.get("stability") or {}
    if stability:
        lines += [
            "",
            "## Does STSB train unstably? (the paper's observation, as numbers)",
            "",
            "Seed spread: the standard deviation of the validation MSE across seeds divided by its mean, "
            "averaged over epochs. Roughness: the mean relative jump of the validation MSE from one epoch "
            "to the next.",
            "",
            "| Scheme | Seed spread | Roughness |",
            "|---|---:|---:|",
        ]
        for scheme, s in stability.items():
            spread_text = "—" if s["seed_spread"] is None else f"{s['seed_spread']:.3f}"
            rough = "—" if s["roughness"] is None else f"{s['roughness']:.3f}"
            lines.append(f"| {scheme.upper()} | {spread_text} | {rough} |")
        lines += ["", stability_sentence(stability)]
    lines += [
        "",
        "## Per run",
        "",
        "| Run | Epochs | Train loss | Val MSE | Test MSE | Test PSNR | Test SSIM | Precision | Train time |",
        "|---|---:|---:|---:|---:|---:|---:|---|---:|",
    ]
    for r in runs:
        s = r["scores"]
        lines.append(
            f"| {Path(r['run']).name} | {r['epochs']} | {s['train_loss']:.4f} | {s['val_mse']:.4f} | "
            f"{s['test_mse']:.4f} | {s['test_psnr']:.2f} | {s['test_ssim']:.3f} | "
            f"{r.get('precision', 'fp32')} | {r['train_seconds'] / 60:.1f} min |"
        )
    lines += ["", "## Figures", ""]
    figs = results.get("figures") or {}
    if figs.get("single_frame") is not None:
        lines += [
            f"Fig. 8 analogue: test frame {figs['single_frame']} of {figs['town']}, derained by one "
            f"seed's model of each scheme ({figure_seeds_text(figs)}; PSNR against the clear frame "
            "under each).",
            "",
            f"![one test frame per scheme]({FIG_SINGLE})",
            "",
            f"Fig. 9 analogue: test frames {', '.join(str(f) for f in figs['consecutive_frames'])} "
            f"of {figs['town']}.",
            "",
            f"![three consecutive test frames per scheme]({FIG_CONSECUTIVE})",
            "",
        ]
    else:
        lines += [
            "Figures 8-9 need the runs' checkpoints, which are not committed; none was on disk for this "
            "invocation, so they were not redrawn.",
            "",
        ]
    lines += [
        "Loss per epoch: validation MSE (solid; the band is ± one standard deviation over the seeds) and "
        "training loss (dashed). A narrow band and a smooth curve mean a scheme trains stably.",
        "",
        f"![validation loss per epoch]({FIG_CURVES})",
        "",
    ]
    return "\n".join(lines)


def stability_sentence(stability: dict[str, dict[str, float | None]]) -> str:
    """Whether STSB's validation curves spread or jump most, in words."""
    spreads = {s: v["seed_spread"] for s, v in stability.items() if v["seed_spread"] is not None}
    if "stsb" not in spreads or len(spreads) < 2:
        return "The seed spread needs at least two seeds of STSB and of another scheme."
    widest = max(spreads, key=lambda s: spreads[s])
    rough = {s: v["roughness"] for s, v in stability.items() if v["roughness"] is not None}
    roughest = max(rough, key=lambda s: rough[s]) if rough else None
    text = f"The seed spread is widest for {widest.upper()} ({spreads[widest]:.3f})"
    if widest == "stsb":
        text += ", as the paper observed"
    else:
        text += f"; STSB's is {spreads['stsb']:.3f}, so our runs do not show the paper's STSB instability"
    if roughest is not None:
        text += f"; the curve jumps most from epoch to epoch for {roughest.upper()} ({rough[roughest]:.3f})"
    return text + "."
