"""`derain experiment report`: ``reports/README.md`` from the experiments' results files.

The README puts the paper's Table 1 and Table 2 beside ours, shows the figures, the inference speed
table, and a "where and why we differ" section. That section is generated from the numbers: each
sentence is either a measured fact or text that is true whatever the outcome, and each comparison's
wording is chosen by the numbers it compares.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from derain.experiments import batching, paper, speed, steering

README = "README.md"
#: the steering test on rain that derain's generator did not render: the test town's clear frames made
#: rainy by `derain data rainify` with the town's own angles (docs/data.md, "Your car's log")
RAINIFIED_DIR = "rainified"
RAINIFIED_COMMAND = (
    "derain data rainify --in data/town05/clear --town town05 --drive-log data/town05/frames.csv --hfov 90 "
    "--camera-height 1.45 --pitch -6 --fps 10 --split test --seed 5 --out data/rainified-town05; derain "
    "experiment steering --data data/rainified-town05 --skip-prenet --speed-seconds 0 --out reports/rainified"
)


def _load(path: Path) -> dict[str, Any] | None:
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"cannot read {path}: {exc} (rerun the experiment that writes it)") from exc


# ------------------------------------------------------------------------------------- the differences


def _spread(stat: dict[str, Any]) -> float:
    return stat["std"] if stat["std"] is not None else 0.0


def batching_differences(b: dict[str, Any]) -> list[str]:
    """Facts about where our Table 1 differs from the paper's, each chosen by the numbers."""
    facts = []
    budget, summary = b["budget"], b["summary"]
    frame_epochs = budget["epochs"] * b["frames"]["train"]
    paper_frame_epochs = paper.SETUP["epochs"] * paper.SETUP["train_pairs"]
    share = frame_epochs / paper_frame_epochs
    facts.append(
        f"Budget: each of our runs trained {budget['epochs']} epochs on {b['frames']['train']:,} pairs "
        f"at width {budget['width']} ({frame_epochs:,} frame updates, {share:.1%} of the paper's "
        f"{paper_frame_epochs:,}: {paper.SETUP['epochs']} epochs on {paper.SETUP['train_pairs']:,} pairs "
        f"at width {paper.SETUP['width']}) "
        f"on {', '.join(b.get('machines') or [b['machine']])}; the paper used {paper.SETUP['hardware']}."
        + (
            " Networks trained this much less have not converged as far, so our absolute losses are not the "
            "paper's converged values."
            if share < 0.5
            else ""
        )
    )
    facts.append(
        f"Data: our frames come from `{b['data']}` (preset {b['data_preset']}), "
        + (
            "rendered by derain's own scene generator (derain.sim), not CARLA: its rain, light and towns "
            "differ from the paper's modified CARLA, so absolute MSE values are not comparable across the "
            "two datasets; rankings and ratios are."
            if b.get("data_generator", "derain.sim") == "derain.sim"
            else f"made by {b['data_generator']}."
        )
    )
    ours = b["ranking_test_mse"]
    theirs = paper.TABLE1_RANKING
    if ours == theirs:
        facts.append(
            f"Ranking by test MSE: ours matches the paper's ({' < '.join(s.upper() for s in ours)})."
        )
    elif len(ours) > 1:
        facts.append(
            f"Ranking by test MSE differs: ours {' < '.join(s.upper() for s in ours)}, the paper's "
            f"{' < '.join(s.upper() for s in theirs)}."
        )
    if len(ours) > 1:
        first, second = ours[0], ours[1]
        a, c = summary[first]["test_mse"], summary[second]["test_mse"]
        gap = c["mean"] - a["mean"]
        if min(a["n"], c["n"]) < 2:
            facts.append(
                f"{first.upper()} and {second.upper()} have {a['n']} and {c['n']} complete seed(s): with one "
                "seed there is no seed-to-seed spread to judge the gap between them by."
            )
        elif gap < _spread(a) + _spread(c):
            facts.append(
                f"The best two schemes ({first.upper()}, {second.upper()}) differ in mean test MSE by "
                f"{gap:.5f}, "
                f"less than the sum of their seed standard deviations ({_spread(a):.5f} + {_spread(c):.5f}): "
                f"with {a['n']} seeds our runs do not separate them."
            )
        else:
            facts.append(
                f"{first.upper()} beats {second.upper()} in mean test MSE by {gap:.5f}, more than the sum "
                f"of their seed standard deviations ({_spread(a):.5f} + {_spread(c):.5f})."
            )
    if "strb" in summary:
        ratio = summary["strb"]["test_mse"]["mean"] / paper.TABLE1_MSE["strb"]["test"]
        facts.append(
            f"Our STRB test MSE is {summary['strb']['test_mse']['mean']:.4f}, {ratio:.2f}× the paper's "
            f"{paper.TABLE1_MSE['strb']['test']:.4f}."
        )
    harder = [s for s in summary if summary[s]["val_mse"]["mean"] > summary[s]["test_mse"]["mean"]]
    facts.append(
        "In the paper every scheme's validation loss is higher than its test loss (its validation town "
        f"was the harder one; STSB's {paper.TABLE1_MSE['stsb']['val']:.4f} vs "
        f"{paper.TABLE1_MSE['stsb']['test']:.4f}). "
        + (
            f"Ours: validation above test for {', '.join(s.upper() for s in harder)}"
            + (
                ""
                if len(harder) == len(summary)
                else f", not for the other{'s' if len(summary) - len(harder) > 1 else ''}"
            )
            + "."
            if harder
            else "Ours: validation MSE is below test MSE for every scheme: our validation town is the "
            "easier one."
        )
    )
    if all(summary[s]["val_mse"]["n"] > 1 for s in summary):
        spreads = ", ".join(f"{s.upper()} {_spread(summary[s]['val_mse']):.5f}" for s in summary)
        widest = max(summary, key=lambda s: _spread(summary[s]["val_mse"]))
        facts.append(
            f"Seed-to-seed standard deviation of the final validation MSE (training stability): {spreads}; "
            f"widest for {widest.upper()}"
            + (
                ", as the paper's unstable STSB would suggest."
                if widest == "stsb"
                else " (the paper singles out STSB as the unstable scheme)."
            )
        )
    return facts


