"""The training and export commands end to end on the tiny recording, and their errors."""

from __future__ import annotations

import json
import shutil

import pytest
import torch

from derain.cli import main
from derain.export import read_metadata

torch.set_num_threads(1)

FAST = ["--epochs", "1", "--batch-size", "4", "--threads", "1", "--workers", "0", "--no-progress"]


def test_train_then_export_derain_net(tiny_recording, tmp_path, contracts):
    run = tmp_path / "runs" / "strb"
    args = ["train", "--data", str(tiny_recording), "--out", str(run), "--width", "4", "--scheme", "strb"]
    assert main([*args, *FAST, "--max-frames-per-town", "4", "--max-eval-frames-per-town", "2"]) == 0
    summary = json.loads((run / "summary.json").read_text())
    assert summary["complete"] and {"test_mse", "test_psnr", "test_ssim"} == set(summary["test"])
    config = json.loads((run / "config.json").read_text())
    assert (config["lr"], config["beta1"], config["beta2"], config["loss"]) == (2e-4, 0.5, 0.999, "mse")

    onnx_path = tmp_path / "models" / "derain.onnx"
    assert main(["export", str(run), "--out", str(onnx_path)]) == 0
    meta = read_metadata(onnx_path)
    assert meta["contract"] == contracts["derain"]
    prov = meta["provenance"]
    assert (prov["model"], prov["scheme"], prov["epochs"], prov["arch"]) == (
        "derain_net",
        "strb",
        1,
        {"width": 4},
    )
    assert prov["data"]["preset"] == "tiny" and prov["data"]["generator_version"]
    assert prov["metrics"]["test_mse"] == pytest.approx(summary["test"]["test_mse"])


def test_resume_extends_a_run_and_refuses_changes(tiny_recording, tmp_path, capsys):
    run = tmp_path / "run"
    base = [
        "train",
        "--data",
        str(tiny_recording),
        "--out",
        str(run),
        "--width",
        "4",
        "--max-frames-per-town",
        "2",
    ]
    base += ["--max-eval-frames-per-town", "1"]
    assert main([*base, *FAST]) == 0
    assert main([*base, *FAST]) == 1
    assert (
        "already holds a run (checkpoint.pt, summary.json, metrics.jsonl); pass --resume"
        in capsys.readouterr().err
    )
    assert main(["train", "--out", str(run), "--resume", "--scheme", "rtrb", "--epochs", "2"]) == 1
    assert "cannot change a resumed run's settings: --scheme rtrb" in capsys.readouterr().err
    assert (
        main(["train", "--out", str(run), "--resume", "--epochs", "2", "--no-progress", "--workers", "0"])
        == 0
    )
    rows = (run / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(r)["epoch"] for r in rows] == [1, 2]


