"""The training loop on a synthetic task: the loss falls, runs resume exactly, run folders are complete."""

from __future__ import annotations

import json
import re

import pytest
import torch
from _synthetic import StreakPairs, bar_task, streak_config, streak_task

from derain import checkpoint as run_files
from derain.metrics import ssim
from derain.models import build_model
from derain.settings import TrainSettings, resolve
from derain.train import (
    MSE_SSIM_WEIGHT,
    SSIM_L1_WEIGHT,
    epochs_within_budget,
    evaluate,
    fit,
    image_metrics,
    make_loss,
)

torch.set_num_threads(1)


def test_a_few_steps_lower_the_loss(tmp_path):
    config = streak_config(tmp_path / "run", epochs=3, lr=1e-3)
    torch.manual_seed(config.seed)
    untrained = build_model("derain_net", config.arch)
    task = streak_task(config, torch.device("cpu"))
    before = evaluate(untrained, task, task.train, config, torch.device("cpu"))["mse"]
    summary = fit(config, streak_task, resume=False)
    rows = run_files.read_metrics(tmp_path / "run")
    assert [r["epoch"] for r in rows] == [1, 2, 3]
    assert rows[0]["steps"] == 3  # 12 frames, batches of 4
    model, _ = run_files.load_model(tmp_path / "run")
    after = evaluate(model, task, task.train, config, torch.device("cpu"))["mse"]
    assert rows[-1]["train_loss"] < 0.85 * rows[0]["train_loss"]
    # eval mode follows because BatchNorm statistics are re-estimated after every epoch
    assert after < 0.85 * before, (before, after)
    assert rows[0]["bn_batches"] == 3
    assert summary["complete"] and set(summary["test"]) == {"test_mse", "test_psnr", "test_ssim"}


def test_run_folder_holds_config_metrics_checkpoint_and_summary(tmp_path):
    fit(streak_config(tmp_path / "run"), streak_task, resume=False)
    run = tmp_path / "run"
    config = json.loads((run / "config.json").read_text())
    assert config["scheme"] == "strb" and config["parameters"] > 0
    # --workers as given (0 here), and what the epoch loaders ran with
    assert config["workers"] == 0 and config["loader_workers"] == 0
    assert config["device_used"] == "cpu"  # a GPU run names its GPU: cpu describes only the host
    header = (run / "metrics.csv").read_text().splitlines()[0].split(",")
    assert header[0] == "epoch" and {"train_loss", "val_loss", "val_psnr", "val_ssim"} <= set(header)
    assert json.loads((run / "summary.json").read_text())["complete"] is True
    assert not list(run.glob(".*.tmp*")), "atomic writes leave no temporary files"


@pytest.mark.parametrize("scheme", ["stsb", "rtrb"])
def test_one_epoch_plus_resume_equals_two_epochs(tmp_path, scheme):
    straight = tmp_path / "straight"
    fit(streak_config(straight, epochs=2, scheme=scheme), streak_task, resume=False)
    split = tmp_path / "split"
    fit(streak_config(split, epochs=1, scheme=scheme), streak_task, resume=False)
    fit(streak_config(split, epochs=2, scheme=scheme), streak_task, resume=True)
    a, b = run_files.load_checkpoint(straight), run_files.load_checkpoint(split)
    assert a["epoch"] == b["epoch"] == 2
    for key, value in a["state_dict"].items():
        assert torch.allclose(value.float(), b["state_dict"][key].float(), atol=1e-6), key
    rows_a, rows_b = run_files.read_metrics(straight), run_files.read_metrics(split)
    assert [r["epoch"] for r in rows_b] == [1, 2]
    assert rows_a[1]["train_loss"] == pytest.approx(rows_b[1]["train_loss"], rel=1e-6)


def test_resume_drops_metric_rows_written_after_the_last_checkpoint(tmp_path):
    run = tmp_path / "run"
    fit(streak_config(run, epochs=1), streak_task, resume=False)
    run_files.append_metrics(run, {"epoch": 2, "train_loss": 9.9})  # a run that died mid-epoch
    fit(streak_config(run, epochs=2), streak_task, resume=True)
    rows = run_files.read_metrics(run)
    assert [r["epoch"] for r in rows] == [1, 2] and rows[1]["train_loss"] != 9.9


