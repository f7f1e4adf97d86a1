"""Synthetic tracker feeds for the daemon tests: people walking across the bundled map's area."""

from __future__ import annotations

import numpy as np

from laced.messages import PersonObservation, TrackFrame


def walker_frames(n_persons: int = 12, rate_hz: float = 10.0, duration_s: float = 30.0, t0: float = 1.351e9,
                  seed: int = 0, centre=(-12.5, 2.5)) -> list[TrackFrame]:
    """Frames at ``rate_hz``: each person walks straight at 1-1.5 m/s with a little noise,
    entering at a random time, for 10-25 s, around ``centre`` (the middle of the ATC area)."""
    rng = np.random.default_rng(seed)
    start = rng.uniform(0, duration_s / 2, n_persons)
    length = rng.uniform(10, 25, n_persons)
    heading = rng.uniform(0, 2 * np.pi, n_persons)
    speed = rng.uniform(1.0, 1.5, n_persons)
    origin = np.asarray(centre) - 0.5 * (speed * length)[:, None] * np.column_stack([np.cos(heading), np.sin(heading)])
    frames = []
    for k in range(int(duration_s * rate_hz)):
        t = k / rate_hz
        persons = []
        for i in np.flatnonzero((t >= start) & (t <= start + length)):
            d = speed[i] * (t - start[i])
            x, y = origin[i] + d * np.array([np.cos(heading[i]), np.sin(heading[i])]) + rng.normal(0, 0.02, 2)
            persons.append(PersonObservation(id=int(i) if i % 2 else f"p{i}", x_m=float(x), y_m=float(y)))
        if persons:
            frames.append(TrackFrame(stamp_s=t0 + t, persons=persons))
    return frames


def feed(client, frames: list[TrackFrame], until, pause_s: float = 0.01, source: str | None = None) -> int:
    """Publish ``frames`` through a laced.client Client, one every ``pause_s``, until ``until()``
    holds (or the frames run out); the number sent."""
    import time

    sent = 0
    for frame in frames:
        if until():
            break
        client.publish(frame, source)
        sent += 1
        time.sleep(pause_s)
    return sent
