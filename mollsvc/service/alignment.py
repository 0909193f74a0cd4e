"""The misalignment search of a mission, in parts that separate workers can compute.

The examples are the mission's ledger (one per cell, unit weight) frozen when the search
starts; shifts are searched around the mission's current offset, so the result's
`best_offset_m` is the absolute offset (east, north metres) to apply. Features are the raw
int8 stack values read through the paging cache (exact: value = q/127, `quantum`).

The model that scores a shift: "pooled" (the default where the feature set has mixture
memberships) — the shared linear model plus each component's deviation, an example's
component read at its shifted cell — or "linear", the model on the mission's bands as
first proposed; either with the mission's alpha, σ_l and σ_g, unit weight per example and
a prior mean of 0, whatever the mission's learner. Measured (README): on the bundled
scene the linear model's shift missed the imposed one by 1.2 m east, the pooled one's by
0.05 m.

Splitting: with the "runs" (default) and "fft" methods every part computes all shifts for
a slice of the examples (the frozen ledger is in cell order, so a slice is a band of rows;
cost follows the examples' windows); with "gather" every part computes a block of shifts
for all examples (cost follows the shifts). Parts combine exactly (`combine_shift_stats`).
"""

from __future__ import annotations

import io
import itertools
import math
from dataclasses import dataclass

import numpy as np
from rasterio.windows import Window

from mollsvc.alignment import (
    DEFAULT_METHOD,
    METHODS,
    MODELS,
    AlignmentResult,
    ShiftGrid,
    ShiftStats,
    alignment_from_stats,
    combine_shift_stats,
    shift_statistics,
)
from mollsvc.errors import InvalidParameters
from mollsvc.learning import FeatureMap
from mollsvc.plots import png_figure
from mollsvc.service.features import FEATURE_SCALE, feature_layer_name
from mollsvc.service.missions import MissionService, shift_cells
from mollsvc.store.missions import pack_arrays, unpack_arrays
from tiles.encode import encode_geotiff

EXAMPLES_PER_PART = 200_000  # ≈0.2 s of "runs" work per part: more would be job overhead
SHIFTS_PER_PART = 256
MAX_PARTS = 16


@dataclass(frozen=True)
class AlignmentRequest:
    """extent_m: search ±extent_m east and north; step_m: the step (None: one cell);
    method: "runs", "fft", "gather" or "auto" (the measured fastest, "runs"); model:
    "linear", "pooled" or "auto" (pooled where the features have mixture memberships)."""

    extent_m: float = 6.3
    step_m: float | None = None
    method: str = "auto"
    model: str = "auto"

    def resolved_model(self, fmap: FeatureMap) -> str:
        """The model for a mission of these features (`FeatureMap`)."""
        if self.model != "auto" and self.model not in MODELS:
            raise InvalidParameters(f"model must be auto or one of {', '.join(MODELS)}")
        if self.model == "pooled" and not len(fmap.clusters):
            raise InvalidParameters(
                "the pooled model needs mixture membership bands among the mission's features"
            )
        if self.model == "auto":
            return "pooled" if len(fmap.clusters) else "linear"
        return self.model

    def grid(self, resolution: float) -> ShiftGrid:
        try:
            return ShiftGrid.from_metres(resolution, self.extent_m, self.step_m)
        except ValueError as exc:
            raise InvalidParameters(str(exc)) from None

    @property
    def resolved_method(self) -> str:
        if self.method != "auto" and self.method not in METHODS:
            raise InvalidParameters(f"method must be auto or one of {', '.join(METHODS)}")
        return DEFAULT_METHOD if self.method == "auto" else self.method


def freeze_examples(service: MissionService, mission_id: str) -> dict[str, np.ndarray]:
    """The mission's examples now: vehicle-frame cells (m,) int64 and labels y (m,)."""
    record = service.mission(mission_id)
    rows = service.missions.all_rows(mission_id)
    if not len(rows):
        raise InvalidParameters(f"mission {record.id} has no examples to align")
    return {"cells": rows.cells, "y": rows.y, "version": np.int64(record.version)}


