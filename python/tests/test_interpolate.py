"""``derain interpolate``: a fine-tuned model blended with its base, weight by weight (WiSE-FT)."""

from __future__ import annotations

import copy

import numpy as np
import onnxruntime as ort
import pytest
import torch
from _synthetic import trained_looking_net

from derain.cli import main
from derain.export import export_onnx, read_metadata
from derain.interpolate import InterpolateError, batch_norms_as_affine, blend_weights, interpolate

ARCH = {"width": 4, "residual": True}


def _net(seed: int, arch: dict = ARCH) -> torch.nn.Module:
    return trained_looking_net(seed, arch)


def _run_onnx(path, x: torch.Tensor) -> np.ndarray:
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    (out,) = session.run(None, {session.get_inputs()[0].name: x.numpy()})
    return out


def test_batch_norms_as_affine_keeps_what_the_network_computes():
    net = _net(0)
    x = torch.rand(2, 3, 256, 256)
    with torch.no_grad():
        expected = net(x)
        rewritten = batch_norms_as_affine(copy.deepcopy(net))
        assert torch.allclose(rewritten(x), expected, atol=1e-5)
    norm = next(m for m in rewritten.modules() if isinstance(m, torch.nn.BatchNorm2d))
    assert torch.all(norm.running_mean == 0)


def test_the_ends_of_the_line_are_the_two_models_and_the_middle_blends_each_layer():
    base, tuned = _net(0), _net(1)
    x = torch.rand(1, 3, 256, 256)
    with torch.no_grad():
        assert torch.allclose(
            blend_weights(copy.deepcopy(base), copy.deepcopy(tuned), 0.0)(x), base(x), atol=1e-5
        )
        assert torch.allclose(
            blend_weights(copy.deepcopy(base), copy.deepcopy(tuned), 1.0)(x), tuned(x), atol=1e-5
        )
    half = blend_weights(copy.deepcopy(base), copy.deepcopy(tuned), 0.5)
    conv = next(k for k, v in half.state_dict().items() if k.endswith(".weight") and v.dim() == 4)
    expected = (base.state_dict()[conv] + tuned.state_dict()[conv]) / 2
    assert torch.allclose(half.state_dict()[conv], expected)
    # a BatchNorm blends as the affine map it computes: the scale halfway between the two scales
    name = next(n for n, m in base.named_modules() if isinstance(m, torch.nn.BatchNorm2d))
    scales = [dict(m.named_modules())[name] for m in (base, tuned)]
    scale = [bn.weight / torch.sqrt(bn.running_var + bn.eps) for bn in scales]
    assert torch.allclose(dict(half.named_modules())[name].weight, (scale[0] + scale[1]) / 2, atol=1e-6)


def test_interpolate_two_exported_files(tmp_path):
    base, tuned = _net(0), _net(1)
    export_onnx(base, "derain", tmp_path / "base.onnx", {"run": "base"})
    export_onnx(tuned, "derain", tmp_path / "tuned.onnx", {"run": "tuned"})
    x = torch.rand(1, 3, 256, 256)
    for alpha, reference in ((0.0, base), (1.0, tuned)):
        out = tmp_path / f"blend{alpha}.onnx"
        report = interpolate(tmp_path / "base.onnx", tmp_path / "tuned.onnx", alpha, out)
        assert report["max_abs_diff"] < 1e-4
        with torch.no_grad():
            np.testing.assert_allclose(_run_onnx(out, x), reference(x).numpy(), atol=1e-4)
    provenance = read_metadata(tmp_path / "blend1.0.onnx")["provenance"]
    assert provenance["interpolation"]["alpha"] == 1.0
    assert provenance["interpolation"]["base_run"] == "base"
    assert provenance["model"] == "derain_net" and provenance["run"] == "tuned blended with base"


def test_the_cli_refuses_different_networks_a_bad_alpha_and_a_missing_file(tmp_path, capsys):
    export_onnx(_net(0), "derain", tmp_path / "base.onnx", {"run": "base"})
    export_onnx(_net(1, {"width": 8, "residual": True}), "derain", tmp_path / "wide.onnx", {"run": "wide"})
    base = str(tmp_path / "base.onnx")
    with pytest.raises(InterpolateError, match="wide.onnx"):
        interpolate(tmp_path / "base.onnx", tmp_path / "wide.onnx", 0.5, tmp_path / "out.onnx")
    out = str(tmp_path / "out.onnx")
    assert main(["interpolate", base, base, "--alpha", "1.5", "--out", out]) == 1
    assert "--alpha must be in [0, 1]" in capsys.readouterr().err
    assert main(["interpolate", str(tmp_path / "nope.onnx"), base, "--alpha", "0.5", "--out", out]) == 1
    assert "nope.onnx" in capsys.readouterr().err
    assert main(["interpolate", base, base, "--alpha", "0.5", "--out", str(tmp_path)]) == 1
    assert f"--out {tmp_path} is a folder; name the ONNX file to write" in capsys.readouterr().err
    assert not (tmp_path / "out.onnx").exists()
