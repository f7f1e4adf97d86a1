"""Velocity observations for maps, and the observed motion of a person for predictors.

Both come from finite differences of positions on the dt grid: the datasets' own speed
columns disagree with their positions, so they are never used.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from laced.geometry import TWO_PI, wrap_angle
from laced.tracks import Segments


@dataclass(frozen=True)
class Observations:
    """Velocity observations (N,) each: time (unix s), position (m), speed (m/s), direction.

    direction is in radians in [0, 2 pi), 0 along +x. An observation sits at the position the
    person reached, with the velocity that brought them there (causal: available online as
    soon as the point is).
    """

    t: np.ndarray
    xy: np.ndarray
    speed: np.ndarray
    direction: np.ndarray

    def __len__(self) -> int:
        return len(self.t)

    def __getitem__(self, index) -> "Observations":
        return Observations(self.t[index], self.xy[index], self.speed[index], self.direction[index])

    @classmethod
    def from_segments(cls, seg: Segments) -> "Observations":
        """One observation per consecutive pair of grid points within each segment."""
        if seg.t.size == 0:
            return cls.empty()
        d = np.diff(seg.xy, axis=0)
        first_of_segment = np.zeros(len(seg.t), dtype=bool)
        first_of_segment[seg.start[:-1]] = True
        valid = ~first_of_segment[1:]
        d = d[valid]
        return cls(
            t=seg.t[1:][valid],
            xy=seg.xy[1:][valid],
            speed=np.hypot(d[:, 0], d[:, 1]) / seg.dt_s,
            direction=np.arctan2(d[:, 1], d[:, 0]) % TWO_PI,
        )

    @classmethod
    def from_velocities(cls, t, xy, vxy) -> "Observations":
        vxy = np.asarray(vxy, dtype=float)
        return cls(
            t=np.asarray(t, dtype=float),
            xy=np.asarray(xy, dtype=float),
            speed=np.hypot(vxy[:, 0], vxy[:, 1]),
            direction=np.arctan2(vxy[:, 1], vxy[:, 0]) % TWO_PI,
        )

    @classmethod
    def empty(cls) -> "Observations":
        z = np.zeros(0)
        return cls(z, np.zeros((0, 2)), z, z)

    @classmethod
    def concatenate(cls, parts: list["Observations"]) -> "Observations":
        if not parts:
            return cls.empty()
        return cls(
            np.concatenate([p.t for p in parts]),
            np.concatenate([p.xy for p in parts]),
            np.concatenate([p.speed for p in parts]),
            np.concatenate([p.direction for p in parts]),
        )


def check_observations(X: Observations) -> Observations:
    """X as a map's fit and partial_fit take it, or an error naming what is wrong: fields of
    matching lengths (xy (N, 2)), finite numbers, speeds >= 0. Arrays pass as they are; lists become float64."""
    if not isinstance(X, Observations):
        raise TypeError(f"expected Observations, got {type(X).__name__}")
    fields = {name: np.asarray(getattr(X, name)) for name in ("t", "xy", "speed", "direction")}
    for name, a in fields.items():
        if a.dtype.kind not in "iuf":
            raise TypeError(f"observations' {name} must hold numbers, got dtype {a.dtype}")
    n = len(fields["t"])
    if fields["xy"].shape != (n, 2) or any(fields[k].shape != (n,) for k in ("t", "speed", "direction")):
        shapes = ", ".join(f"{k} {a.shape}" for k, a in fields.items())
        raise ValueError(f"observations need t, speed, direction (N,) and xy (N, 2); got {shapes}")
    if any(fields[k] is not getattr(X, k) for k in fields):
        X = Observations(**fields)
    finite = np.isfinite(X.xy).all(axis=1) & np.isfinite(X.speed) & np.isfinite(X.direction) & np.isfinite(X.t)
    if not finite.all():
        raise ValueError(f"{int((~finite).sum())} observations have NaN or infinite values")
    # A speed is a magnitude: a signed one (a velocity component given as the speed) was taken
    # for standing still by the maps' histograms, silently.
    if (X.speed < 0).any():
        raise ValueError(f"{int((X.speed < 0).sum())} observations have a negative speed; speed is the magnitude "
                         "in m/s (direction, in radians, gives the heading)")
    return X


SPEED_ESTIMATES = ("speeds", "velocity")


@functools.lru_cache(maxsize=64)
def _age_kernel(n_vel: int, sigma_steps: float) -> np.ndarray:
    """The Gaussian weights of velocities 1 (oldest) .. n_vel (newest) of a history, read only."""
    age = np.arange(n_vel, 0, -1, dtype=float)
    w = np.exp(-0.5 * (age / sigma_steps) ** 2)
    w.flags.writeable = False
    return w


class PastVelocities:
    """The O finite-difference velocities of each person's history (P, O + 1, 2), weighted by a
    zero-mean Gaussian kernel of ``sigma_steps`` over their age (1 for the most recent), as in
    the ATLAS benchmark. Computed once per batch: both the motion and the turn rate read them.

    v: velocities (P, O, 2), zero where undefined (NaN history rows); w: their weights (P, O),
    zero where undefined; total: the weight sums (P,), 1 where all are zero; speed: |v| (P, O).
    """

    # Each numpy call on these small arrays costs microseconds (the daemon runs it once per
    # frame, after 100 ms idle): the steps below are those of np.diff and of np.where with a
    # guarded division, written with fewer calls, for the same numbers.

    def __init__(self, history: np.ndarray, dt_s: float, sigma_steps: float = 1.5) -> None:
        v = (history[:, 1:] - history[:, :-1]) / dt_s  # (P, O, 2)
        valid = np.isfinite(v).all(axis=2)
        w = np.where(valid, _age_kernel(v.shape[1], sigma_steps), 0.0)
        total = w.sum(axis=1)
        self.dt_s = dt_s
        self.total = np.where(total > 0, total, 1.0)
        self.w = w
        self.v = np.where(valid[..., None], v, 0.0)
        self.speed = np.hypot(self.v[..., 0], self.v[..., 1])

    def motion(self, speed_estimate: str = "speeds") -> tuple[np.ndarray, np.ndarray]:
        """Speed (m/s) and heading (rad) per person: see `observed_motion`."""
        if speed_estimate not in SPEED_ESTIMATES:
            raise ValueError(f"unknown speed estimate {speed_estimate!r}; choose one of {', '.join(SPEED_ESTIMATES)}")
        v, w, s = self.v, self.w, self.speed
        if speed_estimate == "speeds":
            speed = (w * s).sum(axis=1) / self.total
        else:
            speed = np.hypot((w * v[..., 0]).sum(axis=1), (w * v[..., 1]).sum(axis=1)) / self.total
        moving = s[..., None] > 0
        unit = np.divide(v, s[..., None], out=np.zeros_like(v), where=moving)
        cx = (w * unit[..., 0]).sum(axis=1)
        cy = (w * unit[..., 1]).sum(axis=1)
        return speed, np.arctan2(cy, cx)

    def turn_rate(self, min_speed_m_s: float = 0.3) -> np.ndarray:
        """Turn rate (rad/s) per person: see `observed_turn_rate`."""
        v, w, s = self.v, self.w, self.speed
        direction = np.arctan2(v[..., 1], v[..., 0])
        change = direction[:, 1:] - direction[:, :-1]
        wrap_angle(change, out=change)
        usable = (s >= min_speed_m_s) & (w > 0)
        wt = np.where(usable[:, 1:] & usable[:, :-1], w[:, 1:], 0.0)
        total = wt.sum(axis=1)
        mean = np.divide((wt * change).sum(axis=1), total, out=np.zeros(len(total)), where=total > 0)
        return mean / self.dt_s


def observed_motion(
    history: np.ndarray, dt_s: float, sigma_steps: float = 1.5, speed_estimate: str = "speeds"
) -> tuple[np.ndarray, np.ndarray]:
    """Speed (m/s) and heading (rad) from the last positions of each person.

    history: float64 (P, O + 1, 2), oldest first, the current position last; leading rows may be
    NaN where a person has been seen for less than O steps (at least two points are needed).
    The O finite-difference velocities are weighted as `PastVelocities` says; the heading is the
    weighted circular mean of the velocity directions. ``speed_estimate``: "speeds" (the paper)
    takes the weighted mean of the speeds; "velocity" the length of the weighted mean velocity,
    which is near zero for a person standing in tracker jitter (steps of random direction) and
    equal to "speeds" for a person walking straight. A person standing still (all velocities
    zero) gets speed 0 and heading 0.
    """
    return PastVelocities(history, dt_s, sigma_steps).motion(speed_estimate)


def observed_turn_rate(history: np.ndarray, dt_s: float, sigma_steps: float = 1.5, min_speed_m_s: float = 0.3) -> np.ndarray:
    """Turn rate (rad/s, counter-clockwise positive) of each person, (P,).

    The weighted mean (the kernel of `observed_motion`, by the age of the later velocity) of the
    heading changes between consecutive finite-difference velocities, counting only pairs where
    both are at least ``min_speed_m_s`` (slower steps have no reliable direction); 0 without such
    a pair.
    """
    return PastVelocities(history, dt_s, sigma_steps).turn_rate(min_speed_m_s)