def test_a_resumed_run_trains_where_it_is_and_guards_what_it_holds(tiny_recording, tmp_path, capsys):
    base = ["--data", str(tiny_recording), "--width", "4", "--max-frames-per-town", "2"]
    base += ["--max-eval-frames-per-town", "1", *FAST]
    first, copy = tmp_path / "first", tmp_path / "copy"
    assert main(["train", "--out", str(first), *base]) == 0
    shutil.copytree(first, copy)
    resume = ["train", "--out", str(copy), "--resume", "--no-progress", "--workers", "0"]
    # a copied run continues in the copy; the run it was copied from is left as it was
    assert main([*resume, "--epochs", "2"]) == 0
    epochs = lambda run: [json.loads(r)["epoch"] for r in (run / "metrics.jsonl").read_text().splitlines()]  # noqa: E731
    assert (epochs(first), epochs(copy)) == ([1], [1, 2])
    # fewer epochs than it holds
    assert main([*resume, "--epochs", "1"]) == 1
    assert "has trained 2 epochs already" in capsys.readouterr().err
    # a checkpoint that is not this run's: another width, or weights without the optimiser
    other = tmp_path / "other"
    assert main(["train", "--out", str(other), *base, "--width", "2"]) == 0
    saved = (copy / "checkpoint.pt").read_bytes()
    shutil.copy(other / "checkpoint.pt", copy / "checkpoint.pt")
    assert main([*resume, "--epochs", "3"]) == 1
    assert f"{copy / 'checkpoint.pt'} holds derain_net" in capsys.readouterr().err
    (copy / "checkpoint.pt").write_bytes(saved)
    state = torch.load(copy / "checkpoint.pt", weights_only=False)
    del state["optimizer"]
    torch.save(state, copy / "checkpoint.pt")
    assert main([*resume, "--epochs", "3"]) == 1
    assert "has no optimiser state" in capsys.readouterr().err
    # a config that is JSON but not an object
    (copy / "config.json").write_text("[1]")
    assert main([*resume, "--epochs", "3"]) == 1
    assert f"{copy / 'config.json'}: expected a JSON object" in capsys.readouterr().err
    # a config that is an object but not a run's settings, or of the wrong types
    (copy / "config.json").write_text("{}")
    assert main([*resume, "--epochs", "3"]) == 1
    assert f"{copy / 'config.json'}: no 'model', 'data', 'epochs'" in capsys.readouterr().err
    config = json.loads((first / "config.json").read_text())
    for key, value, words in [
        ("epochs", "ten", "an integer"),
        ("batch_size", None, "an integer"),
        ("lr", "x", "a number"),
    ]:
        (copy / "config.json").write_text(json.dumps({**config, key: value}))
        assert main([*resume, "--no-progress"]) == 1
        assert f"{copy / 'config.json'}: '{key}' must be {words}, got {value!r}" in capsys.readouterr().err
    # a finished run without its checkpoint is still a run: a new one does not take its place
    (first / "checkpoint.pt").unlink()
    assert main(["train", "--out", str(first), *base]) == 1
    assert "already holds a run (summary.json, metrics.jsonl)" in capsys.readouterr().err
    assert epochs(first) == [1]


def test_train_steering_then_export(tiny_recording, tmp_path, contracts):
    run = tmp_path / "pilotnet"
    assert main(["train-steering", "--data", str(tiny_recording), "--out", str(run), *FAST]) == 0
    config = json.loads((run / "config.json").read_text())
    assert config["arch"]["output_scale"] >= 1.0 and config["shift_correction"] > 0
    # validated and tested on the lane-following frames the steering test scores
    assert config["eval_segments"] == ["straight", "gradual_turn"]
    regularised = tmp_path / "regularised"
    argv = [
        "--data",
        str(tiny_recording),
        "--out",
        str(regularised),
        "--dropout",
        "0.3",
        "--weight-decay",
        "1e-4",
        "--contrast",
        "0.6",
        "1.4",
        "--saturation",
        "0.5",
        "1.5",
        "--mirror-share",
        "0.5",
        "--shift-by-speed",
        "--loss",
        "l1",
        "--ema",
        "0.99",
    ]
    assert main(["train-steering", *argv, "--keep-best", *FAST]) == 0
    config = json.loads((regularised / "config.json").read_text())
    assert config["arch"]["dropout"] == 0.3 and config["weight_decay"] == 1e-4 and config["keep_best"]
    assert config["contrast"] == [0.6, 1.4] and config["saturation"] == [0.5, 1.5]
    assert config["mirror_share"] == 0.5 and config["shift_by_speed"] is True and config["loss"] == "l1"
    assert config["ema"] == 0.99 and "live_state_dict" in torch.load(
        regularised / "checkpoint.pt", weights_only=False
    )
    # --keep-best chose by the validation MAE, the metric an L1 loss optimises
    rows = [json.loads(line) for line in (regularised / "metrics.jsonl").read_text().splitlines()]
    assert all(r["val_loss"] == pytest.approx(r["val_mae"]) for r in rows if r.get("val_loss") is not None)
    assert (regularised / "best.pt").is_file()
    several = tmp_path / "several-towns"
    more = ["--extra-data", str(tiny_recording), "--validate-extra"]
    assert main(["train-steering", "--data", str(tiny_recording), "--out", str(several), *more, *FAST]) == 0
    assert json.loads((several / "config.json").read_text())["extra_validation"] is True
    onnx_path = tmp_path / "pilotnet.onnx"
    assert main(["export", str(run), "--out", str(onnx_path)]) == 0
    assert read_metadata(onnx_path)["contract"] == contracts["steering"]


