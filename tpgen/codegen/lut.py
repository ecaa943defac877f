"""Fixed-point plan stage (helper): layout of the weighting-function lookup table.

The TP model's weighting functions are piecewise linear on the transform grid
(``TPModel.weight``). The table reproduces them with breakpoints *on that grid*: a
fine segment (every grid point) where the weights change fast and coarse segments
(every q-th grid point) elsewhere, so the fine part is exact and the coarse part's error
is known exactly — both curves are piecewise linear, so the largest difference is at a
grid point. When the weights are even in the scheduling variable and the grid is
symmetric, the table covers |p| only (folded).

At run time, in segment s starting at breakpoint value ``start_s`` with spacing
``h_s``, the position is ``(|p| − start_s) · (1/h_s)`` — a precomputed reciprocal, no
division. Formats are not decided here: :mod:`tpgen.codegen.fixedpoint` quantises the layout.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from ..tp.transform import is_uniform

__all__ = ["LutSegment", "LutLayout", "plan_layout"]


@dataclass(frozen=True)
class LutSegment:
    """Breakpoints grid[m0], grid[m0 + q], …, grid[m0 + (count − 1) q] (folded axis)."""

    m0: int
    step: int
    count: int


@dataclass(frozen=True)
class LutLayout:
    """Where the table's breakpoints are, on the (possibly folded) grid axis.

    Attributes
    ----------
    folded : bool
        Table over |p − center|, with ``axis`` the grid points ≥ center.
    axis : ndarray
        Grid coordinates of the table axis (all TP grid points, or the upper half).
    values : ndarray, shape (len(axis), R)
        The TP weights at ``axis``.
    segments : tuple of LutSegment
    center : float
    """

    folded: bool
    axis: np.ndarray
    values: np.ndarray
    segments: tuple
    center: float

    @property
    def breakpoint_indices(self) -> np.ndarray:
        idx = []
        for s in self.segments:
            idx.extend(s.m0 + s.step * np.arange(s.count))
        return np.unique(np.asarray(idx, dtype=np.int64))

    @property
    def entries(self) -> int:
        return int(len(self.breakpoint_indices))


def _fold(grid, W, tol=1e-12):
    """Upper half of a symmetric grid when the weights are even, else None."""
    n = len(grid)
    if not np.allclose(grid + grid[::-1], grid[0] + grid[-1], rtol=0, atol=1e-12 * np.ptp(grid)):
        return None
    if not np.allclose(W, W[::-1], rtol=0, atol=tol):
        return None
    center = 0.5 * (grid[0] + grid[-1])
    half = n // 2
    return center, grid[half:] - center, W[half:]


def _coarse_error(values, m_lo, m_hi, q):
    """Max |piecewise-linear on every point − chord every q points| over [m_lo, m_hi]."""
    if m_hi <= m_lo or q == 1:
        return 0.0
    m = np.arange(m_lo, m_hi + 1)
    k = (m - m_lo) // q
    k = np.minimum(k, (m_hi - m_lo) // q - 1)
    a = m_lo + k * q
    b = a + q
    t = ((m - a) / q)[:, None]
    chord = values[a] * (1 - t) + values[b] * t
    return float(np.max(np.abs(chord - values[m])))


def plan_layout(grid: ArrayLike, W: ArrayLike, *, max_error: float, max_entries: int,
                max_step: int = 128) -> LutLayout:
    """Choose the table breakpoints: fewest entries with coarse error ≤ ``max_error``.

    Parameters
    ----------
    grid : ndarray (n,)
        The TP transform grid of the scheduling parameter.
    W : ndarray (n, R)
        The weights at the grid points.
    max_error : float
        Allowed interpolation error of the layout itself (before quantisation).
    max_entries : int
        Upper bound on breakpoints.

    Notes
    -----
    Unfolded tables use up to three segments (coarse, fine, coarse) around the grid
    interval where the weights' second difference is largest; folded tables use two
    (fine from the centre, then coarse).
    """
    grid = np.asarray(grid, dtype=float)
    W = np.asarray(W, dtype=float)
    f = _fold(grid, W)
    if not is_uniform(grid):
        return _piecewise_layout(grid, W, f, max_error=max_error, max_entries=max_entries,
                                 max_step=max_step)
    if f is not None:
        center, axis, values = f
        M = len(axis)
        best = None
        for q in range(1, min(max_step, M - 1) + 1):
            # coarse part from m_c to M-1 in steps of q: (M-1-m_c) % q == 0
            for m_c in range((M - 1) % q, M, q):
                if _coarse_error(values, m_c, M - 1, q) <= max_error:
                    segs = (LutSegment(0, 1, m_c + 1),) if m_c > 0 else ()
                    if m_c < M - 1:
                        segs += (LutSegment(m_c, q, (M - 1 - m_c) // q + 1),)
                    n = (m_c + 1) + (M - 1 - m_c) // q
                    if best is None or n < best[0]:
                        best = (n, segs)
                    break                      # larger m_c only adds fine entries
        n, segs = best
        if n > max_entries:
            raise ValueError(f"lookup table needs {n} entries > {max_entries} for "
                             f"error {max_error:g}")
        return LutLayout(True, axis, values, segs, center)
    # unfolded: fine window around the sharpest point, coarse outside
    n = len(grid)
    curv = np.max(np.abs(np.diff(W, 2, axis=0)), axis=1) if n > 2 else np.zeros(1)
    peak = int(np.argmax(curv)) + 1
    best = None
    for q in range(1, min(max_step, n - 1) + 1):
        for half in range(0, n):
            lo = max(0, peak - half)
            lo -= lo % q                            # left coarse part: 0, q, ..., lo
            hi = min(n - 1, peak + half)
            hi += (n - 1 - hi) % q                  # right coarse part: hi, ..., n - 1
            if (_coarse_error(W, 0, lo, q) <= max_error
                    and _coarse_error(W, hi, n - 1, q) <= max_error):
                segs = []
                if lo > 0:
                    segs.append(LutSegment(0, q, lo // q + 1))
                segs.append(LutSegment(lo, 1, hi - lo + 1))
                if hi < n - 1:
                    segs.append(LutSegment(hi, q, (n - 1 - hi) // q + 1))
                cnt = lo // q + (hi - lo + 1) + (n - 1 - hi) // q
                if best is None or cnt < best[0]:
                    best = (cnt, tuple(segs))
                break
    cnt, segs = best
    if cnt > max_entries:
        raise ValueError(f"lookup table needs {cnt} entries > {max_entries} for "
                         f"error {max_error:g}")
    return LutLayout(False, grid, W, segs, 0.0)


def _runs(axis: np.ndarray) -> list[tuple[int, int]]:
    """Maximal runs of equal spacing of a grid axis: (first, last) indices, sharing
    their ends (relative tolerance 1e-6 between neighbouring spacings)."""
    d = np.diff(axis)
    runs, start = [], 0
    for i in range(1, len(d)):
        if abs(d[i] - d[i - 1]) > 1e-6 * max(d[i], d[i - 1]):
            runs.append((start, i))
            start = i
    runs.append((start, len(d)))
    return runs


def _piecewise_layout(grid, W, f, *, max_error, max_entries, max_step) -> LutLayout:
    """The layout of a piecewise-uniform grid (:func:`tpgen.tp.transform.refined_grid`):
    one segment per run of equal spacing (so a segment's breakpoints are equally spaced,
    as the run-time position ``(|p| − start) / h`` needs), each coarsened to every q-th
    grid point where the chord error stays ≤ ``max_error``."""
    folded = f is not None
    if folded:
        center, axis, values = f
    else:
        center, axis, values = 0.0, grid, W
    segs, cnt = [], 1
    for lo, hi in _runs(axis):
        while lo < hi:                  # a coarse segment, then the run's remainder
            span = hi - lo
            q = max(q for q in range(1, min(max_step, span) + 1)
                    if _coarse_error(values, lo, lo + q * (span // q), q) <= max_error)
            k = span // q
            segs.append(LutSegment(lo, q, k + 1))
            cnt += k
            lo += q * k
    if cnt > max_entries:
        raise ValueError(f"lookup table needs {cnt} entries > {max_entries} for "
                         f"error {max_error:g}")
    return LutLayout(folded, axis, values, tuple(segs), center if folded else 0.0)