def steering_differences(s: dict[str, Any]) -> list[str]:
    facts = list(steering.steering_findings(s))
    mae = s["summary"]["mae_deg"]
    pilot = s["models"]["pilotnet"]["provenance"]
    epochs = pilot.get("epochs")
    data = pilot.get("data") if isinstance(pilot.get("data"), dict) else {}
    how = []
    if epochs is not None:
        how.append(f"for {epochs} epochs")
    if data.get("preset"):
        how.append(f"on preset {data['preset']} data")
    trained = f"; it was trained {' '.join(how)}" if how else ""
    if mae["clear"] > paper.TABLE2_MAE_DEG["clear"]:
        facts.append(
            f"Our PilotNet's error on clear frames ({mae['clear']:.3f}°) is above the paper's "
            f"({paper.TABLE2_MAE_DEG['clear']:.3f}°){trained}. Every other condition's error includes "
            "this inherent error."
        )
    else:
        facts.append(
            f"Our PilotNet's error on clear frames ({mae['clear']:.3f}°) is at or below the paper's "
            f"({paper.TABLE2_MAE_DEG['clear']:.3f}°)."
        )
    quality = s["summary"]["image_scores"]
    prenet = quality.get("prenet_heavy")
    facts.append(
        f"On these frames our derained heavy rain is {quality['derained_heavy']['psnr']:.2f} dB PSNR / "
        f"{quality['derained_heavy']['ssim']:.3f} SSIM from the clear frame (rainy input: "
        f"{quality['heavy_rain']['psnr']:.2f} dB / {quality['heavy_rain']['ssim']:.3f}"
        + (f"; PReNet: {prenet['psnr']:.2f} dB / {prenet['ssim']:.3f})." if prenet else "; PReNet not run).")
    )
    if s.get("every", 1) > 1:
        facts.append(f"Only one in every {s['every']} lane-following test frames was evaluated (`--every`).")
    if s.get("max_frames"):
        facts.append(
            f"Only the first {s['max_frames']} lane-following test frames were evaluated (`--max-frames`)."
        )
    facts.append(
        f"Our test run has {s['summary']['frames']} lane-following frames; the paper's test set had "
        f"{paper.SETUP['test_pairs']:,} frames of Town05 before its filter (it does not say how many "
        "remained)."
    )
    return facts


