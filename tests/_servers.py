"""Helpers shared by the end-to-end tests: build a workspace binary, run derain-server on an
ephemeral 127.0.0.1 port and read the address it reports."""

from __future__ import annotations

import json
import re
import subprocess
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def cargo_binary(name: str) -> Path:
    """Builds the binary (a no-op when up to date) and returns its path in cargo's target folder.

    It is built the way ``cargo test`` builds it (``cargo test --no-run``: the workspace's default
    members with their dev-dependencies), not with ``cargo build -p``: the dev-dependencies turn on
    features in crates tract depends on, and a build with a different feature set compiles tract
    once more (about eight minutes on two cores). After ``scripts/test.sh``'s ``cargo test`` this is
    a no-op; ``cargo test`` puts the workspace's binaries in the same target folder."""
    subprocess.run(["cargo", "test", "-q", "--no-run"], cwd=REPO, check=True)
    meta = subprocess.run(
        ["cargo", "metadata", "--format-version", "1", "--no-deps"],
        cwd=REPO,
        check=True,
        capture_output=True,
        text=True,
    )
    return Path(json.loads(meta.stdout)["target_directory"]) / "debug" / name


@contextmanager
def running_server(args: list[str]) -> Iterator[tuple[str, subprocess.Popen]]:
    """derain-server with ``args`` (plus an ephemeral address); yields its base URL and process."""
    binary = cargo_binary("derain-server")
    proc = subprocess.Popen(
        [str(binary), *args, "--addr", "127.0.0.1:0"],
        stderr=subprocess.PIPE,
        text=True,
        env={"RUST_LOG": "info", "PATH": "/usr/bin:/bin"},
    )
    address: list[str] = []
    ready = threading.Event()

    def read_log() -> None:  # keep draining stderr so the server never blocks on a full pipe
        assert proc.stderr is not None
        for line in proc.stderr:
            found = re.search(r"addr=(127\.0\.0\.1:\d+)", line)
            if found and not address:
                address.append(found.group(1))
                ready.set()

    threading.Thread(target=read_log, daemon=True).start()
    try:
        if not ready.wait(timeout=120):
            pytest.fail("derain-server did not report its address")
        yield f"http://{address[0]}", proc
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)
