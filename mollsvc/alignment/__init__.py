"""The misalignment search: the learner's evidence for every shift of imagery against
vehicle positions, from sufficient statistics of all shifts at once (pure arrays)."""

from mollsvc.alignment.search import (
    DEFAULT_EXTENT_M,
    DEFAULT_METHOD,
    METHODS,
    MODELS,
    AlignmentOffset,
    AlignmentResult,
    ReadWindow,
    ShiftGrid,
    ShiftStats,
    alignment_from_stats,
    combine_shift_stats,
    pooled_statistics,
    refine_peak,
    search_alignment,
    shift_statistics,
)

__all__ = [
    "DEFAULT_EXTENT_M",
    "DEFAULT_METHOD",
    "METHODS",
    "MODELS",
    "AlignmentOffset",
    "AlignmentResult",
    "ReadWindow",
    "ShiftGrid",
    "ShiftStats",
    "alignment_from_stats",
    "combine_shift_stats",
    "pooled_statistics",
    "refine_peak",
    "search_alignment",
    "shift_statistics",
]
