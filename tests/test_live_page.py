"""The live page in a real browser: headless Chromium (the system's package) plays the built-in sample
through derain-server and shows what `/stream` computes.

Driven over the Chrome DevTools Protocol (a WebSocket, the `websockets` package): the page is opened
on the server's 127.0.0.1 port with ``?autoplay=sample``, then the test reads the page's state and its
canvases with ``Runtime.evaluate``. Checked: the derained canvas is drawn and differs from the input;
the gauges' numbers are the ones `/stream` returns for the same sample frames (sent again here by the
test itself); the frame counter advances; a bad frame injected into the page's socket shows its JSON
error code in words; and a screenshot is saved (``DERAIN_SCREENSHOT=path`` keeps a copy there).

Skipped, with the reason printed, when no Chromium is installed (`scripts/setup.sh` installs the
Debian package `chromium` with apt when it runs as root).
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import subprocess
import time
import urllib.request
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
from _servers import REPO, running_server

websockets_sync = pytest.importorskip(
    "websockets.sync.client", reason="the websockets package is not installed"
)

CHROMIUM = next((p for p in map(shutil.which, ("chromium", "chromium-browser", "google-chrome")) if p), None)
PATIENCE_S = 120  # a guard against a hang on a loaded 2-core machine, never a speed assertion


class DevTools:
    """A minimal Chrome DevTools Protocol client over one page target."""

    def __init__(self, ws) -> None:
        self.ws = ws
        self.next_id = 0

    def call(self, method: str, **params):
        self.next_id += 1
        self.ws.send(json.dumps({"id": self.next_id, "method": method, "params": params}))
        while True:  # events arrive between answers; skip them
            message = json.loads(self.ws.recv(timeout=PATIENCE_S))
            if message.get("id") == self.next_id:
                if "error" in message:
                    raise RuntimeError(f"{method}: {message['error']}")
                return message["result"]

    def eval(self, expression: str):
        result = self.call("Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in result:
            raise RuntimeError(f"{expression}: {result['exceptionDetails']}")
        return result["result"].get("value")

    def wait_for(self, expression: str, what: str):
        deadline = time.monotonic() + PATIENCE_S
        while time.monotonic() < deadline:
            value = self.eval(expression)
            if value:
                return value
            time.sleep(0.25)
        pytest.fail(f"the page never showed {what} ({expression})")


@pytest.fixture(scope="module")
def chromium(tmp_path_factory):
    """Headless Chromium with remote debugging on an ephemeral port; yields that port."""
    if CHROMIUM is None:
        pytest.skip(
            "Chromium is not installed, so the live page's browser test cannot run: scripts/setup.sh installs "
            "the Debian package `chromium` with apt when run as root"
        )
    profile = tmp_path_factory.mktemp("chromium")
    proc = subprocess.Popen(
        [
            CHROMIUM,
            "--headless=new",
            "--no-sandbox",  # containers and CI run as root
            "--disable-gpu",
            "--disable-dev-shm-usage",
            "--no-first-run",
            "--remote-debugging-address=127.0.0.1",
            "--remote-debugging-port=0",
            f"--user-data-dir={profile}",
            "--window-size=1200,900",
            "about:blank",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    port_file = profile / "DevToolsActivePort"
    deadline = time.monotonic() + PATIENCE_S
    while not (port_file.is_file() and port_file.read_text().strip()):
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            pytest.fail(f"{CHROMIUM} did not start its DevTools endpoint")
        time.sleep(0.2)
    yield int(port_file.read_text().split()[0])
    proc.kill()
    proc.wait(timeout=30)


@pytest.fixture(scope="module")
def server():
    """derain-server with the shipped models and the page on."""
    with running_server(["--model", str(REPO / "models" / "derain.onnx"), "--workers", "2"]) as (url, _):
        yield url


@contextmanager
def open_page(port: int, url: str) -> Iterator[DevTools]:
    """A new tab on ``url``, driven over its DevTools socket; waits until the page has loaded."""
    request = urllib.request.Request(f"http://127.0.0.1:{port}/json/new?{url}", method="PUT")
    with urllib.request.urlopen(request, timeout=30) as response:
        target = json.loads(response.read())
    with websockets_sync.connect(target["webSocketDebuggerUrl"], max_size=None, open_timeout=30) as ws:
        page = DevTools(ws)
        page.wait_for("document.readyState === 'complete' && !!window.derainDemo", "the page loaded")
        yield page


def stream_results(url: str, frames: list[bytes]) -> list[dict]:
    """What `/stream` answers for these frames, in order (policy all: nothing dropped)."""
    ws_url = url.replace("http://", "ws://") + "/stream?policy=all&format=jpeg"
    answers = []
    with websockets_sync.connect(ws_url, max_size=None, open_timeout=30) as ws:
        for frame in frames:
            ws.send(frame)
            info = json.loads(ws.recv(timeout=PATIENCE_S))
            if "error" not in info:
                ws.recv(timeout=PATIENCE_S)  # the derained image
            answers.append(info)
    return answers


CANVAS_STATS = """(() => {
  const read = (id) => { const c = document.getElementById(id);
    const t = document.createElement('canvas'); t.width = 256; t.height = 256;
    t.getContext('2d').drawImage(c, 0, 0, 256, 256); return t.getContext('2d').getImageData(0, 0, 256, 256).data; };
  const a = read('input'), b = read('derained');
  let sum = 0, sumSq = 0, diff = 0, opaque = 0;
  for (let i = 0; i < b.length; i += 4) {
    const v = (b[i] + b[i + 1] + b[i + 2]) / 3; sum += v; sumSq += v * v; opaque += b[i + 3] > 0;
    diff += Math.abs(a[i] - b[i]) + Math.abs(a[i + 1] - b[i + 1]) + Math.abs(a[i + 2] - b[i + 2]);
  }
  const n = b.length / 4, mean = sum / n;
  return { mean, std: Math.sqrt(sumSq / n - mean * mean), opaque: opaque / n, mean_abs_diff: diff / (3 * n) };
})()"""


def test_the_page_plays_the_sample_and_shows_what_the_stream_computes(chromium, server, tmp_path):
    with open_page(chromium, f"{server}/demo?autoplay=sample") as page:
        page.call("Page.enable")
        page.wait_for("window.derainDemo && window.derainDemo.shown >= 4", "four derained frames")

        stats = page.eval(CANVAS_STATS)
        assert stats["opaque"] == 1.0 and stats["std"] > 5, f"the derained canvas is blank: {stats}"
        assert stats["mean_abs_diff"] > 1, f"the derained canvas equals the input: {stats}"

        # the counter advances while the sample plays
        before = int(page.eval("document.getElementById('frames').textContent"))
        page.wait_for(f"window.derainDemo.shown > {before + 2}", "the frame counter advance")

        # the numbers the page shows are /stream's for the same frames
        page.eval("document.getElementById('play').click()")  # pause, so the last result stays put
        time.sleep(1.0)
        results = [
            r for r in page.eval("window.derainDemo.results") if "sample" in r and r.get("sample") is not None
        ]
        assert results, "the page recorded no sample results"
        manifest = json.loads(urllib.request.urlopen(f"{server}/demo/sample.json", timeout=30).read())
        frames = [urllib.request.urlopen(server + u, timeout=30).read() for u in manifest["frames"]]
        expected = stream_results(server, frames)
        for r in results:
            want = expected[r["sample"]]
            assert abs(r["steering_raw_deg"] - want["steering_raw_deg"]) < 1e-3, (r, want)
            assert abs(r["steering_derained_deg"] - want["steering_derained_deg"]) < 1e-3, (r, want)
        last = results[-1]
        shown_raw = page.eval("document.getElementById('steer-raw').textContent")
        shown_derained = page.eval("document.getElementById('steer-derained').textContent")
        assert shown_raw == f"{last['steering_raw_deg']:.2f}°"
        assert shown_derained == f"{last['steering_derained_deg']:.2f}°"

        # a bad frame shows the server's error code in words
        bad = bytes([1, 2, 3, 4, 5, 6, 7, 8])
        code = stream_results(server, [bad])[0]["error"]["code"]
        page.eval(f"window.derainDemo.sendRaw(new Uint8Array({list(bad)}))")
        text = page.wait_for(
            f"(t => t.includes('{code}') && t)(document.getElementById('errors').textContent)",
            f"the error {code}",
        )
        assert "frame refused" in text

        # the whole frame: the derained canvas takes the input's own size
        page.eval(
            "(s => { s.value = 'full'; s.dispatchEvent(new Event('change')); })(document.getElementById('size'))"
        )
        page.wait_for("document.getElementById('conn').textContent.includes('whole frame')", "size full")
        shown = int(page.eval("window.derainDemo.shown"))
        page.eval("document.getElementById('play').click()")  # play again
        page.wait_for(f"window.derainDemo.shown > {shown + 1}", "whole derained frames")
        sizes = page.eval(
            "['input', 'derained'].map(id => [document.getElementById(id).width, document.getElementById(id).height])"
        )
        assert sizes[0] == sizes[1] and sizes[0] != [256, 256], sizes

        shot = base64.b64decode(page.call("Page.captureScreenshot", format="png")["data"])
        assert shot[:8] == b"\x89PNG\r\n\x1a\n"
        (tmp_path / "live_page.png").write_bytes(shot)
        if os.environ.get("DERAIN_SCREENSHOT"):
            Path(os.environ["DERAIN_SCREENSHOT"]).write_bytes(shot)


def test_the_page_says_when_the_server_is_gone(chromium, tmp_path):
    """With nothing listening, the page shows a 'server gone' message instead of failing silently."""
    with running_server(["--model", str(REPO / "models" / "derain.onnx"), "--workers", "1"]) as (url, proc):
        with open_page(chromium, f"{url}/demo") as page:
            page.wait_for(
                "document.getElementById('conn').textContent.startsWith('connected')", "a connection"
            )
            proc.kill()
            proc.wait(timeout=30)
            text = page.wait_for(
                "(t => t.includes('server gone') && t)(document.getElementById('errors').textContent)",
                "'server gone'",
            )
            assert "server gone" in text


def test_the_page_says_when_the_server_is_full_and_keeps_few_frames_unanswered(chromium):
    """With every stream taken the page says the server is busy (a browser cannot read the 503);
    under `policy=all` on a one-worker server slower than the sample's frame rate, the page waits
    for answers instead of queueing frames without end."""
    args = ["--model", str(REPO / "models" / "derain.onnx"), "--workers", "1", "--max-streams", "1"]
    with running_server(args) as (url, _):
        stream_url = url.replace("http://", "ws://") + "/stream"
        with websockets_sync.connect(stream_url, open_timeout=30):  # the only place
            with open_page(chromium, f"{url}/demo") as page:
                text = page.wait_for(
                    "(t => t.includes('could not open') && t)(document.getElementById('errors').textContent)",
                    "'could not open the stream'",
                )
                assert "busy" in text
        with open_page(chromium, f"{url}/demo") as page:
            page.wait_for(
                "document.getElementById('conn').textContent.startsWith('connected')", "a connection"
            )
            page.eval(
                "(s => { s.value = 'all'; s.dispatchEvent(new Event('change')); })(document.getElementById('policy'))"
            )
            page.wait_for("document.getElementById('conn').textContent.includes('policy all')", "policy all")
            page.eval("document.getElementById('src-sample').click()")
            page.wait_for("window.derainDemo.shown >= 1", "a derained frame")
            # a camera far faster than one worker derains: 200 frames/s
            page.eval("window.derainDemo.sampleFps = 200; start()")
            page.wait_for("window.derainDemo.shown >= 4", "more derained frames")
            most = 0
            for _ in range(20):
                most = max(most, page.eval("window.derainDemo.sentCount - window.derainDemo.nextUnanswered"))
                time.sleep(0.1)
            sent, shown = page.eval("[window.derainDemo.sentCount, window.derainDemo.shown]")
            # one worker: the server's window of a stream is 2 frames
            assert most <= 2, f"{most} frames waited for an answer at once"
            assert sent - shown <= 2, (sent, shown)
