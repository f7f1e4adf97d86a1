"""Person tracks: raw samples as read from a dataset, and continuous tracks resampled onto a grid.

Everything is kept as flat, sorted arrays so that resampling, finite differences and window
cutting are vectorised over all persons at once.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from laced.checks import is_number
from laced.errors import DataError


# In grid steps: keeps a grid point that falls a rounding error past a sample (the online
# buffers, laced.buffers, use the same).
GRID_TOLERANCE = 1e-9


@dataclass(frozen=True)
class Tracks:
    """Raw track samples of many persons, at whatever rate the source recorded them.

    t: float64 (N,) unix seconds; person: int64 (N,); xy: float64 (N, 2) metres.
    Rows need not be sorted; `resample` sorts them.
    """

    t: np.ndarray
    person: np.ndarray
    xy: np.ndarray
    sources: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        # Arrays pass as they are; lists (a library user's) become arrays.
        for name in ("t", "person", "xy"):
            object.__setattr__(self, name, np.asarray(getattr(self, name)))
        n = len(self.t)
        if self.person.shape != (n,) or self.xy.shape != (n, 2):
            raise ValueError(
                f"tracks need t (N,), person (N,), xy (N, 2); got {self.t.shape}, "
                f"{self.person.shape}, {self.xy.shape}"
            )
        # What the file readers check, for tracks a library user makes: strings failed deep in
        # resample, NaN positions spread through the interpolation into the map, NaN times
        # dropped the whole track without a word, fractional ids were kept as float ids.
        for name in ("t", "xy", "person"):
            if getattr(self, name).dtype.kind not in "iuf":
                raise ValueError(f"tracks' {name} must hold numbers, got dtype {getattr(self, name).dtype}")
        bad = ~(np.isfinite(self.t) & np.isfinite(self.xy).all(axis=1))
        if bad.any():
            raise ValueError(f"{int(bad.sum())} track samples have NaN or infinite t or xy (the first at row {int(bad.argmax())})")
        if self.person.dtype.kind == "f":
            if not (np.isfinite(self.person).all() and (self.person == np.round(self.person)).all()):
                raise ValueError("tracks' person ids must be integers")
            object.__setattr__(self, "person", self.person.astype(np.int64))

    def __len__(self) -> int:
        return len(self.t)

    @property
    def n_persons(self) -> int:
        return int(np.unique(self.person).size)

    @classmethod
    def concatenate(cls, parts: list["Tracks"]) -> "Tracks":
        if not parts:
            raise DataError("no track files given")
        return cls(
            t=np.concatenate([p.t for p in parts]),
            person=np.concatenate([p.person for p in parts]),
            xy=np.concatenate([p.xy for p in parts]),
            sources=tuple(s for p in parts for s in p.sources),
        )


@dataclass(frozen=True)
class Segments:
    """Continuous tracks on a regular time grid of step ``dt_s``.

    Segment i occupies rows ``start[i]:start[i + 1]`` of t (N,), xy (N, 2) and person (N,);
    consecutive rows of a segment are exactly dt_s apart.
    """

    dt_s: float
    t: np.ndarray
    xy: np.ndarray
    person: np.ndarray
    start: np.ndarray
    sources: tuple[str, ...] = field(default=())

    @property
    def n_segments(self) -> int:
        return len(self.start) - 1

    @property
    def lengths(self) -> np.ndarray:
        return np.diff(self.start)

    def segment_index(self) -> np.ndarray:
        """Segment number of every row, int64 (N,)."""
        return np.repeat(np.arange(self.n_segments), self.lengths)

    def select(self, keep: np.ndarray) -> "Segments":
        """The segments where ``keep`` (bool per segment) is true."""
        rows = np.repeat(keep, self.lengths)
        lengths = self.lengths[keep]
        return Segments(
            dt_s=self.dt_s,
            t=self.t[rows],
            xy=self.xy[rows],
            person=self.person[rows],
            start=np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
            sources=self.sources,
        )


def resample(tracks: Tracks, dt_s: float = 1.0, max_gap_s: float = 1.5, min_points: int = 2) -> Segments:
    """Resample raw tracks onto a grid of step ``dt_s`` by linear interpolation.

    A person's track is split wherever two consecutive raw samples are more than ``max_gap_s``
    apart; each piece gets its own grid starting at its first sample, so the first point is
    exact. Pieces with fewer than ``min_points`` grid points are dropped.
    """
    # None or "1" failed in the comparison, a TypeError naming neither.
    for name, value in (("dt_s", dt_s), ("max_gap_s", max_gap_s)):
        if not (is_number(value) and value > 0):
            raise ValueError(f"{name} must be a positive number of seconds, got {value!r}")
    if len(tracks) == 0:
        return _empty_segments(dt_s, tracks.sources)
    order = np.lexsort((tracks.t, tracks.person))
    t = tracks.t[order]
    person = tracks.person[order]
    xy = tracks.xy[order]
    # Repeated timestamps of one person carry no motion and would break interpolation.
    same = (np.diff(person) == 0) & (np.diff(t) <= 0)
    if same.any():
        keep = np.concatenate([[True], ~same])
        t, person, xy = t[keep], person[keep], xy[keep]

    new_piece = np.concatenate([[True], (np.diff(person) != 0) | (np.diff(t) > max_gap_s)])
    piece = np.cumsum(new_piece) - 1
    piece_first = np.flatnonzero(new_piece)
    piece_last = np.concatenate([piece_first[1:] - 1, [len(t) - 1]])
    t0 = t[piece_first]
    duration = t[piece_last] - t0
    n_grid = np.floor(duration / dt_s + GRID_TOLERANCE).astype(np.int64) + 1
    keep_piece = n_grid >= min_points
    if not keep_piece.any():
        return _empty_segments(dt_s, tracks.sources)

    # Lay the pieces end to end on one monotonic axis so one np.interp call serves them all.
    stride = float(duration.max()) + 2.0 * dt_s
    u = (t - t0[piece]) + piece * stride
    kept = np.flatnonzero(keep_piece)
    n_kept = n_grid[kept]
    grid_piece = np.repeat(kept, n_kept)
    start = np.concatenate([[0], np.cumsum(n_kept)]).astype(np.int64)
    k = np.arange(start[-1]) - np.repeat(start[:-1], n_kept)
    u_grid = k * dt_s + grid_piece * stride
    out_xy = np.column_stack([np.interp(u_grid, u, xy[:, 0]), np.interp(u_grid, u, xy[:, 1])])
    return Segments(
        dt_s=float(dt_s),
        t=t0[grid_piece] + k * dt_s,
        xy=out_xy,
        person=person[piece_first][grid_piece],
        start=start,
        sources=tracks.sources,
    )


def _empty_segments(dt_s: float, sources: tuple[str, ...]) -> Segments:
    return Segments(
        dt_s=float(dt_s),
        t=np.zeros(0),
        xy=np.zeros((0, 2)),
        person=np.zeros(0, dtype=np.int64),
        start=np.zeros(1, dtype=np.int64),
        sources=sources,
    )


def gap_hint(tracks: Tracks, max_gap_s: float) -> str:
    """An explanation to add to "no usable track" errors when ``max_gap_s`` is shorter than the
    tracks' median sampling interval (then every track is split at every sample); else ""."""
    if len(tracks) < 2:
        return ""
    order = np.lexsort((tracks.t, tracks.person))
    dt = np.diff(tracks.t[order])[np.diff(tracks.person[order]) == 0]
    dt = dt[dt > 0]
    if not dt.size or float(np.median(dt)) <= max_gap_s:
        return ""
    return (f"; the tracks are sampled every {float(np.median(dt)):g} s (median), longer than the "
            f"largest gap kept within a track, max_gap_s = {max_gap_s:g}")