def test_resume_refuses_changed_settings_but_extends_epochs():
    saved = {"scheme": "strb", "epochs": 1, "seed": 0, "device": "cpu", "out": "x"}
    with pytest.raises(ValueError, match="--scheme rtrb"):
        resolve({"scheme": "rtrb", "epochs": None}, {}, saved)
    settings = resolve({"scheme": "strb", "epochs": 5, "device": "cuda", "seed": None}, {}, saved)
    assert (settings.epochs, settings.device, settings.seed) == (5, "cuda", 0)


def test_epochs_within_budget_are_what_the_rest_holds_at_the_last_pace():
    assert epochs_within_budget(10, 1, left_s=35.0, epoch_s=10.0) == 4  # three more fit
    assert epochs_within_budget(10, 1, left_s=500.0, epoch_s=10.0) == 10  # never more than asked
    assert epochs_within_budget(10, 2, left_s=9.9, epoch_s=10.0) == 2  # not one more: stop now
    assert epochs_within_budget(10, 3, left_s=-5.0, epoch_s=10.0) == 3  # over budget: stop now
    assert epochs_within_budget(4, 6, left_s=100.0, epoch_s=1.0) == 6  # never fewer than done


def test_a_spent_time_budget_ends_the_run_after_its_first_epoch(tmp_path):
    run = tmp_path / "run"
    config = streak_config(run, epochs=5, lr_schedule="cosine", time_budget_min=1e-6)
    summary = fit(config, streak_task, resume=False)
    assert [r["epoch"] for r in run_files.read_metrics(run)] == [1]  # the first epoch always runs
    assert summary["complete"] and (summary["epochs"], summary["epochs_requested"]) == (1, 5)
    saved = json.loads((run / "config.json").read_text())
    assert (saved["epochs"], saved["epochs_requested"], saved["time_budget_min"]) == (1, 5, 1e-6)
    assert run_files.load_checkpoint(run)["epoch"] == 1
    assert set(summary["test"]) == {"test_mse", "test_psnr", "test_ssim"}


def test_a_time_budget_that_holds_the_run_changes_nothing(tmp_path):
    summary = fit(streak_config(tmp_path / "run", epochs=2, time_budget_min=600.0), streak_task, resume=False)
    assert (summary["epochs"], summary["epochs_requested"]) == (2, 2)
    assert [r["epoch"] for r in run_files.read_metrics(tmp_path / "run")] == [1, 2]


def test_time_budget_is_checked_and_a_new_epoch_count_replaces_a_shortened_one():
    with pytest.raises(ValueError, match="--time-budget must be positive"):
        TrainSettings(time_budget_min=0.0).check()
    saved = {"scheme": "strb", "epochs": 3, "epochs_requested": 20, "time_budget_min": 5.0, "out": "x"}
    kept = resolve({"epochs": None, "threads": 2}, {}, saved)
    assert (kept.epochs, kept.epochs_requested, kept.time_budget_min) == (3, 20, 5.0)
    # a new budget (a machine setting) fits the epochs first asked for, not the ones the last one left
    budgeted = resolve({"epochs": None, "time_budget_min": 30.0}, {}, saved)
    assert (budgeted.epochs, budgeted.epochs_requested, budgeted.time_budget_min) == (20, None, 30.0)
    extended = resolve({"epochs": 8}, {}, saved)
    assert (extended.epochs, extended.epochs_requested) == (8, None)


def test_a_resume_with_a_new_time_budget_trains_on_towards_the_epochs_asked_for(tmp_path):
    run = tmp_path / "run"
    fit(streak_config(run, epochs=3, time_budget_min=1e-6), streak_task, resume=False)
    assert [r["epoch"] for r in run_files.read_metrics(run)] == [1]  # the budget was spent at once
    saved = json.loads((run / "config.json").read_text())
    settings = resolve({"epochs": None, "time_budget_min": 600.0, "out": str(run)}, {}, saved)
    summary = fit(settings, streak_task, resume=True)
    assert [r["epoch"] for r in run_files.read_metrics(run)] == [1, 2, 3]
    assert summary["complete"] and (summary["epochs"], summary["epochs_requested"]) == (3, 3)


