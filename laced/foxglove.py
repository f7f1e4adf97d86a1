"""``foxglove.SceneUpdate`` messages (Foxglove's JSON schema layout) drawing what the daemon saw
and predicted: a sphere at each person's current position, the observed history as a thin line
and the most likely predicted trajectory as a thicker one. Recorded so that an MCAP log opens
in Foxglove's 3D panel as it is.
"""

from __future__ import annotations

import numpy as np
import msgspec

from laced.messages import TrackFrame


class _F(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Base of the Foxglove types (every field present, as Foxglove writes them)."""


class Time(_F):
    sec: int
    nsec: int


class Vector3(_F):
    x: float
    y: float
    z: float


class Point3(_F):
    x: float
    y: float
    z: float


class Quaternion(_F):
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    w: float = 1.0


class Pose(_F):
    position: Vector3
    orientation: Quaternion = Quaternion()


class Color(_F):
    r: float
    g: float
    b: float
    a: float


class KeyValuePair(_F):
    key: str
    value: str


class SpherePrimitive(_F):
    pose: Pose
    size: Vector3
    color: Color


class LinePrimitive(_F):
    type: int  # 0 LINE_STRIP, 1 LINE_LOOP, 2 LINE_LIST
    pose: Pose
    thickness: float
    scale_invariant: bool
    points: list[Point3]
    color: Color
    colors: list[Color] = []
    indices: list[int] = []


class TextPrimitive(_F):
    pose: Pose
    billboard: bool
    font_size: float
    scale_invariant: bool
    color: Color
    text: str


class SceneEntity(_F):
    timestamp: Time
    frame_id: str
    id: str
    lifetime: Time
    frame_locked: bool
    metadata: list[KeyValuePair] = []
    arrows: list[dict] = []
    cubes: list[dict] = []
    spheres: list[SpherePrimitive] = []
    cylinders: list[dict] = []
    lines: list[LinePrimitive] = []
    triangles: list[dict] = []
    texts: list[TextPrimitive] = []
    models: list[dict] = []


class SceneEntityDeletion(_F):
    timestamp: Time
    type: int  # 0 MATCHING_ID, 1 ALL
    id: str


class SceneUpdate(_F):
    deletions: list[SceneEntityDeletion]
    entities: list[SceneEntity]


_ORIGIN = Pose(Vector3(0.0, 0.0, 0.0))
_PERSON = Color(0.2, 0.6, 1.0, 1.0)
_HISTORY = Color(0.6, 0.6, 0.6, 0.8)
_BEST = Color(1.0, 0.45, 0.1, 0.9)
_OFF_MAP = Color(0.8, 0.2, 0.8, 0.9)


def stamp(t_s: float) -> Time:
    sec = int(np.floor(t_s))
    # The fraction apart keeps the nanoseconds a unix-time float has; one that rounds up to a
    # whole second carries into the seconds.
    extra, nsec = divmod(int(round((t_s - sec) * 1e9)), 1_000_000_000)
    return Time(sec + extra, nsec)


def _points(xy) -> list[Point3]:
    return [Point3(float(x), float(y), 0.0) for x, y in xy]


def scene_update(
    source: str, tracks: TrackFrame, ids: list[str] = (), paths: np.ndarray | None = None,
    on_map: list[bool] = (), history: np.ndarray | None = None, lifetime_s: float = 1.0,
) -> SceneUpdate:
    """Entities of one frame: every tracked person, and for the predicted ones (``ids`` (P,),
    with ``paths`` (P, T, 2) m, the method's single predicted path, ``on_map`` (P,) and
    ``history`` (P, O + 1, 2) m) their history and predicted path. A person not in a later
    scene disappears after ``lifetime_s``."""
    ts = stamp(tracks.stamp_s)
    lifetime = stamp(lifetime_s)
    predicted = {pid: i for i, pid in enumerate(ids)} if paths is not None else {}
    entities = []
    for person in tracks.persons:
        here = Pose(Vector3(person.x_m, person.y_m, 0.0))
        spheres = [SpherePrimitive(here, Vector3(0.4, 0.4, 1.7), _PERSON)]
        lines = []
        i = predicted.get(person.id)
        if i is not None:
            if history is not None:
                finite = history[i][np.isfinite(history[i]).all(axis=1)]
                lines.append(LinePrimitive(0, _ORIGIN, 0.05, False, _points(finite.tolist()), _HISTORY))
            path = [(person.x_m, person.y_m), *paths[i].tolist()]
            lines.append(LinePrimitive(0, _ORIGIN, 0.1, False, _points(path), _BEST if on_map[i] else _OFF_MAP))
        entities.append(
            SceneEntity(
                timestamp=ts, frame_id=tracks.frame_id, id=f"{source}/{person.id}", lifetime=lifetime,
                frame_locked=False, spheres=spheres, lines=lines,
            )
        )
    return SceneUpdate(deletions=[], entities=entities)
