"""Evaluation windows: observed past, current point and ground-truth future, cut from tracks."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from laced.checks import is_integer
from laced.geometry import Bounds
from laced.tracks import Segments


@dataclass(frozen=True)
class Windows:
    """W windows: history (W, obs + 1, 2) ending at the current point, future (W, H, 2) at
    t_now + k dt, and the person (W,), current time t_now (W,) and segment (W,) of each."""

    history: np.ndarray
    future: np.ndarray
    person: np.ndarray
    t_now: np.ndarray
    segment: np.ndarray
    dt_s: float

    def __len__(self) -> int:
        return len(self.history)

    @property
    def n_persons(self) -> int:
        return int(np.unique(self.person).size)

    @property
    def current(self) -> np.ndarray:
        return self.history[:, -1]

    def __getitem__(self, index) -> "Windows":
        return Windows(
            self.history[index], self.future[index], self.person[index], self.t_now[index],
            self.segment[index], self.dt_s,
        )


def cut_windows(seg: Segments, obs_steps: int, horizon_steps: int, bounds: Bounds | None = None) -> Windows:
    """Cut each segment into non-overlapping windows of obs + 1 + horizon points whose current
    point (index obs) lies inside ``bounds`` (a Bounds or (xmin, xmax, ymin, ymax) in metres).

    Greedy along each track: the first window whose current point is inside, then the first such
    window starting after it ends, and so on. The chain is followed for all segments at once, one
    window per segment per iteration.
    """
    # 3.0 steps failed as an IndexError deep in the window gather.
    integers = is_integer(obs_steps) and is_integer(horizon_steps)
    if not integers or obs_steps < 1 or horizon_steps < 1:
        raise ValueError(f"need integers obs_steps >= 1 and horizon_steps >= 1, got {obs_steps!r}, {horizon_steps!r}")
    if bounds is not None and not isinstance(bounds, Bounds):
        bounds = Bounds.from_values(bounds)  # a tuple, as the maps take it, had no .contains
    length = obs_steps + 1 + horizon_steps
    n = len(seg.t)
    seg_of = seg.segment_index()
    rows = np.arange(n)
    fits = rows + length <= seg.start[1:][seg_of] if n else np.zeros(0, dtype=bool)
    cand = fits.copy()
    if bounds is not None and n:
        cand[fits] = bounds.contains(seg.xy[rows[fits] + obs_steps])
    # next_cand[i]: the first candidate start at or after row i (n where there is none).
    next_cand = np.minimum.accumulate(np.where(cand, rows, n)[::-1])[::-1]
    next_cand = np.append(next_cand, n)
    seg_of = np.append(seg_of, -1)
    segments = np.arange(seg.n_segments)
    cur = next_cand[seg.start[:-1]]
    starts = []
    while True:
        ok = seg_of[cur] == segments
        if not ok.any():
            break
        cur, segments = cur[ok], segments[ok]
        starts.append(cur)
        cur = next_cand[np.minimum(cur + length, n)]
    first = np.sort(np.concatenate(starts)) if starts else np.zeros(0, dtype=np.int64)
    xy = seg.xy[first[:, None] + np.arange(length)[None, :]] if len(first) else np.zeros((0, length, 2))
    now = first + obs_steps
    return Windows(
        history=xy[:, : obs_steps + 1],
        future=xy[:, obs_steps + 1 :],
        person=seg.person[now],
        t_now=seg.t[now],
        segment=seg_of[first],
        dt_s=seg.dt_s,
    )


def paper_track_filter(seg: Segments, gap_steps: int = 5, min_distance_m: float = 1.0) -> np.ndarray:
    """The authors' protocol: drop a track if any two of its positions ``gap_steps`` apart are
    closer than ``min_distance_m`` (it paused or dawdled). Returns keep (bool per segment)."""
    if len(seg.t) <= gap_steps:
        return np.ones(seg.n_segments, dtype=bool)
    seg_of = seg.segment_index()
    same = seg_of[gap_steps:] == seg_of[:-gap_steps]
    d = np.linalg.norm(seg.xy[gap_steps:] - seg.xy[:-gap_steps], axis=1)
    slow = same & (d < min_distance_m)
    bad = np.zeros(seg.n_segments, dtype=bool)
    bad[seg_of[gap_steps:][slow]] = True
    return ~bad
