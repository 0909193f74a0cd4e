"""Kernels of the all-shifts evidence search: chunking, validity, gather + Gram, FFT
correlation, run prefix sums.

Frames: examples sit at scene cells (rows, cols). A chunk is a set of examples with bounding
box (row0, col0, height, width) in scene cells; its *window* is that box grown by the shift
grid's margin M cells on every side, so for a shift (Δrow, Δcol) with |Δrow|, |Δcol| <= M the
imagery cell of box cell (i, j) is window pixel (M + i + Δrow, M + j + Δcol).

Windows are (k, rows, cols) float64 feature values, 0 where there is no data. Everything here
is pure array code; `mollsvc.alignment` drives it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.fft
from numba import njit
from numpy.typing import NDArray

WORK_ELEMENTS = 1 << 22
"""Float64 elements in one temporary (32 MiB): bounds the shifts gathered at once and the
feature-product maps transformed at once."""

SPLIT_GAIN = 0.05
"""A chunk is split when that shrinks its window area by at least this fraction."""

INT32_LIMIT = 2.0**31
""""runs" sums a chunk in int32 when every Gram entry it can reach, Σ counts · q_max², is below
this."""

QUANTUM_TOLERANCE = 1e-3
"""Largest |value / quantum - round(value / quantum)| accepted as a quantised feature."""


@dataclass(frozen=True)
class Chunk:
    """Examples of one spatial chunk: `index` (m_c,) into the caller's example arrays and
    their bounding box row0, col0, height, width (scene cells)."""

    index: NDArray[np.intp]
    row0: int
    col0: int
    height: int
    width: int


def _window_area(span_a: NDArray, span_b: NDArray, margin: int) -> NDArray:
    return (span_a + 2 * margin) * (span_b + 2 * margin)


def _best_cut(
    a_lo: NDArray, a_hi: NDArray, b_lo: NDArray, b_hi: NDArray, margin: int
) -> tuple[float, NDArray, NDArray] | None:
    """The cut of items (extents [a_lo, a_hi] along axis a, [b_lo, b_hi] along b) into those
    starting before and from some a_lo, that minimises the summed window area of both sides:
    (area, left positions, right positions), or None if every item starts at the same a."""
    order = np.argsort(a_lo, kind="stable")
    a_start, a_end = a_lo[order], a_hi[order]
    lo, hi = b_lo[order], b_hi[order]
    cuts = np.flatnonzero(a_start[1:] != a_start[:-1]) + 1
    if not len(cuts):
        return None
    end_left = np.maximum.accumulate(a_end)
    end_right = np.maximum.accumulate(a_end[::-1])[::-1]
    lo_left, hi_left = np.minimum.accumulate(lo), np.maximum.accumulate(hi)
    lo_right = np.minimum.accumulate(lo[::-1])[::-1]
    hi_right = np.maximum.accumulate(hi[::-1])[::-1]
    left = _window_area(
        end_left[cuts - 1] - a_start[0] + 1, hi_left[cuts - 1] - lo_left[cuts - 1] + 1, margin
    )
    right = _window_area(
        end_right[cuts] - a_start[cuts] + 1, hi_right[cuts] - lo_right[cuts] + 1, margin
    )
    best = int(np.argmin(left + right))
    cut = cuts[best]
    return float(left[best] + right[best]), order[:cut], order[cut:]


def split_chunks(
    rows: NDArray[np.int64], cols: NDArray[np.int64], margin: int, max_side: int
) -> list[Chunk]:
    """Partition examples (rows, cols) (m,) into chunks with small windows.

    Examples are first grouped into runs: examples on consecutive cells of one row (a cell
    may hold several), cut into pieces at most `max_side` cells long. A chunk holds whole
    runs; it is cut in two (across rows or columns, wherever the summed window area of the
    two halves is least) while that saves at least SPLIT_GAIN of its window area, or while
    its bounding box is longer than `max_side` cells. Along a path this follows the path, so
    the windows hold little imagery that no example can reach, and no run is split ("runs"
    costs per run).
    """
    col0 = cols.min()
    order = np.argsort((rows - rows.min()) * (cols.max() - col0 + 1) + (cols - col0), kind="stable")
    r, c = rows[order], cols[order]
    starts = np.ones(len(r), bool)
    starts[1:] = (r[1:] != r[:-1]) | (c[1:] - c[:-1] > 1)
    run_col0 = c[starts][np.cumsum(starts) - 1]
    piece = (c - run_col0) // max_side
    starts[1:] |= piece[1:] != piece[:-1]
    run_of = np.cumsum(starts) - 1
    first = np.flatnonzero(starts)
    last = np.append(first[1:], len(r)) - 1
    run_row, run_lo, run_hi = r[first], c[first], c[last]
    chunk_of_run = np.empty(len(first), np.int64)
    boxes: list[tuple[int, int, int, int]] = []
    stack = [np.arange(len(first))]
    while stack:
        idx = stack.pop()
        rr, lo, hi = run_row[idx], run_lo[idx], run_hi[idx]
        r0, c0 = int(rr.min()), int(lo.min())
        h, w = int(rr.max()) - r0 + 1, int(hi.max()) - c0 + 1
        area = float(_window_area(np.array(h), np.array(w), margin))
        cuts = [
            cut
            for cut in (_best_cut(rr, rr, lo, hi, margin), _best_cut(lo, hi, rr, rr, margin))
            if cut
        ]
        if cuts:
            total, left, right = min(cuts, key=lambda cut: cut[0])
            if total < (1.0 - SPLIT_GAIN) * area or max(h, w) > max_side:
                stack += [idx[left], idx[right]]
                continue
        chunk_of_run[idx] = len(boxes)
        boxes.append((r0, c0, h, w))
    chunk_of = chunk_of_run[run_of]
    by_chunk = np.argsort(chunk_of, kind="stable")
    bounds = np.searchsorted(chunk_of[by_chunk], np.arange(len(boxes) + 1))
    return [Chunk(order[by_chunk[bounds[i] : bounds[i + 1]]], *box) for i, box in enumerate(boxes)]


def window_arrays(
    window: np.ma.MaskedArray, quantum: float | None
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Feature values (k, rows, cols) float64, 0 where no data, and validity (rows, cols).

    A pixel is valid when every band has finite data. With `quantum`, values are returned as
    integers value / quantum (exact products and sums in float64); ValueError if they are not
    multiples of it.
    """
    data = np.array(np.ma.getdata(window), dtype=np.float64)
    valid = np.isfinite(data).all(axis=0)
    mask = np.ma.getmask(window)
    if mask is not np.ma.nomask:
        valid &= ~mask.any(axis=0)
    np.copyto(data, 0.0, where=~valid)
    if quantum is not None:
        data /= quantum
        q = np.rint(data)
        data -= q
        err = max(float(data.max(initial=0.0)), -float(data.min(initial=0.0)))
        if err > QUANTUM_TOLERANCE:
            raise ValueError(
                f"features are not multiples of quantum {quantum} (off by {err:.3g} steps); "
                "pass quantum=None for unquantised features"
            )
        data = q
    return data, valid


