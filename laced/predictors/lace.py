"""LaCE-LHMP (Section III-D): observed motion biased, step by step, by directions sampled from
the laminar component of the nearest cluster, with a kernel set by its laminar dominance."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from laced.geometry import wrap_angle
from laced.lace_map import LaceMap
from laced.predictors.base import OFF_MAP_LOG_PROB, History, Prediction, check_request, roll_out


class LacePredictor:
    """Sample trajectories from a LaCE map.

    Each step: the nearest usable cluster centre; within ``radius_m`` a (speed, direction) cell is
    drawn from its Gamma_L, Delta = wrap(w_cell - w), w += Delta * exp(-beta Delta^2) with
    beta = beta_scale * beta_base ** KL of that cluster (the paper: 10 ** KL); speed stays the observed speed; the position moves by
    speed * dt. Without a centre within reach the step is a CVM step scored ``off_map_log_prob``.
    A sample's score is the sum of log Gamma_L of its drawn cells.
    """

    name = "lace"
    deterministic = False

    def __init__(
        self,
        lace_map: LaceMap,
        radius_m: float = 1.0,
        sigma_obs_steps: float = 1.5,
        off_map_log_prob: float = OFF_MAP_LOG_PROB,
        beta_base: float = 10.0,
        beta_scale: float = 1.0,
    ) -> None:
        self.lace_map = lace_map
        self.beta_base = beta_base
        self.beta_scale = beta_scale
        self.radius_m = radius_m
        self.sigma_obs_steps = sigma_obs_steps
        self.off_map_log_prob = off_map_log_prob
        self._tables_version = None

    def _tables(self):
        """Sampling tables of the map, rebuilt only when the map changes (online refinement)."""
        m = self.lace_map
        key = (id(m), m.version_, self.beta_base, self.beta_scale)
        if self._tables_version != key:
            usable = np.flatnonzero(m.usable_)
            lam = m.laminar_[usable].reshape(len(usable), m.grid.n_states)
            cdf = np.cumsum(lam, axis=1)
            cdf /= cdf[:, -1:]
            # One flat, increasing array: cluster j's CDF is shifted by j, so a single
            # searchsorted of (j + u) samples every (person, sample) from its own cluster.
            self._flat_cdf = (cdf + np.arange(len(usable))[:, None]).ravel()
            with np.errstate(divide="ignore"):
                self._log_lam = np.log(lam)
            self._beta = self.beta_scale * self.beta_base ** m.kl_[usable]
            self._tree = cKDTree(m.cluster_centers_[usable].reshape(-1, 2))
            self._n_states = m.grid.n_states
            self._grid = m.grid
            self._tables_version = key
        return self

    def predict(self, history: History, horizon_steps: int, n_samples: int, rng: np.random.Generator) -> Prediction:
        check_request(history, horizon_steps, n_samples)
        if not self.radius_m > 0:
            raise ValueError(f"radius_m must be positive, got {self.radius_m}")
        t = self._tables()
        ns = t._n_states

        def steer(pos, w, lp, on):
            dist, cl = t._tree.query(pos, k=1, distance_upper_bound=self.radius_m)
            hit = dist <= self.radius_m
            on[:] = hit
            every = hit.all()  # the common case: no fancy-index copies
            c = cl if every else cl[hit]
            if c.size == 0:
                return
            key = c + rng.random(c.size)
            # searchsorted is about twice as fast on sorted keys (cache locality).
            order = np.argsort(key)
            flat = np.empty_like(c)
            flat[order] = np.searchsorted(t._flat_cdf, key[order], side="right")
            cell = np.clip(flat - c * ns, 0, ns - 1)
            w_hit = w if every else w[hit]
            delta = wrap_angle(t._grid.cell_direction(cell) - w_hit)
            turned = w_hit + delta * np.exp(-t._beta[c] * delta**2)
            if every:
                w[:] = turned
                lp[:] = t._log_lam[c, cell]
            else:
                w[hit] = turned
                lp[hit] = t._log_lam[c, cell]

        return roll_out(history, horizon_steps, n_samples, self.sigma_obs_steps, self.off_map_log_prob, steer)