def test_an_extension_stopped_before_its_end_is_not_a_finished_run(tmp_path, monkeypatch):
    import derain.train as train_module

    run = tmp_path / "run"
    fit(streak_config(run, epochs=2), streak_task, resume=False)
    train_epoch = train_module.train_epoch

    def interrupted_at_the_fourth_epoch(*args, **kwargs):
        if args[7] == 3:  # the 0-based epoch: three have been trained
            raise KeyboardInterrupt
        return train_epoch(*args, **kwargs)

    monkeypatch.setattr(train_module, "train_epoch", interrupted_at_the_fourth_epoch)
    with pytest.raises(KeyboardInterrupt):
        fit(streak_config(run, epochs=30), streak_task, resume=True)
    assert run_files.load_checkpoint(run)["epoch"] == 3
    summary = json.loads((run / "summary.json").read_text())
    assert summary["complete"] is False and summary["previous"]["epochs"] == 2
    with pytest.raises(run_files.RunError, match="has not finished training"):
        run_files.load_run_for_export(run)
    # such a run left complete (by a version that kept its old summary) is refused all the same
    (run / "summary.json").write_text(json.dumps(summary["previous"]))
    with pytest.raises(run_files.RunError, match="summary.json is of 2 epochs, but the run has trained 3"):
        run_files.load_run_for_export(run)
    monkeypatch.undo()
    fit(streak_config(run, epochs=4), streak_task, resume=True)
    _, provenance = run_files.load_run_for_export(run)
    assert provenance["epochs"] == provenance["kept_epoch"] == 4


@pytest.mark.parametrize(
    ("values", "message"),
    [
        ({"epochs": "ten"}, "'epochs' must be an integer, got 'ten'"),
        ({"epochs": True}, "'epochs' must be an integer, got True"),
        ({"batch_size": None}, "'batch_size' must be an integer, got None"),
        ({"lr": "x"}, "'lr' must be a number, got 'x'"),
        ({"data": 5}, "'data' must be a string or null, got 5"),
        ({"keep_best": 1}, "'keep_best' must be true or false, got 1"),
        ({"arch": [4]}, "'arch' must be an object, got [4]"),
        ({"extra_data": "data/real"}, "'extra_data' must be a list of strings, got 'data/real'"),
        ({"brightness": [0.6]}, "'brightness' must be a list of 2 numbers, got [0.6]"),
        ({"segments": [1]}, "'segments' must be a list of strings or null, got [1]"),
    ],
)
def test_settings_of_the_wrong_type_are_refused_naming_the_file_and_key(values, message):
    with pytest.raises(ValueError, match=f"^runs/x/config.json: {re.escape(message)}$"):
        TrainSettings.from_dict(values, source="runs/x/config.json")


def test_a_saved_config_without_a_runs_keys_is_refused_naming_them():
    from derain.settings import RUN_CONFIG_KEYS

    with pytest.raises(ValueError, match="config.json: no 'model', 'data', 'epochs': not a training run's"):
        TrainSettings.from_dict({}, source="config.json", required=RUN_CONFIG_KEYS)
    complete = {"model": "derain_net", "data": "/d", "epochs": 2, "lr": 1}  # an integer is a number
    assert TrainSettings.from_dict(complete, required=RUN_CONFIG_KEYS).lr == 1


def test_no_amp_is_fp32_also_on_resume():
    saved = {"scheme": "strb", "epochs": 1, "precision": "auto", "out": "x"}
    assert resolve({"amp": False, "precision": None}, {}, saved).precision == "fp32"
    assert resolve({"amp": False}, {}, None).precision == "fp32"
    assert resolve({"amp": None}, {}, saved).precision == "auto"
    with pytest.raises(ValueError, match="--no-amp is --precision fp32; it cannot go with --precision bf16"):
        resolve({"amp": False, "precision": "bf16"}, {}, None)


