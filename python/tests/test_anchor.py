"""``derain train --anchor-model``: the frozen parent's output as the target on the simulator's rain."""

from __future__ import annotations

import json
from types import SimpleNamespace

import pytest
import torch
from _synthetic import trained_looking_net

from derain.anchor import AnchoredLoss, AnchorError, anchored_items, load_teacher
from derain.cli import main
from derain.data.datasets import FrameRef, PairedFrames
from derain.export import export_onnx
from derain.models import build_model
from derain.settings import TrainSettings

torch.set_num_threads(1)

ARCH = {"width": 4, "residual": True}


@pytest.fixture(scope="module")
def teacher_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("teacher") / "derain.onnx"
    model = trained_looking_net(3, ARCH).eval()
    export_onnx(model, "derain", path, {"model": "derain_net", "arch": ARCH}, parity_inputs=1)
    return path


def _refs(*refs: FrameRef) -> SimpleNamespace:
    return SimpleNamespace(refs=list(refs))


def test_only_the_main_recordings_rainy_frames_are_anchored():
    dataset = _refs(
        FrameRef("town01", "heavy_rain", 0, source=0),
        FrameRef("town01", "clear", 0, source=0),  # a clear -> clear pair keeps its own target
        FrameRef("real", "heavy_rain", 0, source=1),  # --extra-data keeps its clean target
        FrameRef("town03", "light_rain", 4, source=0),
    )
    assert anchored_items(dataset).tolist() == [True, False, False, True]
    assert anchored_items(SimpleNamespace(source=dataset)).tolist() == [True, False, False, True]


def _captured_target(teacher, anchored, share, batch, x, target, **steering):
    """The target the pixel loss is handed, and the loss."""
    seen = []

    def pixel(y, t):
        seen.append(t)
        return torch.nn.functional.mse_loss(y, t)

    loss = AnchoredLoss(teacher, anchored, share, pixel, **steering)(batch, x, x, target)
    return seen[0], loss


def test_the_teachers_share_replaces_the_anchored_targets_and_no_other(teacher_file):
    teacher = load_teacher(teacher_file, ARCH)
    x = torch.rand(3, 3, 256, 256)
    target = torch.rand(3, 3, 256, 256)
    batch = {"index": torch.tensor([0, 2, 1])}
    anchored = torch.tensor([False, True, True])  # items 1 and 2: the batch's rows 2 and 1
    with torch.no_grad():
        taught = teacher(x).clamp(0, 1)
    whole, _ = _captured_target(teacher, anchored, 1.0, batch, x, target)
    assert torch.equal(whole[0], target[0])
    assert torch.allclose(whole[1:], taught[1:], atol=1e-6)
    half, _ = _captured_target(teacher, anchored, 0.5, batch, x, target)
    assert torch.allclose(half[1:], (target[1:] + taught[1:]) / 2, atol=1e-6)
    none, _ = _captured_target(teacher, torch.tensor([False, False, False]), 1.0, batch, x, target)
    assert none is target


def test_the_blended_target_is_the_two_term_loss_up_to_a_constant(teacher_file):
    teacher = load_teacher(teacher_file, ARCH)
    x, target = torch.rand(2, 3, 256, 256), torch.rand(2, 3, 256, 256)
    batch, anchored = {"index": torch.tensor([0, 1])}, torch.tensor([True, True])
    with torch.no_grad():
        taught = teacher(x).clamp(0, 1)
    mse = torch.nn.functional.mse_loss
    anchored_loss = AnchoredLoss(teacher, anchored, 0.25, mse)
    outputs = torch.rand(2, 3, 256, 256), torch.rand(2, 3, 256, 256)
    two_terms = [0.75 * mse(y, target) + 0.25 * mse(y, taught) for y in outputs]
    blended = [anchored_loss(batch, x, y, target) for y in outputs]
    assert (two_terms[0] - two_terms[1]).item() == pytest.approx((blended[0] - blended[1]).item(), abs=1e-6)


def test_the_steering_term_reads_the_teachers_output_on_the_anchored_rows_only(teacher_file):
    teacher = load_teacher(teacher_file, ARCH)
    x, target, y = torch.rand(3, 3, 256, 256), torch.rand(3, 3, 256, 256), torch.rand(3, 3, 256, 256)
    batch, anchored = {"index": torch.tensor([0, 1, 2])}, torch.tensor([True, False, True])
    calls = []

    class Judge(torch.nn.Module):
        def forward(self, out, reference):
            calls.append((out, reference))
            return (out - reference).pow(2).mean()

    mse = torch.nn.functional.mse_loss
    plain = AnchoredLoss(teacher, anchored, 1.0, mse)(batch, x, y, target)
    steered = AnchoredLoss(teacher, anchored, 1.0, mse, Judge(), 0.5)(batch, x, y, target)
    with torch.no_grad():
        taught = teacher(x[[0, 2]]).clamp(0, 1)
    ((out, reference),) = calls
    assert torch.equal(out, y[[0, 2]]) and torch.allclose(reference, taught, atol=1e-6)
    assert steered.item() == pytest.approx(plain.item() + 0.5 * mse(y[[0, 2]], taught).item(), rel=1e-5)


