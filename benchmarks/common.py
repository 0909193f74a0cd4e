"""Helpers shared by the benchmarks: the real data folder, a results table, peak memory."""

from __future__ import annotations

import os
import resource
from pathlib import Path

SHARED_DATA = Path(
    os.environ.get("MOLLSVC_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data")
)


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far, MiB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def print_table(title: str, rows: list[tuple[str, str, str, str]]) -> None:
    """One table: case, ours, reference, ratio."""
    header = ("case", "ours", "reference", "ratio")
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(4)]
    print(f"\n{title}")
    for row in [header, tuple("-" * w for w in widths), *rows]:
        print("  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=True)))
