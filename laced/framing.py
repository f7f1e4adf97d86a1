"""Track frames as a tracker would publish them, made from dataset tracks (for sample logs,
replays and benchmarks): every person's position at each frame time of a fixed rate, linearly
interpolated within continuous pieces of their track (split at gaps longer than ``max_gap_s``)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from laced.keys import Keys
from laced.mcaplog import TRACK_SCHEMA, LogWriter
from laced.messages import PersonObservation, TrackFrame
from laced.tracks import Tracks


def frames_from_tracks(tracks: Tracks, rate_hz: float, max_gap_s: float = 1.5) -> Iterator[TrackFrame]:
    """Non-empty frames at multiples of 1 / rate_hz (unix time), oldest first."""
    if not rate_hz > 0:
        raise ValueError(f"rate_hz must be positive, got {rate_hz}")
    if len(tracks) == 0:
        return
    order = np.lexsort((tracks.t, tracks.person))
    t, person, xy = tracks.t[order], tracks.person[order], tracks.xy[order]
    keep = np.concatenate([[True], (np.diff(person) != 0) | (np.diff(t) > 0)])
    t, person, xy = t[keep], person[keep], xy[keep]
    new = np.concatenate([[True], (np.diff(person) != 0) | (np.diff(t) > max_gap_s)])
    piece = np.cumsum(new) - 1
    first = np.flatnonzero(new)
    last = np.concatenate([first[1:] - 1, [len(t) - 1]])
    # Frame numbers n (time n / rate) inside each piece.
    n0 = np.ceil(t[first] * rate_hz - 1e-9).astype(np.int64)
    n1 = np.floor(t[last] * rate_hz + 1e-9).astype(np.int64)
    count = np.maximum(n1 - n0 + 1, 0)
    which = np.repeat(np.arange(len(first)), count)
    n = n0[which] + np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
    stride = float(t.max() - t.min()) + 10.0
    u = (t - t.min()) + piece * stride
    uq = (n / rate_hz - t.min()) + which * stride
    pos = np.column_stack([np.interp(uq, u, xy[:, 0]), np.interp(uq, u, xy[:, 1])])
    ids = person[first][which]
    by_frame = np.lexsort((ids, n))
    n, ids, pos = n[by_frame], ids[by_frame], np.round(pos[by_frame], 3)
    bounds = np.flatnonzero(np.concatenate([[True], np.diff(n) != 0, [True]]))
    for a, b in zip(bounds[:-1], bounds[1:]):
        yield TrackFrame(
            stamp_s=float(n[a] / rate_hz),
            persons=[PersonObservation(id=str(i), x_m=float(x), y_m=float(y)) for i, (x, y) in zip(ids[a:b].tolist(), pos[a:b].tolist())],
        )


def write_track_log(frames, path: str | Path, keys: Keys = Keys(), source: str = "tracker", chunk_bytes: int = 65_536) -> int:
    """Write frames of one source into an MCAP log as the daemon records them; returns the count."""
    import msgspec

    enc = msgspec.json.Encoder()
    topic = keys.tracks(source)
    n = 0
    with open(path, "wb") as fh:
        w = LogWriter(fh, chunk_bytes)
        for n, frame in enumerate(frames, start=1):
            w.write(topic, TRACK_SCHEMA, enc.encode(frame), int(round(frame.stamp_s * 1e9)), n - 1, metadata={"source": source})
        w.finish()
    return n
