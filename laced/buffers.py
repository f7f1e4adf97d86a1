"""Per-person track buffers of a live stream: what the daemon and replay know about each person.

Trackers publish at their own rate; each person's raw samples are turned into two things:

* the learning grid: points at t0 + k dt from the first sample of each continuous piece, linearly
  interpolated and split at gaps longer than ``max_gap_s``, exactly as `laced.tracks.resample`
  does offline, so the observations fed to the map online are the ones `laced build` would use;
* the observed history for prediction: positions at now - j dt (j = O..0), interpolated from the
  person's recent raw samples, so every prediction starts at the current position and its past
  velocities span exactly dt, as the predictors expect (`laced.observations.observed_motion`).

State lives in fixed arrays of ``max_persons`` slots, updated for all persons of a frame at once.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from laced.geometry import TWO_PI
from laced.observations import Observations
from laced.tracks import GRID_TOLERANCE


# What a frame without new grid points learns: one shared instance, as its arrays hold nothing.
_NO_OBSERVATIONS = Observations.empty()


@dataclass(frozen=True)
class Ingested:
    """The accepted persons of one frame (frame order, duplicates removed).

    ids: person ids (P,); history: float64 (P, O + 1, 2) at now - j dt, NaN before a person's
    track starts; predictable: bool (P,), at least the last two history rows are known;
    observations: new learning-grid observations of this frame; rejected: persons not taken,
    by reason, and the frame index of the first entry refused for each reason (for the log);
    gaps: persons seen before whose track starts over here (a gap over max_gap_s).
    """

    ids: list[str]
    history: np.ndarray
    predictable: np.ndarray
    observations: Observations
    rejected: Counter
    gaps: int = 0
    first_rejected: dict[str, int] = field(default_factory=dict)


def listed_once(ids: list[str]) -> tuple[dict[str, int], int]:
    """The persons of a frame to take: index of each id listed once (frame order), and how many
    entries were dropped. A person listed twice in one frame: which entry is right is unknown,
    so none is taken (a ghost position would teach the map a jump that never happened)."""
    once = dict(zip(ids, range(len(ids))))  # a later entry overwrites the index, not the place
    if len(once) == len(ids):
        return once, 0
    seen = Counter(ids)
    twice = {pid for pid, n in seen.items() if n > 1}
    return {pid: i for pid, i in once.items() if pid not in twice}, sum(seen[pid] for pid in twice)


class TrackBuffers:
    """Tracks of up to ``max_persons`` persons over several sources.

    dt_s: grid step of the map; obs_steps: O, past velocities kept for prediction; max_gap_s:
    a longer gap between two samples of a person starts a new piece; timeout_s: a person not
    seen for this long (data time of their source) is forgotten; ring: raw samples kept per
    person (must cover O * dt at the tracker's rate; older ones fall off).
    """

    def __init__(
        self, dt_s: float, obs_steps: int, max_gap_s: float, timeout_s: float, max_persons: int, ring: int = 64
    ) -> None:
        if not dt_s > 0 or obs_steps < 1 or not max_gap_s > 0 or not timeout_s > 0 or max_persons < 1 or ring < 2:
            raise ValueError(
                f"invalid buffer settings dt_s={dt_s}, obs_steps={obs_steps}, max_gap_s={max_gap_s}, "
                f"timeout_s={timeout_s}, max_persons={max_persons}, ring={ring}"
            )
        self.dt_s = float(dt_s)
        self.obs_steps = int(obs_steps)
        self.max_gap_s = float(max_gap_s)
        self.timeout_s = float(timeout_s)
        self.max_persons = int(max_persons)
        self.ring = int(ring)
        c, r = self.max_persons, self.ring
        self._slots: dict[int, dict[str, int]] = {}  # per source: person id -> slot
        self._key: list[tuple[int, str] | None] = [None] * c
        self._free = list(range(c - 1, -1, -1))
        self._active = np.zeros(c, dtype=bool)
        self._source = np.full(c, -1, dtype=np.int64)
        self._last_t = np.zeros(c)
        self._last_xy = np.zeros((c, 2))
        # Ring times, and after them one +inf that ends every window _history reads (see there).
        self._ring_t_flat = np.full(c * r + 1, -np.inf)
        self._ring_t_flat[-1] = np.inf
        self._ring_t = self._ring_t_flat[:-1].reshape(c, r)
        self._ring_xy = np.zeros((c, r, 2))
        self._ring_n = np.zeros(c, dtype=np.int64)
        self._ring_head = np.zeros(c, dtype=np.int64)
        self._grid_t0 = np.zeros(c)
        self._grid_next = np.zeros(c, dtype=np.int64)
        self._grid_prev = np.zeros((c, 2))
        self._window = np.arange(-r, 0)  # ring places of the newest entries, relative to the head
        self._back = self.dt_s * np.arange(self.obs_steps, -1, -1, dtype=float)  # now - this: the query times
        # Per source, no active person of it was last seen before this (a lower bound).
        self._oldest: dict[int, float] = {}

    @property
    def n_tracked(self) -> int:
        return sum(map(len, self._slots.values()))

    def update(self, source: int, stamp_s: float, ids: list[str], xy: np.ndarray) -> Ingested:
        """Add one frame of ``source`` (an integer id) at ``stamp_s``: ids (N,), xy float64 (N, 2), finite."""
        rejected: Counter = Counter()
        first: dict[str, int] = {}
        self._expire(source, stamp_s)
        last_of, twice = listed_once(ids)
        if twice:
            rejected["duplicate_person"] += twice
            first["duplicate_person"] = next(i for i, pid in enumerate(ids) if pid not in last_of)
        mine = self._slots.setdefault(source, {})
        rows = list(last_of.values())  # frame order
        slots = list(map(mine.get, last_of))
        fresh = None
        if None in slots:
            rows, slots, fresh = self._take_new(source, mine, ids, rows, slots, rejected, first)
        s = np.array(slots, dtype=np.int64)
        last_t = self._last_t[s]
        go = last_t < stamp_s  # else a repeated or out-of-order sample: no motion
        if fresh is not None:
            go |= fresh
        # count_nonzero, not .all(): on a small array the reduction machinery costs more.
        stale = len(go) - np.count_nonzero(go)
        if stale:
            rejected["stale_sample"] += stale
            first["stale_sample"] = rows[int(go.argmin())]
            keep = go.nonzero()[0]
            rows, s, last_t = [rows[j] for j in keep.tolist()], s[keep], last_t[keep]
            fresh = None if fresh is None else fresh[keep]
        # Everyone listed once and taken (most frames): the frame's own arrays, in its order.
        new_xy = np.zeros((0, 2)) if not rows else xy if len(rows) == len(xy) else xy[rows]
        gap = stamp_s - last_t > self.max_gap_s  # a person seen before whose piece ends here
        if fresh is not None:
            gap &= ~fresh
        restart = gap if fresh is None else gap | fresh
        go_on, go_on_xy = s, new_xy  # most frames: everyone continues their piece
        if np.count_nonzero(restart):
            go_on, go_on_xy = s[~restart], new_xy[~restart]
            self._start_piece(s[restart], stamp_s, new_xy[restart])
        obs = self._grid(go_on, stamp_s, go_on_xy)
        self._append(go_on, stamp_s, go_on_xy)
        self._last_t[s] = stamp_s
        self._last_xy[s] = new_xy
        if len(s):
            self._oldest[source] = min(self._oldest.get(source, math.inf), stamp_s)
        history, known = self._history(s, stamp_s)
        predictable = known[:, -2]  # the current row is always known
        taken = ids[:] if len(rows) == len(ids) else [ids[i] for i in rows]
        return Ingested(taken, history, predictable, obs, rejected, int(gap.sum()), first)

    def forget_source(self, source: int) -> int:
        """Forget every person of ``source`` (it went silent); how many there were."""
        self._oldest.pop(source, None)
        n = self._release(np.flatnonzero(self._active & (self._source == source)))
        self._slots.pop(source, None)  # sources come and go under new ids: keep no empty dict
        return n

    # ------------------------------------------------------------------ internals
    def _take_new(
        self, source: int, mine: dict[str, int], ids: list[str], rows: list[int], slots: list[int | None],
        rejected: Counter, first: dict[str, int],
    ) -> tuple[list[int], list[int], np.ndarray]:
        """Free slots for the persons new to ``source`` (slot None), in frame order while any are
        left: the rows and slots taken, and which of them are new."""
        taken_rows, taken, fresh = [], [], []
        for i, slot in zip(rows, slots):
            is_new = slot is None
            if is_new:
                if not self._free:
                    rejected["persons_limit"] += 1
                    first.setdefault("persons_limit", i)
                    continue
                slot = self._free.pop()
                mine[ids[i]] = slot
                self._key[slot] = (source, ids[i])
                self._active[slot] = True
                self._source[slot] = source
            taken_rows.append(i)
            taken.append(slot)
            fresh.append(is_new)
        return taken_rows, taken, np.array(fresh, dtype=bool)

    def _expire(self, source: int, stamp_s: float) -> None:
        """Forget the persons of ``source`` not seen for ``timeout_s``. A scan of every slot
        costs more than the rest of a small frame, so it runs only when the source's oldest
        last-seen time (a lower bound, kept since the last scan) says someone may be due."""
        cutoff = stamp_s - self.timeout_s
        if self._oldest.get(source, math.inf) >= cutoff:
            return
        mine = self._active & (self._source == source)
        self._release(np.flatnonzero(mine & (self._last_t < cutoff)))
        left = self._last_t[mine & (self._last_t >= cutoff)]
        self._oldest[source] = float(left.min()) if left.size else math.inf

    def _release(self, old: np.ndarray) -> int:
        for slot in old.tolist():
            source, pid = self._key[slot]
            del self._slots[source][pid]
            self._key[slot] = None
            self._free.append(slot)
        self._active[old] = False
        return len(old)

    def _start_piece(self, s: np.ndarray, t: float, xy: np.ndarray) -> None:
        """A new continuous piece: its first sample is grid point 0 and the only raw sample."""
        self._grid_t0[s] = t
        self._grid_next[s] = 1
        self._grid_prev[s] = xy
        self._ring_t[s] = -np.inf  # the previous piece's samples may lie within the next queries
        self._ring_t[s, 0] = t
        self._ring_xy[s, 0] = xy
        self._ring_n[s] = 1
        self._ring_head[s] = 1 % self.ring

    def _append(self, s: np.ndarray, t: float, xy: np.ndarray) -> None:
        h = self._ring_head[s]
        at = s * self.ring + h  # flat indices: faster to scatter to than (slot, place) pairs
        self._ring_t_flat[at] = t
        self._ring_xy.reshape(-1, 2)[at] = xy
        self._ring_head[s] = (h + 1) % self.ring
        self._ring_n[s] = np.minimum(self._ring_n[s] + 1, self.ring)

    def _grid(self, s: np.ndarray, t: float, xy: np.ndarray) -> Observations:
        """Grid points passed between each person's last sample and this one, as observations
        (position reached, velocity over the last grid step), like Observations.from_segments."""
        if len(s) == 0:
            return _NO_OBSERVATIONS
        dt = self.dt_s
        t0 = self._grid_t0[s]
        reached = (t - t0) / dt + GRID_TOLERANCE
        first = self._grid_next[s]
        # floor(reached) >= first, as first is an integer: most frames pass no grid point.
        if not np.count_nonzero(reached >= first):
            return _NO_OBSERVATIONS
        k_max = np.floor(reached).astype(np.int64)
        n = np.maximum(k_max - first + 1, 0)
        total = int(n.sum())
        who = np.repeat(np.arange(len(s)), n)
        start = np.concatenate([[0], np.cumsum(n)[:-1]])
        k = first[who] + np.arange(total) - start[who]
        tk = t0[who] + k * dt
        t_prev = self._last_t[s][who]
        frac = (tk - t_prev) / (t - t_prev)
        a = self._last_xy[s][who]
        pts = a + frac[:, None] * (xy[who] - a)
        # The step into each grid point starts at the previous grid point: the person's stored
        # one for the first point of this frame, the one just before it otherwise.
        prev = np.empty_like(pts)
        prev[1:] = pts[:-1]
        is_first = np.zeros(total, dtype=bool)
        is_first[start[n > 0]] = True
        prev[is_first] = self._grid_prev[s][who[is_first]]
        d = pts - prev
        last = np.concatenate([start[1:], [total]]) - 1
        has = n > 0
        self._grid_prev[s[has]] = pts[last[has]]
        self._grid_next[s] = np.maximum(first, k_max + 1)
        return Observations(
            t=tk, xy=pts, speed=np.hypot(d[:, 0], d[:, 1]) / dt, direction=np.arctan2(d[:, 1], d[:, 0]) % TWO_PI
        )

    def _history(self, s: np.ndarray, now: float) -> tuple[np.ndarray, np.ndarray]:
        """Positions at now - j dt, j = O..0, by linear interpolation between raw samples
        (P, O + 1, 2), NaN where unknown, and which are known (P, O + 1)."""
        p, r = len(s), self.ring
        if p == 0:
            return np.zeros((0, self.obs_steps + 1, 2)), np.zeros((0, self.obs_steps + 1), dtype=bool)
        q = now - self._back  # (Q,)
        n = self._ring_n[s][:, None]
        # Each person's newest m ring entries in time order (m the most any person keeps), then
        # the +inf after the ring, as flat indices; a gather by flat index (take) costs a fraction
        # of one by (slot, place). The m - n entries before a person's samples are older than
        # every query time: unused (-inf, see _start_piece) or dropped (below). So the window
        # ascends and ends in inf, and the first entry after a query time is never before start.
        m = int(n.max())
        flat = np.empty((p, m + 1), dtype=np.int64)
        np.remainder(self._ring_head[s][:, None] + self._window[-m:], r, out=flat[:, :m])
        flat[:, :m] += (s * r)[:, None]
        flat[:, m] = len(self._ring_t_flat) - 1
        ts = self._ring_t_flat.take(flat)  # (P, m + 1)
        # argmax stops at the first later entry; a sum would read the whole row.
        i = (ts[:, None, :] > q[None, :, None]).argmax(axis=2)  # (P, Q)
        start = m - n  # the person's oldest sample
        known = i > start  # a sample at or before the query time is kept
        # The entries around each query time: the last at or before it and the next one (the
        # same one at the current time and where the track starts later), both in one array so
        # that each gather below is one call.
        ab = np.empty((p, 2, len(q)), dtype=np.int64)
        np.maximum(i - 1, start, out=ab[:, 0])
        np.minimum(i, m - 1, out=ab[:, 1])
        # Query times only move forward, so samples older than the oldest one used now are never
        # used again: dropping them keeps the window at O dt of samples whatever the ring size.
        self._ring_n[s] = m - ab[:, 0, 0]
        ab += np.arange(0, p * (m + 1), m + 1)[:, None, None]
        t_ab = ts.take(ab)
        ta = t_ab[:, 0]
        span = t_ab[:, 1] - ta
        # span is 0 only where both are one entry: at the current time (q - ta = 0) and before a
        # track starts (replaced by NaN below).
        frac = (q - ta) / np.where(span > 0, span, np.inf)
        xy_ab = self._ring_xy.reshape(-1, 2).take(flat.take(ab), axis=0)  # (P, 2, Q, 2)
        xa = xy_ab[:, 0]
        out = xa + frac[..., None] * (xy_ab[:, 1] - xa)
        out[~known] = np.nan
        return out, known
