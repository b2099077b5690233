"""The experiments that regenerate the paper's tables: the frame filter, the table writers on fixed
numbers, and smoke runs of `derain experiment batching|steering|report` on the tiny recording."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from derain import checkpoint as run_files
from derain.cli import main
from derain.data.datasets import recording_identity
from derain.data.layout import SEGMENTS, FrameRecord
from derain.experiments import batching, paper, report, steering

torch.set_num_threads(1)  # two threads on the shared 2 cores spin far slower under load


def record(frame: int, segment: str, angle: float = 0.0) -> FrameRecord:
    return FrameRecord(frame, frame * 0.1, 0.0, 0.0, 0.0, angle / 14, angle, 0.0, segment)


# ------------------------------------------------------------------------------------------ the filter


def test_lane_following_drops_intersections_and_sharp_turns_only():
    records = [record(i, SEGMENTS[i % len(SEGMENTS)]) for i in range(12)]
    kept = steering.lane_following(records)
    assert [r.frame for r in kept] == [0, 1, 4, 5, 8, 9]
    assert {r.segment for r in kept} == {"straight", "gradual_turn"}
    assert steering.lane_following([]) == []
    assert steering.lane_following(records, excluded=()) == records


def test_scene_positions_spread_over_the_run():
    assert steering.scene_positions(60) == [10, 30, 50]
    assert steering.scene_positions(2) == [0, 1]
    assert steering.scene_positions(0) == []


# ------------------------------------------------------------------------------ batching numbers, fixed


def fake_run(scheme: str, seed: int, test_mse: float, val: list[float]) -> dict:
    values = dict(zip(batching.METRICS, (test_mse, 20.0, 0.5), strict=True))
    scores = {f"{s}_{m}": v for s in batching.SPLITS for m, v in values.items()}
    scores["test_mse"] = test_mse
    scores["val_mse"] = val[-1]
    scores["train_loss"] = test_mse / 2
    return {
        "run": f"runs/{scheme}-s{seed}",
        "scheme": scheme,
        "seed": seed,
        "epochs": len(val),
        "scores": scores,
        "curves": {"epoch": list(range(1, len(val) + 1)), "train_loss": val, "val_loss": val},
        "train_seconds": 60.0,
        "parameters": 1000,
        "flops_per_frame": 2e9,
    }


def fake_batching_results(test_mse: dict[str, list[float]]) -> dict:
    runs = [
        fake_run(scheme, seed, mse, [0.05, 0.02, mse + 0.001])
        for scheme, values in test_mse.items()
        for seed, mse in enumerate(values)
    ]
    summary = batching.aggregate(runs)
    seeds = list(range(len(next(iter(test_mse.values())))))
    return {
        "data": "data",
        "data_preset": "cpu",
        "towns": {"train": ["town01", "town03"], "val": ["town02"], "test": ["town05"]},
        "frames": {"train": 800, "val": 200, "test": 250},
        "budget": {
            "epochs": 3,
            "width": 16,
            "seeds": seeds,
            "schemes": list(test_mse),
            "batch_size": 10,
            "rain": "heavy_rain",
        },
        "train_eval_frames_per_town": 40,
        "parameters": 1000,
        "flops_per_frame": 2e9,
        "runs": runs,
        "missing": [],
        "summary": summary,
        "comparisons": batching.comparisons(runs),
        "stability": batching.stability(runs),
        "ranking_test_mse": batching.ranking(summary),
        "train_seconds": 540.0,
        "wall_seconds": 600.0,
        "machine": "test CPU (2 logical CPUs)",
        "figures": {
            "town": "town05",
            "single_frame": 3,
            "consecutive_frames": [2, 3, 4],
            "single": batching.FIG_SINGLE,
            "consecutive": batching.FIG_CONSECUTIVE,
            "curves": batching.FIG_CURVES,
        },
    }


def test_mean_std_ranking_and_paired_wins_on_fixed_numbers():
    stat = batching.mean_std([0.010, 0.012, 0.014])
    assert stat["mean"] == pytest.approx(0.012) and stat["std"] == pytest.approx(0.002) and stat["n"] == 3
    assert batching.mean_std([0.5])["std"] is None
    results = fake_batching_results({"stsb": [0.03, 0.031], "strb": [0.010, 0.013], "rtrb": [0.012, 0.011]})
    assert results["ranking_test_mse"] == ["strb", "rtrb", "stsb"]
    assert batching.paired_wins(results["runs"], "strb", "rtrb") == (1, 2)
    assert batching.paired_wins(results["runs"], "rtrb", "stsb") == (2, 2)


def test_batching_markdown_puts_the_paper_beside_mean_and_std():
    results = fake_batching_results({"stsb": [0.03, 0.032], "strb": [0.010, 0.012], "rtrb": [0.012, 0.014]})
    text = batching.batching_markdown(results)
    assert "| STRB | 0.0055 ± 0.0007 | 0.0012 | 0.0120 ± 0.0014 | 0.0130 | 0.0110 ± 0.0014 | 0.0106 |" in text
    assert "| STSB |" in text and "0.0821" in text  # the paper's STSB validation loss
    assert "ours: STRB < RTRB < STSB (best first); the paper's: STRB < RTRB < STSB" in text
    assert (
        "STRB has the lower test MSE than RTRB by 0.00200 on average (2 of 2 seeds; paired t-test p = 0 "
        in text
    )
    assert "supported at the 5% level" in text  # every seed's difference is the same: no spread
    assert "| STRB − RTRB | test_mse | 2 | -0.0020 |" in text
    assert "## Does STSB train unstably?" in text and "Incomplete" not in text
    assert "3 epochs, batch 10, derain_net width 16" in text and "800 train pairs" in text
    for figure in (batching.FIG_SINGLE, batching.FIG_CONSECUTIVE, batching.FIG_CURVES):
        assert f"({figure})" in text


def test_batching_markdown_names_missing_runs_and_unsupported_orderings():
    results = fake_batching_results(
        {"stsb": [0.03, 0.01, 0.02], "strb": [0.01, 0.03, 0.019], "rtrb": [0.02] * 3}
    )
    results["missing"] = ["stsb-s3", "strb-s3"]
    text = batching.batching_markdown(results)
    assert "**Incomplete: 2 runs of this budget are missing: stsb-s3, strb-s3.**" in text
    assert "not supported, the seeds do not separate STRB and STSB" in text
    assert "Figures 8-9 need the runs' checkpoints" not in text
    assert "over 3 seeds" in text
    results = fake_batching_results({"stsb": [0.03, 0.01, 0.02], "strb": [0.01, 0.03], "rtrb": [0.02]})
    # seeds per scheme differ while the table fills: the header names each scheme's count
    text = batching.batching_markdown(results)
    assert "over the complete seeds of each scheme (RTRB 1, STRB 2, STSB 3)" in text
    results["figures"] = {"curves": batching.FIG_CURVES}
    assert "Figures 8-9 need the runs' checkpoints" in batching.batching_markdown(results)


def test_paired_statistics_on_cases_with_known_answers():
    from derain.experiments import stats

    low, high = stats.interval95([1.0, 2.0, 3.0])
    assert (low + high) / 2 == pytest.approx(2.0) and high - 2.0 == pytest.approx(
        4.302653 / math.sqrt(3), rel=1e-6
    )
    assert stats.interval95([1.0]) is None
    # differences 1, 2, 3: t = 2 / (1 / sqrt 3) = 3.4641 on 2 degrees of freedom, two-sided p = 0.07418
    c = stats.paired_comparison({0: 3.0, 1: 4.0, 2: 5.0, 9: 1.0}, {0: 2.0, 1: 2.0, 2: 2.0})
    assert c["seeds"] == [0, 1, 2] and c["n"] == 3 and c["mean_diff"] == pytest.approx(2.0)
    assert c["t"] == pytest.approx(3.464102, rel=1e-6) and c["p"] == pytest.approx(0.074180, rel=1e-4)
    assert c["lower_in"] == 0 and not stats.supported(c)
    assert stats.supported(stats.paired_comparison({0: 1.0, 1: 2.0}, {0: 1.5, 1: 2.5}))  # always 0.5 lower
    assert stats.paired_comparison({0: 1.0}, {0: 2.0})["p"] is None
    spread = stats.curve_spread([[1.0, 1.0, 2.0], [3.0, 3.0, 2.0]])
    assert spread["seed_spread"] == pytest.approx((2 * math.sqrt(2) / 2 + 0.0) / 3)
    assert spread["roughness"] == pytest.approx((0 + 1.0 + 0 + 1 / 3) / 4)
    assert stats.curve_spread([[1.0, 2.0]])["seed_spread"] is None


def test_batching_differences_follow_the_numbers():
    agree = fake_batching_results({"stsb": [0.03, 0.031], "strb": [0.010, 0.0101], "rtrb": [0.020, 0.0201]})
    text = " ".join(report.batching_differences(agree))
    assert "ours matches the paper's (STRB < RTRB < STSB)" in text
    assert "STRB beats RTRB in mean test MSE" in text
    close = fake_batching_results({"stsb": [0.011, 0.030], "strb": [0.020, 0.010], "rtrb": [0.014, 0.015]})
    text = " ".join(report.batching_differences(close))
    assert "Ranking by test MSE differs: ours RTRB < STRB < STSB" in text
    assert "our runs do not separate them" in text
    assert "widest for STSB" in text


def test_plan_run_trains_resumes_skips_and_refuses(tmp_path):
    budget = batching.Budget(epochs=2, width=4, seeds=[0])
    wanted = batching.wanted_settings(tmp_path / "data", "strb", 0, budget)
    run = tmp_path / "strb-s0"
    assert batching.plan_run(run, wanted, 2) == "train"
    run.mkdir()
    (run / run_files.CHECKPOINT).write_bytes(b"x")
    run_files.write_json(run / run_files.CONFIG, {**wanted, "data": str(tmp_path / "data"), "epochs": 2})
    run_files.append_metrics(run, {"epoch": 1, "train_loss": 0.1})
    assert batching.plan_run(run, wanted, 2) == "resume"  # one epoch short
    run_files.append_metrics(run, {"epoch": 2, "train_loss": 0.1})
    assert batching.plan_run(run, wanted, 2) == "resume"  # all epochs, but no final test scores yet
    run_files.write_json(run / run_files.SUMMARY, {"complete": True, "epochs": 2})
    assert batching.plan_run(run, wanted, 2) == "done"
    assert batching.plan_run(run, wanted, 3) == "resume"  # extend a finished run
    with pytest.raises(ValueError, match="trained for 2 epochs, more than --epochs 1"):
        batching.plan_run(run, wanted, 1)
    with pytest.raises(ValueError, match=r"other settings: arch \{'width': 4\} \(wanted \{'width': 8\}\)"):
        batching.plan_run(run, {**wanted, "arch": {"width": 8}}, 2)


def test_budget_refuses_nonsense():
    with pytest.raises(ValueError, match="--epochs"):
        batching.Budget(epochs=0).validate()
    with pytest.raises(ValueError, match="repeats a seed"):
        batching.Budget(seeds=[1, 1]).validate()
    with pytest.raises(ValueError, match="--schemes"):
        batching.Budget(schemes=["sgd"]).validate()


# ------------------------------------------------------------------------------ steering numbers, fixed


def fixed_frames() -> list[steering.FrameResult]:
    """Recorded angles 0..4; clear predictions off by +0.5; heavy rain always 0; derained heavy off by -1."""
    frames = []
    for i in range(5):
        truth = float(i)
        preds = {
            "clear": truth + 0.5,
            "light_rain": truth * 0.5,
            "heavy_rain": 0.0,
            "derained_heavy": truth - 1.0,
            "derained_light": truth,
            "prenet_heavy": 2.0 * truth,
            "derained_clear": truth + 0.5,
        }
        scores = {name: {"psnr": 20.0 + i, "ssim": 0.5} for name in steering.IMAGES}
        frames.append(steering.FrameResult("town05", i, "straight", truth, preds, scores))
    return frames


def fixed_steering_results() -> dict:
    frames = fixed_frames()
    results = {
        "data": "data",
        "data_preset": "cpu",
        "towns": ["town05"],
        "frames_total": 8,
        "excluded_by_segment": {"intersection": 2, "sharp_turn": 1},
        "max_frames": None,
        "backend": "rust",
        "jobs": 2,
        "seconds": 12.0,
        "models": {
            k: {"path": f"models/{k}.onnx", "backend": "rust", "provenance": {"model": k, "epochs": 5}}
            for k in ("derain", "prenet", "pilotnet")
        },
        "summary": steering.steering_summary(frames),
        "scenes": [{"town": "town05", "frame": 2, "segment": "straight"}],
    }
    return results


def test_steering_summary_matches_hand_computed_values():
    s = steering.steering_summary(fixed_frames())
    assert s["frames"] == 5
    assert s["mae_deg"]["clear"] == pytest.approx(0.5)
    assert s["mae_deg"]["heavy_rain"] == pytest.approx(2.0)  # mean of 0..4
    assert s["mae_deg"]["derained_heavy"] == pytest.approx(1.0)
    assert s["mae_deg"]["light_rain"] == pytest.approx(1.0)  # mean of i/2
    assert s["max_abs_error_deg"]["prenet_heavy"] == pytest.approx(4.0)
    # clear is off by +0.5 on every frame: all offset, no spread; heavy rain's errors are -0..-4
    assert (s["mean_error_deg"]["clear"], s["error_sd_deg"]["clear"]) == pytest.approx((0.5, 0.0))
    assert (s["mean_error_deg"]["heavy_rain"], s["error_sd_deg"]["heavy_rain"]) == pytest.approx(
        (-2.0, 2**0.5)
    )
    # clear = derained_heavy + 1.5 exactly: slope 1, intercept 1.5, R² 1
    fit = s["regression"]["derained_heavy"]
    assert (fit["slope"], fit["intercept"], fit["r2"]) == pytest.approx((1.0, 1.5, 1.0))
    assert s["regression"]["light_rain"]["slope"] == pytest.approx(2.0)
    assert s["regression"]["heavy_rain"]["slope"] is None  # constant predictions have no line
    assert s["image_scores"]["derained_heavy"]["psnr"] == pytest.approx(22.0)


def test_steering_markdown_and_findings_on_fixed_numbers():
    results = fixed_steering_results()
    text = steering.steering_markdown(results)
    assert "| Clear | 0.500 | 0.356 | 0.50 | +0.50 | 0.00 |" in text
    assert "| Heavy rain | 2.000 | 1.204 | 4.00 | -2.00 | 1.41 |" in text
    assert "| Heavy rain | 2.000 | 1.204 |" in text
    assert "| Derained light rain (ours) | 0.000 | — |" in text
    assert "| Derained heavy rain (ours) | 1.000 | 1.500 | 1.000 | 0.956 |" in text
    assert (
        "5 lane-following frames evaluated (of 8; left out as the paper did: 2 intersection, 1 sharp_turn)"
        in text
    )
    findings = " ".join(steering.steering_findings(results))
    assert (
        "Deraining heavy rain lowered PilotNet's MAE by 50% (2.000° → 1.000°); in the paper it lowered it by 58%"
        in findings
    )
    assert "PReNet's derained heavy rain left it unchanged (2.000°)" in findings
    assert "Heavy-rain MAE is 2.00× the light-rain MAE" in findings
    assert "On clear frames PilotNet's error has a mean of +0.500° (a constant offset)" in findings


def test_order_text_marks_ties():
    assert steering.order_text({"a": 1.0, "b": 1.0001, "c": 0.5}, str.upper) == "C < A = B"
    assert steering.order_text({"a": 2.0, "b": 1.0}, str.upper) == "B < A"


def test_readme_says_what_has_not_run_and_assembles_what_has(tmp_path):
    text = report.readme_markdown(None, None, None)
    assert "Not run yet: `derain experiment batching" in text and "No experiment has been run yet." in text
    b = fake_batching_results({"stsb": [0.03, 0.032], "strb": [0.010, 0.012], "rtrb": [0.012, 0.014]})
    text = report.readme_markdown(b, fixed_steering_results(), None)
    assert "| STRB | 0.0055 ± 0.0007 | 0.0012 |" in text
    assert "| Heavy rain | 2.000 | 1.204 | n/a | — |" in text
    assert (
        "## Where and why we differ from the paper" in text and "Budget: each of our runs trained 3" in text
    )
    with pytest.raises(FileNotFoundError, match="holds no results"):
        report.write_readme(tmp_path)


def test_readme_shows_the_steering_ceiling_under_table_2_when_it_has_one():
    ceiling = {
        "test_frames": 84,
        "train_frames": 2000,
        "label_sd_deg": 3.77,
        "every": 3,
        "mae_deg": {"constant (training median)": 4.17, "curvature": 1.26, "geometry": 1.99, "speed": 1.91},
    }
    without = report.readme_markdown(None, fixed_steering_results(), None)
    text = report.readme_markdown(None, fixed_steering_results(), None, None, ceiling)
    assert "How low PilotNet's error can go" not in without
    assert "| curvature: the road's curvature 0-30 m ahead | 1.26 |" in text
    assert text.index("## Table 2") < text.index("| constant (training median) | 4.17 |")


def test_readme_shows_table_2_on_rainifys_rain_from_its_own_steering_file(tmp_path):
    s = fixed_steering_results()
    without = report.readme_markdown(None, s, None)
    assert "## Table 2 on rain the generator did not render" in without
    assert f"Not run yet: `{report.RAINIFIED_COMMAND}`." in without
    rainified = fixed_steering_results()
    rainified["summary"]["mae_deg"]["heavy_rain"] = 3.924
    text = report.readme_markdown(None, s, None, rainified=rainified)
    heavy = rainified["summary"]["image_scores"]["heavy_rain"]
    assert "| Heavy rain | 3.924 | " in text and f"{heavy['ssim']:.3f} |" in text
    assert text.index("## Table 2 on rain") < text.index("## Real camera frames")
    # write_readme reads it from the report folder's rainified/ beside the main results
    (tmp_path / report.RAINIFIED_DIR).mkdir()
    (tmp_path / steering.RESULTS_FILE).write_text(json.dumps(s))
    (tmp_path / report.RAINIFIED_DIR / steering.RESULTS_FILE).write_text(json.dumps(rainified))
    assert "| Heavy rain | 3.924 | " in report.write_readme(tmp_path).read_text()


def test_readme_from_a_partial_table_and_an_older_steering_file_says_what_it_has():
    b = fake_batching_results({"stsb": [0.03, 0.032], "strb": [0.010, 0.012], "rtrb": [0.011]})
    b["missing"] = ["rtrb-s1"]
    s = fixed_steering_results()
    # a steering.json from before the "clear through ours" condition: no MAE, no regression for it
    s["summary"]["mae_deg"].pop("derained_clear", None)
    s["summary"]["regression"].pop("derained_clear", None)
    text = report.readme_markdown(b, s, None)
    assert "over 1–2 seeds per scheme (missing runs: rtrb-s1" in text
    # RTRB has one seed: no claim that it is separated from STRB by the seeds
    assert "STRB and RTRB have 2 and 1 complete seed(s)" in text
    assert "Clear through ours" not in text


# ---------------------------------------------------------------------------------------- smoke runs


@pytest.fixture(scope="module")
def batching_run(tiny_recording, tmp_path_factory):
    root = tmp_path_factory.mktemp("batching")
    argv = [
        "experiment", "batching", "--data", str(tiny_recording), "--out", str(root / "reports"),
        "--runs", str(root / "runs"), "--results", str(root / "results"), "--seeds", "0", "--epochs", "1",
        "--width", "4",
        "--max-frames-per-town", "4", "--train-eval-frames-per-town", "2", "--threads", "1",
        "--workers", "0", "--device", "cpu",
    ]  # fmt: skip
    assert main(argv) == 0
    return root, argv


def test_batching_smoke_trains_each_scheme_and_writes_report_and_figures(batching_run):
    root, _ = batching_run
    reports = root / "reports"
    results = json.loads((reports / batching.RESULTS_FILE).read_text())
    assert set(results["summary"]) == {"stsb", "strb", "rtrb"}
    assert results["actions"] == {"stsb-s0": "train", "strb-s0": "train", "rtrb-s0": "train"}
    for run in results["runs"]:
        assert run["epochs"] == 1 and all(math.isfinite(v) for v in run["scores"].values())
        assert json.loads((Path(run["run"]) / "summary.json").read_text())["complete"]
    assert results["frames"]["train"] == 5 * 4
    text = (reports / batching.REPORT_FILE).read_text()
    assert "| STRB |" in text and "1 epoch, batch 10, derain_net width 4" in text
    for name in (batching.FIG_SINGLE, batching.FIG_CONSECUTIVE, batching.FIG_CURVES):
        png = (reports / name).read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000, name
    assert results["figures"]["seeds"] == {"stsb": 0, "strb": 0, "rtrb": 0}
    assert "STSB (seed 0), STRB (seed 0), RTRB (seed 0)" in text


def test_a_run_on_a_gpu_is_described_by_its_gpu_not_its_host_cpu():
    host = {"name": "Some Xeon", "isa": "AVX512", "bf16": True}
    assert batching._machine_text({"cpu": host, "device_used": "cuda:0 NVIDIA H100 80GB HBM3"}) == (
        "NVIDIA H100 80GB HBM3 (GPU)"
    )
    assert batching._machine_text({"cpu": host, "device_used": "cpu"}) == "Some Xeon (AVX512, bf16 yes)"
    assert batching._machine_text({"cpu": host}) == "Some Xeon (AVX512, bf16 yes)"  # runs before it was kept


def test_frame_figures_are_redrawn_only_from_more_schemes_or_earlier_seeds():
    on_disk = {"stsb": (3, None), "strb": (3, None), "rtrb": (3, None)}
    drawn = {"schemes": ["stsb", "strb", "rtrb"], "seeds": {"stsb": 0, "strb": 0, "rtrb": 0}}
    # a fresh machine that trained seed 3 keeps the committed seed-0 figures the caption names
    assert batching.keeps_earlier_figures(drawn, on_disk)
    assert batching.keeps_earlier_figures(
        {"schemes": drawn["schemes"]}, on_disk
    )  # drawn before seeds were kept
    assert not batching.keeps_earlier_figures({**drawn, "seeds": {"stsb": 4, "strb": 0, "rtrb": 0}}, on_disk)
    assert not batching.keeps_earlier_figures({"schemes": ["strb"], "seeds": {"strb": 0}}, on_disk)
    assert batching.keeps_earlier_figures(drawn, {})
    assert batching.figure_seeds_text(drawn) == "STSB (seed 0), STRB (seed 0), RTRB (seed 0)"


def test_batching_rerun_skips_finished_runs(batching_run):
    root, argv = batching_run
    checkpoint = root / "runs" / "strb-s0" / run_files.CHECKPOINT
    before = checkpoint.stat().st_mtime_ns
    assert main(argv) == 0
    results = json.loads((root / "reports" / batching.RESULTS_FILE).read_text())
    assert set(results["actions"].values()) == {"done"}
    assert checkpoint.stat().st_mtime_ns == before


def test_batching_refuses_a_run_folder_made_with_another_width(batching_run, capsys):
    root, argv = batching_run
    changed = [*argv]
    changed[changed.index("--width") + 1] = "8"
    assert main(changed) == 1
    assert "made with other settings: arch" in capsys.readouterr().err


def test_batching_results_alone_rebuild_the_report_without_training(batching_run, tmp_path):
    import shutil

    root, argv = batching_run
    shutil.copytree(root / "results", tmp_path / "results")
    for run in ("stsb-s0", "strb-s0", "rtrb-s0"):
        assert sorted(p.name for p in (tmp_path / "results" / run).iterdir()) == [
            "config.json", "metrics.jsonl", "scores.json", "summary.json"
        ]  # fmt: skip
        config_path = tmp_path / "results" / run / "config.json"
        config = json.loads(config_path.read_text())
        config["cpu"] = {"name": "Another CPU", "isa": "AVX512", "bf16": True}  # trained elsewhere
        config_path.write_text(json.dumps(config))
    moved = [*argv]
    moved[moved.index("--runs") + 1] = str(tmp_path / "no-runs")  # a machine without the run folders
    moved[moved.index("--results") + 1] = str(tmp_path / "results")
    moved[moved.index("--out") + 1] = str(tmp_path / "reports")
    assert main(moved) == 0
    readme = report.write_readme(tmp_path / "reports").read_text()
    assert "on Another CPU (AVX512, bf16 yes)" in readme  # the runs' machine, not this one
    assert batching.FIG_SINGLE not in readme and "Figures 8-9 were not drawn" in readme
    assert batching.FIG_CURVES in readme
    results = json.loads((tmp_path / "reports" / batching.RESULTS_FILE).read_text())
    assert set(results["actions"].values()) == {"done"} and results["missing"] == []
    assert not (tmp_path / "no-runs").exists()
    before = json.loads((root / "reports" / batching.RESULTS_FILE).read_text())
    assert results["summary"]["strb"]["test_mse"] == before["summary"]["strb"]["test_mse"]
    assert (
        "Figures 8-9 need the runs' checkpoints" in (tmp_path / "reports" / batching.REPORT_FILE).read_text()
    )


def test_results_scored_on_other_train_frames_are_scored_again_or_refused(batching_run, tmp_path, capsys):
    import shutil

    root, argv = batching_run
    shutil.copytree(root / "results", tmp_path / "results")
    other = [*argv]
    other[other.index("--train-eval-frames-per-town") + 1] = "3"
    other[other.index("--results") + 1] = str(tmp_path / "results")
    other[other.index("--out") + 1] = str(tmp_path / "reports")
    without_runs = [*other]
    without_runs[without_runs.index("--runs") + 1] = str(tmp_path / "no-runs")
    assert main(without_runs) == 1
    err = capsys.readouterr().err
    assert (
        "scored on the first 2 frames of each train town, not 3" in err
        and "--train-eval-frames-per-town 2" in err
    )
    assert main(other) == 0  # the checkpoints are there: scored again, not trained again
    results = json.loads((tmp_path / "reports" / batching.RESULTS_FILE).read_text())
    assert set(results["actions"].values()) == {"done"}
    for run in ("stsb-s0", "strb-s0", "rtrb-s0"):
        assert json.loads((tmp_path / "results" / run / "scores.json").read_text())["frames_per_town"] == 3


def test_folder_options_that_name_a_file_are_refused_before_any_work(
    batching_run, tiny_models, tmp_path, capsys
):
    root, argv = batching_run
    a_file = tmp_path / "a-file"
    a_file.write_text("")
    for flag in ("--out", "--runs", "--results"):
        changed = [*argv]
        changed[changed.index(flag) + 1] = str(a_file)
        assert main(changed) == 1
        assert f"{flag} {a_file}: is a file, not a folder" in capsys.readouterr().err
    steering_argv = [
        "experiment", "steering", "--data", str(root), "--derain", str(tiny_models["derain"]),
        "--pilotnet", str(tiny_models["pilotnet"]), "--skip-prenet", "--no-progress",
    ]  # fmt: skip
    assert main([*steering_argv, "--out", str(a_file)]) == 1
    assert f"--out {a_file}: is a file, not a folder" in capsys.readouterr().err
    assert main([*steering_argv, "--out", str(a_file / "steering")]) == 1
    assert (
        f"--out {a_file / 'steering'}: lies under the file {a_file}, not a folder" in capsys.readouterr().err
    )
    assert main([*steering_argv, "--out", str(tmp_path / "out"), "--jobs", "-3"]) == 1
    assert "--jobs must be at least 1, got -3" in capsys.readouterr().err
    assert main(["experiment", "report", "--out", str(a_file)]) == 1
    assert f"--out {a_file}: is a file, not a report folder" in capsys.readouterr().err


def test_real_refuses_a_model_named_after_its_own_columns_or_named_twice(tiny_models, tmp_path, capsys):
    model = tiny_models["derain"]
    for specs, words in (
        ([f"input={model}"], "'input' names the report's own column"),
        ([f"clean={model}"], "'clean' names the report's own column"),
        ([f"a={model}", f"a={model}"], "the name 'a' is given twice"),
    ):
        argv = ["experiment", "real", "--data", str(tmp_path), "--out", str(tmp_path / "out")]
        for spec in specs:
            argv += ["--model", spec]
        assert main(argv) == 1
        assert words in capsys.readouterr().err


def test_batching_report_from_a_partial_set_names_the_missing_runs(batching_run, tmp_path):
    root, argv = batching_run
    more = [*argv, "--max-new-runs", "0"]
    more[more.index("--seeds") + 1 : more.index("--seeds") + 2] = ["0", "1"]
    more[more.index("--out") + 1] = str(tmp_path / "reports")
    assert main(more) == 0
    results = json.loads((tmp_path / "reports" / batching.RESULTS_FILE).read_text())
    assert results["missing"] == ["stsb-s1", "strb-s1", "rtrb-s1"]
    assert results["actions"]["strb-s1"] == "left" and results["actions"]["strb-s0"] == "done"
    text = (tmp_path / "reports" / batching.REPORT_FILE).read_text()
    assert "missing: stsb-s1, strb-s1, rtrb-s1" in text


def test_a_run_killed_mid_epoch_resumes_to_the_same_numbers(tiny_recording, tmp_path, monkeypatch):
    """Killed during epoch 2 (after epoch 1's checkpoint), restarted, it ends where an uninterrupted run
    ends; the kill publishes nothing."""

    def argv(name: str) -> list[str]:
        return [
            "experiment", "batching", "--data", str(tiny_recording), "--out", str(tmp_path / name / "reports"),
            "--runs", str(tmp_path / name / "runs"), "--results", str(tmp_path / name / "results"),
            "--schemes", "strb", "--seeds", "0", "--epochs", "2", "--width", "4", "--max-frames-per-town", "4",
            "--train-eval-frames-per-town", "2", "--threads", "1", "--workers", "0", "--device", "cpu",
        ]  # fmt: skip

    assert main(argv("whole")) == 0
    steps = {"n": 0}
    real_step = torch.optim.Adam.step

    def dying_step(self, *args, **kwargs):
        steps["n"] += 1
        if steps["n"] == 3:  # 20 pairs in batches of 10: the first step of epoch 2
            raise KeyboardInterrupt("killed")
        return real_step(self, *args, **kwargs)

    monkeypatch.setattr(torch.optim.Adam, "step", dying_step)
    assert main(argv("killed")) != 0  # the trainer stops at the interrupt, the experiment fails
    assert not (tmp_path / "killed" / "results" / "strb-s0").exists()
    assert len(run_files.read_metrics(tmp_path / "killed" / "runs" / "strb-s0")) == 1
    monkeypatch.setattr(torch.optim.Adam, "step", real_step)
    assert main(argv("killed")) == 0
    killed = json.loads((tmp_path / "killed" / "reports" / batching.RESULTS_FILE).read_text())
    whole = json.loads((tmp_path / "whole" / "reports" / batching.RESULTS_FILE).read_text())
    assert killed["actions"] == {"strb-s0": "resume"}
    for a, b in zip(killed["runs"], whole["runs"], strict=True):
        assert a["curves"]["val_loss"] == pytest.approx(b["curves"]["val_loss"], rel=1e-5)
        assert a["scores"] == pytest.approx(b["scores"], rel=1e-5)


def test_batching_extends_finished_runs_by_resuming_them(batching_run):
    root, argv = batching_run
    longer = [*argv, "--schemes", "strb"]
    longer[longer.index("--epochs") + 1] = "2"
    assert main(longer) == 0
    results = json.loads((root / "reports" / batching.RESULTS_FILE).read_text())
    assert results["actions"] == {"strb-s0": "resume"} and set(results["summary"]) == {"strb"}
    rows = run_files.read_metrics(root / "runs" / "strb-s0")
    assert [r["epoch"] for r in rows] == [1, 2]
    assert len(results["runs"][0]["curves"]["val_loss"]) == 2


@pytest.fixture(scope="module")
def tiny_models(tmp_path_factory, contracts):
    from derain.export import export_onnx
    from derain.models import build_model

    root = tmp_path_factory.mktemp("models")
    torch.manual_seed(0)
    specs = {
        "derain": ("derain_net", {"width": 4}, "derain"),
        "prenet": ("prenet", {"stages": 1, "residual_blocks": 1, "channels": 4}, "derain"),
        "pilotnet": ("pilotnet", {}, "steering"),
    }
    paths = {}
    for role, (name, arch, kind) in specs.items():
        paths[role] = root / f"{role}.onnx"
        export_onnx(build_model(name, arch), kind, paths[role], {"epochs": 0}, contract=contracts[kind])
    return paths


def test_steering_refuses_a_test_town_without_recorded_angles_before_evaluating(
    tiny_recording, tiny_models, tmp_path, capsys
):
    from _recordings import copy_without_test_angles

    data = tmp_path / "data"
    csv_path = copy_without_test_angles(tiny_recording, data, rows=slice(0, 1))  # the first frame's
    argv = [
        "experiment", "steering", "--data", str(data), "--derain", str(tiny_models["derain"]),
        "--pilotnet", str(tiny_models["pilotnet"]), "--skip-prenet", "--out", str(tmp_path / "out"),
        "--no-progress", "--speed-seconds", "0",
    ]  # fmt: skip
    assert main(argv) != 0
    err = capsys.readouterr().err
    assert f"{csv_path}: no steering angle" in err, err
    assert not (tmp_path / "out" / steering.RESULTS_FILE).exists()


@pytest.mark.parametrize("backend", ["rust", "onnxruntime"])
def test_steering_smoke_writes_table_figures_and_speed(tiny_recording, tiny_models, tmp_path, backend):
    out = tmp_path / "reports"
    argv = [
        "experiment", "steering", "--data", str(tiny_recording), "--derain", str(tiny_models["derain"]),
        "--prenet", str(tiny_models["prenet"]), "--pilotnet", str(tiny_models["pilotnet"]),
        "--out", str(out), "--backend", backend, "--jobs", "2", "--no-progress",
        "--speed-seconds", "0.05" if backend == "rust" else "0", "--every", "1" if backend == "rust" else "2",
    ]  # fmt: skip
    assert main(argv) == 0
    results = json.loads((out / steering.RESULTS_FILE).read_text())
    s = results["summary"]
    assert s["frames"] >= 3 and set(s["mae_deg"]) == set(steering.CONDITIONS)
    assert all(math.isfinite(v) for v in s["mae_deg"].values())
    rows = (out / steering.FRAMES_FILE).read_text().splitlines()
    assert len(rows) == s["frames"] + 1
    text = (out / steering.REPORT_FILE).read_text()
    assert "## Table 2" in text and "0.356" in text and f"--backend {backend}" in text
    for name in (
        steering.FIG_SCENES,
        steering.FIG_ERROR_HEAVY,
        steering.FIG_ERROR_LIGHT,
        steering.FIG_REGRESSION_HEAVY,
        steering.FIG_REGRESSION_LIGHT,
    ):
        png = (out / name).read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000, name
    if backend == "rust":
        speed = json.loads((out / steering.SPEED_FILE).read_text())
        measured = {(r["engine"], r["measures"]): r for r in speed["rows"]}
        assert len(measured) == 4 and all(r.get("median_ms", 0) > 0 for r in measured.values()), measured
        assert main(["experiment", "report", "--out", str(out)]) == 0
        readme = (out / "README.md").read_text()
        assert "| Heavy rain |" in readme and "tract (bindings, as built)" in readme
        assert "Not run yet: `derain experiment batching" in readme
    else:
        assert not (out / steering.SPEED_FILE).exists()
        assert s["frames"] == 3 and "one in every 2 of them" in text  # the tiny test town has 6 frames


def test_backends_agree_on_the_same_model(batching_run, tiny_recording, tmp_path):
    """The torch backend (run folder) and onnxruntime and rust (its export) derain a frame alike."""
    from derain import contract
    from derain.data.layout import Recording
    from derain.experiments import engines
    from derain.export import export_run

    run = batching_run[0] / "runs" / "strb-s0"
    onnx_path = tmp_path / "strb.onnx"
    export_run(run, onnx_path)
    frame = contract.prepare_frame(Recording.open(tiny_recording).load_image("town05", "heavy_rain", 0))
    outputs = {
        b: engines.load(onnx_path if b != "torch" else run, "derain", b).run(frame) for b in engines.BACKENDS
    }
    for backend, image in outputs.items():
        assert image.shape == (256, 256, 3) and image.dtype == np.uint8
        diff = np.abs(image.astype(int) - outputs["torch"].astype(int)).max()
        assert diff <= 1, f"{backend} differs from torch by {diff} levels"


def test_steering_refuses_wrong_models_with_the_file_named(tiny_recording, tiny_models, tmp_path, capsys):
    base = [
        "experiment", "steering", "--data", str(tiny_recording), "--prenet", str(tiny_models["prenet"]),
        "--pilotnet", str(tiny_models["pilotnet"]), "--out", str(tmp_path), "--backend", "onnxruntime",
    ]  # fmt: skip
    assert main([*base, "--derain", str(tiny_models["pilotnet"])]) == 1
    err = capsys.readouterr().err
    assert f"{tiny_models['pilotnet']}: its contract is for a 'steering' model" in err
    assert main([*base, "--derain", str(tmp_path / "missing.onnx")]) == 1
    assert "missing.onnx: no such model file" in capsys.readouterr().err
    assert main([*base, "--derain", str(tiny_models["derain"]), "--backend", "torch"]) == 1
    assert "--backend torch needs a training run folder" in capsys.readouterr().err
    assert not (tmp_path / steering.RESULTS_FILE).exists()


def _steering_command(recording, models) -> list[str]:
    """`derain experiment steering` on the tiny recording and models, quiet, without the speed table."""
    return [
        "experiment", "steering", "--data", str(recording), "--derain", str(models["derain"]),
        "--prenet", str(models["prenet"]), "--pilotnet", str(models["pilotnet"]),
        "--backend", "onnxruntime", "--jobs", "2", "--no-progress", "--speed-seconds", "0",
    ]  # fmt: skip


def test_steering_takes_the_test_towns_of_more_recordings(tiny_recording, tiny_models, tmp_path, capsys):
    second = tmp_path / "second-draw"
    second.symlink_to(tiny_recording, target_is_directory=True)
    base = _steering_command(tiny_recording, tiny_models)
    assert main([*base, "--out", str(tmp_path / "one")]) == 0
    assert main([*base, "--out", str(tmp_path / "two"), "--more-test", str(second)]) == 0
    one = json.loads((tmp_path / "one" / steering.RESULTS_FILE).read_text())
    two = json.loads((tmp_path / "two" / steering.RESULTS_FILE).read_text())
    towns = one["towns"]
    assert two["towns"] == towns + [f"second-draw/{t}" for t in towns]
    assert two["summary"]["frames"] == 2 * one["summary"]["frames"]
    assert two["frames_total"] == 2 * one["frames_total"] and two["more_test"] == [str(second)]
    # the same frames twice: the same errors, so the same MAE; each frame is in the CSV under its town
    assert two["summary"]["mae_deg"] == pytest.approx(one["summary"]["mae_deg"])
    rows = (tmp_path / "two" / steering.FRAMES_FILE).read_text().splitlines()[1:]
    assert {r.split(",")[0] for r in rows} == set(two["towns"])
    assert f"and the test towns of `{second}`" in (tmp_path / "two" / steering.REPORT_FILE).read_text()
    # two recordings in folders of one name would mix two draws under one name
    (tmp_path / "elsewhere").mkdir()
    third = tmp_path / "elsewhere" / "second-draw"
    third.symlink_to(tiny_recording, target_is_directory=True)
    assert main([*base, "--out", str(tmp_path / "three"), "--more-test", str(second), str(third)]) == 1
    assert "two test towns would share a name" in capsys.readouterr().err


def test_steering_skip_prenet_leaves_its_row_out_and_keeps_ours(tiny_recording, tiny_models, tmp_path):
    base = _steering_command(tiny_recording, tiny_models)
    assert main([*base, "--out", str(tmp_path / "full")]) == 0
    assert main([*base, "--out", str(tmp_path / "skip"), "--skip-prenet"]) == 0
    full = json.loads((tmp_path / "full" / steering.RESULTS_FILE).read_text())
    skip = json.loads((tmp_path / "skip" / steering.RESULTS_FILE).read_text())
    assert "prenet_heavy" in full["summary"]["mae_deg"] and "prenet_heavy" not in skip["summary"]["mae_deg"]
    assert "prenet_heavy" not in skip["summary"]["image_scores"] and skip["models"]["prenet"] is None
    # every other row is the same frames through the same models
    for section in ("mae_deg", "mean_error_deg"):
        kept = {k: v for k, v in full["summary"][section].items() if k != "prenet_heavy"}
        assert skip["summary"][section] == pytest.approx(kept)
    assert skip["summary"]["regression"].keys() == full["summary"]["regression"].keys() - {"prenet_heavy"}
    header = (tmp_path / "skip" / steering.FRAMES_FILE).read_text().splitlines()[0].split(",")
    assert "prenet_heavy" not in header and "derained_heavy" in header
    text = (tmp_path / "skip" / steering.REPORT_FILE).read_text()
    assert "not evaluated (`--skip-prenet`)" in text and "(PReNet)" not in text
    assert (tmp_path / "skip" / steering.FIG_SCENES).is_file()
    # its frames file still pairs with a full run's for `steering-compare`
    from derain.experiments import steering_compare as sc

    result = sc.compare(sc.read_frames(tmp_path / "full"), sc.read_frames(tmp_path / "skip"), draws=200)
    # (R² is undefined, NaN, where the tiny models' predictions do not vary)
    diffs = {row["name"]: row["mean_diff"] for row in result["rows"]}
    assert all(math.isnan(d) or abs(d) <= 1e-3 for d in diffs.values()), diffs


def test_speed_table_and_its_difference_line_on_fixed_rows():
    from derain.experiments.speed import speed_markdown

    table = {
        "model": "m.onnx", "model_name": "derain_net", "arch": {"width": 16}, "parameters": 1234,
        "cpu": "Test CPU", "logical_cpus": 2, "seconds_per_engine": 3.0,
        "rows": [
            {"engine": "onnxruntime (1 thread)", "measures": "network", "median_ms": 40.0, "min_ms": 38.0,
             "iterations": 50},
            {"engine": "tract (release, cargo bench)", "measures": "network", "median_ms": 50.0,
             "min_ms": None, "iterations": None},
            {"engine": "PyTorch eager (1 thread)", "measures": "network", "error": "RuntimeError: no"},
        ],
    }  # fmt: skip
    text = speed_markdown(table)
    assert "| onnxruntime (1 thread) | network | 40.00 | 38.00 | 25.0 | 50 |" in text
    assert "| tract (release, cargo bench) | network | 50.00 | — | 20.0 | criterion |" in text
    assert "| PyTorch eager (1 thread) | network | not measured: RuntimeError: no |" in text
    (line,) = report.speed_differences(table)
    assert "onnxruntime (1 thread) 40.0 ms, tract (release, cargo bench) 50.0 ms" in line
    assert "fastest: onnxruntime (1 thread)" in line


def test_paper_numbers_are_the_published_ones():
    assert paper.TABLE1_RANKING == ["strb", "rtrb", "stsb"]
    assert paper.TABLE2_MAE_DEG["derained_heavy"] == 0.508 and paper.REGRESSION_R2["derained_heavy"] == 0.956


def test_frame_figures_of_an_earlier_invocation_are_kept_only_for_the_same_budget(tmp_path):
    budget = batching.Budget(schemes=("stsb", "strb"), seeds=(0,), epochs=2, width=4)
    assert batching.earlier_frame_figures(tmp_path, budget) is None  # nothing drawn yet
    figures = {
        "single": batching.FIG_SINGLE,
        "consecutive": batching.FIG_CONSECUTIVE,
        "schemes": ["stsb", "strb"],
    }
    earlier = {"budget": {**dataclasses.asdict(budget), "seeds": [0, 1]}, "figures": figures}
    (tmp_path / batching.RESULTS_FILE).write_text(json.dumps(earlier))
    assert batching.earlier_frame_figures(tmp_path, budget) is None  # the images are gone
    for name in (batching.FIG_SINGLE, batching.FIG_CONSECUTIVE):
        (tmp_path / name).write_bytes(b"png")
    # other seeds are the same budget; other epochs are not
    assert batching.earlier_frame_figures(tmp_path, budget)["schemes"] == ["stsb", "strb"]
    assert batching.earlier_frame_figures(tmp_path, dataclasses.replace(budget, epochs=3)) is None


def test_a_recording_from_before_random_weather_is_the_same_data_as_one_that_says_false():
    old = {"generator": "derain-sim", "generator_version": "3", "preset": "cpu", "seed": 2024}
    assert recording_identity(old) == recording_identity({**old, "random_weather": False})
    assert recording_identity(old) != recording_identity({**old, "random_weather": True})
    # a rainify recording: the same clip with other rain is other data, wherever the clip lies
    rain = {"clip": {"source": "/a/clip", "intensity": "heavy", "atmosphere": True}}
    moved = {"clip": {**rain["clip"], "source": "/b/clip"}}
    dry = {"clip": {**rain["clip"], "atmosphere": False}}
    assert recording_identity({**old, "sequences": rain}) == recording_identity({**old, "sequences": moved})
    assert recording_identity({**old, "sequences": rain}) != recording_identity({**old, "sequences": dry})


# ------------------------------------------------------------------------------ two steering reports


def test_bootstrap_interval_brackets_the_mean_and_repeats():
    from derain.experiments import stats

    values = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0]
    low, high = stats.bootstrap_interval(values, draws=4000, seed=1)
    assert low < 4.5 < high and 2.5 < low and high < 6.5
    assert stats.bootstrap_interval(values, draws=4000, seed=1) == (low, high)  # seeded: a report repeats
    assert stats.bootstrap_interval([2.0, 2.0, 2.0]) == (2.0, 2.0)  # no spread, no width
    assert stats.bootstrap_interval([1.0]) is None
    with pytest.raises(ValueError, match="level"):
        stats.bootstrap_interval(values, level=1.0)


def _frames_file(path, offsets):
    """A steering_frames.csv of fixed_frames() whose derained heavy predictions move by ``offsets``."""
    frames = fixed_frames()
    for f, offset in zip(frames, offsets, strict=True):
        f.predictions["derained_heavy"] += offset
    path.mkdir(parents=True, exist_ok=True)
    (path / steering.FRAMES_FILE).write_text(steering.frames_csv(frames))
    return path


def test_steering_compare_pairs_frames(tmp_path):
    from derain.experiments import steering_compare as sc

    # fixed_frames(): derained heavy is off by -1 everywhere; the candidate is exact on 4 of 5 frames
    base = sc.read_frames(_frames_file(tmp_path / "base", [0.0] * 5))
    candidate = sc.read_frames(_frames_file(tmp_path / "cand", [1.0, 1.0, 1.0, 1.0, 0.0]))
    result = sc.compare(base, candidate, draws=2000)
    heavy = next(r for r in result["rows"] if "Derained heavy" in r["name"] and "PilotNet" in r["name"])
    assert (heavy["base"], heavy["candidate"]) == pytest.approx((1.0, 0.2))
    assert heavy["mean_diff"] == pytest.approx(-0.8) and heavy["candidate_better_in"] == 4
    low, high = heavy["interval95"]
    assert low <= -0.8 <= high and high <= 0.0
    light = next(r for r in result["rows"] if "Derained light" in r["name"])
    assert light["mean_diff"] == 0.0 and light["candidate_better_in"] == 0
    text = sc.compare_markdown(result, "base", "cand")
    assert "| PilotNet absolute error (deg): Derained heavy rain (ours) | 1.000 | 0.200 | -0.800 [" in text
    assert "better | 4 of 5 |" in text
    # which deraining model each folder was measured with, from its steering.json
    derain = {
        "path": "models/derain.onnx",
        "provenance": {"run": "product-w16r", "created": "2026-12-15T14:32Z"},
    }
    (tmp_path / "base" / "steering.json").write_text(json.dumps({"models": {"derain": derain}}))
    assert (
        sc.measured_model(tmp_path / "base") == "`models/derain.onnx` (run product-w16r, 2026-12-15T14:32Z)"
    )
    assert sc.measured_model(tmp_path / "cand") is None
    for odd in ({"models": {"derain": "models/derain.onnx"}}, {"models": {"derain": {"provenance": 3}}}):
        (tmp_path / "cand" / "steering.json").write_text(json.dumps(odd))
        assert sc.measured_model(tmp_path / "cand") is None
    (tmp_path / "cand" / "steering.json").unlink()
    text = sc.compare_markdown(result, "base", "cand", sc.measured_model(tmp_path / "base"), None)
    assert "- base: deraining model `models/derain.onnx` (run product-w16r" in text
    assert "- candidate: deraining model not recorded" in text


def test_steering_compare_r2_rows_and_town_by_town(tmp_path):
    from derain.experiments import steering_compare as sc
    from derain.metrics import r_squared

    assert r_squared([0.0, 1.0, 2.0], [1.0, 3.0, 5.0]) == pytest.approx(1.0)
    assert r_squared([0.0, 1.0, 0.0, 1.0], [0.0, 0.0, 1.0, 1.0]) == pytest.approx(0.0)
    # base: derained heavy on a line with clear (R² 1); the candidate breaks the line on the last frame
    base = sc.read_frames(_frames_file(tmp_path / "base", [0.0] * 5))
    candidate = sc.read_frames(_frames_file(tmp_path / "cand", [0.0, 0.0, 0.0, 0.0, -3.0]))
    result = sc.compare(base, candidate, draws=500)
    r2 = next(r for r in result["rows"] if r["name"].startswith("R² of clear on Derained heavy"))
    assert r2["base"] == pytest.approx(1.0) and r2["candidate"] < 0.5
    assert r2["mean_diff"] == pytest.approx(r2["candidate"] - r2["base"]) and r2["interval95"][0] < 0
    light = next(r for r in result["rows"] if r["name"].startswith("R² of clear on Derained light"))
    assert light["mean_diff"] == pytest.approx(0.0)
    assert result["by_town"] == [result["by_town"][0]] and result["by_town"][0]["frames"] == 5
    assert "Town by town" not in sc.compare_markdown(result, "b", "c")  # one town: nothing to split

    # two draws of the test town: each gets its own row, and the pooled rows still pair every frame
    def two_towns(rows):
        return [{**r, "town": "test-s19/town05"} if int(r["frame"]) >= 3 else r for r in rows]

    result = sc.compare(two_towns(base), two_towns(candidate), draws=500)
    towns = {t["town"]: t for t in result["by_town"]}
    assert set(towns) == {"town05", "test-s19/town05"} and towns["town05"]["frames"] == 3
    assert towns["town05"]["derained_heavy"]["mean_diff"] == pytest.approx(0.0)
    assert towns["test-s19/town05"]["derained_heavy"]["mean_diff"] == pytest.approx(
        1.5
    )  # |-4| - |-1| on one of 2
    text = sc.compare_markdown(result, "b", "c")
    assert "| test-s19/town05 | 2 | +1.500" in text and "| town05 | 3 | +0.000" in text


def test_steering_compare_refuses_other_frames(tmp_path):
    from derain.experiments import steering_compare as sc

    base = sc.read_frames(_frames_file(tmp_path / "base", [0.0] * 5))
    with pytest.raises(ValueError, match="different frames"):
        sc.compare(base, base[:4])
    other_pilotnet = [{**row, "clear": str(float(row["clear"]) + 1.0)} for row in base]
    with pytest.raises(ValueError, match="different steering models"):
        sc.compare(base, other_pilotnet)
    with pytest.raises(FileNotFoundError, match="nowhere does not exist"):
        sc.read_frames(tmp_path / "nowhere")
    (tmp_path / "nowhere").mkdir()
    (tmp_path / "nowhere" / "steering_frames.csv").write_text("a,b\n1,2\n")
    with pytest.raises(ValueError, match="not a steering frames file"):
        sc.read_frames(tmp_path / "nowhere")
