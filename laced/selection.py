"""Choosing one output trajectory per person from sampled futures."""

from __future__ import annotations

import numpy as np

from laced.predictors.base import Prediction

SELECT_MODES = ("most-likely", "per-horizon", "mean")


def best_index(pred: Prediction) -> np.ndarray:
    """Index (P,) of each person's highest-scoring sample over the full horizon."""
    return np.argmax(pred.log_prob, axis=1)


def select(pred: Prediction, mode: str = "most-likely", valid: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """One trajectory per person: positions (P, T, 2) and where it is defined (P, T) bool.

    most-likely: the sample with the highest score over the full horizon.
    per-horizon: for each horizon h, the sample with the best score up to h (the authors' code).
    mean: the mean of the samples.
    valid (P, S, T), optional: where each sample is still predicted (the paper protocol stops a
    trajectory when it leaves the map); the choice at h is made among the samples valid at h.
    """
    if mode not in SELECT_MODES:
        raise ValueError(f"unknown selection {mode!r}; choose one of {', '.join(SELECT_MODES)}")
    pos = pred.positions
    p, s, t, _ = pos.shape
    if valid is None:
        valid = np.ones((p, s, t), dtype=bool)
    rows = np.arange(p)
    if mode == "most-likely":
        b = best_index(pred)
        return pos[rows, b], valid[rows, b]
    if mode == "per-horizon":
        score = np.where(valid, np.cumsum(pred.step_log_prob, axis=2), -np.inf)
        b = np.argmax(score, axis=1)  # (P, T)
        steps = np.arange(t)[None, :]
        return pos[rows[:, None], b, steps], valid[rows[:, None], b, steps]
    n = valid.sum(axis=1)  # (P, T)
    total = np.where(valid[..., None], pos, 0.0).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = total / n[..., None]
    return mean, n > 0
