"""A frame's predictions as they are published: ranked, rounded arrays, turned into a
PredictionFrame Struct (for code that reads it) or written straight to JSON or msgpack.

The direct paths format the coordinates with numpy (`laced.pointjson`) instead of building
tens of thousands of small lists for the encoder. They decode to exactly the Struct's values
(tests check it; the msgpack bytes are even msgspec's own, the JSON pads its numbers to one
width), and the daemon, the recorder and `laced replay` all publish through them, so they
agree byte for byte.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import msgspec
import numpy as np

from laced.messages import PersonPrediction, PredictionFrame, Trajectory
from laced.pointjson import PointWriter, formattable, msgpack_point_lists

_json = msgspec.json.Encoder()
_msgpack = msgspec.msgpack.Encoder()


@dataclass(frozen=True)
class Outgoing:
    """header: the PredictionFrame fields other than ``persons``; per person (P) ids, on_map,
    laminar_dominance (None off the map); points float64 (P, k, T, 2) ranked by score, log_prob
    and probability (P, k) as lists; output float64 (P, T, 2), the single trajectory. Points are
    published rounded to ``decimals``."""

    header: dict[str, Any]
    ids: list[str]
    on_map: list[bool]
    laminar_dominance: list[float | None]
    points: np.ndarray
    log_prob: list[list[float]]
    probability: list[list[float]]
    output: np.ndarray
    decimals: int
    writer: PointWriter | None = None  # the run's, reused from frame to frame

    @cached_property
    def frame(self) -> PredictionFrame:
        """The message as a Struct, its paths as lists."""
        return self._build(np.round(self.points, self.decimals).tolist(), np.round(self.output, self.decimals).tolist())

    @cached_property
    def json(self) -> bytes:
        """The frame in JSON, without building the lists: decoded, it is ``self.frame``."""
        writer = self.writer or PointWriter()
        return self._encode(_json, lambda xy: writer.lists(xy, self.decimals))

    @cached_property
    def msgpack(self) -> bytes:
        """``msgspec.msgpack.encode(self.frame)``, without building the lists."""
        return self._encode(_msgpack, lambda xy: msgpack_point_lists(xy, self.decimals) if formattable(xy) else None)

    def _encode(self, encoder, point_rows: Callable[[np.ndarray], list[msgspec.Raw] | None]) -> bytes:
        """The frame encoded with its paths as pre-encoded rows (all paths, then the outputs),
        or as the Struct where ``point_rows`` cannot write them (None)."""
        p, k, t = self.points.shape[:3]
        rows = point_rows(np.concatenate([self.points.reshape(p * k, t, 2), self.output]))
        if rows is None:
            return encoder.encode(self.frame)
        return encoder.encode(self._build([rows[i * k : (i + 1) * k] for i in range(p)], rows[p * k :]))

    def _build(self, points: list, output: list) -> PredictionFrame:
        persons = [
            PersonPrediction(
                id=pid,
                on_map=self.on_map[i],
                laminar_dominance=self.laminar_dominance[i],
                best=0,
                trajectories=[
                    Trajectory(points=pts, log_prob=lp, probability=pr)
                    for pts, lp, pr in zip(points[i], self.log_prob[i], self.probability[i])
                ],
                output=output[i],
            )
            for i, pid in enumerate(self.ids)
        ]
        return PredictionFrame(persons=persons, **self.header)
