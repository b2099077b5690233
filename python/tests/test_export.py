"""ONNX export: metadata, static shapes, onnxruntime parity, and refusals."""

from __future__ import annotations

import json

import onnx
import pytest
import torch

from derain.export import PARITY_ATOL, ExportError, export_onnx, read_metadata
from derain.models import build_model

torch.set_num_threads(1)


@pytest.mark.parametrize(
    ("name", "arch", "kind", "shape", "names"),
    [
        ("derain_net", {"width": 4}, "derain", [1, 3, 256, 256], ("rainy", "derained")),
        ("pilotnet", {}, "steering", [1, 3, 66, 200], ("yuv", "steering_wheel_deg")),
        ("prenet", {"stages": 2, "residual_blocks": 1}, "derain", [1, 3, 256, 256], ("rainy", "derained")),
    ],
)
def test_export_writes_contract_provenance_and_matches_pytorch(
    tmp_path, contracts, name, arch, kind, shape, names
):
    torch.manual_seed(0)
    model = build_model(name, arch)
    path = tmp_path / f"{name}.onnx"
    report = export_onnx(model, kind, path, {"scheme": "strb", "epochs": 0}, contract=contracts[kind])
    assert report["max_abs_diff"] <= PARITY_ATOL
    meta = read_metadata(path)
    assert meta["contract"] == contracts[kind]
    assert meta["provenance"]["model"] == name and meta["provenance"]["scheme"] == "strb"
    assert {"arch", "commit", "created"} <= set(meta["provenance"])
    proto = onnx.load(str(path))
    assert proto.opset_import[0].version >= 17
    (graph_in,), (graph_out,) = proto.graph.input, proto.graph.output
    assert (graph_in.name, graph_out.name) == names
    dims = [d.dim_value for d in graph_in.type.tensor_type.shape.dim]
    assert dims == shape


def test_export_refuses_a_kind_mismatch(tmp_path, contracts):
    with pytest.raises(ExportError, match="is a 'steering' model"):
        export_onnx(build_model("pilotnet"), "derain", tmp_path / "x.onnx", {}, contract=contracts["derain"])
    with pytest.raises(ExportError, match="contract kind"):
        export_onnx(
            build_model("pilotnet"), "steering", tmp_path / "x.onnx", {}, contract=contracts["derain"]
        )
    assert not (tmp_path / "x.onnx").exists()


class _Drifts(torch.nn.Module):
    """Behaves differently in tracing than in eager mode, so the ONNX graph disagrees with PyTorch."""

    def forward(self, x):
        if torch.jit.is_tracing():
            return x
        return x + 1.0


def test_export_fails_when_onnxruntime_disagrees(tmp_path, contracts, monkeypatch):
    model = build_model("pilotnet")
    drift = _Drifts()
    original = model.forward
    monkeypatch.setattr(model, "forward", lambda x: drift(original(x)))
    path = tmp_path / "bad.onnx"
    with pytest.raises(ExportError, match="onnxruntime disagrees"):
        export_onnx(model, "steering", path, {}, contract=contracts["steering"])
    assert not path.exists()


def test_read_metadata_names_the_file_without_contract(tmp_path, contracts):
    path = tmp_path / "m.onnx"
    export_onnx(build_model("pilotnet"), "steering", path, {}, contract=contracts["steering"])
    proto = onnx.load(str(path))
    del proto.metadata_props[:]
    onnx.save(proto, str(path))
    with pytest.raises(ExportError, match="m.onnx has no derain.contract"):
        read_metadata(path)
    assert json.loads(json.dumps(contracts["steering"]))["input"]["name"] == "yuv"


def test_the_residual_variant_exports_with_parity(tmp_path, contracts):
    """The product variant (input + correction) through ONNX, with a non-zero correction."""
    torch.manual_seed(0)
    model = build_model("derain_net", {"width": 4, "residual": True})
    with torch.no_grad():
        for p in model.head.parameters():
            p.normal_(0.0, 0.05)
    path = tmp_path / "residual.onnx"
    report = export_onnx(model, "derain", path, {"epochs": 0}, contract=contracts["derain"])
    assert report["max_abs_diff"] <= PARITY_ATOL
    assert read_metadata(path)["provenance"]["arch"]["residual"] is True
    assert any(node.op_type == "Add" for node in onnx.load(str(path)).graph.node)


def test_export_refuses_a_folder_as_out_and_a_contract_that_is_no_object(tmp_path, contracts):
    model = build_model("pilotnet")
    with pytest.raises(ExportError, match=f"--out {tmp_path} is a folder; name the ONNX file to write"):
        export_onnx(model, "steering", tmp_path, {}, contract=contracts["steering"])
    with pytest.raises(ExportError, match="a contract is a JSON object, got list"):
        export_onnx(model, "steering", tmp_path / "x.onnx", {}, contract=[])
    assert list(tmp_path.iterdir()) == []