def valid_at_every_shift(
    valid: NDArray[np.bool_], margin: int, offsets: NDArray[np.int64]
) -> NDArray[np.bool_]:
    """(rows - 2M, cols - 2M) bool: box cells whose imagery is valid under every shift
    (Δrow, Δcol) ∈ offsets × offsets, from window validity `valid` (rows, cols)."""
    height, width = valid.shape[0] - 2 * margin, valid.shape[1] - 2 * margin
    along_cols = np.ones((valid.shape[0], width), bool)
    for d in offsets:
        along_cols &= valid[:, margin + d : margin + d + width]
    ok = np.ones((height, width), bool)
    for d in offsets:
        ok &= along_cols[margin + d : margin + d + height]
    return ok


def gather_stats(
    data: NDArray[np.float64],
    base: NDArray[np.int64],
    offsets: NDArray[np.int64],
    y: NDArray[np.float64],
    shift_block: int | None,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """G (B, k, k) = X_sᵀX_s and b (B, k) = X_sᵀy for B shifts by gathering X_s.

    data (k, rows, cols) window; base (m,) flat window index (row·cols + col) of each example
    at zero shift; offsets (B,) flat index offset of each shift (Δrow·cols + Δcol); y (m,).
    `shift_block` shifts are gathered at once (default: as many as fit WORK_ELEMENTS).
    """
    k = data.shape[0]
    table = np.ascontiguousarray(np.moveaxis(data, 0, -1)).reshape(-1, k)
    m = len(base)
    block = shift_block or max(1, WORK_ELEMENTS // max(1, m * k))
    G = np.empty((len(offsets), k, k))
    b = np.empty((len(offsets), k))
    for start in range(0, len(offsets), block):
        stop = min(start + block, len(offsets))
        X = np.take(table, base[None, :] + offsets[start:stop, None], axis=0)
        Xt = X.transpose(0, 2, 1)
        np.matmul(Xt, X, out=G[start:stop])
        np.matmul(Xt, y, out=b[start:stop])
    return G, b


def _lags(
    spectra: NDArray[np.complex128], shape: tuple[int, int], lag_rows: NDArray, lag_cols: NDArray
) -> NDArray[np.float64]:
    """Inverse rfft2 of spectra (n, fh, fw//2 + 1), evaluated only at the lags wanted:
    (n, len(lag_rows), len(lag_cols)). The column pass runs on the wanted rows only."""
    partial = scipy.fft.ifft(spectra, axis=-2, overwrite_x=True)[:, lag_rows]
    return scipy.fft.irfft(partial, n=shape[1], axis=-1)[..., lag_cols]


def _pair_blocks(k: int, size: int) -> list[list[tuple[int, int, int]]]:
    """The pairs j <= i of k features in blocks of at most `size`, each block a list of
    segments (j, i_start, i_stop): products x_j · x_i for i in [i_start, i_stop)."""
    blocks: list[list[tuple[int, int, int]]] = [[]]
    room = size
    for row in range(k):
        start = row
        while start < k:
            if room == 0:
                blocks.append([])
                room = size
            stop = min(k, start + room)
            blocks[-1].append((row, start, stop))
            room -= stop - start
            start = stop
    return blocks


def _fft_window(data: NDArray[np.float64]) -> tuple[NDArray[np.float64], tuple[int, int]]:
    """data (k, rows, cols) zero-padded to a fast rfft2 size, once, so the transforms never
    copy to pad; and that size (fh, fw)."""
    k, rows, cols = data.shape
    shape = (scipy.fft.next_fast_len(rows, real=True), scipy.fft.next_fast_len(cols, real=True))
    padded = np.zeros((k, *shape))
    padded[:, :rows, :cols] = data
    return padded, shape


def _feature_sums(
    padded: NDArray[np.float64],
    shape: tuple[int, int],
    sums: NDArray[np.float64],
    lag_rows: NDArray[np.int64],
    lag_cols: NDArray[np.int64],
) -> NDArray[np.float64]:
    """b (nr, nc, k): b_j(t) = Σ_p sums(p) x_j(p + t), by rfft2 of the padded window."""
    k = padded.shape[0]
    sum_spec = np.conj(scipy.fft.rfft2(sums, shape))
    group = max(1, WORK_ELEMENTS // (shape[0] * shape[1]))
    b = np.empty((len(lag_rows), len(lag_cols), k))
    for start in range(0, k, group):
        j = slice(start, min(start + group, k))
        spec = scipy.fft.rfft2(padded[j])
        spec *= sum_spec
        b[..., j] = np.moveaxis(_lags(spec, shape, lag_rows, lag_cols), 0, -1)
    return b


def fft_stats(
    data: NDArray[np.float64],
    counts: NDArray[np.float64],
    sums: NDArray[np.float64],
    lag_rows: NDArray[np.int64],
    lag_cols: NDArray[np.int64],
    exact: bool,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """G (nr, nc, k, k) and b (nr, nc, k) for every shift of a lattice, by FFT correlation.

    data (k, rows, cols) window; counts, sums (h, w) = (rows - 2M, cols - 2M): number of
    examples and Σ y on each box cell; lags M + Δrow (nr,) and M + Δcol (nc,). With
    G_jl(t) = Σ_p counts(p) x_j(p + t) x_l(p + t) and b_j(t) = Σ_p sums(p) x_j(p + t), each a
    cross-correlation evaluated by rfft2 at the window size (no wrap-around reaches lags
    <= 2M). `exact`: data are integers, so G is rounded to the integers it must be.
    """
    k = data.shape[0]
    padded, shape = _fft_window(data)
    b = _feature_sums(padded, shape, sums, lag_rows, lag_cols)
    count_spec = np.conj(scipy.fft.rfft2(counts, shape))
    group = max(1, WORK_ELEMENTS // (shape[0] * shape[1]))
    G = np.empty((len(lag_rows), len(lag_cols), k, k))
    products = np.empty((min(group, k * (k + 1) // 2), *shape))
    for segments in _pair_blocks(k, group):
        j = np.concatenate([np.full(stop - start, row) for row, start, stop in segments])
        i = np.concatenate([np.arange(start, stop) for _, start, stop in segments])
        maps = products[: len(j)]
        at = 0
        for row, start, stop in segments:
            np.multiply(padded[row], padded[start:stop], out=maps[at : at + stop - start])
            at += stop - start
        spec = scipy.fft.rfft2(maps)
        spec *= count_spec
        corr = np.moveaxis(_lags(spec, shape, lag_rows, lag_cols), 0, -1)
        if exact:
            np.rint(corr, out=corr)
        G[..., j, i] = corr
        G[..., i, j] = corr
    return G, b


def row_steps(
    counts: NDArray[np.int64],
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """The runs of a count map (h, w) as its steps along each row: D(r, c) = W(r, c) -
    W(r, c - 1) for c in 0..w, with W = 0 outside the box.

    Returns row_start (h + 1,): the steps of row r are [row_start[r], row_start[r + 1]);
    their columns (E,) ascending within a row and weights (E,) (a run of unit counts over
    [c0, c1) is +1 at c0 and -1 at c1). Each row's weights sum to 0.
    """
    height, width = counts.shape
    padded = np.zeros((height, width + 2), np.int64)
    padded[:, 1:-1] = counts
    steps = np.diff(padded, axis=1)
    step_rows, step_cols = np.nonzero(steps)
    row_start = np.searchsorted(step_rows, np.arange(height + 1))
    return row_start, step_cols.astype(np.int64), steps[step_rows, step_cols]


@njit(cache=True, nogil=True)
def _row_prefix(data, row, lo, hi, out, q):
    """out[p - lo, d·k + j] = Σ_{lo <= c < p} x_j(c) x_{(j+d) mod k}(c) for p in lo..hi and
    d in 0..k//2, along window row `row` of data (k, rows, cols); q (2k,): scratch of out's
    dtype."""
    k = data.shape[0]
    out[0, :] = 0
    for c in range(lo, hi):
        for j in range(k):
            q[j] = q[j + k] = data[j, row, c]
        before, after = out[c - lo], out[c - lo + 1]
        q_j = q[:k]
        # one k-long product per wrapped diagonal d, a whole vector loop (by rows of the
        # triangle it would be k loops of k - j); slices, so the loop index is a plain range
        # counter and numba emits no negative-index wrap
        for d in range(k // 2 + 1):
            src, dst, q_l = before[d * k : d * k + k], after[d * k : d * k + k], q[d : d + k]
            for i in range(k):
                dst[i] = src[i] + q_j[i] * q_l[i]


@njit(cache=True, nogil=True)
def _runs_gram(data, G, row_start, step_cols, step_weights, lag_rows, lag_col0, col_step):
    """Add to G (nr, nc, (k//2 + 1)·k) the feature products laid out by `_row_prefix`, in
    G's dtype, at lags (lag_rows[a], lag_col0 + b·col_step).

    data (k, rows, cols) window; the steps of the count map (`row_steps`). For each window
    row, the prefix sums of the feature products along it over the columns that the steps
    reaching it need; then for each shift row a and each step (r, c, w) of box row r = row -
    lag_rows[a], G[a, b] -= w · prefix(c + lag_col0 + b·col_step)."""
    k, rows, cols = data.shape
    n_cols, n_products = G.shape[1], G.shape[2]
    height = len(row_start) - 1
    lag_last = lag_col0 + (n_cols - 1) * col_step
    prefix = np.empty((cols + 1, n_products), G.dtype)
    q = np.empty(2 * k, G.dtype)
    for row in range(rows):
        lo, hi = cols + 1, -1
        for a in range(len(lag_rows)):
            r = row - lag_rows[a]
            if 0 <= r < height and row_start[r + 1] > row_start[r]:
                lo = min(lo, step_cols[row_start[r]])
                hi = max(hi, step_cols[row_start[r + 1] - 1])
        if hi < 0:
            continue
        _row_prefix(data, row, lo + lag_col0, hi + lag_last, prefix, q)
        for a in range(len(lag_rows)):
            r = row - lag_rows[a]
            if r < 0 or r >= height:
                continue
            G_a = G[a]
            end = row_start[r + 1]
            # two steps at a time: one pass over G_a per pair
            for e in range(row_start[r], end, 2):
                f = min(e + 1, end - 1)
                w0, w1 = step_weights[e], step_weights[f] if f > e else 0
                p0, p1 = step_cols[e] - lo, step_cols[f] - lo
                for b in range(n_cols):
                    s0, s1 = prefix[p0 + b * col_step], prefix[p1 + b * col_step]
                    dst = G_a[b]
                    for t in range(n_products):
                        dst[t] -= w0 * s0[t] + w1 * s1[t]


def _runs_gram_matrix(
    data: NDArray[np.float64],
    counts: NDArray[np.int64],
    lag_rows: NDArray[np.int64],
    lag_cols: NDArray[np.int64],
    exact: bool,
) -> NDArray[np.float64]:
    """G (nr, nc, k, k) float64 of `runs_stats`."""
    k = data.shape[0]
    q_max = max(float(data.max(initial=0.0)), -float(data.min(initial=0.0)))
    fits = exact and float(counts.sum()) * q_max * q_max < INT32_LIMIT
    n_products = (k // 2 + 1) * k
    G = np.zeros((len(lag_rows), len(lag_cols), n_products), np.int32 if fits else np.float64)
    row_start, step_cols, weights = row_steps(counts)
    col_step = int(lag_cols[1] - lag_cols[0]) if len(lag_cols) > 1 else 1
    _runs_gram(
        data,
        G,
        row_start,
        step_cols,
        weights.astype(G.dtype),
        lag_rows.astype(np.int64),
        int(lag_cols[0]),
        col_step,
    )
    # product d·k + j is x_j x_l, l = (j + d) mod k (d = k/2 holds each pair twice)
    d, j = np.divmod(np.arange(n_products), k)
    at = np.empty((k, k), np.int64)
    at[j, (j + d) % k] = at[(j + d) % k, j] = np.arange(n_products)
    return np.take(G.astype(np.float64), at.ravel(), axis=-1).reshape(*G.shape[:2], k, k)


def runs_stats(
    data: NDArray[np.float64],
    counts: NDArray[np.int64],
    sums: NDArray[np.float64],
    lag_rows: NDArray[np.int64],
    lag_cols: NDArray[np.int64],
    exact: bool,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """G (nr, nc, k, k) and b (nr, nc, k) like `fft_stats`, G from the runs of the examples.

    counts (h, w) int: examples per box cell. Along a row, Σ_c W(c) F(c + Δcol) for the
    feature products F = x_j x_l telescopes to -Σ_steps w · P(c + Δcol), P the row's prefix
    sums of F, so G costs (steps × shifts × k(k+1)/2) adds whatever the runs' length; lag_cols
    must be evenly spaced. b (k maps, y varying per example) is by FFT as in `fft_stats`.
    `exact`: data are integers; the sums are then in int32 when the chunk's Σ counts · q_max²
    is below INT32_LIMIT (numba computes in int64 and stores the low 32 bits, so every
    stored sum is the true one modulo 2³², and the true sums fit), else in float64 (exact
    below 2⁵³).
    """
    col_step = int(lag_cols[1] - lag_cols[0]) if len(lag_cols) > 1 else 1
    if not np.array_equal(lag_cols, lag_cols[0] + col_step * np.arange(len(lag_cols))):
        raise ValueError("runs_stats needs evenly spaced column lags")
    padded, shape = _fft_window(data)
    b = _feature_sums(padded, shape, sums, lag_rows, lag_cols)
    return _runs_gram_matrix(data, counts, lag_rows, lag_cols, exact), b
