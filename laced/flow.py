"""The most likely flow of a map of dynamics, per cluster or location, for either map kind."""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np


class Flow(NamedTuple):
    """Positions (N, 2) m, direction (N,) rad in [0, 2 pi) and speed (N,) m/s."""

    xy: np.ndarray
    direction: np.ndarray
    speed: np.ndarray


def dominant_flow(model: Any) -> Flow:
    """LaCE: the most likely (speed, direction) cell of each usable cluster's laminar component.
    CLiFF: the mean of each location's highest-weight component (as in the paper's Fig. 3)."""
    if model.kind == "lace":
        usable = np.flatnonzero(model.usable_)
        lam = model.laminar_[usable].reshape(len(usable), -1)
        cell = np.argmax(lam, axis=1)
        grid = model.grid
        return Flow(model.cluster_centers_[usable], grid.cell_direction(cell), grid.cell_speed(cell))
    if model.kind == "cliff":
        top = model.dominant_component_
        return Flow(model.locations_, model.means_[top, 0], model.means_[top, 1])
    raise ValueError(f"no flow for map kind {model.kind!r}")
