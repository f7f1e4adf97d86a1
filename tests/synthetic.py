"""Synthetic tracks and observations with known answers, shared by the tests."""

from __future__ import annotations

import numpy as np

from laced.geometry import TWO_PI
from laced.observations import Observations
from laced.tracks import Tracks


def _corridor_path(s: np.ndarray, radius: float = 10.0) -> np.ndarray:
    """Points at arc length s along: east on y = 0 to x = 15, a quarter circle of ``radius``,
    then north along x = 15 + radius."""
    leg = 15.0
    arc = np.pi / 2 * radius
    ang = np.clip((s - leg) / radius, 0.0, np.pi / 2)
    x = np.where(s <= leg, s, leg + radius * np.sin(ang))
    y = np.where(s <= leg, 0.0, radius * (1.0 - np.cos(ang)))
    north = s > leg + arc
    x = np.where(north, leg + radius, x)
    y = np.where(north, radius + (s - leg - arc), y)
    return np.column_stack([x, y])


def l_corridor_tracks(n_persons: int = 60, speed: float = 1.2, seed: int = 0, t0: float = 1.0e9) -> Tracks:
    """People walk east along y ~ 0, turn left through a bend of about 10 m radius, and walk north to
    y ~ 30. Sampled at 1 Hz with 5 cm of position noise and a per-person lateral offset;
    each person starts 7 s after the previous one."""
    rng = np.random.default_rng(seed)
    t_all, p_all, xy_all = [], [], []
    for i in range(n_persons):
        s = np.arange(0.0, 48.0, speed)
        xy = _corridor_path(s, radius=10.0 + rng.normal(0.0, 0.5)) + rng.normal(0.0, 0.05, (len(s), 2))
        t_all.append(t0 + 7.0 * i + np.arange(len(s)))
        p_all.append(np.full(len(s), i))
        xy_all.append(xy)
    return Tracks(np.concatenate(t_all), np.concatenate(p_all).astype(np.int64), np.vstack(xy_all))


def straight_tracks(n_persons: int = 5, speed: float = 1.3, n_points: int = 40, t0: float = 1.0e9) -> Tracks:
    """Noise-free straight walkers at constant velocity in different headings."""
    t_all, p_all, xy_all = [], [], []
    for i in range(n_persons):
        heading = i * TWO_PI / n_persons + 0.3
        k = np.arange(n_points)
        xy = np.column_stack([np.cos(heading), np.sin(heading)]) * speed * k[:, None] + [i * 3.0, -i]
        t_all.append(t0 + k)
        p_all.append(np.full(n_points, i))
        xy_all.append(xy)
    return Tracks(np.concatenate(t_all), np.concatenate(p_all).astype(np.int64), np.vstack(xy_all))


def flow_with_noise(
    n: int = 600, noise_share: float = 0.25, seed: int = 0, centre=(0.0, 0.0), direction_sd: float = 0.08,
    speed_sd: float = 0.08,
) -> Observations:
    """Observations in one spot: a dominant flow east at 1.2 m/s plus scattered random motion."""
    rng = np.random.default_rng(seed)
    n_noise = int(n * noise_share)
    n_flow = n - n_noise
    direction = np.concatenate([rng.normal(0.0, direction_sd, n_flow) % TWO_PI, rng.uniform(0, TWO_PI, n_noise)])
    speed = np.concatenate([np.abs(rng.normal(1.2, speed_sd, n_flow)), rng.uniform(0.0, 2.5, n_noise)])
    order = rng.permutation(n)
    xy = np.asarray(centre) + rng.normal(0.0, 0.2, (n, 2))
    return Observations(np.arange(n, dtype=float), xy, speed[order], direction[order])


def random_observations(n: int = 3000, seed: int = 0, extent: float = 10.0) -> Observations:
    rng = np.random.default_rng(seed)
    return Observations(
        t=np.sort(rng.uniform(0, 1000, n)),
        xy=rng.uniform(0, extent, (n, 2)),
        speed=np.abs(rng.normal(1.0, 0.5, n)),
        direction=rng.uniform(0, TWO_PI, n),
    )