def test_a_run_resumes_only_with_the_command_that_trains_it(tiny_recording, tmp_path, capsys):
    pilotnet, derain_net = tmp_path / "pilotnet", tmp_path / "derain-net"
    small = ["--data", str(tiny_recording), "--max-frames-per-town", "2", "--max-eval-frames-per-town", "1"]
    assert main(["train-steering", *small, "--out", str(pilotnet), *FAST]) == 0
    assert main(["train", *small, "--out", str(derain_net), "--width", "4", *FAST]) == 0
    resume = ["--resume", "--epochs", "2", "--no-progress", "--workers", "0"]
    assert main(["train", "--out", str(pilotnet), *resume]) == 1
    assert "is a pilotnet run, made by `derain train-steering`" in capsys.readouterr().err
    assert main(["train-steering", "--out", str(derain_net), *resume]) == 1
    assert "is a derain_net run, made by `derain train`: resume it with `derain train --resume`" in (
        capsys.readouterr().err
    )
    assert [json.loads(r)["epoch"] for r in (pilotnet / "metrics.jsonl").read_text().splitlines()] == [1]


def test_a_run_resumes_from_anywhere_and_with_its_recordings_moved(
    tiny_recording, tmp_path, monkeypatch, capsys
):
    recordings = tmp_path / "recordings"
    shutil.copytree(tiny_recording, recordings / "tiny")
    run = tmp_path / "run"
    monkeypatch.chdir(recordings)
    small = ["--width", "4", "--max-frames-per-town", "2", "--max-eval-frames-per-town", "1", *FAST]
    assert main(["train", "--data", "tiny", "--extra-data", "tiny", "--out", str(run), *small]) == 0
    config = json.loads((run / "config.json").read_text())
    here = str((recordings / "tiny").resolve())
    assert (config["data"], config["extra_data"]) == (here, [here])  # as absolute paths
    assert config["extra_data_meta"][0]["preset"] == "tiny"
    resume = ["train", "--out", str(run), "--resume", "--no-progress", "--workers", "0"]
    monkeypatch.chdir(tmp_path)
    assert main([*resume, "--epochs", "2"]) == 0
    # the recording moved: without --data it is refused naming the flag, with --data it trains on
    moved = tmp_path / "moved"
    (recordings / "tiny").rename(moved)
    assert main([*resume, "--epochs", "3"]) == 1
    assert f"the run's recording {here} does not exist" in capsys.readouterr().err
    assert main([*resume, "--epochs", "3", "--data", str(moved)]) == 1
    assert "pass --extra-data with where they are now" in capsys.readouterr().err
    assert main([*resume, "--epochs", "3", "--data", "moved", "--extra-data", "moved", "moved"]) == 1
    assert "--extra-data: the run trained with 1 extra recording(s)" in capsys.readouterr().err
    # a recording of other data is refused naming what differs
    other = tmp_path / "other"
    shutil.copytree(moved, other)
    meta = json.loads((other / "meta.json").read_text())
    (other / "meta.json").write_text(json.dumps({**meta, "seed": meta["seed"] + 1}))
    assert main([*resume, "--epochs", "3", "--data", str(other), "--extra-data", "moved"]) == 1
    assert f"--data {other} is not the recording this run trained on: seed" in capsys.readouterr().err
    assert main([*resume, "--epochs", "3", "--data", "moved", "--extra-data", str(other)]) == 1
    assert f"--extra-data {other} is not the recording this run trained on: seed" in capsys.readouterr().err
    assert main([*resume, "--epochs", "3", "--data", "moved", "--extra-data", "moved"]) == 0
    config = json.loads((run / "config.json").read_text())
    assert (config["data"], config["extra_data"]) == (str(moved.resolve()), [str(moved.resolve())])
    assert [json.loads(r)["epoch"] for r in (run / "metrics.jsonl").read_text().splitlines()] == [1, 2, 3]


