"""CLiFF-LHMP (Zhu et al. 2023): observed motion biased, step by step, by velocities sampled from
the semi-wrapped mixture of the best-observed CLiFF-map location within reach."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from laced import swgmm
from laced.cliff_map import CliffMap
from laced.geometry import TWO_PI, wrap_angle
from laced.predictors.base import (
    OFF_MAP_LOG_PROB, History, Prediction, check_map, check_numbers, check_request, check_shared_params, check_time_step, roll_out,
)


class CliffPredictor:
    """Sample trajectories from a CLiFF-map.

    Each step: among the map locations within ``radius_m`` the one with the highest observation
    ratio; a component drawn by weight, (direction, speed) drawn from its Gaussian; the heading
    turns by Delta exp(-beta Delta^2), Delta = wrap(w_sampled - w), with the fixed beta = 1; the
    speed stays the observed speed; the position moves by speed * dt. Without a location within
    reach the step is a CVM step scored ``off_map_log_prob``. A step's score is the mixture's
    log-density of the sampled (direction, speed).
    """

    name = "cliff"
    deterministic = False
    uses_map = True

    def __init__(
        self,
        cliff_map: CliffMap,
        radius_m: float = 1.0,
        sigma_obs_steps: float = 1.5,
        off_map_log_prob: float = OFF_MAP_LOG_PROB,
        beta: float = 1.0,
    ) -> None:
        self.cliff_map = cliff_map
        self.radius_m = radius_m
        self.sigma_obs_steps = sigma_obs_steps
        self.off_map_log_prob = off_map_log_prob
        self.beta = beta
        self._tables_key = None

    def _tables(self):
        """Lookup and sampling tables of the map, rebuilt only when the map or radius change."""
        m = self.cliff_map
        key = (id(m), m.version_, self.radius_m)
        if self._tables_key != key:
            means, cov, weights = m.padded()
            self._means = means
            self._chol = np.linalg.cholesky(cov)  # (L, C, 2, 2), lower
            a, b, d, log_norm = swgmm.precision_terms(cov)
            with np.errstate(divide="ignore"):
                self._terms = (a, b, d, log_norm + np.log(weights))  # log w folded in; -inf in the padding
            total = weights.sum(axis=1, keepdims=True)
            cdf = np.cumsum(weights / np.where(total > 0, total, 1.0), axis=1)
            cdf[:, -1] = np.inf  # guards against rounding: u < 1 always finds a component
            self._cdf = cdf
            self._n_comp = np.count_nonzero(weights > 0, axis=1)
            self._reach = _Reach.build(m.locations_, m.observation_ratio_, self.radius_m) if m.n_locations_ else None
            self._tables_key = key
        return self

    def predict(self, history: History, horizon_steps: int, n_samples: int, rng: np.random.Generator | int | None) -> Prediction:
        check_request(history, horizon_steps, n_samples)
        rng = np.random.default_rng(rng)  # a Generator passes unchanged; a seed or None makes one
        check_numbers(self, "radius_m", "beta")
        if not 0 < self.radius_m < float("inf"):  # inf failed inside numpy's reshape
            raise ValueError(f"radius_m must be positive and finite (m), got {self.radius_m}")
        if not 0 <= self.beta < float("inf"):  # as LaCE's beta_scale: < 0 swings headings wildly
            raise ValueError(f"beta must be finite and >= 0, got {self.beta!r}")
        check_shared_params(self.sigma_obs_steps, self.off_map_log_prob)
        check_map(self.cliff_map, CliffMap, "cliff_map")
        check_time_step(history, self.cliff_map.dt_s)
        t = self._tables()

        def steer(pos, w, lp, on):
            if t._reach is None:
                return
            loc, hit = t._reach.best(pos)
            on[:] = hit
            lh = loc[hit]
            if lh.size == 0:
                return
            comp = np.minimum((rng.random(lh.size)[:, None] > t._cdf[lh]).sum(axis=1), t._n_comp[lh] - 1)
            z = rng.standard_normal((lh.size, 2))
            mean = t._means[lh, comp]
            chol = t._chol[lh, comp]
            theta = (mean[:, 0] + chol[:, 0, 0] * z[:, 0]) % TWO_PI
            rho = mean[:, 1] + chol[:, 1, 0] * z[:, 0] + chol[:, 1, 1] * z[:, 1]
            lp[hit] = swgmm.log_density_terms(theta, rho, t._means[lh], *(x[lh] for x in t._terms))
            delta = wrap_angle(theta - w[hit])
            w[hit] = w[hit] + delta * np.exp(-self.beta * delta**2)

        return roll_out(history, horizon_steps, n_samples, self.sigma_obs_steps, self.off_map_log_prob, steer)


class _Reach:
    """The location within ``radius`` with the highest priority (ties: the nearest), exactly,
    for many positions at once: a raster of cells of radius / 2 lists every location that can
    be within reach of some point of the cell, so a query compares a handful of candidates."""

    def __init__(self, locations, rank, radius, origin, cell, candidates) -> None:
        self.locations = locations
        self.rank = rank
        self.radius = radius
        self.origin = origin
        self.cell = cell
        self.candidates = candidates  # (nx, ny, K) location indices, len(locations) = none

    @classmethod
    def build(cls, locations: np.ndarray, priority: np.ndarray, radius: float) -> "_Reach":
        cell = radius / 2
        origin = locations.min(axis=0) - radius
        shape = np.ceil((locations.max(axis=0) + radius - origin) / cell).astype(np.int64) + 1
        gx, gy = np.meshgrid(np.arange(shape[0]), np.arange(shape[1]), indexing="ij")
        centres = origin + (np.column_stack([gx.ravel(), gy.ravel()]) + 0.5) * cell
        pairs = cKDTree(centres).sparse_distance_matrix(
            cKDTree(locations), radius + cell * np.sqrt(0.5) + 1e-9, output_type="ndarray"
        )
        c, loc = pairs["i"].astype(np.int64), pairs["j"].astype(np.int64)
        order = np.lexsort((loc, c))
        c, loc = c[order], loc[order]
        count = np.bincount(c, minlength=len(centres))
        slot = np.arange(len(c)) - (np.cumsum(count) - count)[c]
        table = np.full((len(centres), max(1, int(count.max()) if len(count) else 1)), len(locations), dtype=np.int64)
        table[c, slot] = loc
        # Dense integer ranks: a difference in priority always outweighs one in distance.
        rank = np.unique(priority, return_inverse=True)[1].ravel().astype(float)
        return cls(locations, np.append(rank, -np.inf), radius, origin,
                   cell, table.reshape(int(shape[0]), int(shape[1]), -1))

    def best(self, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Location index (N,) for positions (N, 2) and whether there is one within reach."""
        n_loc = len(self.locations)
        ij = np.floor((pos - self.origin) / self.cell).astype(np.int64)
        shape = np.array(self.candidates.shape[:2])
        inside = ((ij >= 0) & (ij < shape)).all(axis=1)
        ij = np.where(inside[:, None], ij, 0)
        cand = np.where(inside[:, None], self.candidates[ij[:, 0], ij[:, 1]], n_loc)  # (N, K)
        safe = np.minimum(cand, n_loc - 1)
        dist = np.hypot(self.locations[safe, 0] - pos[:, :1], self.locations[safe, 1] - pos[:, 1:])
        near = (cand < n_loc) & (dist <= self.radius)
        key = np.where(near, self.rank[safe] - dist / (2 * self.radius + 1), -np.inf)
        best = np.argmax(key, axis=1)
        rows = np.arange(len(pos))
        return cand[rows, best], near[rows, best]
