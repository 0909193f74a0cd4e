"""PNG plots of results (matplotlib, headless): the one place that sets up a figure."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO


@contextmanager
def png_figure(target: Path | BinaryIO, figsize: tuple[float, float]) -> Iterator[tuple]:
    """(figure, axes) to draw on; written to `target` (a path or a binary file) as PNG at
    110 dpi when the block ends, then closed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=figsize, dpi=110)
    try:
        yield fig, ax
        fig.tight_layout()
        fig.savefig(target, format="png")
    finally:
        plt.close(fig)