def test_out_must_be_a_run_folder_or_a_new_one(tiny_recording, tmp_path, capsys):
    a_file = tmp_path / "a-file"
    a_file.write_text("mine")
    # refused before the data loads: --data names no recording here
    assert main(["train", "--data", str(tmp_path / "nope"), "--out", str(a_file)]) == 1
    assert f"--out {a_file}: is a file, not a run folder" in capsys.readouterr().err
    assert main(["train", "--data", str(tmp_path / "nope"), "--out", str(a_file / "run")]) == 1
    assert (
        f"--out {a_file / 'run'}: lies under the file {a_file}, not a run folder" in capsys.readouterr().err
    )
    recording = tmp_path / "recording"
    recording.mkdir()
    (recording / "meta.json").write_text("{}")
    argv = ["--data", str(tiny_recording), "--width", "4", "--max-frames-per-town", "2", *FAST]
    assert main(["train", *argv, "--out", str(recording)]) == 1
    assert f"--out {recording} is a recording (it holds meta.json)" in capsys.readouterr().err
    assert sorted(p.name for p in recording.iterdir()) == ["meta.json"]
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "config.json").write_text('{"my": 1}')
    assert main(["train-steering", "--data", str(tiny_recording), "--out", str(foreign), *FAST]) == 1
    assert f"--out {foreign} holds a config.json that is not a training run's" in capsys.readouterr().err
    assert (foreign / "config.json").read_text() == '{"my": 1}'
    assert sorted(p.name for p in foreign.iterdir()) == ["config.json"]


