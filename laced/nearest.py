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

# Candidates stored per grid cell; cells needing more are answered by the k-d tree.
CANDIDATES = 4
MAX_CELLS = 4_000_000
# What a grid cell holds: its one possible nearest centre, several candidates, too many
# (ask the tree), or no centre within reach of any of its points.
ONE, SEVERAL, FALLBACK, OFF = 0, 1, 2, 3


class NearestCentre:
    """Nearest of ``centres`` (K, 2) to query points, and whether it lies within ``radius_m``."""

    def __init__(self, centres: np.ndarray, radius_m: float, cell_m: float | None = None) -> None:
        centres = np.ascontiguousarray(centres, dtype=float).reshape(-1, 2)
        if not radius_m > 0:
            raise ValueError(f"radius_m must be positive, got {radius_m}")
        self.centres = centres
        self._cx = centres[:, 0].copy()
        self._cy = centres[:, 1].copy()
        self.radius_m = float(radius_m)
        self._tree = cKDTree(centres) if len(centres) else None
        if self._tree is None:
            return
        lo = centres.min(axis=0) - radius_m
        hi = centres.max(axis=0) + radius_m
        extent = hi - lo
        # An eighth of the mean centre spacing leaves most cells with a single candidate.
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
        fallback = possible[:, CANDIDATES] if k > CANDIDATES else np.zeros(len(grid), dtype=bool)
        # No point of the cell is within reach of any centre: off the map without a look.
        off = dist[:, 0] - half_diag > radius_m
        kind = np.where(possible[:, 1:CANDIDATES].any(axis=1), SEVERAL, ONE).astype(np.int8)
        kind[fallback] = FALLBACK
        kind[off] = OFF
        table[off] = 0
        # One extra cell, off the map, for points outside the grid.
        self._kind = np.append(kind, np.int8(OFF))
        self._table = np.vstack([table, np.zeros((1, CANDIDATES), dtype=table.dtype)]).astype(np.int32)
        self._off_cell = len(grid)
        self._lo = lo
        self._cell = cell
        self._shape = shape

    def query(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Index of the nearest centre (N,) and whether it is within reach (N,) bool, for xy (N, 2).

        No validation (hot path); the index is meaningless where the second array is False.
        Column-wise arithmetic throughout: reductions over a length-2 axis are several times
        slower in numpy.
        """
        n = len(xy)
        if self._tree is None:
            return np.zeros(n, dtype=np.int64), np.zeros(n, dtype=bool)
        x, y = xy[:, 0], xy[:, 1]
        fx = (x - self._lo[0]) * (1.0 / self._cell)
        fy = (y - self._lo[1]) * (1.0 / self._cell)
        inside = (fx >= 0) & (fy >= 0) & (fx < self._shape[0]) & (fy < self._shape[1])
        flat = fx.astype(np.int64) * self._shape[1] + fy.astype(np.int64)
        flat[~inside] = self._off_cell
        kind = self._kind[flat]
        nearest = self._table[flat, 0].astype(np.int64)
        several = np.flatnonzero(kind == SEVERAL)
        if several.size:
            cand = self._table[flat[several]]
            d2 = (self._cx[cand] - x[several, None]) ** 2 + (self._cy[cand] - y[several, None]) ** 2
            nearest[several] = cand[np.arange(len(several)), np.argmin(d2, axis=1)]
        slow = np.flatnonzero(kind == FALLBACK)
        if slow.size:
            nearest[slow] = self._tree.query(xy[slow], k=1)[1]
        # The distance itself, not its square, is compared: the same rounding as the tree's.
        dist = np.sqrt((self._cx[nearest] - x) ** 2 + (self._cy[nearest] - y) ** 2)
        hit = (kind != OFF) & (dist <= self.radius_m)
        return nearest, hit
