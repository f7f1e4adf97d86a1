"""MCAP logs of laced: channels, writing, and reading back (also files cut short by a crash).

A log holds JSON messages (message encoding ``json``) whose schemas are the JSON Schemas of
`laced.schemas` (schema encoding ``jsonschema``): track frames on one channel per source (topic
``{prefix}/{site}/tracks/{source}``, the Zenoh key they came in on), predictions likewise,
map events on ``{prefix}/{site}/map/events`` and optionally a ``foxglove.SceneUpdate`` channel.
Track messages carry the daemon's frame number in ``sequence`` (it seeds that frame's sampler).
A file may carry the settings it was recorded with (metadata ``laced``), the maps served when
it began (attachments ``map.<kind>``: ``map.lace``, ``map.cliff``) and the observations then
pooled for map growth (attachment ``growth.pool``, a `laced.poolfile`).
"""

from __future__ import annotations

import json
import logging
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import msgspec
import numpy as np
from mcap.exceptions import McapError
from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from laced import datasets, schemas
from laced.buffers import listed_once
from laced.errors import DataError
from laced.keys import Keys
from laced.messages import TrackFrame
from laced.tracks import Tracks

log = logging.getLogger(__name__)

SCHEMA_ENCODING = "jsonschema"
MESSAGE_ENCODING = "json"
PROFILE = "laced"
METADATA_NAME = "laced"
TRACK_SCHEMA = "laced.TrackFrame"
PREDICTION_SCHEMA = "laced.PredictionFrame"
MAP_EVENT_SCHEMA = "laced.MapEvent"
SCENE_SCHEMA = "foxglove.SceneUpdate"


def map_attachment(kind: str) -> str:
    """The name of the attachment holding the served map of ``kind`` (map.lace, map.cliff)."""
    return f"map.{kind}"


# The growth pool when the file began: with it, a replay that learns grows the map as the daemon
# did after a restart (the pool came back from its snapshot) or after a file before it.
POOL_ATTACHMENT = "growth.pool"


def map_events_topic(keys: Keys) -> str:
    return f"{keys.base}/map/events"


def scene_topic(keys: Keys) -> str:
    return f"{keys.base}/scene"


class LogWriter:
    """An MCAP writer that registers each schema and (topic, schema) channel on first use.

    Not thread-safe: one thread owns it (the recorder's, or a converter's).
    """

    def __init__(self, stream: IO[bytes], chunk_bytes: int = 65_536) -> None:
        self._writer = Writer(stream, chunk_size=chunk_bytes, compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library="laced")
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, str], int] = {}
        self.messages = 0

    def channel(self, topic: str, schema_name: str, metadata: dict[str, str] | None = None) -> int:
        key = (topic, schema_name)
        cid = self._channels.get(key)
        if cid is None:
            sid = self._schemas.get(schema_name)
            if sid is None:
                data = schemas.render(schemas.generate_one(schema_name)).encode()
                sid = self._schemas[schema_name] = self._writer.register_schema(schema_name, SCHEMA_ENCODING, data)
            cid = self._channels[key] = self._writer.register_channel(topic, MESSAGE_ENCODING, sid, metadata or {})
        return cid

    def write(self, topic: str, schema_name: str, data: bytes, log_time_ns: int, sequence: int = 0,
              publish_time_ns: int | None = None, metadata: dict[str, str] | None = None) -> None:
        cid = self.channel(topic, schema_name, metadata)
        self._writer.add_message(
            cid, log_time=log_time_ns, data=data,
            publish_time=log_time_ns if publish_time_ns is None else publish_time_ns, sequence=sequence,
        )
        self.messages += 1

    def metadata(self, name: str, data: dict[str, str]) -> None:
        self._writer.add_metadata(name, data)

    def attach(self, name: str, data: bytes, log_time_ns: int, media_type: str = "application/octet-stream") -> None:
        self._writer.add_attachment(log_time_ns, log_time_ns, name, media_type, data)

    def flush(self) -> None:
        """Close the open chunk and hand everything to the OS (survives a killed process)."""
        self._writer.flush()

    def finish(self) -> None:
        self._writer.finish()


@dataclass(frozen=True)
class LogMessage:
    topic: str
    schema: str
    channel_metadata: dict[str, str]
    log_time_ns: int
    sequence: int
    data: bytes


@dataclass
class LogContents:
    """What `read_log` found besides the messages: settings, the map at start, truncation."""

    metadata: dict[str, dict[str, str]]
    attachments: dict[str, bytes]
    truncated: bool = False
    messages: int = 0


# What a file cut off mid-record raises inside the mcap reader.
_TRUNCATION = (McapError, EOFError, struct.error, zlib.error, ValueError, OSError)


