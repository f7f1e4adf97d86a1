"""Constant velocity model: a straight line at the observed speed and heading."""

from __future__ import annotations

import numpy as np

from laced.observations import observed_motion
from laced.predictors.base import History, Prediction, check_request, check_shared_params


class CvmPredictor:
    """CVM with the observed motion of the core predictor (Gaussian-weighted last O velocities).

    It is deterministic: every requested sample is the same line, so it returns one sample.
    """

    name = "cvm"
    deterministic = True
    uses_map = False

    def __init__(self, sigma_obs_steps: float = 1.5) -> None:
        self.sigma_obs_steps = sigma_obs_steps

    def predict(self, history: History, horizon_steps: int, n_samples: int, rng: np.random.Generator | int | None) -> Prediction:
        check_request(history, horizon_steps, n_samples)
        check_shared_params(self.sigma_obs_steps)
        speed, heading = observed_motion(history.xy, history.dt_s, self.sigma_obs_steps)
        k = np.arange(1, horizon_steps + 1) * history.dt_s
        step = np.stack([speed * np.cos(heading), speed * np.sin(heading)], axis=1)  # (P, 2) m/s
        pos = history.current[:, None, :] + k[None, :, None] * step[:, None, :]
        p = history.n_persons
        return Prediction(
            positions=pos[:, None],
            step_log_prob=np.zeros((p, 1, horizon_steps)),
            on_map=np.zeros((p, 1, horizon_steps), dtype=bool),
        )