def test_settings_are_one_frozen_record_that_round_trips_through_config_json():
    import dataclasses

    settings = TrainSettings(out="runs/x", extra_data=("data/real",), segments=("straight",))
    with pytest.raises(dataclasses.FrozenInstanceError):
        settings.lr = 1.0  # type: ignore[misc]
    assert TrainSettings.from_dict(json.loads(json.dumps(settings.to_dict()))) == settings
    assert settings.to_dict()["extra_data"] == ["data/real"]
    # the paper's defaults (section 4) are the dataclass's own
    paper = TrainSettings()
    assert (paper.epochs, paper.batch_size, paper.lr, paper.beta1, paper.scheme) == (
        100,
        10,
        2e-4,
        0.5,
        "strb",
    )
    with pytest.raises(ValueError, match="unknown training settings: colour"):
        TrainSettings.from_dict({"colour": "red"})
    legacy = TrainSettings.from_dict({"amp": False, "width": 16})  # keys older run folders wrote
    assert legacy.precision == "fp32"
    with pytest.raises(ValueError, match="--augment-share must be in"):
        resolve({"augment_share": 1.5}, {}, None)
    with pytest.raises(ValueError, match="--batch-size must be at least 2"):
        resolve({"batch_size": 1}, {}, None)


def test_missing_checkpoint_is_a_clear_error(tmp_path):
    with pytest.raises(run_files.RunError, match="checkpoint.pt is missing"):
        run_files.load_checkpoint(tmp_path)
    (tmp_path / "checkpoint.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(run_files.RunError, match="cannot load"):
        run_files.load_checkpoint(tmp_path)


def test_image_metrics_clamp_like_the_service():
    data = StreakPairs(towns=1, frames=1)
    target = data[0]["clear"].float().unsqueeze(0) / 255
    over = target + 0.5  # a tanh output above 1 is clamped to 1 by the contract
    scores = image_metrics(over, target)
    expected = ((target.clamp(max=1.0) - (target + 0.5).clamp(max=1.0)) ** 2).mean()
    assert scores["mse"].item() == pytest.approx(expected.item(), rel=1e-5)


def _check_loss(name: str, formula) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The loss ``name`` is zero on identical images, equals ``formula(noisy, target)`` on noisy ones
    and passes a gradient; returns (noisy, target, value) for the loss's own checks."""
    torch.manual_seed(0)
    target = torch.rand(2, 3, 24, 24)
    noisy = (target + 0.1 * torch.randn_like(target)).clamp(0, 1).requires_grad_(True)
    loss = make_loss(name)
    assert loss(target, target).item() == pytest.approx(0.0, abs=1e-6)
    value = loss(noisy, target)
    assert value.item() == pytest.approx(formula(noisy, target).item(), rel=1e-5)
    value.backward()
    assert noisy.grad is not None and noisy.grad.abs().sum() > 0
    return noisy, target, value


def test_ssim_l1_loss_weighs_structure_and_pixel_error():
    _, target, _ = _check_loss(
        "ssim_l1",
        lambda y, t: SSIM_L1_WEIGHT * (1 - ssim(y, t).mean()) + (1 - SSIM_L1_WEIGHT) * (y - t).abs().mean(),
    )
    # a flat shift of brightness keeps structure but not pixels: L1 still sees it
    assert make_loss("ssim_l1")((target + 0.05).clamp(0, 1), target).item() > 0.005
    with pytest.raises(ValueError, match="ssim_l1"):
        make_loss("l2")


def test_mse_ssim_loss_adds_a_structure_term_to_mse():
    noisy, target, value = _check_loss(
        "mse_ssim", lambda y, t: ((y - t) ** 2).mean() + MSE_SSIM_WEIGHT * (1 - ssim(y, t).mean())
    )
    # both terms pull: the loss is above MSE alone and above the weighted structure term alone
    mse_only = ((noisy - target) ** 2).mean().item()
    assert value.item() > mse_only > 0
    assert value.item() > MSE_SSIM_WEIGHT * (1 - ssim(noisy, target).mean()).item() > 0


def test_road_weighted_mse_counts_the_road_rows_more_and_keeps_the_mse_scale():
    torch.manual_seed(0)
    target = torch.rand(2, 3, 256, 256)
    noisy = (target + 0.1 * torch.randn_like(target)).clamp(0, 1)
    # weight 1 is the MSE exactly
    assert make_loss("mse", 1.0)(noisy, target).item() == pytest.approx(
        make_loss("mse")(noisy, target).item(), rel=1e-6
    )
    # an error on the road rows (the steering contract's road crop, rows 100-227) costs
    # three times an equal error above them at weight 3
    road, sky = target.clone(), target.clone()
    road[..., 150, :] += 0.5
    sky[..., 20, :] += 0.5
    weighted = make_loss("mse", 3.0)
    assert weighted(road, target).item() == pytest.approx(3 * weighted(sky, target).item(), rel=1e-5)
    # a uniform error costs what the MSE says: the weights are normalised
    assert weighted(target + 0.1, target).item() == pytest.approx(0.01, rel=1e-4)
    with pytest.raises(ValueError, match="256-row"):
        weighted(target[..., :64, :], target[..., :64, :])
    with pytest.raises(ValueError, match="mse loss only"):
        make_loss("ssim", 2.0)
    with pytest.raises(ValueError, match="--road-weight"):
        TrainSettings(road_weight=0.0).check()
    with pytest.raises(ValueError, match="--road-weight"):
        TrainSettings(road_weight=2.0, loss="ssim").check()


def test_prenet_trains_through_the_same_loop(tmp_path):
    config = streak_config(
        tmp_path / "prenet",
        model="prenet",
        arch={},
        loss="ssim",
        epochs=2,
        lr=1e-3,
        threads=1,
    )
    fit(config, lambda settings, device: streak_task(settings, device, size=16), resume=False)
    rows = run_files.read_metrics(tmp_path / "prenet")
    assert rows[-1]["train_loss"] < rows[0]["train_loss"]


def test_pilotnet_trains_through_the_same_loop(tmp_path):
    config = streak_config(
        tmp_path / "pilotnet",
        model="pilotnet",
        arch={"output_scale": 10.0},
        scheme="rtrb",
        epochs=4,
        lr=1e-3,
        batch_size=8,
        precision="fp32",  # train-steering's default: a regression in degrees wants fp32
    )
    fit(config, bar_task, resume=False)
    rows = run_files.read_metrics(tmp_path / "pilotnet")
    assert rows[-1]["train_loss"] < 0.8 * rows[0]["train_loss"]
    assert {"val_mae", "val_mse"} <= set(rows[-1])


def test_batchnorm_recalibration_makes_eval_mode_follow_training(tmp_path):
    """Without recalibration the running statistics trail the weights and eval-mode output is worse
    than the training loss says; with it, eval-mode MSE on the training frames is close to it."""
    scores = {}
    for bn_batches in (0, 3):
        run = tmp_path / f"bn{bn_batches}"
        config = streak_config(run, epochs=2, lr=1e-3, bn_batches=bn_batches)
        fit(config, streak_task, resume=False)
        model, _ = run_files.load_model(run)
        task = streak_task(config, torch.device("cpu"))
        scores[bn_batches] = evaluate(model, task, task.train, config, torch.device("cpu"))["mse"]
    assert scores[3] < 0.9 * scores[0], scores


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_both_precisions_train_and_are_recorded(tmp_path, monkeypatch, precision):
    import derain.train as train

    caps = train.cpu_capability()
    if precision == "bf16" and not caps["bf16"]:
        if not caps["bf16_emulated"]:
            pytest.skip(
                "oneDNN runs no bfloat16 on this CPU, not even emulated: the bf16 path cannot run here"
            )
        # Plain AVX-512: oneDNN emulates bf16 (slowly, so the trainer never picks it); the path still runs.
        monkeypatch.setattr(train, "cpu_capability", lambda: {**caps, "bf16": True})
    run = tmp_path / precision
    fit(streak_config(run, epochs=3, lr=1e-3, precision=precision), streak_task, resume=False)
    rows = run_files.read_metrics(run)
    assert rows[-1]["train_loss"] < 0.85 * rows[0]["train_loss"]
    config = json.loads((run / "config.json").read_text())
    assert config["precision_used"] == precision and "isa" in config["cpu"]


def test_bf16_counts_only_where_the_cpu_has_it_natively(monkeypatch):
    """oneDNN says bf16 on plain AVX-512, where it emulates it at half fp32's speed: not bf16."""
    import derain.train as train

    monkeypatch.setattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", lambda: True)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False)
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False)
    caps = train.cpu_capability()
    assert caps["bf16_emulated"] and not caps["bf16"]
    assert train.resolve_precision("auto", torch.device("cpu")) == "fp32"
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: True)
    assert train.cpu_capability()["bf16"]
    assert train.resolve_precision("auto", torch.device("cpu")) == "bf16"


