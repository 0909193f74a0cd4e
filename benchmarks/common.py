"""Helpers shared by the benchmarks: the real data folder, a results table, peak memory, and
the CPU time the host took from this virtual machine."""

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


def cpu_times() -> tuple[float, float]:
    """(total, stolen) CPU seconds of all cores since boot, from /proc/stat (Linux; zeros
    elsewhere). Steal is time the hypervisor gave to other guests while ours wanted to run."""
    try:
        fields = Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]
    except OSError:
        return 0.0, 0.0
    ticks = [int(v) for v in fields[:8]]
    hz = os.sysconf("SC_CLK_TCK")
    return sum(ticks) / hz, ticks[7] / hz


def steal_share(before: tuple[float, float], after: tuple[float, float]) -> float:
    """Stolen share of all CPU time between two `cpu_times()` readings (0 … 1)."""
    total = after[0] - before[0]
    return (after[1] - before[1]) / total if total > 0 else 0.0


def print_table(title: str, rows: list[tuple[str, str, str, str]]) -> None:
    """One table: case, ours, reference, ratio."""
    header = ("case", "ours", "reference", "ratio")
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(4)]
    print(f"\n{title}")
    for row in [header, tuple("-" * w for w in widths), *rows]:
        print("  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=True)))
