"""Displacement metrics as pure array functions (no I/O, no plotting).

Horizon h counts steps 1..T. ADE(h) averages a window's errors over steps 1..h, FDE(h) is its
error at step h. Masks say where a trajectory is still predicted; they are prefix-closed (a
trajectory that stopped does not restart), and each horizon is averaged over the windows
defined there.
"""

from __future__ import annotations

import numpy as np


def displacement(pred: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Euclidean errors: pred (W, T, 2) or (W, S, T, 2) against truth (W, T, 2) -> (W[, S], T)."""
    pred = np.asarray(pred, dtype=float)
    truth = np.asarray(truth, dtype=float)
    # Else numpy broadcast mismatched windows or horizons into errors of the wrong pairs, or
    # failed with "operands could not be broadcast".
    if truth.ndim != 3 or truth.shape[2] != 2 or pred.ndim not in (3, 4) or (
        pred.shape[0], pred.shape[-2:]) != (truth.shape[0], truth.shape[1:]):
        raise ValueError(f"pred must be (W, T, 2) or (W, S, T, 2) and truth (W, T, 2), got {pred.shape} and {truth.shape}")
    if pred.ndim == 4:
        truth = truth[:, None]
    return np.linalg.norm(pred - truth, axis=-1)


def ade_fde(err: np.ndarray, valid: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ADE(h), FDE(h) and the number of windows scored at h, for errors (W, T)."""
    _check_errors(err, 2, "(W, T)")
    per_window_ade = np.cumsum(err, axis=1) / np.arange(1, err.shape[1] + 1)
    if valid is None:
        return per_window_ade.mean(axis=0), err.mean(axis=0), np.full(err.shape[1], err.shape[0])
    n = valid.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        ade = np.where(valid, per_window_ade, 0.0).sum(axis=0) / n
        fde = np.where(valid, err, 0.0).sum(axis=0) / n
    return ade, fde, n


def topk_ade_fde(err: np.ndarray, valid: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Top-k ADE(h) and FDE(h): per window, the best of its k samples; errors (W, S, T)."""
    _check_errors(err, 3, "(W, S, T)")
    per_sample_ade = np.cumsum(err, axis=2) / np.arange(1, err.shape[2] + 1)
    if valid is None:
        return per_sample_ade.min(axis=1).mean(axis=0), err.min(axis=1).mean(axis=0)
    best_ade = np.where(valid, per_sample_ade, np.inf).min(axis=1)
    best_fde = np.where(valid, err, np.inf).min(axis=1)
    scored = np.isfinite(best_ade)
    n = scored.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        ade = np.where(scored, best_ade, 0.0).sum(axis=0) / n
        fde = np.where(scored, best_fde, 0.0).sum(axis=0) / n
    return ade, fde


def _check_errors(err: np.ndarray, ndim: int, shape: str) -> None:
    if np.ndim(err) != ndim:
        raise ValueError(f"errors must be {shape}, got shape {np.shape(err)}")