def test_auto_precision_falls_back_to_fp32_without_bf16(monkeypatch):
    import derain.train as train

    monkeypatch.setattr(
        train, "cpu_capability", lambda: {"isa": "AVX2", "bf16": False, "bf16_emulated": False, "amx": False}
    )
    assert train.resolve_precision("auto", torch.device("cpu")) == "fp32"
    with pytest.raises(ValueError, match="no bfloat16"):
        train.resolve_precision("bf16", torch.device("cpu"))


def test_residual_identity_share_and_augmentation_train_through_the_loop(tmp_path):
    """The product recipe on the synthetic task: a residual net, clear -> clear pairs, augmentation."""
    from _synthetic import identity_streak_task

    run = tmp_path / "product"
    config = streak_config(
        run,
        arch={"width": 4, "residual": True},
        epochs=3,
        lr=1e-3,
        identity_share=0.25,
        augment=True,
        lr_schedule="cosine",
    )
    fit(config, identity_streak_task, resume=False)
    rows = run_files.read_metrics(run)
    assert rows[0]["steps"] == 4  # 12 rainy frames + 4 identity frames, batches of 4
    assert rows[-1]["train_loss"] < rows[0]["train_loss"]
    assert rows[-1]["lr"] < rows[0]["lr"] <= 1e-3


