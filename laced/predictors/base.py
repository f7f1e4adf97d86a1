"""What every predictor takes and returns, so CVM, CLiFF-LHMP and LaCE-LHMP are interchangeable."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from typing import Protocol

import numpy as np

from laced.checks import is_integer, is_number

# Log-probability of a step taken off the map (no cluster within reach): a CVM step with a fixed
# penalty, so trajectories never stop and every method covers every window to the full horizon.
OFF_MAP_LOG_PROB = float(np.log(1e-5))


@dataclass(frozen=True)
class History:
    """Observed positions of P persons on the predictor's time grid.

    xy: float64 (P, O + 1, 2), oldest first, current position last (any array-like of numbers is
    taken as float64). Leading rows may be NaN for persons seen for fewer than O steps; at least
    the last two rows must be finite.
    """

    xy: np.ndarray
    dt_s: float

    def __post_init__(self) -> None:
        # float64 arrays pass as they are (the daemon's); lists, ints and float32 become float64.
        try:
            object.__setattr__(self, "xy", np.asarray(self.xy, dtype=float))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"history xy must hold numbers (metres): {exc}") from None
        if self.xy.ndim != 3 or self.xy.shape[1] < 2 or self.xy.shape[2] != 2:
            raise ValueError(f"history xy must be (P, O + 1 >= 2, 2), got {self.xy.shape}")
        # None or "1" failed in the comparison, a TypeError that named no field.
        if not (is_number(self.dt_s) and self.dt_s > 0):
            raise ValueError(f"dt_s must be a positive number of seconds, got {self.dt_s!r}")
        if self.xy.shape[0] and not np.isfinite(self.xy[:, -2:]).all():
            raise ValueError("history needs finite last two positions for every person")

    @property
    def n_persons(self) -> int:
        return self.xy.shape[0]

    @property
    def current(self) -> np.ndarray:
        return self.xy[:, -1]


@dataclass(frozen=True)
class Prediction:
    """Sampled futures of P persons, S samples each, at t_now + k dt for k = 1..T.

    positions: float64 (P, S, T, 2); step_log_prob: float64 (P, S, T), the log-probability of
    each step's sampled motion under the map (a fixed penalty off the map); on_map: bool
    (P, S, T), whether that step used the map. start_cluster, from LaCE-LHMP only: int64 (P,),
    the usable map cluster within reach of each current position whose laminar component the
    first step sampled, -1 off the map (the published laminar dominance is that cluster's).
    """

    positions: np.ndarray
    step_log_prob: np.ndarray
    on_map: np.ndarray
    start_cluster: np.ndarray | None = None

    @cached_property
    def log_prob(self) -> np.ndarray:
        """Score of each sample over the full horizon, (P, S)."""
        return self.step_log_prob.sum(axis=2)

    @property
    def n_samples(self) -> int:
        return self.positions.shape[1]

    @property
    def horizon_steps(self) -> int:
        return self.positions.shape[2]


class Predictor(Protocol):
    """predict(history, horizon_steps, n_samples, rng) -> Prediction, vectorised over persons x samples.

    rng: an np.random.Generator (used as it is), or a seed for np.random.default_rng."""

    name: str
    deterministic: bool
    # Whether it reads a map (on_map can be True): evaluation reports how many windows start on it.
    uses_map: bool

    def predict(
        self, history: History, horizon_steps: int, n_samples: int, rng: np.random.Generator | int | None
    ) -> Prediction: ...


def check_request(history: History, horizon_steps: int, n_samples: int) -> None:
    if not isinstance(history, History):
        raise TypeError(f"expected History, got {type(history).__name__}")
    # int() would truncate 5.5 to 5 steps (LaCE) where CVM failed inside numpy: refuse both.
    for name, value in (("horizon_steps", horizon_steps), ("n_samples", n_samples)):
        if not is_integer(value) or value < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {value!r}")


def check_numbers(owner: object, *names: str) -> None:
    """Each named parameter of ``owner`` is a number: None (meant as "off", as some others take
    it) or a string failed in the range checks with a TypeError naming no parameter."""
    for name in names:
        value = getattr(owner, name)
        if not is_number(value) or isinstance(value, bool):
            raise ValueError(f"{name} must be a number, got {value!r}")


def check_shared_params(sigma_obs_steps: float, off_map_log_prob: float = 0.0) -> None:
    """The parameters the predictors share, by name: a kernel width of 0 weighted every past
    velocity 0 (everyone predicted standing), NaN made NaN positions, and a non-finite
    off-map score makes the scores that rank the samples non-finite."""
    for name, value in (("sigma_obs_steps", sigma_obs_steps), ("off_map_log_prob", off_map_log_prob)):
        if not is_number(value):
            raise ValueError(f"{name} must be a number, got {value!r}")
    if not 0 < sigma_obs_steps < float("inf"):
        raise ValueError(f"sigma_obs_steps must be positive and finite, got {sigma_obs_steps!r}")
    if not -float("inf") < off_map_log_prob < float("inf"):
        raise ValueError(f"off_map_log_prob must be finite, got {off_map_log_prob!r}")


def check_map(model: object, kind: type, name: str) -> None:
    """A map-based predictor's map is a fitted map of its kind: a path, None or the other kind
    failed on a missing attribute deep inside ('str' object has no attribute ...)."""
    if not isinstance(model, kind):
        raise TypeError(f"{name} must be a {kind.__name__} (mapfile.load of a map file), got {type(model).__name__}")
    model._require_fitted()


def check_time_step(history: History, map_dt_s: float) -> None:
    """A map-based method steps at the map's time step: its pull per step was learned at that
    step (a history at another one would go through silently, pulled too often or too rarely)."""
    if abs(history.dt_s - map_dt_s) > 1e-9 * map_dt_s:
        raise ValueError(
            f"history dt_s={history.dt_s:g} differs from the map's dt_s={map_dt_s:g}; resample the "
            "history onto the map's time step"
        )


# steer(pos (N, 2), heading (N,), log_prob (N,), on_map (N,)): one step of a map-based method.
Steer = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], None]


def roll_out(
    history: History, horizon_steps: int, n_samples: int, sigma_obs_steps: float, off_map_log_prob: float,
    steer: Steer,
) -> Prediction:
    """The sampling loop map-based predictors share, vectorised over persons x samples.

    Every (person, sample) starts at the current position with the observed speed and heading.
    Each step, ``steer`` turns the headings in place and fills that step's log-probability
    (preset to ``off_map_log_prob``) and on-map flag (preset False) where the map applies; then
    every position moves by speed * dt along its heading, so the speed is held throughout.
    """
    from laced.observations import observed_motion

    p, s, h = history.n_persons, int(n_samples), int(horizon_steps)
    speed, heading = observed_motion(history.xy, history.dt_s, sigma_obs_steps)
    n = p * s
    pos = np.repeat(history.current, s, axis=0)  # (N, 2), person-major
    w = np.repeat(heading, s)
    step_len = np.repeat(speed, s) * history.dt_s
    out = np.empty((h, n, 2))
    logp = np.full((h, n), off_map_log_prob)
    on = np.zeros((h, n), dtype=bool)
    for k in range(h):
        steer(pos, w, logp[k], on[k])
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
