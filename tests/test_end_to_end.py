"""End to end across the languages: a PyTorch model exported by Python, served by the Rust binary
`derain-server`, answers over real HTTP exactly what the Rust core returns through the bindings.

Chain under test: derain.models -> derain.export (ONNX + contract metadata) -> derain-server
(tract, axum) -> HTTP on 127.0.0.1 -> bytes compared with derain.Pipeline (the same core, in-process).
"""

from __future__ import annotations

import io
import json
import signal
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import torch
from _servers import running_server
from PIL import Image


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> Path:
    """A tiny random-initialised derain_net and PilotNet, exported the way `derain export` does."""
    from derain.export import export_onnx
    from derain.models import build_model

    torch.manual_seed(0)
    folder = tmp_path_factory.mktemp("models")
    derain = build_model("derain_net", {"width": 4}).eval()
    pilotnet = build_model("pilotnet").eval()
    export_onnx(derain, "derain", folder / "derain.onnx", {"scheme": "strb", "note": "end-to-end test"})
    export_onnx(pilotnet, "steering", folder / "pilotnet.onnx", {"note": "end-to-end test"})
    return folder


@pytest.fixture(scope="module")
def rainy_frame(tmp_path_factory) -> np.ndarray:
    """One heavy-rain frame of the test town, rendered by the scene generator at camera size."""
    from derain.data.layout import Recording
    from derain.sim.generate import generate

    root = tmp_path_factory.mktemp("recording")
    generate(root, preset="tiny", towns=["town05"], frames=2, workers=1, progress=False)
    return Recording.open(root).load_image("town05", "heavy_rain", 1)


@pytest.fixture(scope="module")
def server(models: Path):
    """derain-server on an ephemeral port, given only --model (PilotNet is found beside it)."""
    with running_server(["--model", str(models / "derain.onnx"), "--workers", "2"]) as (url, proc):
        yield url, proc


def _png(frame: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(frame).save(buffer, format="PNG")
    return buffer.getvalue()


def test_http_answer_equals_the_core_through_the_bindings(server, models, rainy_frame):
    import derain

    url, _ = server
    request = urllib.request.Request(
        f"{url}/derain", data=_png(rainy_frame), headers={"Content-Type": "image/png"}, method="POST"
    )
    with urllib.request.urlopen(request, timeout=60) as response:
        assert response.status == 200
        assert response.headers["Content-Type"] == "image/png"
        served = np.asarray(Image.open(io.BytesIO(response.read())).convert("RGB"))
        headers = {k.lower(): v for k, v in response.headers.items()}

    expected = derain.Pipeline.load(models / "derain.onnx", models / "pilotnet.onnx").run(rainy_frame)
    assert served.shape == (256, 256, 3)
    np.testing.assert_array_equal(served, expected["derained"])
    angles = {k: float(v) for k, v in headers.items() if k.startswith("x-steering")}
    assert len(angles) == 2, f"expected two steering headers, got {sorted(headers)}"
    np.testing.assert_allclose(
        sorted(angles.values()),
        sorted([expected["steering_derained_deg"], expected["steering_raw_deg"]]),
        atol=1e-4,
    )


def test_models_endpoint_shows_the_python_provenance(server):
    url, _ = server
    with urllib.request.urlopen(f"{url}/models", timeout=30) as response:
        body = json.loads(response.read())
    text = json.dumps(body)
    assert "end-to-end test" in text  # provenance written by derain.export travels to the service
    assert "strb" in text


def test_sigterm_stops_the_server_cleanly(server):
    _, proc = server
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=30) == 0