def plan_parts(n_examples: int, grid: ShiftGrid, method: str) -> list[dict]:
    """Part descriptions: slices of the examples (runs, fft) or blocks of shifts (gather)."""
    if method in ("runs", "fft"):
        n = max(1, min(MAX_PARTS, math.ceil(n_examples / EXAMPLES_PER_PART)))
        edges = np.linspace(0, n_examples, n + 1).astype(int)
        return [{"examples": [int(a), int(b)]} for a, b in itertools.pairwise(edges)]
    n = max(1, min(MAX_PARTS, math.ceil(grid.size / SHIFTS_PER_PART)))
    edges = np.linspace(0, grid.size, n + 1).astype(int)
    return [{"shifts": [int(a), int(b)]} for a, b in itertools.pairwise(edges)]


def part_statistics(
    service: MissionService,
    mission_id: str,
    examples: dict[str, np.ndarray],
    grid: ShiftGrid,
    method: str,
    part: dict,
    model: str = "linear",
) -> ShiftStats:
    """The statistics of one part (see `plan_parts`) for `model` (resolved, one of MODELS)."""
    record = service.mission(mission_id)
    scene = service.scenes.open(record.scene)
    reader = scene.reader(feature_layer_name(record.featureset_id))
    # the evidence of a shift is `model`'s on the mission's bands, whatever its learner
    fmap = service.feature_map(record)
    bands = fmap.bands
    d_row, d_col = shift_cells(record.offset_x, record.offset_y, scene.grid.resolution)
    rows, cols = np.divmod(examples["cells"], scene.grid.width)
    y = examples["y"]
    a, b = part.get("examples", [0, len(y)])
    shifts = np.arange(*part["shifts"]) if "shifts" in part else None

    def read_window(row0: int, col0: int, height: int, width: int) -> np.ma.MaskedArray:
        stored = reader.read(Window(col0, row0, width, height))
        values = np.ma.getdata(stored).astype(np.float64) * FEATURE_SCALE
        mask = np.ma.getmaskarray(stored)
        return np.ma.MaskedArray(values[bands], mask=mask[bands])

    return shift_statistics(
        read_window,
        rows[a:b] + d_row,
        cols[a:b] + d_col,
        y[a:b],
        grid,
        shift_indices=shifts,
        method=method,
        quantum=FEATURE_SCALE,
        groups=fmap.clusters if model == "pooled" else None,
    )


def stats_bytes(stats: ShiftStats) -> bytes:
    """One part's statistics as an npz blob (the job stores it with the chunk)."""
    return pack_arrays(
        {
            "indices": stats.indices,
            "G": stats.G,
            "b": stats.b,
            "yy": np.float64(stats.yy),
            "n": np.float64(stats.n),
            "n_dropped": np.int64(stats.n_dropped),
        }
    )


def stats_from_bytes(blob: bytes) -> ShiftStats:
    z = unpack_arrays(blob)
    return ShiftStats(
        z["indices"], z["G"], z["b"], float(z["yy"]), float(z["n"]), int(z["n_dropped"])
    )


def finish_alignment(
    service: MissionService,
    mission_id: str,
    grid: ShiftGrid,
    method: str,
    parts: list[ShiftStats],
) -> AlignmentResult:
    """The search's result from every part's statistics, under the mission's prior."""
    record = service.mission(mission_id)
    hyper = service.hyper(record)
    alpha = np.asarray(hyper.alpha, np.float64)
    noise_var = hyper.sigma_l**2 + hyper.sigma_g**2
    try:
        stats = combine_shift_stats(parts)
    except ValueError as exc:
        raise InvalidParameters(str(exc)) from None
    if stats.grouped and alpha.ndim and alpha.size != stats.b.shape[2] * (stats.b.shape[1] + 1):
        raise InvalidParameters(
            "the pooled model needs one alpha, or one per pooled weight: search with the linear "
            "model"
        )
    try:
        return alignment_from_stats(grid, stats, alpha, noise_var, method)
    except ValueError as exc:
        raise InvalidParameters(str(exc)) from None


