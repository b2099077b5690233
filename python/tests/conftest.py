"""Shared fixtures: the canonical contracts, and one tiny recording per test session."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="session")
def contracts() -> dict[str, dict]:
    """The canonical contracts: from the Rust core when the bindings are built, else the JSON of
    docs/contract.md (the same text the core is written against)."""
    try:
        from derain import contract

        return {kind: contract.default_contract(kind) for kind in ("derain", "steering")}
    except ImportError:
        text = (REPO / "docs" / "contract.md").read_text()
        blocks = [json.loads(b) for b in re.findall(r"```json\n(.*?)```", text, re.S)]
        return {b["kind"]: b for b in blocks if "kind" in b}


@pytest.fixture(scope="session")
def tiny_recording(tmp_path_factory) -> Path:
    """The generator's ``tiny`` preset (6 frames per town, three weathers), rendered once per session."""
    from derain.sim.generate import generate

    root = tmp_path_factory.mktemp("recording") / "tiny"
    generate(root, preset="tiny", workers=2, progress=False)
    return root
