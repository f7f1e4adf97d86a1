"""Exact nearest-centre queries within a reach, fast enough for every prediction step.

A k-d tree query costs about 0.3 us per point, which made it three quarters of a LaCE
prediction. Here a regular grid over the centres (plus the reach) stores, per cell, every
centre that can be the nearest one to some point of that cell; a query gathers those few
candidates and takes the closest. Cells with too many candidates fall back to the tree, so the
answer is exactly the tree's (up to ties between equidistant centres).

Where the centres fill only part of their bounding box (a second hall far from the first, an
outpost the map grew into), a grid over the whole box at the centres' own fineness would be
too large: the box is then cut into square blocks of cells, and only the blocks within
reach of a centre get cells; the others share one block of empty cells.
"""

from __future__ import annotations

import copy

import numpy as np
from scipy.spatial import cKDTree

# Candidates stored per grid cell; the rare cells needing more are answered by the k-d tree.
CANDIDATES = 8
MAX_CELLS = 1_000_000
# The cell size follows the centres' spacing: the box's area per centre, or, where some centres
# lie far from the rest, twice their median distance to the nearest other one (k-means centres
# sit 0.7 times the area spacing apart: the bundled map 0.83 m against 1.18 m, so maps without
# such outliers keep the area spacing).
NEIGHBOUR_SPACING = 2.0
BLOCK_SHIFT = 4  # blocks of at least 16 x 16 cells (more where the box is wide)
# A lookup extended by new centres (a growing map) is built anew once they pass this fraction of
# the centres it was built for: its cells keep the size chosen for the old centres' spacing.
EXTEND_FRACTION = 0.25