def read_log(path: str | Path, contents: LogContents | None = None) -> Iterator[LogMessage]:
    """Messages of an MCAP file in file order. A file cut short (a crash) is read up to its
    last complete chunk; ``contents.truncated`` then says so and a warning is logged."""
    path = Path(path)
    contents = contents if contents is not None else LogContents({}, {})
    try:
        fh = open(path, "rb")
    except OSError as exc:
        raise DataError(f"{path}: cannot open ({exc.strerror})") from None
    schema_names: dict[int, str] = {}
    channels: dict[int, Channel] = {}
    header = False
    with fh:
        reader = StreamReader(fh, validate_crcs=True, record_size_limit=1 << 30)
        try:
            for record in reader.records:
                if isinstance(record, Message):
                    ch = channels.get(record.channel_id)
                    if ch is None:
                        continue
                    contents.messages += 1
                    yield LogMessage(
                        ch.topic, schema_names.get(ch.schema_id, ""), dict(ch.metadata), record.log_time,
                        record.sequence, record.data,
                    )
                elif isinstance(record, Schema):
                    schema_names[record.id] = record.name
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Metadata):
                    contents.metadata[record.name] = dict(record.metadata)
                elif isinstance(record, Attachment):
                    contents.attachments[record.name] = bytes(record.data)
                elif isinstance(record, Header):
                    header = True
        except _TRUNCATION as exc:
            # A file that begins as MCAP and ends early is a cut recording (a daemon killed in
            # its first moments ends inside its first records), not another format.
            if not header:
                # Some reader errors (EndOfFile) carry no text; an exception object is always true.
                detail = str(exc) or ("empty file" if path.stat().st_size == 0 else f"cut short, {type(exc).__name__}")
                raise DataError(f"{path}: not a readable MCAP file ({detail})") from None
            contents.truncated = True
            log.warning("%s: truncated (crash?); read %d messages up to the last complete chunk", path, contents.messages)


_track_decoder = msgspec.json.Decoder(TrackFrame)


@dataclass(frozen=True)
class LoggedFrame:
    source: str
    sequence: int
    log_time_ns: int
    frame: TrackFrame


def read_track_frames(path: str | Path, contents: LogContents | None = None) -> list[LoggedFrame]:
    """The track frames of a log in file order, decoded and validated."""
    out = []
    for m in read_log(path, contents):
        if m.schema != TRACK_SCHEMA:
            continue
        try:
            frame = _track_decoder.decode(m.data)
        except msgspec.DecodeError as exc:
            raise DataError(f"{path}: bad track frame #{m.sequence} on {m.topic}: {exc}") from None
        source = m.channel_metadata.get("source") or m.topic.rsplit("/", 1)[-1]
        out.append(LoggedFrame(source, m.sequence, m.log_time_ns, frame))
    return out


def source_restarts(frames: list[LoggedFrame]) -> list[bool]:
    """Per frame: stamped at or before its source's previous frame in the log. The daemon admits
    such a frame only once it takes the source as restarted (``limits.restart_after_s``) and then
    forgets the source's persons: from this frame on, its ids are new persons."""
    last: dict[str, float] = {}
    out = []
    for f in frames:
        out.append(f.frame.stamp_s <= last.get(f.source, -np.inf))
        last[f.source] = f.frame.stamp_s
    return out


def source_runs(frames: list[LoggedFrame]) -> list[int]:
    """Per frame: how many times its source had restarted (`source_restarts`) up to it; an id
    is one person within one run of its source."""
    count: dict[str, int] = {}
    out = []
    for f, restarted in zip(frames, source_restarts(frames)):
        out.append(count.get(f.source, 0) + restarted)
        count[f.source] = out[-1]
    return out


def frames_to_tracks(frames: list[LoggedFrame], sources: tuple[str, ...] = ()) -> tuple[Tracks, list[tuple[str, str, int]]]:
    """Raw samples of all persons: Tracks with integer person numbers, and the (source, id, run)
    of each number; run is the frame's `source_runs`, so an id after a restart is another
    person, as the daemon takes it, not the old timeline interleaved. The
    entries of an id listed twice in one frame are left out, as the daemon's buffers leave them."""
    keys: dict[tuple[str, str, int], int] = {}
    t, person, xy = [], [], []
    for f, r in zip(frames, source_runs(frames)):
        persons = f.frame.persons
        for i in listed_once([p.id for p in persons])[0].values():
            p = persons[i]
            k = (f.source, p.id, r)
            n = keys.setdefault(k, len(keys))
            t.append(f.frame.stamp_s)
            person.append(n)
            xy.append((p.x_m, p.y_m))
    tracks = Tracks(
        np.asarray(t, dtype=float), np.asarray(person, dtype=np.int64), np.asarray(xy, dtype=float).reshape(-1, 2),
        sources,
    )
    return tracks, list(keys)


@datasets.register("mcap-tracks", ".mcap")
def read_mcap_tracks(path: Path) -> Tracks:
    """TrackFrame messages of an MCAP log (as `laced serve --record` writes), as raw tracks;
    persons are told apart by (source, id)."""
    tracks, _ = frames_to_tracks(read_track_frames(path), (str(path),))
    if len(tracks) == 0:
        raise DataError(f"{path}: no {TRACK_SCHEMA} messages")
    return tracks


def recorded_settings(contents: LogContents) -> dict[str, Any] | None:
    """The config a daemon recorded into the log (a plain dict), if any."""
    meta = contents.metadata.get(METADATA_NAME)
    if not meta or "config" not in meta:
        return None
    return json.loads(meta["config"])
