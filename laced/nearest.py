"""Exact nearest-centre queries within a reach, fast enough for every prediction step.

A k-d tree query costs about 0.3 us per point, which made it three quarters of a LaCE
prediction. Here a regular grid over the centres (plus the reach) stores, per cell, every
centre that can be the nearest one to some point of that cell; a query gathers those few
candidates and takes the closest. Cells with too many candidates fall back to the tree, so the
answer is exactly the tree's (up to ties between equidistant centres).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

# Candidates stored per grid cell; the rare cells needing more are answered by the k-d tree.
CANDIDATES = 8
MAX_CELLS = 1_000_000


class NearestCentre:
    """Nearest of ``centres`` (K, 2) to query points, and whether it lies within ``radius_m``."""

    def __init__(self, centres: np.ndarray, radius_m: float, cell_m: float | None = None) -> None:
        centres = np.ascontiguousarray(centres, dtype=float).reshape(-1, 2)
        if not radius_m > 0:
            raise ValueError(f"radius_m must be positive, got {radius_m}")
        self.centres = centres
        # A sentinel centre at infinity fills the candidate lists of cells out of reach.
        self._cx = np.append(centres[:, 0], np.inf)
        self._cy = np.append(centres[:, 1], np.inf)
        self.radius_m = float(radius_m)
        self._reach2 = _largest_square_within(self.radius_m)
        self._tree = cKDTree(centres) if len(centres) else None
        if self._tree is None:
            return
        lo = centres.min(axis=0) - radius_m
        hi = centres.max(axis=0) + radius_m
        extent = hi - lo
        # An eighth of the mean centre spacing leaves most cells with one or two candidates.
        spacing = np.sqrt(extent[0] * extent[1] / len(centres))
        cell = cell_m or max(spacing / 8.0, 1e-3)
        cell = max(cell, float(np.sqrt(extent[0] * extent[1] / MAX_CELLS)))
        # One spare cell on every side: points exactly at the reach are still on the grid.
        lo = lo - cell
        shape = np.maximum(np.ceil(extent / cell).astype(np.int64), 1) + 2
        gx = lo[0] + (np.arange(shape[0]) + 0.5) * cell
        gy = lo[1] + (np.arange(shape[1]) + 0.5) * cell
        grid = np.stack(np.meshgrid(gx, gy, indexing="ij"), axis=-1).reshape(-1, 2)
        k = min(CANDIDATES + 1, len(centres))
        dist, idx = self._tree.query(grid, k=k)
        dist, idx = dist.reshape(len(grid), k), idx.reshape(len(grid), k)
        # Every point of a cell is within half a diagonal of its centre, so a centre can only
        # be nearest to one of them if it is within d_1 + a diagonal of the cell centre.
        half_diag = cell * np.sqrt(0.5)
        possible = dist <= dist[:, :1] + 2.0 * half_diag
        # Impossible candidates repeat the nearest one, so they never win the argmin.
        table = np.where(possible[:, :CANDIDATES], idx[:, :CANDIDATES], idx[:, :1])
        if table.shape[1] < CANDIDATES:
            table = np.pad(table, ((0, 0), (0, CANDIDATES - table.shape[1])), mode="edge")
        # No point of the cell is within reach of any centre: only the sentinel, at infinity.
        off = dist[:, 0] - half_diag > radius_m
        table[off] = len(centres)
        count = np.where(off, 1, possible[:, :CANDIDATES].sum(axis=1))
        # Keep only as many columns as the busiest cell needs: fewer gathers per query.
        self._table = np.ascontiguousarray(table[:, : max(int(count.max()), 1)], dtype=np.int32)
        self._first = self._table[:, 0].astype(np.int64)  # the answer in most cells, contiguous
        self._several = count > 1
        self._fallback = (possible[:, CANDIDATES] & ~off) if k > CANDIDATES else np.zeros(len(grid), dtype=bool)
        self._any_fallback = bool(self._fallback.any())
        self._lo = lo
        self._inv_cell = 1.0 / cell
        self._shape = shape

    def query(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Index of the nearest centre (N,) and whether it is within reach (N,) bool, for xy (N, 2).

        No validation (hot path); the index is meaningless where the second array is False.
        Points off the grid are clamped to its border cells: those lie beyond the reach of every
        centre, and the exact distance test below turns such points away whatever the cell's
        candidates. Column-wise arithmetic: reductions over a length-2 axis are slow in numpy;
        array methods rather than numpy functions: their wrappers cost as much as the work here.
        """
        n = len(xy)
        if self._tree is None:
            return np.zeros(n, dtype=np.int64), np.zeros(n, dtype=bool)
        x, y = xy[:, 0], xy[:, 1]
        g = ((xy - self._lo) * self._inv_cell).astype(np.int64)
        np.minimum(np.maximum(g, 0, out=g), self._shape - 1, out=g)  # np.clip is slower here
        flat = g[:, 0] * self._shape[1] + g[:, 1]
        # Most cells have a single possible nearest centre: a lookup; the others compare theirs.
        nearest = self._first[flat]
        several = self._several[flat].nonzero()[0]
        if several.size:
            cand = self._table[flat[several]]  # (M, C)
            d2 = (self._cx[cand] - x[several, None]) ** 2 + (self._cy[cand] - y[several, None]) ** 2
            nearest[several] = cand[np.arange(len(several)), d2.argmin(axis=1)]
        if self._any_fallback:
            slow = self._fallback[flat].nonzero()[0]
            if slow.size:
                nearest[slow] = self._tree.query(xy[slow], k=1)[1]
        d2 = (self._cx[nearest] - x) ** 2 + (self._cy[nearest] - y) ** 2
        return nearest, d2 <= self._reach2


def _largest_square_within(r: float) -> float:
    """The largest double d2 with sqrt(d2) <= r. sqrt is correctly rounded and monotone, so
    ``d2 <= this`` decides exactly as ``sqrt(d2) <= r`` (the tree's rounding) without the sqrt."""
    d2 = r * r
    while np.sqrt(np.nextafter(d2, np.inf)) <= r:
        d2 = np.nextafter(d2, np.inf)
    while np.sqrt(d2) > r:
        d2 = np.nextafter(d2, -np.inf)
    return float(d2)
