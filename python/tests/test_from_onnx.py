"""An exported model's weights back in PyTorch (``--init-from FILE.onnx``), folded BatchNorms included."""

from __future__ import annotations

import copy
import json

import pytest
import torch
from _synthetic import streak_config, streak_task, trained_looking_net

from derain import checkpoint as run_files
from derain.export import export_onnx, export_run
from derain.models import build_model
from derain.models.from_onnx import OnnxWeightsError, calibrate_folded_batch_norms, load_onnx_weights
from derain.train import fit, same_weights, weightless_changes

ARCH = {"width": 4, "residual": True}


def test_weights_come_back_exactly_folded_batch_norms_included(tmp_path):
    source = trained_looking_net(0)
    path = tmp_path / "model.onnx"
    export_onnx(source, "derain", path, {"run": "test"})
    target = trained_looking_net(1)
    folded = load_onnx_weights(target, path)
    assert folded and all(name.endswith(".1") for name in folded)  # the Conv's BatchNorm successor
    x = torch.rand(2, 3, 256, 256)
    with torch.no_grad():
        assert torch.allclose(target.eval()(x), source(x), atol=1e-5)


def test_weights_stored_once_for_several_layers_come_back_to_each(tmp_path):
    # Two BatchNorms of one width with equal statistics: the exporter keeps one tensor and makes
    # the other an Identity of it, as in a model exported after a fine-tune from an ONNX file.
    source = trained_looking_net(0)
    # the decoder's: after a ConvTranspose, which the export does not fold them into
    norms = [
        m
        for n, m in source.named_modules()
        if n.startswith("decoder") and isinstance(m, torch.nn.BatchNorm2d)
    ]
    first, second = next(
        (a, b) for a in norms for b in norms if a is not b and a.num_features == b.num_features
    )
    second.running_mean.copy_(first.running_mean)
    second.running_var.copy_(first.running_var)
    path = tmp_path / "model.onnx"
    export_onnx(source, "derain", path, {"run": "test"})
    import onnx

    assert any(node.op_type == "Identity" for node in onnx.load(str(path)).graph.node)
    target = trained_looking_net(1)
    load_onnx_weights(target, path)
    x = torch.rand(2, 3, 256, 256)
    with torch.no_grad():
        assert torch.allclose(target.eval()(x), source(x), atol=1e-5)


def test_calibration_keeps_eval_outputs_and_makes_training_mode_start_where_eval_is(tmp_path):
    source = trained_looking_net(0)
    path = tmp_path / "model.onnx"
    export_onnx(source, "derain", path, {"run": "test"})
    target = build_model("derain_net", ARCH)
    folded = load_onnx_weights(target, path)
    torch.manual_seed(2)
    batches = [torch.rand(4, 3, 256, 256) for _ in range(3)]
    with torch.no_grad():
        expected = source(batches[0])
        uncalibrated = copy.deepcopy(target).train()(batches[0])  # a copy: train mode moves running stats
    assert calibrate_folded_batch_norms(target, folded, batches) == 12
    with torch.no_grad():
        assert torch.allclose(target.eval()(batches[0]), expected, atol=1e-5)
        calibrated = copy.deepcopy(target).train()(batches[0])
    # batch statistics of one batch against those of three: close, and far closer than before
    before, after = (uncalibrated - expected).abs().mean(), (calibrated - expected).abs().mean()
    assert after < 0.25 * before, (before, after)


def test_a_blends_batch_norms_are_calibrated_too(tmp_path):
    # `derain interpolate` writes every BatchNorm as its eval-mode map with neutral statistics;
    # fine-tuned from such a file without calibration, training mode would renormalise them all.
    from derain.interpolate import batch_norms_as_affine

    source = batch_norms_as_affine(trained_looking_net(0)).eval()
    path = tmp_path / "blend.onnx"
    export_onnx(source, "derain", path, {"run": "test"})
    target = build_model("derain_net", ARCH)
    to_fit = load_onnx_weights(target, path)
    assert any(name.startswith("decoder") for name in to_fit)  # not folded: a ConvTranspose's
    torch.manual_seed(3)
    batches = [torch.rand(4, 3, 256, 256) for _ in range(3)]
    with torch.no_grad():
        expected = source(batches[0])
        uncalibrated = copy.deepcopy(target).train()(batches[0])
    calibrate_folded_batch_norms(target, to_fit, batches)
    with torch.no_grad():
        assert torch.allclose(target.eval()(batches[0]), expected, atol=1e-5)
        calibrated = copy.deepcopy(target).train()(batches[0])
    before, after = (uncalibrated - expected).abs().mean(), (calibrated - expected).abs().mean()
    assert after < 0.25 * before, (before, after)


