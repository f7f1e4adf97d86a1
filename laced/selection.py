"""Choosing one output trajectory per person from sampled futures."""

from __future__ import annotations

import numpy as np

from laced.predictors.base import Prediction

SELECT_MODES = ("most-likely", "per-horizon", "mean", "weighted", "median", "mode")
# The defaults of laced (see the README's ablation): the score-weighted mean of 20 samples at a
# temperature of 30 nats, whatever k of top-k.
DEFAULT_SELECT = "weighted"
DEFAULT_SELECT_SAMPLES = 20
DEFAULT_TEMPERATURE = 30.0
# Kernel width (m) of the end-point density of "mode" selection.
MODE_BANDWIDTH_M = 1.0
# Weiszfeld iterations of "median" selection. Convergence is slow where the median sits on
# samples (standing persons); on ATC, 50 iterations are within 5 mm of 200 on average.
MEDIAN_ITERATIONS = 50


def best_index(pred: Prediction) -> np.ndarray:
    """Index (P,) of each person's highest-scoring sample over the full horizon."""
    return np.argmax(pred.log_prob, axis=1)


def select(
    pred: Prediction, mode: str = "most-likely", valid: np.ndarray | None = None, temperature: float = DEFAULT_TEMPERATURE
) -> tuple[np.ndarray, np.ndarray]:
    """One trajectory per person: positions (P, T, 2) and where it is defined (P, T) bool.

    most-likely: the sample with the highest score over the full horizon.
    per-horizon: for each horizon h, the sample with the best score up to h (the authors' code).
    mean: the mean of the samples at each horizon.
    weighted: the mean with weights exp(score / temperature) (scores in nats): between "mean"
      (temperature -> inf) and "most-likely" (-> 0); it discounts samples that left the map.
    median: the geometric median of the samples at each horizon (minimises the summed distance).
    mode: the sample whose end point has the most other end points nearby (Gaussian kernel of
      MODE_BANDWIDTH_M): the centre of the densest cluster of end points. Full protocol only.
    valid (P, S, T), optional: where each sample is still predicted (the paper protocol stops a
    trajectory when it leaves the map); the choice at h is made among the samples valid at h.
    """
    if mode not in SELECT_MODES:
        raise ValueError(f"unknown selection {mode!r}; choose one of {', '.join(SELECT_MODES)}")
    if not temperature > 0:
        raise ValueError(f"temperature must be positive, got {temperature}")
    pos = pred.positions
    p, s, t, _ = pos.shape
    # Without a mask (the full protocol, the daemon) the averaging modes skip the masking: the
    # same arithmetic, so the same numbers, with fewer full-size temporaries.
    unmasked = valid is None
    if unmasked:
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
    if mode == "mode":
        if not valid.all():
            raise ValueError("mode selection needs every sample to the full horizon (the full protocol)")
        end = pos[:, :, -1]
        d2 = ((end[:, :, None, :] - end[:, None, :, :]) ** 2).sum(axis=-1)  # (P, S, S)
        b = np.exp(-0.5 * d2 / MODE_BANDWIDTH_M**2).sum(axis=2).argmax(axis=1)
        return pos[rows, b], valid[rows, b]
    if unmasked:
        count, defined, kept = s, np.ones((p, t), dtype=bool), pos
    else:
        n = valid.sum(axis=1)  # (P, T) samples kept per horizon
        count, defined, kept = n[..., None], n > 0, np.where(valid[..., None], pos, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        if mode == "weighted":
            score = pred.log_prob
            weight = np.exp((score - score.max(axis=1, keepdims=True)) / temperature)[:, :, None]  # (P, S, 1)
            if unmasked:
                # x and y side by side in one axis: a product broadcast over an axis of 2 is slow.
                paths = (weight * kept.reshape(p, s, 2 * t)).sum(axis=1).reshape(p, t, 2)
                return paths / weight.sum(axis=1)[..., None], defined
            weight = weight * valid  # (P, S, T)
            return (weight[..., None] * kept).sum(axis=1) / weight.sum(axis=1)[..., None], defined
        centre = kept.sum(axis=1) / count
        if mode == "median":
            centre = _geometric_median(kept, valid.astype(float)[..., None], centre)
    return centre, defined


def _geometric_median(pos: np.ndarray, weight: np.ndarray, start: np.ndarray) -> np.ndarray:
    """Weiszfeld's iteration per (person, horizon): pos (P, S, T, 2), weight (P, S, T, 1) (0 drops a
    sample), start (P, T, 2). No validation."""
    m = start
    for _ in range(MEDIAN_ITERATIONS):
        d = np.sqrt(((pos - m[:, None]) ** 2).sum(axis=-1, keepdims=True))
        # A sample on the current estimate would divide by zero: a floor of 1 mm keeps it finite.
        wd = weight / np.maximum(d, 1e-3)
        m = (wd * pos).sum(axis=1) / wd.sum(axis=1)
    return m