class NearestCentre:
    """Nearest of ``centres`` (K, 2) to query points, and whether it lies within ``radius_m``.
    ``cell_m`` fixes the grid's cell side (default: from the centres' spacing); ``margin_m``
    widens the grid by that much on every side, room for centres that `extended` adds later."""

    def __init__(self, centres: np.ndarray, radius_m: float, cell_m: float | None = None, margin_m: float = 0.0) -> None:
        centres = np.ascontiguousarray(centres, dtype=float).reshape(-1, 2)
        # An infinite reach made an infinite grid: the build never ended.
        if not 0 < radius_m < float("inf"):
            raise ValueError(f"radius_m must be positive and finite, got {radius_m}")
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
        spacing = centre_spacing(centres, extent[0] * extent[1], self._tree)
        cell = cell_m or max(spacing / 8.0, 1e-3)
        # Room around the centres for more to come (a growing map: see `extended`).
        lo, hi = lo - margin_m, hi + margin_m
        extent = hi - lo
        self._blocks = None
        if cell_m is None and np.prod(np.ceil(extent / cell) + 2) > MAX_CELLS:
            cell, lo, shape, cells = self._block_layout(lo, extent, cell)
        else:
            cell = max(cell, float(np.sqrt(extent[0] * extent[1] / MAX_CELLS)))
            # One spare cell on every side: points exactly at the reach are still on the grid.
            lo = lo - cell
            shape = np.maximum(np.ceil(extent / cell).astype(np.int64), 1) + 2
            gx = lo[0] + (np.arange(shape[0]) + 0.5) * cell
            gy = lo[1] + (np.arange(shape[1]) + 0.5) * cell
            cells = np.stack(np.meshgrid(gx, gy, indexing="ij"), axis=-1).reshape(-1, 2)
        self._cell = cell
        self._built_for = len(centres)
        self._fill(cells, cell)
        self._lo = lo
        self._lo_rows = lo[None, :]
        self._inv_cell = 1.0 / cell
        self._top = shape - 1
        self._shape = (int(shape[0]), int(shape[1]))  # (ix, iy) -> flat cell index, row-major
        self._row_starts = np.zeros(0, dtype=np.int64)

    def _block_layout(self, lo: np.ndarray, extent: np.ndarray, cell: float):
        """Cells only in the blocks within reach of a centre (see the module docstring), for a
        box from ``lo`` of ``extent``: the cell side (coarser than asked when the kept cells or
        the block table would pass MAX_CELLS), the grid origin, its shape in cells (whole
        blocks) and the centres of the cells kept. ``_blocks`` maps a block (row-major) to the
        first row of its cells; blocks out of reach all map to row 0, cells out of reach."""
        r, shift = self.radius_m, BLOCK_SHIFT
        while True:
            origin = lo - cell  # one spare cell on every side, as the full grid has
            side = cell * (1 << shift)
            nb = np.maximum(np.ceil((extent + 2 * cell) / side).astype(np.int64), 1)
            if np.prod(nb) > MAX_CELLS:  # the block table (int32) is bounded too: larger blocks
                shift += 1
                continue
            # The blocks that the square around each centre's reach overlaps (a cell that reaches
            # into the disk lies in one): a few per centre.
            first = np.floor((self.centres - r - origin) / side).astype(np.int64)
            last = np.floor((self.centres + r - origin) / side).astype(np.int64)
            off = np.arange(int((last - first).max()) + 1)
            bx = (first[:, 0, None] + off)[:, :, None]
            by = (first[:, 1, None] + off)[:, None, :]
            ok = (bx <= last[:, 0, None, None]) & (by <= last[:, 1, None, None])
            keys = np.unique((bx * nb[1] + by)[ok])
            if (len(keys) + 1) << (2 * shift) <= MAX_CELLS:
                break
            cell *= 2.0
        block = 1 << shift
        self._shift, self._mask = shift, block - 1
        self._blocks = np.zeros(int(np.prod(nb)), dtype=np.int32)
        self._blocks[keys] = (np.arange(1, len(keys) + 1) * block * block).astype(np.int32)
        self._block_strides = np.array([nb[1], 1], dtype=np.int64)
        self._local_strides = np.array([block, 1], dtype=np.int64)
        # Row 0: a block of cells far below the grid, out of reach of every centre; then each
        # kept block's cells, in (local x, local y) order as a query numbers them.
        local = np.column_stack([np.arange(block * block) // block, np.arange(block * block) % block])
        corner = np.column_stack([keys // nb[1], keys % nb[1]]) * block
        ij = np.vstack([local - 2 * int(nb.max()) * block, (corner[:, None, :] + local).reshape(-1, 2)])
        return cell, origin, nb * block, origin + (ij + 0.5) * cell

    def _fill(self, grid: np.ndarray, cell: float) -> None:
        """The candidate tables of the cells centred at ``grid`` (M, 2), side ``cell``."""
        self._n = len(self.centres)
        table, count, self._first, self._fallback = self._cell_tables(grid, cell)
        # Keep only as many columns as the busiest cell needs: fewer gathers per query.
        self._table = np.ascontiguousarray(table[:, : max(int(count.max()), 1)])
        self._any_fallback = bool(self._fallback.any())

    def _cell_tables(self, grid: np.ndarray, cell: float) -> tuple[np.ndarray, ...]:
        """For the cells centred at ``grid`` (M, 2), side ``cell``: their candidates (M,
        CANDIDATES) int64, how many of those are possible (M,), the centre that decides each
        cell alone (M,) (-1: none; len(centres): the cell is out of reach), and whether the
        tree must answer for the cell (M,) bool."""
        centres, radius_m = self.centres, self.radius_m
        k = min(CANDIDATES + 1, len(centres))
        # Every point of a cell is within half a diagonal of its centre, so a centre can only
        # be nearest to one of them if it is within d_1 + a diagonal of the cell centre.
        half_diag = cell * np.sqrt(0.5)
        # Every core: a grown map's new lookup (a million cells at 3,000 centres) stalls the
        # worker for its build, once in a while, and this query is half of it.
        dist, idx = self._tree.query(grid, k=k, distance_upper_bound=_search_bound(radius_m, cell), workers=-1)
        dist, idx = dist.reshape(len(grid), k), idx.reshape(len(grid), k)
        possible = dist <= dist[:, :1] + 2.0 * half_diag
        # Impossible candidates repeat the nearest one, so they never win the argmin.
        table = np.array(idx[:, :CANDIDATES], dtype=np.int64)
        np.copyto(table, idx[:, :1], where=~possible[:, :CANDIDATES])
        if table.shape[1] < CANDIDATES:
            table = np.pad(table, ((0, 0), (0, CANDIDATES - table.shape[1])), mode="edge")
        # No point of the cell is within reach of any centre: only the sentinel, at infinity.
        off = dist[:, 0] - half_diag > radius_m
        table[off] = len(centres)
        count = np.where(off, 1, np.count_nonzero(possible[:, :CANDIDATES], axis=1))
        fallback = (possible[:, CANDIDATES] & ~off) if k > CANDIDATES else np.zeros(len(grid), dtype=bool)
        # Cells with one possible centre whose every point is within reach of it (with a margin
        # far above rounding) are decided by the lookup alone: ``first`` holds that centre. It
        # holds len(centres) in cells out of reach, and -1 in the rest, which compare their
        # candidates' exact squared distances. One table, so a query gathers once.
        inside = (count == 1) & ~off & ~fallback & (dist[:, 0] + half_diag <= radius_m * (1 - 1e-9) - 1e-9)
        first = np.where(inside | off, table[:, 0], -1)
        return table, count, first, fallback

    def extended(self, more: np.ndarray) -> NearestCentre | None:
        """This lookup with the centres ``more`` (M, 2) appended, which take the indices after
        the old ones; None where it cannot be extended, and one must be built anew: when they
        lie near the edge of its grid or in blocks it has no cells for, or would make the
        centres more than EXTEND_FRACTION above those it was built for (its cells were sized
        for their spacing), or when it holds too few centres.

        Only the cells within the search bound of a new centre are filled again: every other
        cell's candidates are the old ones, since the tree never returns a centre beyond the
        bound. Growing a map by a few clusters then costs milliseconds instead of a whole
        build (hundreds of milliseconds at 3,000 clusters). Its answers are those of a new
        lookup (up to ties between equidistant centres)."""
        more = np.ascontiguousarray(more, dtype=float).reshape(-1, 2)
        n_old, n_new = len(self.centres), len(self.centres) + len(more)
        if self._tree is None or n_old <= CANDIDATES or not len(more) or n_new > self._built_for * (1 + EXTEND_FRACTION):
            return None
        cell = self._cell
        bound = _search_bound(self.radius_m, cell)
        # The cells whose centres may lie within the bound of a new centre: a square of them
        # around each. Off the grid's spare border, so that points clamped onto the border
        # stay out of reach of every centre.
        low = np.floor((more - bound - self._lo) * self._inv_cell).astype(np.int64)  # cell coordinates
        high = np.floor((more + bound - self._lo) * self._inv_cell).astype(np.int64)
        if (low < 1).any() or (high > self._top - 1).any():
            return None
        span = np.arange(int((high - low).max()) + 1)
        gx = np.broadcast_to((low[:, 0, None] + span)[:, :, None], (len(more), len(span), len(span)))
        gy = np.broadcast_to((low[:, 1, None] + span)[:, None, :], gx.shape)
        within = (gx <= high[:, 0, None, None]) & (gy <= high[:, 1, None, None])
        g = np.unique(np.column_stack([gx[within], gy[within]]), axis=0)
        rows = self._rows_of(g)
        if self._blocks is not None and rows.min() < 1 << (2 * self._shift):
            return None  # a block without cells: they lie out of reach of every old centre
        new = copy.copy(self)  # the grid's geometry is shared; the tables are new arrays
        new.centres = np.vstack([self.centres, more])
        new._cx = np.append(new.centres[:, 0], np.inf)
        new._cy = np.append(new.centres[:, 1], np.inf)
        new._tree = cKDTree(new.centres)
        new._n = n_new
        table, count, first, fallback = new._cell_tables(self._lo + (g + 0.5) * cell, cell)
        # The sentinel index moves to the end, past the new centres.
        width = max(self._table.shape[1], int(count.max()))
        new._table = np.where(self._table == n_old, n_new, self._table)
        if width > new._table.shape[1]:  # repeating a row's last candidate changes no argmin
            new._table = np.pad(new._table, ((0, 0), (0, width - new._table.shape[1])), mode="edge")
        new._table[rows] = table[:, :width]
        new._first = np.where(self._first == n_old, n_new, self._first)
        new._first[rows] = first
        new._fallback = self._fallback.copy()
        new._fallback[rows] = fallback
        new._any_fallback = bool(new._fallback.any())
        return new

    def _rows_of(self, g: np.ndarray) -> np.ndarray:
        """The table rows of the cells at integer grid coordinates ``g`` (N, 2), clamped onto the
        grid (``g`` may be changed in place)."""
        if self._blocks is None:
            # One call clamps both columns and combines them: a step of the roll-out makes a
            # query, so its numpy calls count.
            return np.ravel_multi_index((g[:, 0], g[:, 1]), self._shape, mode="clip")
        np.minimum(np.maximum(g, 0, out=g), self._top, out=g)  # np.clip is slower here
        return self._blocks.take((g >> self._shift) @ self._block_strides) + (g & self._mask) @ self._local_strides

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
        if len(self._lo_rows) < n:
            # The grid origin repeated per point: subtracting a (2,) row would broadcast over an
            # axis of length 2, four times slower than this elementwise subtraction.
            self._lo_rows = np.tile(self._lo, (max(n, 2 * len(self._lo_rows)), 1))
        flat = self._rows_of(((xy - self._lo_rows[:n]) * self._inv_cell).astype(np.intp))
        # Most cells decide alone; the others compare the squared distances of their candidates.
        nearest = self._first.take(flat)
        check = (nearest < 0).nonzero()[0]
        hit = nearest < self._n
        if check.size:
            cells = flat.take(check)
            # take, not []: fancy indexing of a 2-d array costs a microsecond more per call.
            cand = self._table.take(cells, axis=0)  # (M, C)
            at = xy.take(check, axis=0)
            dx = self._cx.take(cand)
            dx -= at[:, :1]
            dy = self._cy.take(cand)
            dy -= at[:, 1:]
            dx *= dx
            dy *= dy
            dx += dy
            best = dx.argmin(axis=1)
            if len(self._row_starts) < len(best):  # where each row of dx starts, flat
                self._row_starts = np.arange(0, 2 * dx.size, dx.shape[1])
            best += self._row_starts[: len(best)]
            near, d2 = cand.take(best), dx.take(best)
            if self._any_fallback:
                slow = self._fallback.take(cells).nonzero()[0]
                if slow.size:
                    near[slow] = self._tree.query(at[slow], k=1)[1]
                    d2[slow] = (self._cx[near[slow]] - at[slow, 0]) ** 2 + (self._cy[near[slow]] - at[slow, 1]) ** 2
            nearest[check] = near
            hit[check] = d2 <= self._reach2
        return nearest, hit


def centre_spacing(centres: np.ndarray, area_m2: float, tree: cKDTree) -> float:
    """The spacing of ``centres`` (K >= 1, 2) over ``area_m2``: the area per centre, or, where
    some lie far from the rest, NEIGHBOUR_SPACING times their median distance to the nearest
    other one (0 when most are repeated: the area's spacing then)."""
    spacing = float(np.sqrt(area_m2 / len(centres)))
    if len(centres) > 1:
        neighbour = float(np.median(tree.query(centres, k=2)[0][:, 1]))
        if neighbour > 0:
            spacing = min(spacing, NEIGHBOUR_SPACING * neighbour)
    return spacing


def _search_bound(radius_m: float, cell: float) -> float:
    """How far from a cell's centre its candidates are searched. A cell whose nearest centre is
    farther than the reach plus half a diagonal is out of reach, so only centres within the
    reach plus three half diagonals can be candidates of a cell in reach: the tree skips the
    rest, which fills a grid about twice as fast (the bundled map 28 -> 15 ms, 3,000 centres
    221 -> 110 ms). The margin covers rounding."""
    return (radius_m + 3.0 * (cell * np.sqrt(0.5))) * (1 + 1e-9) + 1e-9


def _largest_square_within(r: float) -> float:
    """The largest double d2 with sqrt(d2) <= r. sqrt is correctly rounded and monotone, so
    ``d2 <= this`` decides exactly as ``sqrt(d2) <= r`` (the tree's rounding) without the sqrt."""
    d2 = r * r
    while np.sqrt(np.nextafter(d2, np.inf)) <= r:
        d2 = np.nextafter(d2, np.inf)
    while np.sqrt(d2) > r:
        d2 = np.nextafter(d2, -np.inf)
    return float(d2)