def test_validate_extra_adds_the_extra_recordings_val_towns(tiny_recording, tmp_path):
    from derain.train_steering import steering_config, steering_task

    base = {"data": str(tiny_recording), "out": str(tmp_path / "r"), "cache": "none"}
    alone = steering_task(steering_config(base, None), torch.device("cpu"))
    more = {**base, "extra_data": [str(tiny_recording)]}
    trained_only = steering_task(steering_config(more, None), torch.device("cpu"))
    validated = steering_task(steering_config({**more, "extra_validation": True}, None), torch.device("cpu"))
    assert len(trained_only.val) == len(alone.val)
    assert len(validated.val) == 2 * len(alone.val)
    assert len(validated.test) == len(alone.test)  # testing never leaves --data's test towns
    assert len(validated.train) == len(trained_only.train) == 2 * len(alone.train)
    # a recording of train towns only adds no validation; with no extra val town at all it is refused
    train_only = tmp_path / "train-only"
    shutil.copytree(tiny_recording, train_only)
    meta = json.loads((train_only / "meta.json").read_text())
    meta["splits"]["val"] = []
    (train_only / "meta.json").write_text(json.dumps(meta))
    mixed = {**base, "extra_data": [str(train_only), str(tiny_recording)], "extra_validation": True}
    assert len(steering_task(steering_config(mixed, None), torch.device("cpu")).val) == len(validated.val)
    with pytest.raises(ValueError, match="none of the --extra-data recordings has val towns"):
        only = {**base, "extra_data": [str(train_only)], "extra_validation": True}
        steering_task(steering_config(only, None), torch.device("cpu"))


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["train", "--data", "{tmp}/nope", "--out", "{tmp}/run"], "nope does not exist"),
        (["train", "--out", "{tmp}/run"], "--data is required"),
        (["train", "--out", "{tmp}/run", "--resume"], "checkpoint.pt does not exist"),
        (["train", "--data", "{tmp}", "--out", "{tmp}/run"], "meta.json is missing"),
        (["export", "{tmp}/missing", "--out", "{tmp}/m.onnx"], "missing does not exist"),
        (["train", "--data", "{tmp}", "--out", "{tmp}/run", "--epochs", "0"], "--epochs must be at least 1"),
        (
            ["train", "--data", "{tmp}", "--out", "{tmp}/r", "--patch-size", "4"],
            "--patch-size must be at least 11",
        ),
        (
            ["train", "--data", "{tmp}", "--out", "{tmp}/r", "--patch-size", "64"],
            "--patch-size applies to prenet",
        ),
        (
            ["train", "--data", "{tmp}", "--out", "{tmp}/r", "--fusion", "gates"],
            "--fusion applies to the temporal variant only",
        ),
        (
            ["train", "--data", "{tmp}", "--out", "{tmp}/r", "--frames", "3", "--fusion", "gates"],
            "--fusion gates needs --residual",
        ),
        (
            ["train", "--data", "{tmp}", "--out", "{tmp}/r", "--guided-radius", "3"],
            "--guided-radius needs --residual",
        ),
        (
            ["train", "--data", "{tmp}", "--out", "{tmp}/r", "--residual", "--guided-eps", "1e-4"],
            "--guided-eps applies with --guided-radius only",
        ),
        (
            [
                "train",
                "--data",
                "{tmp}",
                "--out",
                "{tmp}/r",
                "--residual",
                "--guided-radius",
                "1",
                "--guided-scale",
                "3",
            ],
            "--guided-scale must be 1 or 2",
        ),
        (
            ["train", "--data", "{tmp}", "--out", "{tmp}/r", "--residual", "--guided-scale", "2"],
            "--guided-scale applies with --guided-radius only",
        ),
        (
            ["train-steering", "--data", "{tmp}", "--out", "{tmp}/r", "--lr", "0"],
            "--lr must be a positive number",
        ),
        (
            ["train", "--data", "{tmp}", "--out", "{tmp}/r", "--lr", "inf"],
            "--lr must be a positive number, got inf",
        ),
        (
            ["train-steering", "--data", "{tmp}", "--out", "{tmp}/r", "--contrast", "1.4", "0.6"],
            "--contrast must be a range 0 < LOW <= HIGH, got 1.4 0.6",
        ),
        (
            ["train-steering", "--data", "{tmp}", "--out", "{tmp}/r", "--mirror-share", "1.5"],
            "--mirror-share must be in [0, 1], got 1.5",
        ),
        (
            ["train-steering", "--data", "{tmp}", "--out", "{tmp}/r", "--validate-extra"],
            "--validate-extra needs --extra-data",
        ),
        (
            ["train-steering", "--data", "{tmp}", "--out", "{tmp}/r", "--shift-correction", "nan"],
            "--shift-correction must be a finite number, got nan",
        ),
        (["export", "{tmp}/missing", "--out", "{tmp}"], "is a folder; name the ONNX file to write"),
        (
            ["interpolate", "{tmp}/a.onnx", "{tmp}/b.onnx", "--alpha", "0.5", "--out", "{tmp}"],
            "is a folder; name the ONNX file to write",
        ),
    ],
)
def test_bad_input_is_a_clear_error(tmp_path, capsys, argv, message):
    assert main([a.replace("{tmp}", str(tmp_path)) for a in argv]) == 1
    assert message in capsys.readouterr().err


def test_prenet_rejects_a_width(tiny_recording, tmp_path, capsys):
    argv = [
        "train",
        "--model",
        "prenet",
        "--width",
        "8",
        "--data",
        str(tiny_recording),
        "--out",
        str(tmp_path / "p"),
    ]
    assert main(argv) == 1
    assert "--width applies to derain_net only" in capsys.readouterr().err


def test_export_refuses_an_unfinished_run(tiny_recording, tmp_path, capsys):
    run = tmp_path / "run"
    args = [
        "train",
        "--data",
        str(tiny_recording),
        "--out",
        str(run),
        "--width",
        "4",
        "--max-frames-per-town",
        "2",
    ]
    assert main([*args, "--max-eval-frames-per-town", "1", *FAST]) == 0
    contract = tmp_path / "contract.json"
    contract.write_text("[]")
    assert main(["export", str(run), "--out", str(tmp_path / "m.onnx"), "--contract", str(contract)]) == 1
    assert f"contract {contract}: expected a JSON object, got list" in capsys.readouterr().err
    (run / "summary.json").unlink()
    assert main(["export", str(run), "--out", str(tmp_path / "m.onnx")]) == 1
    assert "has not finished training" in capsys.readouterr().err
