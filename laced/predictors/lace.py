"""LaCE-LHMP (Section III-D): observed motion biased, step by step, by directions sampled from
the laminar component of the nearest cluster, with a kernel set by its laminar dominance."""

from __future__ import annotations

import numpy as np

from laced.checks import is_number
from laced.geometry import wrap_angle
from laced.lace_map import LaceMap
from laced.observations import SPEED_ESTIMATES, PastVelocities
from laced.predictors.base import (
    OFF_MAP_LOG_PROB, History, Prediction, check_map, check_numbers, check_request, check_shared_params, check_time_step,
)

# laced's defaults beyond the paper, chosen on a validation split of the map hours (README,
# "Beyond the paper"), and the paper's own settings (Section III-D) for the same parameters.
DEFAULT_SETTINGS = {
    "beta_scale": 0.3,
    "speed_estimate": "velocity",
    "stand_speed_m_s": 0.5,
    "speed_relax_s": None,
    "turn_half_life_s": 0.6,
}
PAPER_SETTINGS = {
    "beta_scale": 1.0,
    "speed_estimate": "speeds",
    "stand_speed_m_s": 0.0,
    "speed_relax_s": None,
    "turn_half_life_s": None,
}


# Walkers per step from which sorting the sampling keys by cluster pays off (measured on ATC).
SORT_FROM = 4096
# Buckets of the guide table per cluster (a power of two, so bucket edges are exact): on ATC
# about 6 % of draws fall in a bucket that spans a cell boundary and need the binary search.
# More buckets: fewer searches, but a larger table (8 MB at 500 clusters) to rebuild rows of
# after each refinement. 4096 measured 0.1 ms faster per 50-person frame than 2048 (cold caches
# after the 100 ms between frames); 8192 gained little more for twice the memory.
GUIDE_BUCKETS = 4096
# Clusters whose sampling tables are computed at a time, and room for more kept in the tables.
TABLE_BLOCK_ROWS = 64
TABLE_HEADROOM = 64