def test_a_teacher_that_cannot_be_used_is_refused_with_its_name(tmp_path, teacher_file):
    with pytest.raises(AnchorError, match="no-such.onnx"):
        load_teacher(tmp_path / "no-such.onnx", ARCH)
    pilotnet = tmp_path / "pilotnet.onnx"
    provenance = {"model": "pilotnet", "arch": {}}
    export_onnx(build_model("pilotnet", {}).eval(), "steering", pilotnet, provenance, parity_inputs=1)
    with pytest.raises(AnchorError, match="pilotnet.onnx.*not derain_net"):
        load_teacher(pilotnet, ARCH)
    with pytest.raises(AnchorError, match="reads 1 frames, this run's network 3"):
        load_teacher(teacher_file, {**ARCH, "frames": 3})
    with pytest.raises(AnchorError, match="--anchor-share must be in"):
        AnchoredLoss(
            load_teacher(teacher_file, ARCH), torch.tensor([True]), 0.0, torch.nn.functional.mse_loss
        )


@pytest.mark.parametrize(
    "settings, message",
    [
        ({"anchor_share": 0.5}, "apply with --anchor-model only"),
        ({"anchor_model": "m.onnx", "anchor_share": 1.5}, "--anchor-share must be in"),
        ({"anchor_model": "m.onnx", "model": "prenet"}, "derain_net only"),
        ({"anchor_model": "m.onnx", "patch_size": 100}, "whole frames"),
        ({"anchor_model": "m.onnx", "anchor_steering_weight": 0.0}, "--anchor-steering-weight must be in"),
        ({"anchor_steering_weight": 0.1}, "apply with --anchor-model only"),
    ],
)
def test_anchor_settings_that_cannot_work_are_refused(settings, message):
    with pytest.raises(ValueError, match=message):
        TrainSettings(out="runs/x", **settings).check()


def test_a_fine_tune_with_its_parent_as_anchor_keeps_the_parent_on_the_main_recording(
    tiny_recording, tmp_path, teacher_file
):
    """End to end: the main recording's rainy items get the teacher's output as target, the extra
    recording's keep the clear frame, and the run records the anchor."""
    run = tmp_path / "run"
    args = ["train", "--data", str(tiny_recording), "--extra-data", str(tiny_recording), "--out", str(run)]
    args += [
        "--width",
        "4",
        "--residual",
        "--init-from",
        str(teacher_file),
        "--anchor-model",
        str(teacher_file),
    ]
    args += ["--epochs", "1", "--batch-size", "4", "--threads", "1", "--workers", "0", "--no-progress"]
    args += ["--max-frames-per-town", "2", "--max-eval-frames-per-town", "1", "--lr", "1e-4"]
    assert main(args) == 0
    config = json.loads((run / "config.json").read_text())
    assert (config["anchor_model"], config["anchor_share"]) == (str(teacher_file), None)

    dataset = PairedFrames(tiny_recording, ["town01"], "heavy_rain", 2, more=[(tiny_recording, ["town01"])])
    assert anchored_items(dataset).tolist() == [True, True, False, False]


def test_the_cli_refuses_a_share_without_a_teacher(tiny_recording, tmp_path, capsys):
    args = ["train", "--data", str(tiny_recording), "--out", str(tmp_path / "run"), "--anchor-share", "0.5"]
    assert main(args) == 1
    assert (
        "--anchor-share and --anchor-steering-weight apply with --anchor-model only"
        in capsys.readouterr().err
    )


def test_the_loop_trains_on_the_batch_loss(tmp_path):
    """The training loop hands each batch (with its indices and input) to ``batch_loss`` and learns
    what it returns: a residual net starts as the identity, so with the input as target it has
    nothing to learn."""
    from dataclasses import replace

    from _synthetic import streak_config, streak_task

    from derain import checkpoint as run_files
    from derain.train import fit

    seen: list[torch.Tensor] = []

    def input_as_target(batch, x, y, target):
        seen.append(batch["index"])
        return torch.nn.functional.mse_loss(y, x)

    def task_with_batch_loss(settings, device):
        return replace(streak_task(settings, device), batch_loss=input_as_target)

    config = dict(arch={"width": 4, "residual": True}, lr=1e-3)
    fit(streak_config(tmp_path / "retargeted", **config), task_with_batch_loss, resume=False)
    fit(streak_config(tmp_path / "plain", **config), streak_task, resume=False)
    assert sorted(torch.cat(seen).tolist()) == list(range(12))  # every training item, once
    assert run_files.read_metrics(tmp_path / "retargeted")[0]["train_loss"] == 0.0
    assert run_files.read_metrics(tmp_path / "plain")[0]["train_loss"] > 1e-3


def test_both_steering_terms_share_one_frozen_pilotnet(tiny_recording, tmp_path, teacher_file, monkeypatch):
    """``--steering-weight`` with ``--anchor-steering-weight``: the PilotNet file is read once and
    the same frozen module weighs both terms (one copy on the device, not two)."""
    import derain.train as train
    from derain.models import build_model

    pilotnet = tmp_path / "pilotnet.onnx"
    provenance = {"model": "pilotnet", "arch": {"output_scale": 20.0}}
    export_onnx(build_model("pilotnet", {"output_scale": 20.0}).eval(), "steering", pilotnet, provenance)
    built = []

    def counting(settings, device):
        built.append(train.frozen_steering_loss.__wrapped__(settings, device))
        return built[-1]

    counting.__wrapped__ = train.frozen_steering_loss
    monkeypatch.setattr(train, "frozen_steering_loss", counting)
    settings = TrainSettings(
        data=str(tiny_recording),
        out=str(tmp_path / "run"),
        arch=ARCH,
        loss="mse",
        anchor_model=str(teacher_file),
        steering_weight=0.1,
        anchor_steering_weight=0.1,
        steering_model=str(pilotnet),
        max_frames_per_town=2,
        max_eval_frames_per_town=1,
    )
    settings.check()
    task = train.derain_task(settings, torch.device("cpu"))
    assert len(built) == 1
    assert task.batch_loss.steering is built[0]
