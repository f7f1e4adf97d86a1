"""The discrete (speed, direction) state grid of a LaCE map and its measurement model."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from laced.geometry import TWO_PI


@dataclass(frozen=True)
class VelocityGrid:
    """n_speed bins of speed_bin_m_s from 0 by n_direction bins over [0, 2 pi).

    A state (cell) J is numbered ``speed_bin * n_direction + direction_bin``, so a (K, n_states)
    array reshapes to (K, n_speed, n_direction), the layout of the authors' published maps.
    """

    speed_bin_m_s: float = 0.2
    n_speed: int = 25
    n_direction: int = 36

    def __post_init__(self) -> None:
        if not self.speed_bin_m_s > 0 or self.n_speed < 1 or self.n_direction < 1:
            raise ValueError(f"invalid velocity grid {self}")

    @property
    def n_states(self) -> int:
        return self.n_speed * self.n_direction

    @property
    def max_speed_m_s(self) -> float:
        return self.speed_bin_m_s * self.n_speed

    @property
    def direction_bin_rad(self) -> float:
        return TWO_PI / self.n_direction

    @property
    def speed_centres(self) -> np.ndarray:
        return (np.arange(self.n_speed) + 0.5) * self.speed_bin_m_s

    @property
    def direction_centres(self) -> np.ndarray:
        return (np.arange(self.n_direction) + 0.5) * self.direction_bin_rad

    def cell(self, speed: np.ndarray, direction: np.ndarray) -> np.ndarray:
        """State index of each (speed m/s, direction rad); faster than the grid goes to the last bin.
        A speed of 0 has no direction: `VelocityGrid.directionless` says which to spread."""
        s = np.clip((np.asarray(speed) / self.speed_bin_m_s).astype(np.int64), 0, self.n_speed - 1)
        d = (np.asarray(direction) % TWO_PI / self.direction_bin_rad).astype(np.int64) % self.n_direction
        return s * self.n_direction + d

    @staticmethod
    def directionless(speed: np.ndarray) -> np.ndarray:
        """Which velocities have no direction (bool): a step of length 0, whose arctan2 of 0 is
        a convention, not a heading. They count towards every direction of their speed alike."""
        return np.asarray(speed) <= 0

    def cell_direction(self, cell: np.ndarray) -> np.ndarray:
        """Direction bin centre (rad) of state indices."""
        return (np.asarray(cell) % self.n_direction + 0.5) * self.direction_bin_rad

    def cell_speed(self, cell: np.ndarray) -> np.ndarray:
        """Speed bin centre (m/s) of state indices."""
        return (np.asarray(cell) // self.n_direction + 0.5) * self.speed_bin_m_s

    def measurement(
        self, speed: np.ndarray, direction: np.ndarray, sigma_direction_rad: float, sigma_speed_m_s: float
    ) -> np.ndarray:
        """Unnormalised measurement model M_i(J), float64 (N, n_states).

        M_i(J) = exp(-(wrap(w_i - w_J)^2 / (2 s_w^2) + (v_i - v_J)^2 / (2 s_v^2))). It factorises
        into a speed and a direction term (`measurement_factors`), so it is built as an outer
        product.
        """
        mv, mw = self.measurement_factors(speed, direction, sigma_direction_rad, sigma_speed_m_s)
        return np.einsum("ns,nd->nsd", mv, mw).reshape(len(mv), self.n_states)

    def measurement_factors(
        self, speed: np.ndarray, direction: np.ndarray, sigma_direction_rad: float, sigma_speed_m_s: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """The speed and direction factors of the measurement model, float64 (N, n_speed) and
        (N, n_direction): M_i(s * n_direction + d) = speed[i, s] * direction[i, d].

        Speeds beyond the grid are clipped to its edge, as in the raw histogram, which also
        keeps M away from underflow for tracking glitches. A velocity without a direction
        (`directionless`) has a direction factor of 1 for every direction: it tells the speed only.
        """
        # In place: these run on every partial_fit chunk, and each temporary costs a pass.
        v = np.clip(np.asarray(speed, dtype=float), 0.0, self.max_speed_m_s)
        mv = np.subtract(v[:, None], self.speed_centres[None, :])
        _gaussian(mv, sigma_speed_m_s)
        mw = np.subtract((np.asarray(direction, dtype=float) % TWO_PI)[:, None], self.direction_centres[None, :])
        # Directions and centres both lie in [0, 2 pi), so |wrap(difference)| is
        # min(|d|, 2 pi - |d|): the same floats as wrapping, without a modulo or masks.
        np.abs(mw, out=mw)
        np.minimum(mw, TWO_PI - mw, out=mw)
        _gaussian(mw, sigma_direction_rad)
        still = self.directionless(v)
        if still.any():
            mw[still] = 1.0
        return mv, mw


def _gaussian(d: np.ndarray, sigma: float) -> None:
    """d <- exp(-(d / sigma)^2 / 2), in place."""
    np.divide(d, sigma, out=d)
    np.square(d, out=d)
    np.multiply(d, -0.5, out=d)
    np.exp(d, out=d)