class LacePredictor:
    """Sample trajectories from a LaCE map.

    Each step: the nearest usable cluster centre; within ``radius_m`` a (speed, direction) cell is
    drawn from its Gamma_L, Delta = wrap(w_cell - w), w += Delta * exp(-beta Delta^2) with
    beta = beta_scale * beta_base ** KL of that cluster (the paper: 10 ** KL); the position moves
    by speed * dt. Without a centre within reach the step is a CVM step scored
    ``off_map_log_prob``. A sample's score is the sum of log Gamma_L of its drawn cells.

    Beyond the paper (each measured in the README's ablation; ``PAPER_SETTINGS`` turns them off):
      speed_estimate: "velocity" (default) measures the observed speed as the length of the
        weighted mean velocity, "speeds" (the paper) as the weighted mean of the speeds.
      stand_speed_m_s: persons observed slower than this are predicted to stand still (at 1 Hz
        their observed motion is mostly tracker jitter): every sample stays at the current
        point, draws no cell and scores 0 per step. 0 turns it off.
      beta_scale: 0.3 by default (the paper: 1), i.e. the map's directions pull harder.
      speed_relax_s: a speed model; with a time constant tau (s), each step moves a walker's
        speed towards the drawn cell's speed by the fraction 1 - exp(-dt / tau). None (default,
        the paper): the speed stays the observed speed.
      turn_half_life_s: the observed turn rate carries on, fading with this half-life (s;
        default 0.6). None (the paper): no turn carried over.
    The map is only read, so it stays refinable with partial_fit; tables follow its version.
    """

    name = "lace"
    deterministic = False
    uses_map = True
    # The constructor's parameters, in its order (a test checks it): what _validate checks.
    _PARAMS = ("lace_map", "radius_m", "sigma_obs_steps", "off_map_log_prob", "beta_base", "beta_scale", "speed_estimate",
               "stand_speed_m_s", "speed_relax_s", "turn_half_life_s")

    def __init__(
        self,
        lace_map: LaceMap,
        radius_m: float = 1.0,
        sigma_obs_steps: float = 1.5,
        off_map_log_prob: float = OFF_MAP_LOG_PROB,
        beta_base: float = 10.0,
        beta_scale: float = DEFAULT_SETTINGS["beta_scale"],
        speed_estimate: str = DEFAULT_SETTINGS["speed_estimate"],
        stand_speed_m_s: float = DEFAULT_SETTINGS["stand_speed_m_s"],
        speed_relax_s: float | None = DEFAULT_SETTINGS["speed_relax_s"],
        turn_half_life_s: float | None = DEFAULT_SETTINGS["turn_half_life_s"],
    ) -> None:
        self.lace_map = lace_map
        self.radius_m = radius_m
        self.sigma_obs_steps = sigma_obs_steps
        self.off_map_log_prob = off_map_log_prob
        self.beta_base = beta_base
        self.beta_scale = beta_scale
        self.speed_estimate = speed_estimate
        self.stand_speed_m_s = stand_speed_m_s
        self.speed_relax_s = speed_relax_s
        self.turn_half_life_s = turn_half_life_s
        self._tables_version = None
        self._validated: tuple | None = None

    def _validate(self) -> None:
        # Once per set of parameter objects, not on every call: the daemon predicts every frame,
        # and the checks cost 50 us of a cold one. Compared by identity, so that any new value
        # (1 for 1.0, True for 1) is checked again.
        params = tuple(getattr(self, name) for name in self._PARAMS)
        done = self._validated
        if done is not None and all(a is b for a, b in zip(params, done)):
            return
        self._check_params()
        self._validated = params

    def _check_params(self) -> None:
        check_map(self.lace_map, LaceMap, "lace_map")
        check_numbers(self, "radius_m", "stand_speed_m_s", "beta_scale", "beta_base")
        # inf never finished building the nearest-centre grid (laced eval --radius inf hung).
        if not 0 < self.radius_m < float("inf"):
            raise ValueError(f"radius_m must be positive and finite (m), got {self.radius_m}")
        if self.speed_estimate not in SPEED_ESTIMATES:
            raise ValueError(f"unknown speed_estimate {self.speed_estimate!r}; choose one of {', '.join(SPEED_ESTIMATES)}")
        if not self.stand_speed_m_s >= 0:
            raise ValueError(f"stand_speed_m_s must be >= 0 (0: off), got {self.stand_speed_m_s}")
        # beta < 0 turns exp(-beta Delta^2) into a growing factor: headings swing wildly, silently.
        if not 0 <= self.beta_scale < float("inf"):
            raise ValueError(f"beta_scale must be finite and >= 0, got {self.beta_scale}")
        # beta_base ** KL of a negative base is NaN for fractional KL: NaN positions.
        if not 0 < self.beta_base < float("inf"):
            raise ValueError(f"beta_base must be positive and finite, got {self.beta_base!r}")
        check_shared_params(self.sigma_obs_steps, self.off_map_log_prob)
        for name in ("speed_relax_s", "turn_half_life_s"):
            value = getattr(self, name)
            if value is not None and not (is_number(value) and value > 0):
                raise ValueError(f"{name} must be positive or None, got {value!r}")

    def _tables(self):
        """Sampling tables of the map, kept in step with it: online refinement changes a few
        clusters per batch, and only their rows are recomputed; map growth appends clusters,
        and only theirs are added."""
        m = self.lace_map
        static = (id(m), self.beta_base, self.beta_scale, self.radius_m)
        if self._tables_version == (static, m.version_):
            return self
        usable = np.flatnonzero(m.usable_)
        k_old = len(self._usable) if self._tables_version is not None else 0
        if self._tables_version is not None and self._tables_version[0] == static:
            changed = m.changed_clusters(self._tables_version[1])
            # The usable clusters as before, plus any beyond them (grown clusters that learned):
            # those take the next rows of the tables, which keep their rows otherwise.
            if (changed is not None and len(usable) >= k_old and np.array_equal(usable[:k_old], self._usable)
                    and self._layout(usable, m)):
                # Clusters that became usable learned, so they are among the changed ones.
                self._update_rows(self._usable_pos[changed])
                self._tables_version = (static, m.version_)
                return self
        self._layout(usable, m, fresh=True)
        self._update_rows(np.arange(len(usable)))
        self._tables_version = (static, m.version_)
        return self

    def _layout(self, usable: np.ndarray, m: LaceMap, fresh: bool = False) -> bool:
        """Shape the tables for the usable clusters ``usable`` (labels, ascending): views of the
        kept buffers, whose rows then still hold what they held, and the indexes around them.
        False (nothing changed) when the buffers lack room and ``fresh`` was not asked for: the
        rows would be lost, so all must be computed again."""
        ns = m.grid.n_states
        k = len(usable)
        tables = (("_cdf_rows", k, (ns,), float), ("_cell_rows", k, (ns, 2), float),
                  ("_guide_rows", k + 1, (GUIDE_BUCKETS,), np.int32 if (k + 1) * ns < 2**31 else np.int64),
                  ("_neg_beta_rows", k, (), float))
        if not fresh and not all(self._fits(*table) for table in tables):
            return False
        cdf, cell, guide, neg_beta = (self._buffer(*table) for table in tables)
        self._usable = usable
        self._usable_pos = np.full(len(m.usable_), -1, dtype=np.int64)
        self._usable_pos[usable] = np.arange(k)
        # One flat, increasing array: cluster j's CDF is shifted by j, so a single
        # searchsorted of (j + u) samples every (person, sample) from its own cluster.
        self._flat_cdf = cdf.reshape(-1)
        # log Gamma_L and the direction of every (cluster, cell), side by side: a step reads both
        # for each walker from one cache line (the daemon wakes up to cold caches every frame).
        self._flat_cell = cell.reshape(-1, 2)
        self._cell_direction = m.grid.cell_direction(np.arange(ns))
        # One spare row, all open, for c + u rounded up to c + 1 in the last cluster (below).
        self._guide = guide
        self._guide[k] = -1
        self._neg_beta = neg_beta
        # Each cluster's last flat index.
        self._block_last = (np.arange(1, k + 1) * ns - 1).astype(np.int64)
        self._nearest = m.usable_lookup(self.radius_m)[0]
        self._n_states = ns
        self._label_dtype = np.int16 if k < 2**15 else np.int64
        self._grid = m.grid
        return True

    def _fits(self, name: str, rows: int, tail: tuple[int, ...], dtype) -> bool:
        buf = getattr(self, name, None)
        return buf is not None and len(buf) >= rows and buf.shape[1:] == tail and buf.dtype == dtype

    def _buffer(self, name: str, rows: int, tail: tuple[int, ...], dtype) -> np.ndarray:
        """The first ``rows`` rows of a table buffer kept across full rebuilds, with room for
        TABLE_HEADROOM more clusters: the usable set changes every time the map grows, and
        freeing and allocating tens of megabytes each time leaves the heap larger."""
        if not self._fits(name, rows, tail, dtype):
            setattr(self, name, np.empty((rows + TABLE_HEADROOM,) + tail, dtype=dtype))
        return getattr(self, name)[:rows]

    def _update_rows(self, rows: np.ndarray) -> None:
        """Recompute the tables of usable clusters ``rows`` (positions among the usable ones)."""
        rows = rows[rows >= 0]
        # In blocks of rows, so that a full rebuild's temporaries (B + 1 counts per row, several
        # arrays of them) stay a few megabytes instead of peaking at tens.
        for start in range(0, rows.size, TABLE_BLOCK_ROWS):
            self._update_block(rows[start : start + TABLE_BLOCK_ROWS])

    def _update_block(self, rows: np.ndarray) -> None:
        m = self.lace_map
        ns = m.grid.n_states
        clusters = self._usable[rows]
        lam = m.laminar_[clusters].reshape(len(rows), ns)
        cdf = np.cumsum(lam, axis=1)
        cdf /= cdf[:, -1:]
        flat = (rows[:, None] * ns + np.arange(ns)[None, :]).ravel()
        self._flat_cdf[flat] = (cdf + rows[:, None]).ravel()
        with np.errstate(divide="ignore"):
            self._flat_cell[flat, 0] = np.log(lam).ravel()
        self._flat_cell[flat, 1] = np.tile(self._cell_direction, len(rows))
        self._neg_beta[rows] = -self.beta_scale * self.beta_base ** m.kl_[clusters]
        # Guide table: the flat index the search gives at each bucket edge c + b / B, b < B. A
        # draw c + u with u in bucket b lands between the indices of its two edges (rounding is
        # monotone and the edges are exact), so where they agree that index is the answer;
        # buckets whose edges disagree hold -1 and are searched. The search at an edge counts
        # cluster c's shifted CDF values x <= c + b / B; x - c is exact (x is in [c, c + 1]), so
        # ceil((x - c) B) is the first edge that counts x, and a histogram of those counts them
        # all at once. (The last bucket is always open: x = c + 1 ends every cluster. The first
        # is kept open too: a draw c + u with u within rounding of 1 rounds up to c + 1, the
        # first edge of cluster c + 1, and must reach the search and its clamp to cluster c.)
        b = GUIDE_BUCKETS
        first = np.ceil((self._flat_cdf[flat].reshape(len(rows), ns) - rows[:, None]) * b).astype(np.int64)
        first += np.arange(len(rows))[:, None] * (b + 1)
        found = np.bincount(first.ravel(), minlength=len(rows) * (b + 1)).reshape(len(rows), b + 1)
        np.cumsum(found, axis=1, out=found)
        found += rows[:, None] * ns  # (R, B + 1)
        guide = np.where(found[:, 1:] == found[:, :-1], found[:, :-1], -1)
        guide[:, 0] = -1
        self._guide[rows] = guide

    def predict(self, history: History, horizon_steps: int, n_samples: int, rng: np.random.Generator | int | None) -> Prediction:
        check_request(history, horizon_steps, n_samples)
        self._validate()
        rng = np.random.default_rng(rng)  # a Generator passes unchanged; a seed or None makes one
        check_time_step(history, self.lace_map.dt_s)
        t = self._tables()
        p, s, h = history.n_persons, int(n_samples), int(horizon_steps)
        dt = history.dt_s
        past = PastVelocities(history.xy, dt, self.sigma_obs_steps)
        speed, heading = past.motion(self.speed_estimate)
        turn = None if self.turn_half_life_s is None else past.turn_rate() * dt
        near, here, start_cluster = self.lace_map.nearest_usable(history.current, self.radius_m)
        # Only walkers are simulated; standing persons keep the current point. When everyone
        # walks (most frames), the roll-out is the whole answer and nothing is scattered.
        moving = ~(speed < self.stand_speed_m_s)
        walker = slice(None) if moving.all() else moving.nonzero()[0]
        pw = p if isinstance(walker, slice) else len(walker)
        if pw:
            out, logp, on = self._walk(
                t,
                np.repeat(history.current[walker], s, axis=0),
                np.repeat(heading[walker], s),
                np.repeat(speed[walker], s),
                None if turn is None else np.repeat(turn[walker], s),
                h,
                dt,
                rng,
                (np.repeat(near[walker], s), np.repeat(here[walker], s)),
            )
            walked = (out.transpose(1, 0, 2).reshape(pw, s, h, 2), logp.T.reshape(pw, s, h), on.T.reshape(pw, s, h))
            if pw == p:
                return Prediction(*(np.ascontiguousarray(a) for a in walked), start_cluster=start_cluster)
        # Standing persons keep the current point, score 0 and stay on or off the map as they are;
        # only their rows are filled here (the walkers' are written once, below).
        stand = (~moving).nonzero()[0]
        positions = np.empty((p, s, h, 2))
        positions[stand] = history.current[stand, None, None, :]
        step_log_prob = np.zeros((p, s, h))
        on_map = np.empty((p, s, h), dtype=bool)
        on_map[stand] = here[stand, None, None]
        if pw:
            positions[walker], step_log_prob[walker], on_map[walker] = walked
        return Prediction(positions=positions, step_log_prob=step_log_prob, on_map=on_map, start_cluster=start_cluster)

    def _draw_cells(self, c: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Flat index of the cell drawn by u (N,) in [0, 1) from each cluster c's CDF: exactly
        searchsorted(flat_cdf, c + u), by the guide table where it decides alone."""
        key = c + u  # what the search takes: cluster c's CDF is shifted by c
        # key * B is exact (B is a power of two): its integer part is c B plus the bucket of key
        # (an edge it rounded onto is decided alike from both sides), or (c + 1) B when c + u
        # rounded up to c + 1, the next row's first bucket, which is always open.
        # take, not [] (fewer checks); int64 from here: later gathers by a flat index are faster.
        flat = self._guide.take((key * GUIDE_BUCKETS).astype(np.int64)).astype(np.int64)
        open_ = (flat < 0).nonzero()[0]  # methods, not np functions: small arrays, hot path
        if open_.size:
            co = c.take(open_)
            key = key.take(open_)
            if co.size >= SORT_FROM:
                # searchsorted is several times faster on keys grouped by cluster (each group
                # then searches its own, cached, CDF); a stable sort of small ints is a radix sort.
                order = np.argsort(co.astype(self._label_dtype), kind="stable")
                found = np.empty_like(co)
                found[order] = self._flat_cdf.searchsorted(key[order], side="right")
            else:
                found = self._flat_cdf.searchsorted(key, side="right")
            # A draw of u within rounding of 1 could step into the next cluster's block.
            flat[open_] = np.minimum(found, self._block_last.take(co))
        return flat

    def _walk(self, t, pos, w, v, turn, h, dt, rng, start):
        """Simulate N walking samples for h steps: positions (h, N, 2), step log-probabilities
        (h, N), on-map flags (h, N). No validation (hot path); pos (N, 2), w, v, turn (N,) (turn
        in rad per step, or None); start: the nearest-centre answer for pos, known already."""
        n = len(pos)
        relax = 0.0 if self.speed_relax_s is None else 1.0 - np.exp(-dt / self.speed_relax_s)
        fade = 0.0 if self.turn_half_life_s is None else 0.5 ** (dt / self.turn_half_life_s)
        out = np.empty((h, n, 2))
        logp = np.empty((h, n))
        on = np.empty((h, n), dtype=bool)
        step_m = np.repeat(v * dt, 2).reshape(-1, 2)  # not (N, 1): broadcasting over x, y is slow
        if turn is not None:
            # The carried turn of every step at once: turn fade, turn fade fade, ... multiplied
            # in that order, as a step-by-step product would.
            turns = np.empty((h, n))
            turns[0] = turn * fade
            turns[1:] = fade
            np.multiply.accumulate(turns, axis=0, out=turns)
        for k in range(h):
            if turn is not None:
                w = w + turns[k]
            cl, hit = start if k == 0 else t._nearest.query(pos)
            on[k] = hit
            lp = logp[k]
            if hit[hit.argmin()]:  # hit.all(), without the Python wrapper of ndarray.all
                c = cl
                w_hit = w
            else:
                lp.fill(self.off_map_log_prob)
                c = cl[hit]
                w_hit = w[hit]
            if c.size:
                flat = t._draw_cells(c, rng.random(c.size))
                drawn = t._flat_cell.take(flat, axis=0)  # (log Gamma_L, direction) per walker
                delta = drawn[:, 1]
                delta -= w_hit
                wrap_angle(delta, out=delta)
                w_hit = w_hit + delta * np.exp(t._neg_beta[c] * (delta * delta))
                if c is cl:
                    w = w_hit
                    np.copyto(lp, drawn[:, 0])
                else:
                    w[hit] = w_hit
                    lp[hit] = drawn[:, 0]
                if relax:
                    v_cell = t._grid.cell_speed(flat - c * t._n_states)
                    if c is cl:
                        v = v + relax * (v_cell - v)
                    else:
                        v[hit] += relax * (v_cell - v[hit])
                    step_m = np.repeat(v * dt, 2).reshape(-1, 2)
            step = out[k]
            np.cos(w, out=step[:, 0])
            np.sin(w, out=step[:, 1])
            step *= step_m
            step += pos
            pos = step
        return out, logp, on
