"""Wire messages: frozen msgspec Structs, decoded and validated once at the edge.

Evolve safely: new fields get defaults, an existing field never changes meaning, and
``SCHEMA_VERSION`` is bumped when a message gains fields. JSON Schemas generated from these
types live in ``schemas/`` (see `laced.schemas`); a test fails when they drift.
"""

from __future__ import annotations

from typing import Annotated, Union

import msgspec

SCHEMA_VERSION = 2

# Coordinates beyond this are tracking garbage (the largest sites are hundreds of metres).
MAX_ABS_COORD_M = 1.0e6
MAX_ABS_SPEED_M_S = 100.0

Coord = Annotated[float, msgspec.Meta(ge=-MAX_ABS_COORD_M, le=MAX_ABS_COORD_M, description="metres in frame_id")]
Velocity = Annotated[float, msgspec.Meta(ge=-MAX_ABS_SPEED_M_S, le=MAX_ABS_SPEED_M_S, description="m/s")]
Stamp = Annotated[float, msgspec.Meta(gt=0, description="unix time of the observation, seconds")]
MAX_ID_LENGTH = 128
PersonId = Annotated[str, msgspec.Meta(min_length=1, max_length=MAX_ID_LENGTH)]
FrameId = Annotated[str, msgspec.Meta(min_length=1, max_length=128)]


class Message(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Base of every wire message."""


# The per-person messages (hundreds per frame) are not tracked by the cyclic collector
# (``gc=False``): they hold only scalars, strings, lists of numbers and (PersonPrediction) its
# own Trajectories, so they can never be part of a reference cycle.


class PersonObservation(Message, gc=False):
    """One tracked person in a TrackFrame. ``id`` may be sent as an integer; it is normalised
    to its decimal string, so 7 and "7" are the same person (at most 128 characters either way)."""

    id: Union[PersonId, int]
    x_m: Coord
    y_m: Coord
    vx_m_s: Union[Velocity, None] = None
    vy_m_s: Union[Velocity, None] = None

    def __post_init__(self) -> None:
        if isinstance(self.id, int):
            text = str(self.id)
            # The bound of a string id holds for the string an integer becomes: the recorded
            # frame must decode again (laced replay) and match the TrackFrame schema.
            if len(text) > MAX_ID_LENGTH:
                raise ValueError(f"Expected `int` of length <= {MAX_ID_LENGTH} (decimal digits), got {len(text)} digits in field `id`")
            msgspec.structs.force_setattr(self, "id", text)


class TrackFrame(Message):
    """Persons seen by a tracker at one instant, on ``{prefix}/{site}/tracks/{source}``."""

    stamp_s: Stamp
    persons: list[PersonObservation]
    frame_id: FrameId = "map"


class Trajectory(Message, gc=False):
    """One sampled future: points at stamp_s + k dt for k = 1..horizon."""

    points: list[tuple[float, float]]
    log_prob: float
    probability: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)]


class PersonPrediction(Message, gc=False):
    """One person's futures: ``trajectories`` ranked by score (``best`` is the index of the most
    likely, always 0 from laced), and ``output``, the method's single trajectory (the frame's
    ``select`` rule, e.g. the score-weighted mean of the samples: what `laced eval` scores as
    ADE/FDE). Consumers that want one trajectory take ``output``, falling back on
    ``trajectories[best]`` when it is absent."""

    id: str
    on_map: bool
    laminar_dominance: Union[float, None]
    best: Annotated[int, msgspec.Meta(ge=0)]
    trajectories: list[Trajectory]
    output: Union[list[tuple[float, float]], None] = None


class PredictionFrame(Message):
    """Ranked predictions for the predictable persons of one input frame, on
    ``{prefix}/{site}/predictions/{source}``."""

    stamp_s: float
    frame_id: str
    map_version: int
    dt_s: float
    horizon_s: float
    persons: list[PersonPrediction]
    method: str = "lace"
    source: str = ""
    select: str = "most-likely"


# ---------------------------------------------------------------------------- daemon status
class LatencyStats(Message):
    """Processing latency of recent frames, from arrival at the daemon to predictions published
    (milliseconds, over the last ``count`` frames)."""

    count: int = 0
    p50_ms: Union[float, None] = None
    p90_ms: Union[float, None] = None
    p99_ms: Union[float, None] = None
    max_ms: Union[float, None] = None


class Status(Message):
    """Answer of the ``{prefix}/{site}/status`` queryable. ``rejected``: frames rejected by
    reason, and persons refused inside accepted frames under ``person_<reason>`` (the reasons:
    `laced.intake.REASONS`); ``recorder_dropped``: messages not recorded (queue full, or
    recording stopped by a write error, see ``recorder_error``)."""

    instance: str
    uptime_s: float
    map_version: int
    map_clusters: int
    map_source: str
    learning: bool
    frames_in: int
    frames_dropped: int
    rejected: dict[str, int]
    persons_tracked: int
    predictions_out: int
    persons_predicted: int
    observations_learned: int
    observations_pooled: int
    refinement_batches: int
    clusters_added: int
    snapshots_written: int
    last_snapshot: Union[str, None]
    recorder_file: Union[str, None]
    recorder_dropped: int
    latency: LatencyStats
    last_rejection: Union[str, None] = None
    schema_version: int = SCHEMA_VERSION
    # schema 2
    frames_accepted: int = 0
    sources: int = 0
    recorder_errors: int = 0
    recorder_error: Union[str, None] = None
    snapshot_errors: int = 0
    snapshot_error: Union[str, None] = None
    persons_on_map: int = 0  # of persons_predicted, those with a map centre within predict.radius_m


class MapSummary(Message):
    """Answer of the ``{prefix}/{site}/map`` queryable (``?format=lace`` answers the map file)."""

    kind: str
    version: int
    clusters: int
    bounds_m: tuple[float, float, float, float]
    dt_s: float
    observations: int
    time_span_s: tuple[Union[float, None], Union[float, None]]
    kl_nats_median: Union[float, None]
    has_running_sums: bool
    sources: list[str]
    schema_version: int = SCHEMA_VERSION


# ---------------------------------------------------------------------------- map events
class RefineEvent(Message, tag="refine", tag_field="kind"):
    """A batch of observations applied to the map by partial_fit. stamp_s: data time, the
    newest observation of the batch (the trackers' clock)."""

    stamp_s: float
    map_version: int
    observations: int
    clusters: int


class GrowEvent(Message, tag="grow", tag_field="kind"):
    """New clusters added where pooled observations lay beyond the growth radius. stamp_s:
    data time, the newest pooled observation (the trackers' clock)."""

    stamp_s: float
    map_version: int
    centers: list[tuple[float, float]]
    clusters: int
    bounds_m: tuple[float, float, float, float]


class SnapshotEvent(Message, tag="snapshot", tag_field="kind"):
    """The refined map written to ``path``. stamp_s: when it was written, by the daemon
    host's clock (not data time: a snapshot is not tied to an observation)."""

    stamp_s: float
    map_version: int
    path: str


MapEvent = Union[RefineEvent, GrowEvent, SnapshotEvent]