def speed_differences(table: dict[str, Any]) -> list[str]:
    rows = {(r["engine"], r["measures"]): r for r in table["rows"] if "error" in r or "median_ms" in r}
    network = {e: r for (e, m), r in rows.items() if m == "network" and "median_ms" in r}
    if len(network) < 2:
        return []
    fastest = min(network, key=lambda e: network[e]["median_ms"])
    parts = [f"{e} {network[e]['median_ms']:.1f} ms" for e in network]
    return [
        f"Inference (network only, one thread, {table['cpu']}): {', '.join(parts)}; fastest: {fastest}. The "
        "paper reports no inference time."
    ]


# ------------------------------------------------------------------------------------------ the README


def _table1(b: dict[str, Any]) -> list[str]:
    lines = [
        "| Scheme | Train loss (ours) | (paper) | Validation MSE (ours) | (paper) | Test MSE (ours) "
        "| (paper) | Test PSNR (ours) | Test SSIM (ours) |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    from derain.experiments.batching_report import _fmt as f

    for scheme, st in b["summary"].items():
        p = paper.TABLE1_MSE[scheme]
        lines.append(
            f"| {scheme.upper()} | {f(st['train_loss'], 'loss')} | {p['train']:.4f} | "
            f"{f(st['val_mse'], 'mse')} | {p['val']:.4f} | {f(st['test_mse'], 'mse')} | {p['test']:.4f} | "
            f"{f(st['test_psnr'], 'psnr')} | {f(st['test_ssim'], 'ssim')} |"
        )
    return lines


def _table2(s: dict[str, Any]) -> list[str]:
    summary = s["summary"]
    lines = [
        "| Condition | MAE ours (deg) | MAE paper (deg) | R² vs clear, ours | R² vs clear, paper |",
        "|---|---:|---:|---:|---:|",
    ]
    for c, label in steering.CONDITIONS.items():
        if c not in summary["mae_deg"]:  # a steering.json written before this condition existed
            continue
        p = paper.TABLE2_MAE_DEG.get(c)
        fit = summary["regression"].get(c)
        r2 = "—" if c == "clear" or fit is None else steering._r2_text(fit["r2"])
        pr2 = paper.REGRESSION_R2.get(c)
        lines.append(
            f"| {label} | {summary['mae_deg'][c]:.3f} | {f'{p:.3f}' if p is not None else '—'} | {r2} | "
            f"{f'{pr2:.3f}' if pr2 is not None else '—'} |"
        )
    return lines


def _real_section(r: dict | None) -> list[str]:
    """The real-frame table (``real.json`` from ``derain experiment real``), if it was run."""
    from derain.experiments import real
    from derain.metrics import IDENTICAL_DEFINED, SCORES_DEFINED, psnr_text

    lines = ["## Real camera frames (held-out real clip, rain added; `derain experiment real`)", ""]
    if r is None:
        return lines + ["Not run yet: `derain experiment real --data data/real-test --out reports/`.", ""]
    names = list(r["models"])
    lines += [
        f"{r['frames']} frames of {', '.join(r['towns'])}; PSNR (dB) / SSIM against the clean frame "
        f"({SCORES_DEFINED}; {IDENTICAL_DEFINED}). Details: [real.md](real.md).",
        "",
        "| Rain | Input | " + " | ".join(names) + " |",
        "|---|---:|" + "---:|" * len(names),
    ]
    for rain, row in r["scores"].items():
        cells = [f"{psnr_text(row[k]['psnr'])} / {row[k]['ssim']:.3f}" for k in ("input", *names)]
        lines.append(f"| {real.RAIN_LABELS.get(rain, rain)} | " + " | ".join(cells) + " |")
    return [*lines, ""]


def _rainified_section(rs: dict | None) -> list[str]:
    """Table 2 on rainify's rain (``rainified/steering.json``), if it was run."""
    from derain.metrics import psnr_text

    lines = ["## Table 2 on rain the generator did not render (`derain data rainify`)", ""]
    if rs is None:
        return lines + [f"Not run yet: `{RAINIFIED_COMMAND}`.", ""]
    summary = rs["summary"]
    scores = summary["image_scores"]
    lines += [
        f"The test town's clear frames, made rainy by `derain data rainify` (the generator's drops composited "
        f"over the finished frame, a road-plane depth prior for their occlusion and the veil, instead of "
        f"rendered in the scene), with the town's recorded angles as the drive log: "
        f"{summary['frames']} frames of {', '.join(rs['towns'])}, `--backend {rs['backend']}` (`{RAINIFIED_COMMAND}`). "
        f"Details: [{RAINIFIED_DIR}/{steering.REPORT_FILE}]({RAINIFIED_DIR}/{steering.REPORT_FILE}).",
        "",
        "| Condition | MAE ours (deg) | R² vs clear | PSNR (dB) / SSIM against the clear frame |",
        "|---|---:|---:|---:|",
    ]
    for c, label in steering.CONDITIONS.items():
        if c not in summary["mae_deg"]:
            continue
        fit = summary["regression"].get(c)
        r2 = "—" if fit is None else steering._r2_text(fit["r2"])
        image = scores.get(c)
        score = "—" if image is None else f"{psnr_text(image['psnr'])} / {image['ssim']:.3f}"
        lines.append(f"| {label} | {summary['mae_deg'][c]:.3f} | {r2} | {score} |")
    return [*lines, ""]


def readme_markdown(
    b: dict | None,
    s: dict | None,
    table: dict | None,
    r: dict | None = None,
    ceiling: dict | None = None,
    rainified: dict | None = None,
) -> str:
    lines = [
        "# Reproduction report",
        "",
        "Seferian & Yang, *Enhancing autonomous vehicle safety in rain*, reproduced on derain's data and "
        "engine. "
        "Generated by `derain experiment report` from `batching.json`, `steering.json` and `speed.json`, "
        "which `derain experiment batching` and `derain experiment steering` write, `steering_ceiling.json` "
        "from `derain experiment steering-ceiling`, `real.json` from `derain experiment real` and "
        f"`{RAINIFIED_DIR}/steering.json` from `derain experiment steering` on rainify's rain; nothing "
        "here is typed by hand. Details: [batching.md](batching.md), [steering.md](steering.md).",
        "",
        "## Table 1: batching schemes (deraining MSE)",
        "",
    ]
    if b is None:
        lines += ["Not run yet: `derain experiment batching --data data/ --out reports/`.", ""]
    else:
        # seeds per scheme as they are (a partial Table 1 has fewer for some schemes)
        counts = sorted({int(stat["test_mse"]["n"]) for stat in b["summary"].values()}) or [0]
        n = str(counts[0]) if len(counts) == 1 else f"{counts[0]}–{counts[-1]}"
        missing = b.get("missing") or []
        lines += [
            f"Ours: mean ± sample standard deviation over {n} seed{'s' if n != '1' else ''} per scheme"
            + (f" (missing runs: {', '.join(missing)}; see batching.md)" if missing else "")
            + "; "
            f"{b['budget']['epochs']} epochs, width {b['budget']['width']}, {b['frames']['train']:,} "
            f"train pairs (preset {b['data_preset']}). Paper: {paper.SETUP['epochs']} epochs, "
            f"width {paper.SETUP['width']}, "
            f"{paper.SETUP['train_pairs']:,} pairs.",
            "",
            *_table1(b),
            "",
            *(
                [
                    f"![one test frame per scheme]({b['figures']['single']})",
                    "",
                    f"![three consecutive test frames per scheme]({b['figures']['consecutive']})",
                    "",
                ]
                if b["figures"].get("single_frame") is not None
                else ["Figures 8-9 were not drawn (no run's checkpoint was on disk; see batching.md).", ""]
            ),
            f"![validation loss per epoch]({b['figures']['curves']})",
            "",
        ]
    lines += ["## Table 2: steering error (PilotNet, lane-following test frames)", ""]
    if s is None:
        lines += [
            "Not run yet: `derain experiment steering --data data/ --derain models/derain.onnx "
            "--prenet models/prenet.onnx --pilotnet models/pilotnet.onnx --out reports/`.",
            "",
        ]
    else:
        lines += [
            f"{s['summary']['frames']} frames of {', '.join(s['towns'])}, `--backend {s['backend']}`.",
            "",
            *_table2(s),
            "",
            f"![rainy, clear, PReNet and ours]({steering.FIG_SCENES})",
            "",
            f"![error along the run, heavy rain]({steering.FIG_ERROR_HEAVY})",
            "",
            f"![error along the run, light rain]({steering.FIG_ERROR_LIGHT})",
            "",
            f"![regression, heavy rain]({steering.FIG_REGRESSION_HEAVY})",
            "",
            f"![regression, light rain]({steering.FIG_REGRESSION_LIGHT})",
            "",
        ]
    if ceiling is not None:
        from derain.experiments.steering_ceiling import ceiling_markdown

        lines += [
            "How low PilotNet's error can go on these frames: the recorded angle regressed on the "
            "generator's own state behind each frame (`derain experiment steering-ceiling`, no image "
            "involved), beside a constant.",
            "",
            *ceiling_markdown(ceiling),
            "",
        ]
    lines += _rainified_section(rainified)
    lines += _real_section(r)
    lines += ["## Inference speed (deraining model, this machine)", ""]
    if table is None:
        lines += ["Not measured yet: `derain experiment steering` writes `speed.json`.", ""]
    else:
        lines += [speed.speed_markdown(table)]
    lines += [
        "## Where and why we differ from the paper",
        "",
        "Each point below is computed from the results files; where a sentence explains a difference, it is "
        "chosen by the numbers it explains.",
        "",
    ]
    facts: list[str] = []
    if b is not None:
        facts += batching_differences(b)
    if s is not None:
        facts += steering_differences(s)
    if table is not None:
        facts += speed_differences(table)
    if not facts:
        facts = ["No experiment has been run yet."]
    lines += [f"- {fact}" for fact in facts]
    lines.append("")
    return "\n".join(lines)


def write_readme(out: Path) -> Path:
    """Assemble ``<out>/README.md`` from whichever results files exist there."""
    from derain.experiments.figures import write_text
    from derain.files import check_out_folder

    out = Path(out)
    check_out_folder(out, noun="report folder")
    if not out.is_dir():
        raise FileNotFoundError(
            f"report folder {out} does not exist (run `derain experiment batching` first)"
        )
    b = _load(out / batching.RESULTS_FILE)
    s = _load(out / steering.RESULTS_FILE)
    table = _load(out / steering.SPEED_FILE)
    from derain.experiments.real import RESULTS_FILE as REAL_FILE
    from derain.experiments.steering_ceiling import RESULTS_FILE as CEILING_FILE

    r = _load(out / REAL_FILE)
    ceiling = _load(out / CEILING_FILE)
    if b is None and s is None and table is None:
        raise FileNotFoundError(
            f"{out} holds no results ({batching.RESULTS_FILE}, {steering.RESULTS_FILE}, "
            f"{steering.SPEED_FILE}); "
            "run `derain experiment batching` and `derain experiment steering` first"
        )
    rainified = _load(out / RAINIFIED_DIR / steering.RESULTS_FILE)
    return write_text(out / README, readme_markdown(b, s, table, r, ceiling, rainified))
