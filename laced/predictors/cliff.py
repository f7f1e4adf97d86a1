"""CLiFF-LHMP (Zhu et al. 2023): observed motion biased, step by step, by velocities sampled from
the semi-wrapped mixture of the best-observed CLiFF-map location within reach."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from laced import swgmm
from laced.cliff_map import CliffMap
from laced.geometry import TWO_PI, wrap_angle
from laced.observations import observed_motion
from laced.predictors.base import OFF_MAP_LOG_PROB, History, Prediction, check_request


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
            self._means, self._cov, self._weights = means, cov, weights
            total = weights.sum(axis=1, keepdims=True)
            cdf = np.cumsum(weights / np.where(total > 0, total, 1.0), axis=1)
            cdf[:, -1] = np.inf  # guards against rounding: u < 1 always finds a component
            self._cdf = cdf
            self._n_comp = np.count_nonzero(weights > 0, axis=1)
            chol = np.linalg.cholesky(cov)  # (L, C, 2, 2), lower
            self._chol = chol
            n_loc = m.n_locations_
            # Padding index n_loc (kd-tree "no neighbour") scores -inf.
            self._ratio = np.append(m.observation_ratio_, -np.inf)
            self._tree = cKDTree(m.locations_) if n_loc else None
            # No disk of radius r holds more locations than the densest disk of radius 2 r
            # around a location, so that many neighbours always include every one within r.
            if n_loc:
                reach = self._tree.query_ball_point(m.locations_, 2 * self.radius_m, return_length=True)
                self._k = int(min(n_loc, max(1, reach.max())))
            self._tables_key = key
        return self

    def predict(self, history: History, horizon_steps: int, n_samples: int, rng: np.random.Generator) -> Prediction:
        check_request(history, horizon_steps, n_samples)
        if not self.radius_m > 0:
            raise ValueError(f"radius_m must be positive, got {self.radius_m}")
        t = self._tables()
        p, s, h = history.n_persons, int(n_samples), int(horizon_steps)
        speed, heading = observed_motion(history.xy, history.dt_s, self.sigma_obs_steps)
        n = p * s
        pos = np.repeat(history.current, s, axis=0)  # (N, 2), person-major
        w = np.repeat(heading, s)
        step_len = np.repeat(speed, s) * history.dt_s
        out = np.empty((h, n, 2))
        logp = np.full((h, n), self.off_map_log_prob)
        on = np.zeros((h, n), dtype=bool)
        for k in range(h):
            if t._tree is not None:
                loc, hit = self._best_location(pos)
                if hit.any():
                    lh = loc[hit]
                    comp = np.minimum((rng.random(lh.size)[:, None] > t._cdf[lh]).sum(axis=1), t._n_comp[lh] - 1)
                    z = rng.standard_normal((lh.size, 2))
                    mean = t._means[lh, comp]
                    chol = t._chol[lh, comp]
                    theta = (mean[:, 0] + chol[:, 0, 0] * z[:, 0]) % TWO_PI
                    rho = mean[:, 1] + chol[:, 1, 0] * z[:, 0] + chol[:, 1, 1] * z[:, 1]
                    logp[k, hit] = swgmm.log_density(theta, rho, t._means[lh], t._cov[lh], t._weights[lh])
                    delta = wrap_angle(theta - w[hit])
                    w[hit] = w[hit] + delta * np.exp(-self.beta * delta**2)
                    on[k] = hit
            step = out[k]
            np.cos(w, out=step[:, 0])
            np.sin(w, out=step[:, 1])
            step *= step_len[:, None]
            step += pos
            pos = step
        return Prediction(
            positions=out.transpose(1, 0, 2).reshape(p, s, h, 2),
            step_log_prob=logp.T.reshape(p, s, h),
            on_map=on.T.reshape(p, s, h),
        )

    def _best_location(self, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """For positions (N, 2): the index of the location within reach with the highest
        observation ratio, and whether there is one."""
        _, idx = self._tree.query(pos, k=self._k, distance_upper_bound=self.radius_m)
        idx = idx.reshape(len(pos), -1)
        # Neighbours come nearest first, so a tie goes to the nearest location.
        best = np.argmax(self._ratio[idx], axis=1)
        loc = idx[np.arange(len(pos)), best]
        return loc, loc < self.cliff_map.n_locations_
