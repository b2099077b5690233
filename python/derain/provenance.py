"""Facts about how an artefact was made, for provenance records (the git commit, a UTC timestamp)."""

from __future__ import annotations

import subprocess
from datetime import datetime, timezone
from pathlib import Path


def git_commit(cwd: Path | None = None) -> str:
    """The short commit of the working tree, with ``-dirty`` when tracked files are modified;
    ``"unknown"`` outside a git checkout (e.g. an installed wheel)."""
    cwd = cwd or Path(__file__).resolve().parent
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=cwd, capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=cwd,
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return f"{commit}-dirty" if dirty else commit


def utc_now() -> str:
    return datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