def result_json(result: AlignmentResult, base: tuple[float, float]) -> dict:
    """The result as JSON: offsets absolute (base + shift) and relative, the surface."""
    e, n = result.best.east_m, result.best.north_m
    ge, gn = result.best_on_grid.east_m, result.best_on_grid.north_m
    grid = result.grid
    return {
        "best_offset_m": [round(base[0] + e, 4), round(base[1] + n, 4)],
        "best_offset_on_grid_m": [round(base[0] + ge, 4), round(base[1] + gn, 4)],
        "shift_m": [round(e, 4), round(n, 4)],
        "searched_around_m": list(base),
        "gain_nats": result.gain_nats,
        # a peak on the border of the grid says "search wider", not "found"
        "peak_on_border": bool(max(map(abs, result.best_cells)) >= grid.margin > 0),
        "n_examples": result.n_examples,
        "n_dropped": result.n_dropped,
        "method": result.method,
        "model": result.model,
        "grid": {
            "extent_m": grid.margin * grid.resolution,
            "step_m": grid.step_m,
            "shape": list(grid.shape),
            "axes": "rows: north from +extent down to -extent; cols: east from -extent",
        },
        "surface": np.round(result.surface, 4).tolist(),
    }


def surface_geotiff(result: AlignmentResult) -> bytes:
    """The evidence surface (nats) as a float32 GeoTIFF in offset space: x = east shift,
    y = north shift (metres), pixel = one grid step; no CRS (not a place on Earth)."""
    from affine import Affine

    grid = result.grid
    half = grid.step_m / 2
    extent = grid.margin * grid.resolution
    transform = Affine(grid.step_m, 0, -extent - half, 0, -grid.step_m, extent + half)
    surface = result.surface.astype(np.float32)[None]
    return encode_geotiff(
        surface, np.zeros(result.surface.shape, bool), None, transform, ["log_evidence"]
    )


def surface_png(result: AlignmentResult, base: tuple[float, float]) -> bytes:
    """A plot of the evidence surface with the best shift marked (PNG)."""
    grid = result.grid
    extent = grid.margin * grid.resolution
    half = grid.step_m / 2
    buf = io.BytesIO()
    with png_figure(buf, (5.2, 4.4)) as (fig, ax):
        image = ax.imshow(
            result.surface - result.surface.max(),
            extent=(-extent - half, extent + half, -extent - half, extent + half),
            origin="upper",
            cmap="viridis",
        )
        ax.plot([result.best.east_m], [result.best.north_m], "r+", ms=14, mew=2, label="best")
        ax.plot([0], [0], "wx", ms=8, mew=2, label="current offset")
        ax.set_xlabel("east shift (m)")
        ax.set_ylabel("north shift (m)")
        ax.set_title(
            f"log evidence − max (nats); best ({base[0] + result.best.east_m:.2f}, "
            f"{base[1] + result.best.north_m:.2f}) m",
            fontsize=9,
        )
        ax.legend(loc="lower right", fontsize=8)
        fig.colorbar(image, ax=ax, label="nats")
    return buf.getvalue()


def align_mission(
    service: MissionService, mission_id: str, request: AlignmentRequest | None = None
) -> tuple[AlignmentResult, tuple[float, float]]:
    """The whole search in this process (the job runs the same parts on workers): the
    result and the offset it searched around (east, north m)."""
    request = request or AlignmentRequest()
    record = service.mission(mission_id)
    grid = request.grid(service.scenes.open(record.scene).grid.resolution)
    method = request.resolved_method
    model = request.resolved_model(service.feature_map(record))
    examples = freeze_examples(service, mission_id)
    parts = [
        part_statistics(service, mission_id, examples, grid, method, part, model)
        for part in plan_parts(len(examples["y"]), grid, method)
    ]
    result = finish_alignment(service, mission_id, grid, method, parts)
    return result, (record.offset_x, record.offset_y)
