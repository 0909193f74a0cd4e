"""Misalignment search: the log evidence of the learner for every shift of imagery vs vehicle.

Imagery and vehicle positions can be offset by metres (DESIGN.md §2). For a shift s the
features of example i are read at imagery cell c_i + s; the Bayesian linear regression's
closed-form log evidence of the examples under each s on a grid is the *evidence surface*;
its argmax, refined below a cell, is the offset to apply to the mission.

Frames and signs. An offset is (east, north) metres added to vehicle positions to find the
imagery, the mission's convention: a cell shift (Δrow, Δcol) is east = Δcol·res,
north = -Δrow·res (north positive = row decreasing), so `shift_cells(east, north, res)` of the
mission service maps a grid offset back to exactly its cell shift.

The grid. Shifts are whole cells: a mission reads the nearest imagery cell of an offset, so
an offset between cells has the evidence of its nearest cell and a finer grid only repeats
values. `step_m` is rounded to a whole number of cells (at least one; the grid reports the
step it uses); `extent_m` bounds |east| and |north|. Sub-cell precision comes from fitting a
quadratic to the 3×3 neighbourhood of the peak.

The statistics. Examples are cells with unit weight; any example whose shifted features
have no data at some shift of the grid is dropped for all shifts (evidences are comparable
only over one example set), and counted. Then n and yy are the same for every shift, and
G_s = Σ_i x(c_i + s) x(c_i + s)ᵀ, b_s = Σ_i y_i x(c_i + s) are computed for all shifts by
one of three methods, per spatial chunk of examples (so a long path never needs its whole
bounding box in memory; a chunk holds whole runs, below):

- "runs": per chunk, the examples' runs (consecutive cells of a row). Over a run [c0, c1)
  of a row, Σ_c F(c + s) of a feature product F = x_j x_l at shift s is P(c1 + Δcol) -
  P(c0 + Δcol) on the shifted row, P the row's prefix sums of F, so G costs
  (steps × shifts × k(k+1)/2) adds, two steps per run whatever its length; b (y differs per
  example) is the k feature maps' FFT correlation with the Σy map, as in "fft".
- "fft": per chunk, cross-correlate the example-count map with every feature-product map
  x_j x_l and the Σy map with every feature map (rfft2 at the window size, inverse only at
  the wanted lags). Cost grows with the window area and k², not with the number of shifts.
- "gather": per block of shifts, gather X_s and form X_sᵀX_s, X_sᵀy by batched matmul.
  Cost grows with (shifts × examples × k²); suits a small block of shifts on one worker.

With `quantum` (the feature stack stores value = q · quantum, q an int8; pass 1/127) all
three work on the integers q, so G is exact ("runs" sums them in int32 while a chunk's
Σ n · q_max² < 2³¹, else in float64; "fft" rounds its correlations to the integers they are;
"gather" sums integer products in float64) and is scaled by quantum² at the end.

Measured (benchmarks/bench_alignment.py: real Dubai features, k = 20, 37×37 shifts, 75,334
examples in a 24 m swath, 2 shared cores, three runs): "runs" 0.13–0.14 s, "fft" 0.55–0.62 s,
"gather" 5.2–5.4 s; a refit per shift (gather, `SufficientStats.learn`, `log_evidence`)
23 s through `RasterReader.gather` (35 s in a busier run), 10.5–12 s with the stack in
memory — "runs" is 161–248× and 75–87× faster and is the default, "fft" 41–56× and 18–20×,
"gather" 2–6×. "runs" spends ~50 ms in G (37 M row prefix products, then 220 adds for each
of 1,442 steps × 1,369 shifts) and ~45 ms in b's 21 rfft2 per chunk, the rest in reading and
checking windows; "fft" in 230 forward and (pruned) inverse rfft2 per chunk over windows ~3×
the examples' area (a swath is narrow against the ±M margin); "gather" in the S·m·k gather
and the S·m·k² products. Grouped by 12 components (the pooled model, 260 weights), "runs"
takes 1.98 s against 144 s for a refit per shift in memory (73×): 12 passes and a
260-weight Cholesky per shift.

Splitting the work over processes: statistics are additive over disjoint example sets and
can be concatenated over disjoint blocks of shifts (`combine_shift_stats`). Validity is
decided per example over the whole grid, so either split keeps the example set consistent.
With "runs" and "fft" split the examples (each part costs its windows; slices of examples
sorted by cell are bands of rows, each cutting at most one run); with "gather" split the
shifts (`shift_indices`; "runs" and "fft" compute only the grid rows of the shifts asked for, but a
part still reads, transforms and prefix-sums its whole windows). Threads: the FFTs follow
`scipy.fft.set_workers` (default 1), the matmuls BLAS (threadpoolctl); the caller sets both.
The "runs" kernel is single-threaded (in a thread beside the FFTs, each ran ~1.8× slower on
the 2 shared cores: no gain).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mollsvc.alignment.kernels import (
    WORK_ELEMENTS,
    fft_stats,
    gather_stats,
    runs_stats,
    split_chunks,
    valid_at_every_shift,
    window_arrays,
)
from mollsvc.learning.evidence import log_evidence

ReadWindow = Callable[[int, int, int, int], np.ma.MaskedArray]
"""read_window(row0, col0, height, width) -> (k, height, width) masked float64 feature values
of that window of the scene grid (masked where no data, including outside the scene)."""

Progress = Callable[[float, str], None]

METHODS = ("runs", "fft", "gather")
DEFAULT_METHOD = "runs"
DEFAULT_EXTENT_M = 6.3
MODELS = ("linear", "pooled")
"""What scores a shift: the linear model on the features, or the `pooled` model (shared
weights and each mixture component's deviation), from statistics grouped by component."""
DEFAULT_CHUNK_CELLS = 256
"""Longest side (cells) of a chunk's bounding box: with the margin, bounds a window's size."""
MAX_SHIFTS = 201 * 201


def _check_positive(name: str, metres: float) -> None:
    if not (math.isfinite(metres) and metres > 0):
        raise ValueError(f"{name} must be a finite length > 0 m, got {metres}")


@dataclass(frozen=True)
class AlignmentOffset:
    """An alignment offset: east, north (metres, scene CRS axes) added to vehicle positions
    to find the imagery."""

    east_m: float
    north_m: float


@dataclass(frozen=True)
class ShiftGrid:
    """A square lattice of whole-cell shifts (Δrow, Δcol) = (i·step_cells, j·step_cells),
    |i|, |j| <= n_steps, on a scene grid of `resolution` metres per cell.

    Shifts are numbered row-major over `shape` = (2n+1, 2n+1): index (i + n)·(2n+1) + (j + n);
    axis 0 runs south (Δrow increasing, north decreasing), axis 1 east, like the raster.
    """

    resolution: float
    step_cells: int
    n_steps: int

    def __post_init__(self) -> None:
        _check_positive("resolution", self.resolution)
        if self.step_cells < 1 or self.n_steps < 0:
            raise ValueError("need step_cells >= 1 and n_steps >= 0")
        if self.size > MAX_SHIFTS:
            raise ValueError(
                f"{self.size} shifts; at most {MAX_SHIFTS}: use a smaller extent or a larger step"
            )

    @classmethod
    def from_metres(
        cls, resolution: float, extent_m: float = DEFAULT_EXTENT_M, step_m: float | None = None
    ) -> ShiftGrid:
        """Shifts within ±extent_m (east and north) at step_m (default: one cell), the step
        rounded to a whole number of cells (at least 1)."""
        _check_positive("resolution", resolution)
        if not (math.isfinite(extent_m) and extent_m >= 0):
            raise ValueError(f"extent_m must be finite and >= 0 m, got {extent_m}")
        step_m = resolution if step_m is None else step_m
        _check_positive("step_m", step_m)
        step_cells = max(1, round(step_m / resolution))
        n_steps = math.floor(extent_m / (step_cells * resolution) + 1e-9)
        return cls(float(resolution), step_cells, n_steps)

    @property
    def shape(self) -> tuple[int, int]:
        """(ny, nx) of the evidence surface."""
        side = 2 * self.n_steps + 1
        return side, side

    @property
    def size(self) -> int:
        """Number of shifts S."""
        return (2 * self.n_steps + 1) ** 2

    @property
    def step_m(self) -> float:
        """The step used (metres)."""
        return self.step_cells * self.resolution

    @property
    def margin(self) -> int:
        """Largest |Δrow| or |Δcol| (cells)."""
        return self.n_steps * self.step_cells

    @property
    def offsets(self) -> NDArray[np.int64]:
        """The cell offsets along one axis (2n+1,), ascending."""
        return np.arange(-self.n_steps, self.n_steps + 1, dtype=np.int64) * self.step_cells

    @property
    def zero_index(self) -> int:
        """Index of the zero shift."""
        return self.size // 2

    def cells(
        self, indices: ArrayLike | None = None
    ) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """(Δrow, Δcol) (B,) of shifts `indices` (default all)."""
        idx = self.indices(indices)
        i, j = np.divmod(idx, self.shape[1])
        return self.offsets[i], self.offsets[j]

    def metres(self, indices: ArrayLike | None = None) -> tuple[NDArray, NDArray]:
        """(east, north) metres (B,) of shifts `indices` (default all)."""
        d_row, d_col = self.cells(indices)
        return d_col * self.resolution, -d_row * self.resolution

    def offset_at(self, i: float, j: float) -> AlignmentOffset:
        """The offset at (possibly fractional) surface position (i, j)."""
        east = (j - self.n_steps) * self.step_m
        north = -(i - self.n_steps) * self.step_m
        return AlignmentOffset(float(east), float(north))

    def indices(self, indices: ArrayLike | None = None) -> NDArray[np.int64]:
        """Shift indices as sorted int64 (B,), checked to be in range and distinct."""
        if indices is None:
            return np.arange(self.size, dtype=np.int64)
        given = np.asarray(indices, dtype=np.int64).reshape(-1)
        idx = np.unique(given)
        if not len(idx) or idx[0] < 0 or idx[-1] >= self.size:
            raise ValueError(f"shift indices must be a non-empty subset of 0..{self.size - 1}")
        if len(idx) != len(given):
            raise ValueError("shift indices must be distinct")
        return idx


@dataclass(frozen=True)
class ShiftStats:
    """Data statistics of one example set under a block of shifts.

    indices (B,): shift indices of a `ShiftGrid`; G (B, k, k), b (B, k): Σ xxᵀ and Σ x y of
    the examples' features under each shift — or, grouped by mixture component, G (B, c, k,
    k) and b (B, c, k): those sums over the examples whose shifted cell's largest membership
    is component g (`shift_statistics(groups=…)`); yy = Σ y², n = number of examples (the
    same for every shift); n_dropped: examples left out because some shift of the grid reads
    no data.
    """

    indices: NDArray[np.int64]
    G: NDArray[np.float64]
    b: NDArray[np.float64]
    yy: float
    n: float
    n_dropped: int

    @property
    def grouped(self) -> bool:
        """Whether the sums are per mixture component (G (B, c, k, k))."""
        return self.G.ndim == 4

    def log_evidence(self, alpha: ArrayLike, noise_var: float) -> NDArray[np.float64]:
        """log p(y) (nats) under each shift (B,): one batched Cholesky.

        Ungrouped: the linear model on the features. Grouped: the `pooled` model (the
        features and each component's deviation, `mollsvc.learning.expansion`), whose data
        statistics per shift are assembled from the components' sums. alpha: prior
        precision, scalar or one per weight (k, or k + k·c pooled); noise_var: s² = σ_l² +
        σ_g² (ln cost²)."""
        B = len(self.indices)
        if not self.grouped:
            return log_evidence(
                self.G, self.b, np.full(B, self.yy), np.full(B, self.n), alpha, noise_var
            )
        # the pooled statistics of a block of shifts at a time: d² floats each
        _, c, k, _ = self.G.shape
        block = max(1, WORK_ELEMENTS // (k + k * c) ** 2)
        out = np.empty(B)
        for start in range(0, B, block):
            part = slice(start, min(start + block, B))
            G, b = pooled_statistics(self.G[part], self.b[part])
            n = len(G)
            out[part] = log_evidence(
                G, b, np.full(n, self.yy), np.full(n, self.n), alpha, noise_var
            )
        return out


def pooled_statistics(
    G: NDArray[np.float64], b: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The `pooled` design's G (B, d, d) and b (B, d), d = k + k·c, from the sums per
    component G (B, c, k, k), b (B, c, k). Weights in `FeatureMap` order: the k features,
    then feature j of component g at k + j·c + g. An example of component g has pooled
    features (x, x at the expert slots of g, 0 elsewhere), so the shared block is Σ_g G_g,
    the shared × expert block of g is G_g, and the expert blocks are block-diagonal."""
    B, c, k, _ = G.shape
    d = k + k * c
    pooled = np.zeros((B, d, d))
    for g in range(c):
        slots = k + np.arange(k) * c + g  # the expert weights of component g
        pooled[:, slots[:, None], slots[None, :]] = G[:, g]
    cross = np.moveaxis(G, 1, -1).reshape(B, k, k * c)  # [j, l·c + g] = G_g[j, l]
    pooled[:, :k, :k] = G.sum(axis=1)
    pooled[:, :k, k:] = cross
    pooled[:, k:, :k] = np.swapaxes(cross, 1, 2)
    shared = b.sum(axis=1)
    expert_b = np.swapaxes(b, 1, 2).reshape(B, k * c)  # [l·c + g] = b_g[l]
    return pooled, np.concatenate([shared, expert_b], axis=1)


def combine_shift_stats(parts: Iterable[ShiftStats]) -> ShiftStats:
    """One ShiftStats from parts computed on separate workers.

    Parts with the same shift indices are summed: they must hold disjoint example sets.
    Groups with disjoint indices are concatenated (sorted by index): they must hold the same
    example set (equal n and yy). Raises ValueError otherwise.
    """
    groups: dict[bytes, ShiftStats] = {}
    for part in parts:
        key = part.indices.tobytes()
        have = groups.get(key)
        groups[key] = part if have is None else _sum(have, part)
    if not groups:
        raise ValueError("no statistics to combine")
    blocks = list(groups.values())
    first = blocks[0]
    for block in blocks[1:]:
        if block.n != first.n or not math.isclose(block.yy, first.yy, rel_tol=1e-12):
            raise ValueError("blocks of shifts come from different example sets (n or Σy² differ)")
    indices = np.concatenate([blk.indices for blk in blocks])
    if len(np.unique(indices)) != len(indices):
        raise ValueError("blocks of shifts overlap without being the same block")
    order = np.argsort(indices)
    return ShiftStats(
        indices[order],
        np.concatenate([blk.G for blk in blocks])[order],
        np.concatenate([blk.b for blk in blocks])[order],
        first.yy,
        first.n,
        first.n_dropped,
    )


def _sum(a: ShiftStats, c: ShiftStats) -> ShiftStats:
    return ShiftStats(
        a.indices, a.G + c.G, a.b + c.b, a.yy + c.yy, a.n + c.n, a.n_dropped + c.n_dropped
    )


@dataclass(frozen=True)
class AlignmentResult:
    """Outcome of a misalignment search.

    surface (ny, nx): log evidence (nats) of each shift, laid out like `grid` (row i is
    Δrow = (i - n)·step, north decreasing down the rows); best: the refined offset;
    best_on_grid / best_cells: the grid argmax as an offset and as (Δrow, Δcol) cells;
    gain_nats: evidence at the grid argmax minus at zero shift; n_examples, n_dropped:
    examples used at every shift and those dropped; model: "linear", or "pooled" from
    statistics grouped by component.
    """

    grid: ShiftGrid
    surface: NDArray[np.float64]
    best: AlignmentOffset
    best_on_grid: AlignmentOffset
    best_cells: tuple[int, int]
    gain_nats: float
    n_examples: int
    n_dropped: int
    method: str
    model: str = "linear"


def _examples(
    rows: ArrayLike, cols: ArrayLike, y: ArrayLike
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64]]:
    rows_a, cols_a = np.asarray(rows).reshape(-1), np.asarray(cols).reshape(-1)
    y_a = np.asarray(y, dtype=np.float64).reshape(-1)
    if not (len(rows_a) == len(cols_a) == len(y_a)):
        raise ValueError(
            f"rows, cols and y must have one value per example; got {len(rows_a)}, "
            f"{len(cols_a)} and {len(y_a)}"
        )
    if not len(y_a):
        raise ValueError("no examples: the search needs at least one (row, col, y)")
    if not (np.issubdtype(rows_a.dtype, np.integer) and np.issubdtype(cols_a.dtype, np.integer)):
        raise ValueError("rows and cols must be integer cell indices")
    if not np.isfinite(y_a).all():
        raise ValueError("labels y (ln cost) must be finite")
    return rows_a.astype(np.int64), cols_a.astype(np.int64), y_a


def shift_statistics(
    read_window: ReadWindow,
    rows: ArrayLike,
    cols: ArrayLike,
    y: ArrayLike,
    grid: ShiftGrid,
    *,
    shift_indices: ArrayLike | None = None,
    method: str = DEFAULT_METHOD,
    quantum: float | None = None,
    shift_block: int | None = None,
    chunk_cells: int = DEFAULT_CHUNK_CELLS,
    progress: Progress | None = None,
    groups: ArrayLike | None = None,
) -> ShiftStats:
    """Statistics of examples (rows, cols, y) (m,) under shifts `shift_indices` of `grid`.

    rows, cols: scene cells of the examples (vehicle frame); y: their labels (ln cost), unit
    weight each. read_window: the only I/O, called once per chunk. method: one of METHODS;
    quantum: features are multiples of it (exact integer arithmetic), or None; shift_block:
    shifts gathered at once by "gather" (default: by memory); chunk_cells: longest side of a
    chunk's bounding box; progress(fraction, message) after each chunk; groups: the window
    bands (c,) that are mixture memberships — then the sums are per component, an example
    counting in the component of largest membership at its shifted cell (ties: the first),
    each computed by `method` on the window with the other components' cells zeroed.
    """
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; accepted: {', '.join(METHODS)}")
    members = None if groups is None else np.asarray(groups, np.int64).reshape(-1)
    if members is not None and not len(members):
        raise ValueError("groups must name at least one membership band")
    rows_a, cols_a, y_a = _examples(rows, cols, y)
    idx = grid.indices(shift_indices)
    margin = grid.margin
    chunks = split_chunks(rows_a, cols_a, margin, max(1, int(chunk_cells)))
    acc: list[NDArray[np.float64]] = []
    yy, n, done = 0.0, 0, 0
    for number, chunk in enumerate(chunks, 1):
        height, width = chunk.height + 2 * margin, chunk.width + 2 * margin
        window = read_window(chunk.row0 - margin, chunk.col0 - margin, height, width)
        if window.ndim != 3 or window.shape[1:] != (height, width):
            raise ValueError(
                f"read_window returned shape {window.shape}; expected (k, {height}, {width})"
            )
        if acc and window.shape[0] != acc[1].shape[-1]:
            raise ValueError(
                f"read_window returned {window.shape[0]} bands, then {acc[1].shape[-1]}"
            )
        if members is not None and members.max(initial=-1) >= window.shape[0]:
            raise ValueError(f"groups {members.tolist()} beyond the {window.shape[0]} bands")
        data, valid = window_arrays(window, quantum)
        local_r = rows_a[chunk.index] - chunk.row0
        local_c = cols_a[chunk.index] - chunk.col0
        keep = valid_at_every_shift(valid, margin, grid.offsets)[local_r, local_c]
        y_kept = y_a[chunk.index][keep]
        args = (local_r[keep], local_c[keep], y_kept, grid, idx, method, quantum, shift_block)
        if members is None:
            parts = _chunk_stats(data, *args)
        else:
            winner = np.argmax(data[members], axis=0)
            per_group = [_chunk_stats(data * (winner == g), *args) for g in range(len(members))]
            parts = [np.stack(sums, axis=1) for sums in zip(*per_group, strict=True)]
        if acc:
            for total, part in zip(acc, parts, strict=True):
                total += part
        else:
            acc = parts
        yy += float(y_kept @ y_kept)
        n += len(y_kept)
        done += len(chunk.index)
        if progress is not None:
            progress(done / len(y_a), f"shift statistics: chunk {number}/{len(chunks)}")
    G, b = acc
    if quantum is not None:
        G *= quantum * quantum
        b *= quantum
    return ShiftStats(idx, G, b, yy, float(n), len(y_a) - n)


def _chunk_stats(
    data: NDArray[np.float64],
    local_r: NDArray[np.int64],
    local_c: NDArray[np.int64],
    y: NDArray[np.float64],
    grid: ShiftGrid,
    idx: NDArray[np.int64],
    method: str,
    quantum: float | None,
    shift_block: int | None,
) -> list[NDArray[np.float64]]:
    """[G (B, k, k), b (B, k)] of one chunk's kept examples at box cells (local_r, local_c)."""
    k, height, width = data.shape
    margin = grid.margin
    if not len(y):
        return [np.zeros((len(idx), k, k)), np.zeros((len(idx), k))]
    if method == "gather":
        d_row, d_col = grid.cells(idx)
        base = (local_r + margin) * width + local_c + margin
        G, b = gather_stats(data, base, d_row * width + d_col, y, shift_block)
        return [G, b]
    box = (height - 2 * margin, width - 2 * margin)
    at = local_r * box[1] + local_c
    counts = np.bincount(at, minlength=box[0] * box[1]).reshape(box)
    sums = np.bincount(at, weights=y, minlength=box[0] * box[1]).reshape(box)
    # only the grid rows (Δrow) of the wanted shifts, every column (Δcol)
    grid_row, grid_col = np.divmod(idx, grid.shape[1])
    wanted = np.unique(grid_row)
    lag_rows, lag_cols = margin + grid.offsets[wanted], margin + grid.offsets
    if method == "runs":
        G, b = runs_stats(data, counts, sums, lag_rows, lag_cols, exact=quantum is not None)
    else:
        G, b = fft_stats(
            data, counts.astype(np.float64), sums, lag_rows, lag_cols, exact=quantum is not None
        )
    if len(idx) == G.shape[0] * G.shape[1]:  # whole grid rows: G is already in index order
        return [G.reshape(len(idx), k, k), b.reshape(len(idx), k)]
    at_row = np.searchsorted(wanted, grid_row)
    return [G[at_row, grid_col], b[at_row, grid_col]]


def refine_peak(surface: NDArray[np.float64], peak: tuple[int, int]) -> tuple[float, float]:
    """Sub-step position (di, dj) of the maximum of the quadratic least-squares fit to the
    3×3 neighbourhood of `peak` on `surface`, each clipped to ±0.5 (grid steps).

    (0, 0) when the peak is on the border of the grid or the fit has no maximum.
    """
    i, j = peak
    ny, nx = surface.shape
    if not (0 < i < ny - 1 and 0 < j < nx - 1):
        return 0.0, 0.0
    z = (surface[i - 1 : i + 2, j - 1 : j + 2] - surface[i, j]).reshape(-1)
    u, v = (a.reshape(-1).astype(np.float64) for a in np.mgrid[-1:2, -1:2])
    design = np.stack([np.ones(9), u, v, u * u, u * v, v * v], axis=1)
    coef = np.linalg.lstsq(design, z, rcond=None)[0]
    hessian = np.array([[2.0 * coef[3], coef[4]], [coef[4], 2.0 * coef[5]]])
    if not np.all(np.linalg.eigvalsh(hessian) < 0):
        return 0.0, 0.0
    di, dj = np.clip(np.linalg.solve(hessian, -coef[1:3]), -0.5, 0.5)
    return float(di), float(dj)


def alignment_from_stats(
    grid: ShiftGrid,
    stats: ShiftStats,
    alpha: ArrayLike,
    noise_var: float,
    method: str = DEFAULT_METHOD,
) -> AlignmentResult:
    """The evidence surface, its argmax (grid and refined) and the gain over zero shift,
    from statistics covering every shift of `grid` (e.g. `combine_shift_stats` of blocks)."""
    if not np.array_equal(stats.indices, np.arange(grid.size)):
        raise ValueError(
            f"statistics cover {len(stats.indices)} of the grid's {grid.size} shifts; combine "
            "every block first"
        )
    if stats.n == 0:
        raise ValueError(
            f"all {stats.n_dropped} examples were dropped: none has features at every shift "
            f"within ±{grid.margin} cells (move them away from the scene edge or no-data areas, "
            "or search a smaller extent)"
        )
    surface = stats.log_evidence(alpha, noise_var).reshape(grid.shape)
    peak = np.unravel_index(int(np.argmax(surface)), grid.shape)
    di, dj = refine_peak(surface, (int(peak[0]), int(peak[1])))
    d_row, d_col = grid.cells([int(np.ravel_multi_index(peak, grid.shape))])
    return AlignmentResult(
        grid=grid,
        surface=surface,
        best=grid.offset_at(peak[0] + di, peak[1] + dj),
        best_on_grid=grid.offset_at(peak[0], peak[1]),
        best_cells=(int(d_row[0]), int(d_col[0])),
        gain_nats=float(surface[peak] - surface.flat[grid.zero_index]),
        n_examples=int(stats.n),
        n_dropped=stats.n_dropped,
        method=method,
        model="pooled" if stats.grouped else "linear",
    )


def search_alignment(
    read_window: ReadWindow,
    rows: ArrayLike,
    cols: ArrayLike,
    y: ArrayLike,
    alpha: ArrayLike,
    noise_var: float,
    *,
    resolution: float,
    extent_m: float = DEFAULT_EXTENT_M,
    step_m: float | None = None,
    method: str = DEFAULT_METHOD,
    quantum: float | None = None,
    progress: Progress | None = None,
    shift_block: int | None = None,
    groups: ArrayLike | None = None,
) -> AlignmentResult:
    """The misalignment search over shifts within ±extent_m at step_m (default one cell).

    rows, cols (m,): scene cells of the examples (vehicle frame); y (m,): ln cost labels;
    alpha, noise_var: the learner's prior precision and s² = σ_l² + σ_g²; resolution: metres
    per cell; read_window: see `ReadWindow`; method, quantum, shift_block, progress: see
    `shift_statistics`; groups: the membership bands — the `pooled` model's evidence instead
    of the linear model's (`ShiftStats.log_evidence`). Raises ValueError for no examples or
    none usable at every shift.
    """
    grid = ShiftGrid.from_metres(resolution, extent_m, step_m)
    stats = shift_statistics(
        read_window,
        rows,
        cols,
        y,
        grid,
        method=method,
        quantum=quantum,
        shift_block=shift_block,
        progress=progress,
        groups=groups,
    )
    return alignment_from_stats(grid, stats, alpha, noise_var, method)
