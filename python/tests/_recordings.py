"""Copies of the tiny recording with something taken out, for the refusal tests."""

from __future__ import annotations

import json
import shutil
from pathlib import Path


def copy_without_test_angles(recording: Path, dest: Path, rows: slice = slice(None)) -> Path:
    """``recording`` copied to ``dest`` with the test town's steering angles blanked in ``rows`` of
    its frames.csv ("no angle", as rainify writes for real footage); returns that frames.csv."""
    shutil.copytree(recording, dest)
    town = json.loads((dest / "meta.json").read_text())["splits"]["test"][0]
    csv_path = dest / town / "frames.csv"
    header, *lines = csv_path.read_text().splitlines()
    column = header.split(",").index("steering_wheel_deg")
    rows_cells = [line.split(",") for line in lines]
    for cells in rows_cells[rows]:
        cells[column] = ""
    csv_path.write_text("\n".join([header, *(",".join(c) for c in rows_cells)]) + "\n")
    return csv_path