def test_a_different_network_is_refused_with_the_file_named(tmp_path):
    path = tmp_path / "model.onnx"
    export_onnx(trained_looking_net(0), "derain", path, {"run": "test"})
    with pytest.raises(OnnxWeightsError, match="model.onnx"):
        load_onnx_weights(build_model("derain_net", {"width": 8, "residual": True}), path)


def test_the_trainer_fine_tunes_an_exported_model_and_carries_its_budget(tmp_path):
    parent, child = tmp_path / "parent", tmp_path / "child"
    fit(streak_config(parent, epochs=2, lr=1e-3, precision="fp32"), streak_task, resume=False)
    exported = tmp_path / "parent.onnx"
    export_run(parent, exported)
    fit(
        streak_config(child, epochs=1, lr=1e-5, precision="fp32", init_from=str(exported)),
        streak_task,
        resume=False,
    )
    config = json.loads((child / "config.json").read_text())
    assert config["init_budget"]["frames_seen"] == sum(r["frames"] for r in run_files.read_metrics(parent))
    # the child starts where its parent ended, not from scratch (at lr 1e-5 a fresh net barely moves)
    parent_rows, child_rows = run_files.read_metrics(parent), run_files.read_metrics(child)
    assert child_rows[0]["train_loss"] <= 1.1 * parent_rows[-1]["train_loss"] < parent_rows[0]["train_loss"]
    with pytest.raises(ValueError, match="no such file"):
        fit(
            streak_config(tmp_path / "x", epochs=1, init_from=str(tmp_path / "absent.onnx")),
            streak_task,
            resume=False,
        )


def test_a_fine_tune_that_changes_the_guided_output_says_so():
    # e.g. the shipped guided model fine-tuned without --guided-radius/--guided-scale
    shipped = {"width": 16, "residual": True, "guided_radius": 1, "guided_eps": 3e-5, "guided_scale": 2}
    assert weightless_changes(shipped, {"width": 16, "residual": True}) == (
        "guided output radius 1, eps 3e-05, scale 2 -> none"
    )
    assert weightless_changes(shipped, {**shipped, "guided_scale": 1}).endswith("scale 1")
    # the same guided output, with the defaults written out or left out
    assert weightless_changes(shipped, json.loads(json.dumps(shipped))) is None
    assert (
        weightless_changes({"guided_radius": 1}, {"guided_radius": 1, "guided_eps": 3e-5, "guided_scale": 1})
        is None
    )
    assert weightless_changes({"width": 4}, {"width": 4}) is None


def test_an_exported_residual_model_is_fine_tuned_with_a_guided_output(tmp_path, capsys):
    parent, child = tmp_path / "parent", tmp_path / "child"
    residual = {"width": 4, "residual": True}
    fit(streak_config(parent, arch=residual, epochs=1, precision="fp32"), streak_task, resume=False)
    exported = tmp_path / "parent.onnx"
    export_run(parent, exported)
    guided = {**residual, "guided_radius": 2, "guided_eps": 3e-5}
    fit(
        streak_config(child, arch=guided, epochs=1, lr=1e-5, precision="fp32", init_from=str(exported)),
        streak_task,
        resume=False,
    )
    assert json.loads((child / "config.json").read_text())["arch"] == guided
    assert "guided output none -> radius 2" in capsys.readouterr().out
    # the filter holds no weights; the network's own architecture must still match
    assert same_weights(residual, guided) and not same_weights(residual, {**guided, "width": 8})