def test_fine_tuning_starts_from_the_parent_and_carries_its_budget(tmp_path):
    parent, child = tmp_path / "parent", tmp_path / "child"
    fit(streak_config(parent, epochs=2, lr=1e-3), streak_task, resume=False)
    fit(streak_config(child, epochs=1, lr=1e-4, init_from=str(parent)), streak_task, resume=False)
    config = json.loads((child / "config.json").read_text())
    parent_frames = sum(r["frames"] for r in run_files.read_metrics(parent))
    assert config["init_budget"]["frames_seen"] == parent_frames
    budget = run_files.training_budget(config, run_files.read_metrics(child))
    assert budget["total_frames_seen"] == parent_frames + budget["frames_seen"]
    assert budget["total_epoch_seconds"] >= budget["epoch_seconds"]
    # the parent's checkpoint file itself works as well as its folder, and starts from the same weights
    direct = tmp_path / "direct"
    fit(
        streak_config(direct, epochs=1, lr=1e-4, init_from=str(parent / run_files.CHECKPOINT)),
        streak_task,
        resume=False,
    )
    assert json.loads((direct / "config.json").read_text())["init_budget"]["frames_seen"] == parent_frames
    a, b = run_files.load_checkpoint(child), run_files.load_checkpoint(direct)
    for key, value in a["state_dict"].items():
        assert torch.equal(value, b["state_dict"][key]), key


def test_keep_best_tests_and_loads_the_lowest_validation_epoch_and_survives_resume(tmp_path):
    run = tmp_path / "run"
    # an lr high enough that validation rises after the first epoch (fp32: the same path everywhere)
    settings = {"lr": 2e-2, "keep_best": True, "precision": "fp32"}
    fit(streak_config(run, epochs=2, **settings), streak_task, resume=False)
    summary = fit(streak_config(run, epochs=3, **settings), streak_task, resume=True)
    rows = run_files.read_metrics(run)
    best_epoch = min(rows, key=lambda r: r["val_loss"])["epoch"]
    assert best_epoch < 3, [r["val_loss"] for r in rows]  # else this test would not tell best from last
    assert summary["kept_epoch"] == best_epoch
    model, state = run_files.load_model(run)
    assert state["epoch"] == best_epoch
    # the test metrics are those of the kept weights: evaluate them again on the test split
    config = streak_config(run, epochs=3, **settings)
    task = streak_task(config, torch.device("cpu"))
    again = evaluate(model, task, task.test, config, torch.device("cpu"))
    assert again["mse"] == pytest.approx(summary["test"]["test_mse"], rel=1e-5)
    # the latest epoch stays in checkpoint.pt for --resume
    assert run_files.load_checkpoint(run)["epoch"] == 3
    # a run without keep_best loads its last epoch
    fit(streak_config(tmp_path / "last", epochs=2), streak_task, resume=False)
    assert run_files.load_model(tmp_path / "last")[1]["epoch"] == 2
    assert not (tmp_path / "last" / run_files.BEST).exists()


