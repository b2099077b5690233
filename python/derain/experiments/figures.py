"""Helpers the experiment reports share: image grids, and atomic writing of PNG and text files.

matplotlib runs on its non-interactive Agg backend, so figures render on a headless machine.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from derain.files import atomic_write, atomic_write_text


def pyplot():
    """matplotlib's pyplot on the Agg backend (imported on first use: it is slow to import)."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def write_text(path: Path, text: str) -> Path:
    """Write a report file whole (:mod:`derain.files`), so a reader never sees half a table."""
    return atomic_write_text(path, text)


def save_figure(fig, path: Path, dpi: int = 110) -> Path:
    """Write a figure as PNG via a temporary file and a rename, then close it."""
    try:
        return atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=dpi, bbox_inches="tight"))
    finally:
        pyplot().close(fig)


def image_grid(
    rows: Sequence[Sequence[np.ndarray]],
    path: Path,
    column_titles: Sequence[str] | None = None,
    row_titles: Sequence[str] | None = None,
    cell_titles: Sequence[Sequence[str]] | None = None,
    title: str | None = None,
    cell_inches: float = 2.3,
) -> Path:
    """A grid of (H, W, 3) uint8 images, one list per row, with optional titles; saved as PNG."""
    plt = pyplot()
    n_rows, n_cols = len(rows), max(len(r) for r in rows)
    fig, axes = plt.subplots(
        n_rows, n_cols, figsize=(cell_inches * n_cols, cell_inches * n_rows + 0.3), squeeze=False
    )
    for i, row in enumerate(rows):
        for j in range(n_cols):
            ax = axes[i][j]
            ax.set_xticks([])
            ax.set_yticks([])
            if j >= len(row):
                ax.axis("off")
                continue
            ax.imshow(row[j])
            label = []
            if i == 0 and column_titles is not None:
                label.append(column_titles[j])
            if cell_titles is not None and cell_titles[i][j]:
                label.append(cell_titles[i][j])
            if label:
                ax.set_title("\n".join(label), fontsize=8)
            if j == 0 and row_titles is not None:
                ax.set_ylabel(row_titles[i], fontsize=9)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)
