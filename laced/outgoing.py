"""A frame's predictions as they are published: ranked arrays, turned into a PredictionFrame
Struct (for code that reads it) or written straight to JSON or msgpack.

The direct paths write the numbers with numpy (`laced.fixedjson`, and the msgpack point rows
below) instead of building tens of thousands of small lists for the encoder. They decode to
exactly the Struct's values (tests check it; the msgpack bytes are even msgspec's own, the JSON
pads its fields to fixed widths), and the daemon, the recorder and `laced replay` all publish
through them, so they agree byte for byte.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Any

import msgspec
import numpy as np

from laced.fixedjson import FrameWriter
from laced.messages import PersonPrediction, PredictionFrame, Trajectory

_json = msgspec.json.Encoder()
_msgpack = msgspec.msgpack.Encoder()


@dataclass(frozen=True)
class Outgoing:
    """header: the PredictionFrame fields other than ``persons``; per person (P): ids, on_map
    (P,) bool, laminar_dominance (P,) (NaN off the map: null); paths float64 (P, k + 1, T, 2),
    the k samples ranked by score and then the single output; log_prob and probability (P, k).
    Published rounded: paths to ``writer.point_decimals``, scores to ``writer.score_decimals``."""

    header: dict[str, Any]
    ids: list[str]
    on_map: np.ndarray
    laminar_dominance: np.ndarray
    paths: np.ndarray
    log_prob: np.ndarray
    probability: np.ndarray
    writer: FrameWriter  # the run's, reused from frame to frame

    @property
    def output(self) -> np.ndarray:
        """The single trajectory (P, T, 2)."""
        return self.paths[:, -1]

    @cached_property
    def frame(self) -> PredictionFrame:
        """The message as a Struct, its paths as lists."""
        paths = np.round(self.paths, self.writer.point_decimals)
        return self._build(paths[:, :-1].tolist(), paths[:, -1].tolist())

    @cached_property
    def json(self) -> bytes:
        """The frame in JSON, without building the lists: decoded, it is ``self.frame``."""
        persons = self.writer.persons(self.ids, self.on_map, self.laminar_dominance, self.paths, self.log_prob,
                                      self.probability)
        if persons is None:  # a number the writer cannot write: the Struct, encoded as it is
            return _json.encode(self.frame)
        return _json.encode(PredictionFrame(persons=msgspec.Raw(persons), **self.header))

    @cached_property
    def msgpack(self) -> bytes:
        """``msgspec.msgpack.encode(self.frame)``, without building the lists of points."""
        p, n, t = self.paths.shape[:3]  # n = k + 1 paths a person
        flat = self.paths.reshape(p * n, t, 2)
        if not np.isfinite(flat).all():
            return _msgpack.encode(self.frame)
        rows = msgpack_point_lists(flat, self.writer.point_decimals)
        return _msgpack.encode(self._build([rows[i * n : (i + 1) * n - 1] for i in range(p)], rows[n - 1 :: n]))

    def _build(self, points: list, output: list) -> PredictionFrame:
        d = self.writer.score_decimals
        kl = self.laminar_dominance
        dominance = [v if ok else None for v, ok in zip(np.round(kl, d).tolist(), np.isfinite(kl).tolist())]
        log_prob, probability = np.round(self.log_prob, d).tolist(), np.round(self.probability, d).tolist()
        persons = [
            PersonPrediction(
                id=pid,
                on_map=on,
                laminar_dominance=dominance[i],
                best=0,
                trajectories=[
                    Trajectory(points=pts, log_prob=lp, probability=pr)
                    for pts, lp, pr in zip(points[i], log_prob[i], probability[i])
                ],
                output=output[i],
            )
            for i, (pid, on) in enumerate(zip(self.ids, self.on_map.tolist()))
        ]
        return PredictionFrame(persons=persons, **self.header)


# A point in msgpack as msgspec writes it: a 2-array of two float64 (big-endian).
_MSGPACK_POINT = np.dtype([("array", "u1"), ("fx", "u1"), ("x", ">f8"), ("fy", "u1"), ("y", ">f8")])


def msgpack_point_lists(xy: np.ndarray, decimals: int) -> list[msgspec.Raw]:
    """The msgpack of each row of xy (B, T, 2) rounded to ``decimals``, as B Raw values: what
    ``msgspec.msgpack.encode(np.round(xy, decimals).tolist())`` writes for each row. Every
    row has the same length, so no packing is needed. xy must be finite."""
    b, t = xy.shape[0], xy.shape[1]
    header = bytes([0x90 | t]) if t < 16 else b"\xdc" + t.to_bytes(2, "big") if t < 2**16 else b"\xdd" + t.to_bytes(4, "big")
    rows = np.empty((b, len(header) + t * _MSGPACK_POINT.itemsize), dtype=np.uint8)
    rows[:, : len(header)] = np.frombuffer(header, dtype=np.uint8)
    pts = rows[:, len(header) :].view(_MSGPACK_POINT)  # (B, T)
    pts["array"], pts["fx"], pts["fy"] = 0x92, 0xCB, 0xCB
    rounded = np.round(xy, decimals)
    pts["x"], pts["y"] = rounded[..., 0], rounded[..., 1]
    data = rows.tobytes()
    view, width = memoryview(data), rows.shape[1]
    return [msgspec.Raw(view[i * width : (i + 1) * width]) for i in range(b)]