def test_a_resume_repairs_what_a_run_killed_between_its_end_of_epoch_writes_left(tmp_path):
    run = tmp_path / "run"
    settings = {"keep_best": True, "precision": "fp32"}
    fit(streak_config(run, epochs=1, **settings), streak_task, resume=False)
    # killed after the checkpoint, before its metric row and best.pt
    row = run_files.read_metrics(run)[0]
    (run / run_files.METRICS_JSONL).write_text("")
    (run / run_files.BEST).unlink()
    run_files.settle_for_resume(run, run_files.load_checkpoint(run), keep_best=True)
    assert run_files.read_metrics(run) == [row]
    assert run_files.load_checkpoint(run, name=run_files.BEST)["epoch"] == 1
    # killed while writing a later row: the torn line goes, and the run resumes
    with open(run / run_files.METRICS_JSONL, "a") as f:
        f.write('{"epoch": 2, "train_lo')
    summary = fit(streak_config(run, epochs=2, **settings), streak_task, resume=True)
    rows = run_files.read_metrics(run)
    assert [r["epoch"] for r in rows] == [1, 2] and rows[0] == row
    best = min(rows, key=lambda r: r["val_loss"])["epoch"]
    assert summary["kept_epoch"] == best == run_files.load_checkpoint(run, name=run_files.BEST)["epoch"]


def test_weight_decay_selects_adamw_and_shrinks_weights_the_plain_adam_keeps():
    from derain.train import make_optimizer

    model = torch.nn.Linear(4, 1)
    assert type(make_optimizer(model, TrainSettings())) is torch.optim.Adam
    decayed = make_optimizer(model, TrainSettings(weight_decay=0.1, lr=0.1))
    assert type(decayed) is torch.optim.AdamW
    before = model.weight.detach().clone()
    model.weight.grad = torch.zeros_like(model.weight)
    model.bias.grad = torch.zeros_like(model.bias)
    decayed.step()  # zero gradient: only the decay moves the weights, by lr x weight_decay
    assert torch.allclose(model.weight, before * (1 - 0.1 * 0.1))
    with pytest.raises(ValueError, match="--weight-decay"):
        TrainSettings(weight_decay=-1.0).check()


def test_ema_weights_are_what_the_run_validates_keeps_and_resumes_exactly(tmp_path):
    straight, split = tmp_path / "straight", tmp_path / "split"
    fit(streak_config(straight, epochs=2, lr=1e-3, ema=0.9), streak_task, resume=False)
    fit(streak_config(split, epochs=1, lr=1e-3, ema=0.9), streak_task, resume=False)
    fit(streak_config(split, epochs=2, lr=1e-3, ema=0.9), streak_task, resume=True)
    a, b = run_files.load_checkpoint(straight), run_files.load_checkpoint(split)
    assert a["ema_updates"] == b["ema_updates"] == 6  # 3 steps an epoch, one update after each
    for key in ("state_dict", "live_state_dict"):
        for name, value in a[key].items():
            assert torch.allclose(value.float(), b[key][name].float(), atol=1e-6), (key, name)
    # the average trails the optimiser's weights: the two differ, and the run's weights are the average
    live, average = a["live_state_dict"], a["state_dict"]
    assert any(not torch.equal(live[k], average[k]) for k in live if live[k].is_floating_point())
    model, _ = run_files.load_model(straight)
    for name, value in model.state_dict().items():
        assert torch.equal(value, average[name]), name
    with pytest.raises(ValueError, match="--ema must be in"):
        streak_config(tmp_path / "bad", ema=1.0).check()
