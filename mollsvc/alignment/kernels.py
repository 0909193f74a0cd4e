"""Kernels of the all-shifts evidence search: chunking, validity, gather + Gram, FFT correlation.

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
from numpy.typing import NDArray

WORK_ELEMENTS = 1 << 22
"""Float64 elements in one temporary (32 MiB): bounds the shifts gathered at once and the
feature-product maps transformed at once."""

SPLIT_GAIN = 0.05
"""A chunk is split when that shrinks its window area by at least this fraction."""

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


def _best_cut(a: NDArray, b: NDArray, margin: int) -> tuple[float, NDArray, NDArray] | None:
    """The cut across axis `a` (between distinct values) that minimises the summed window
    area of both sides: (area, left positions, right positions), or None if a is constant."""
    order = np.argsort(a, kind="stable")
    a_s, b_s = a[order], b[order]
    cuts = np.flatnonzero(a_s[1:] != a_s[:-1]) + 1
    if not len(cuts):
        return None
    lo_left, hi_left = np.minimum.accumulate(b_s), np.maximum.accumulate(b_s)
    lo_right = np.minimum.accumulate(b_s[::-1])[::-1]
    hi_right = np.maximum.accumulate(b_s[::-1])[::-1]
    left = _window_area(
        a_s[cuts - 1] - a_s[0] + 1, hi_left[cuts - 1] - lo_left[cuts - 1] + 1, margin
    )
    right = _window_area(a_s[-1] - a_s[cuts] + 1, hi_right[cuts] - lo_right[cuts] + 1, margin)
    best = int(np.argmin(left + right))
    cut = cuts[best]
    return float(left[best] + right[best]), order[:cut], order[cut:]


def split_chunks(
    rows: NDArray[np.int64], cols: NDArray[np.int64], margin: int, max_side: int
) -> list[Chunk]:
    """Partition examples (rows, cols) (m,) into chunks with small windows.

    A chunk is cut in two (across rows or columns, wherever the summed window area of the two
    halves is least) while that saves at least SPLIT_GAIN of its window area, or while its
    bounding box is longer than `max_side` cells. Along a path this follows the path, so the
    windows hold little imagery that no example can reach.
    """
    out: list[Chunk] = []
    stack = [np.arange(len(rows))]
    while stack:
        idx = stack.pop()
        r, c = rows[idx], cols[idx]
        r0, c0 = int(r.min()), int(c.min())
        h, w = int(r.max()) - r0 + 1, int(c.max()) - c0 + 1
        area = float(_window_area(np.array(h), np.array(w), margin))
        cuts = [cut for cut in (_best_cut(r, c, margin), _best_cut(c, r, margin)) if cut]
        if cuts:
            total, left, right = min(cuts, key=lambda cut: cut[0])
            if total < (1.0 - SPLIT_GAIN) * area or max(h, w) > max_side:
                stack += [idx[left], idx[right]]
                continue
        out.append(Chunk(idx, r0, c0, h, w))
    return out


def window_arrays(
    window: np.ma.MaskedArray, quantum: float | None
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Feature values (k, rows, cols) float64, 0 where no data, and validity (rows, cols).

    A pixel is valid when every band has finite data. With `quantum`, values are returned as
    integers value / quantum (exact products and sums in float64); ValueError if they are not
    multiples of it.
    """
    data = np.array(np.ma.getdata(window), dtype=np.float64)
    bad = np.ma.getmaskarray(window) | ~np.isfinite(data)
    valid = ~bad.any(axis=0)
    data[:, ~valid] = 0.0
    if quantum is not None:
        data /= quantum
        q = np.rint(data)
        err = float(np.abs(data - q).max(initial=0.0))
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
    k, rows, cols = data.shape
    shape = (scipy.fft.next_fast_len(rows, real=True), scipy.fft.next_fast_len(cols, real=True))
    count_spec = np.conj(scipy.fft.rfft2(counts, shape))
    sum_spec = np.conj(scipy.fft.rfft2(sums, shape))
    # zero-padded once, so the transforms below never copy to pad
    padded = np.zeros((k, *shape))
    padded[:, :rows, :cols] = data
    group = max(1, WORK_ELEMENTS // (shape[0] * shape[1]))
    G = np.empty((len(lag_rows), len(lag_cols), k, k))
    b = np.empty((len(lag_rows), len(lag_cols), k))
    for start in range(0, k, group):
        j = np.arange(start, min(start + group, k))
        spec = scipy.fft.rfft2(padded[j])
        spec *= sum_spec
        b[..., j] = np.moveaxis(_lags(spec, shape, lag_rows, lag_cols), 0, -1)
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
