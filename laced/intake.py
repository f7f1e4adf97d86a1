"""Admission of track frames: every check a frame passes before the pipeline sees it.

The checks run cheapest first, so a flood of junk costs little: the key (one source chunk under
``{prefix}/{site}/tracks/``), the payload size, the number of sources, the source's frame rate,
the payload's encoding, decoding into a `TrackFrame` (schema, types, ranges, finite numbers),
the persons per frame and the stamp (after the source's last one, within a window around this
host's clock; a source that stays behind its own last stamp for ``limits.restart_after_s`` is
taken as restarted and starts over). A frame that fails one is dropped with a `Rejection`: a
reason (the keys of `REASONS`), the field and a message. `RejectionLog` counts them by reason
and logs each reason at most once per interval. Persons the buffers refuse inside an accepted
frame are counted there too, under ``person_<reason>``.

Per-source state (rate tokens, last stamp) is bounded by ``limits.max_sources``; a source silent
for ``limits.source_idle_s`` is forgotten (`Intake.forget_idle`), so a tracker that went away
does not hold a place forever; one still sending but with every frame rejected that long keeps
its place, and what was tracked of it is forgotten (`Intake.unserved`).
"""

from __future__ import annotations

import json
import logging
import math
import re
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import msgspec

from laced import transport
from laced.config import Limits
from laced.keys import Keys
from laced.messages import TrackFrame

log = logging.getLogger(__name__)

IDLE_CHECK_S = 1.0  # how often the daemon (and replay, by log time) looks for silent sources
KEYS_REMEMBERED_PER_SOURCE = 4  # valid track keys remembered, per limits.max_sources

# What each reason means (frame-level; the buffers' person-level reasons are prefixed person_).
REASONS = {
    "bad_key": "the key under tracks/ is not one plain key chunk (no '/', spaces, non-ASCII, 1-64 characters)",
    "payload_too_large": "payload larger than limits.max_payload_bytes",
    "too_many_sources": "a new source while limits.max_sources are active",
    "rate_limit": "more frames per second from one source than limits.max_frames_per_s",
    "unknown_encoding": "a Zenoh encoding other than JSON (application/json, text/json, zenoh/bytes, "
                        "zenoh/string) or application/msgpack",
    "malformed": "not parseable as its encoding (JSON or msgpack)",
    "missing_field": "a required field is absent",
    "unknown_field": "a field the message does not define",
    "wrong_type": "a field of the wrong type",
    "non_finite": "NaN or an infinite number",
    "out_of_range": "a number or string outside its range (coordinates beyond 1e6 m, stamp <= 0, ...)",
    "too_many_persons": "more persons in one frame than limits.max_persons_per_frame",
    "wrong_frame": "a frame_id other than the maps' frame (setting frame_id)",
    "stamp_too_old": "stamped before limits.min_stamp_s, or more than limits.max_stamp_age_s behind this host's clock",
    "stamp_in_future": "stamped more than limits.max_stamp_ahead_s ahead of this host's clock",
    "out_of_order": "stamped at or before the previous accepted frame of its source (before it for limits.restart_after_s: then it starts over; a repeated stamp never does)",
    "internal_error": "the frame made the worker fail (a bug: the log has the traceback)",
}
PERSON_REASONS = {
    "person_duplicate_person": "a person id listed more than once in one frame (every entry of it is dropped)",
    "person_persons_limit": "a new person while limits.max_persons are tracked",
    "person_stale_sample": "a person's sample not after their previous one",
}

# Zenoh encodings read as JSON: the explicit ones and Zenoh's defaults for bytes and strings
# (what a publisher that sets no encoding sends).
JSON_ENCODINGS = frozenset({transport.JSON, "text/json", "zenoh/bytes", "zenoh/string", ""})
MSGPACK_ENCODINGS = frozenset({transport.MSGPACK})

_AT = re.compile(r" - at `(\$[^`]*)`$")
_NAMED = re.compile(r"field `([^`]+)`")
_BOUND = re.compile(r"^Expected `[^`]+`( of length)? (<|>|<=|>=) ")
_STEP = re.compile(r"\.([^.\[]+)|\[(\d+)\]")


@dataclass(frozen=True)
class Rejection:
    reason: str
    field: str
    message: str

    def detail(self, key: str) -> str:
        return f"{key}: {self.field}: {self.message}"


def take_token(tokens: float, refilled_s: float, now_s: float, rate_per_s: float) -> tuple[bool, float]:
    """A source's token bucket (``rate_per_s`` frames a second, bursts of one second's worth),
    refilled from ``refilled_s`` to ``now_s``: whether a frame at ``now_s`` passes, and the
    tokens left. The daemon's rate limit, and what `laced replay --publish` warns of."""
    tokens = min(rate_per_s, tokens + (now_s - refilled_s) * rate_per_s)
    if tokens < 1.0:
        return False, tokens
    return True, tokens - 1.0


@dataclass
class Timeline:
    """The stamps of one source as the daemon orders them: each frame must come after the last
    accepted one, except that a source staying behind it for ``restart_after_s`` (of the clock
    of ``mono_s``) has restarted and starts over. The daemon's check, and what `laced replay
    --publish` warns of."""

    last_stamp_s: float = -math.inf
    behind_since_s: float | None = None  # since when its frames have all been behind last_stamp_s

    def order(self, stamp_s: float, mono_s: float, restart_after_s: float) -> str:
        """'ok' or 'restarted' (accepted, the latter starting a new timeline), or 'repeat' or
        'behind' (rejected)."""
        if stamp_s == self.last_stamp_s:
            # A repeat (a stalled tracker republishing its last frame) is no step back: counted
            # toward a restart, it made the source forget its persons every restart_after_s.
            return "repeat"
        behind = stamp_s < self.last_stamp_s
        if behind:
            # One frame out of order is dropped; a source that stays behind its own past has
            # restarted (or its clock stepped back), and would otherwise be refused until its new
            # times pass the old ones: up to max_stamp_ahead_s after one frame stamped ahead.
            if self.behind_since_s is None:
                self.behind_since_s = mono_s
            if mono_s - self.behind_since_s < restart_after_s:
                return "behind"
        self.behind_since_s = None
        self.last_stamp_s = stamp_s
        return "restarted" if behind else "ok"


@dataclass
class _Source:
    tokens: float
    refilled_s: float
    timeline: Timeline = field(default_factory=Timeline)
    last_seen_s: float = 0.0
    admitted_s: float | None = None  # its last accepted frame, until `Intake.unserved` reports it


class Admitted(NamedTuple):
    """An accepted frame of ``source``; ``restarted``: the source went back in time (its frames
    have been stamped before its previous one for ``limits.restart_after_s``) and this frame
    starts its new timeline, so what was tracked of it before must be forgotten first."""

    source: str
    frame: TrackFrame
    restarted: bool = False


class Intake:
    """Admits track frames for one daemon: ``admit`` returns an Admitted frame or a Rejection.

    Times: ``now_s`` is this host's unix time (stamp window), ``mono_s`` a monotonic clock
    (rates, idleness). Not thread-safe: the worker owns it.
    """

    def __init__(self, keys: Keys, limits: Limits, frame_id: str = "map") -> None:
        self.keys = keys
        self.limits = limits
        self.frame_id = frame_id
        # tf2 names frames without a leading slash; ROS 1 trackers still send "/map".
        self._frame = frame_id.lstrip("/")
        self._sources: dict[str, _Source] = {}
        self._key_sources: dict[str, str] = {}  # valid track keys seen, and their source
        self._decoders = {
            transport.JSON: msgspec.json.Decoder(TrackFrame),
            transport.MSGPACK: msgspec.msgpack.Decoder(TrackFrame),
        }

    @property
    def sources(self) -> list[str]:
        return list(self._sources)

    def admit(self, key: str, payload: bytes | None, size: int, encoding: str, now_s: float,
              mono_s: float) -> Admitted | Rejection:
        """``payload`` None means it was over the size limit (``size`` bytes) and not kept."""
        lim = self.limits
        source = self._key_sources.get(key)
        if source is None:
            try:
                source = self.keys.source_of(key, "tracks")
            except ValueError as exc:
                return Rejection("bad_key", "key", str(exc))
            # The keys of a run are few and come every frame, and the check's regular
            # expression cost 50 us of a frame cold; bounded against a flood of new keys.
            if len(self._key_sources) >= KEYS_REMEMBERED_PER_SOURCE * lim.max_sources:
                self._key_sources.clear()
            self._key_sources[key] = source
        if payload is None or size > lim.max_payload_bytes:
            return Rejection("payload_too_large", "payload", f"{size} bytes > limits.max_payload_bytes {lim.max_payload_bytes}")
        state = self._sources.get(source)
        if state is None:
            if len(self._sources) >= lim.max_sources:
                return Rejection("too_many_sources", "key", f"a new source while limits.max_sources {lim.max_sources} are active")
            state = self._sources[source] = _Source(tokens=lim.max_frames_per_s, refilled_s=mono_s)
        state.last_seen_s = mono_s
        passes, state.tokens = take_token(state.tokens, state.refilled_s, mono_s, lim.max_frames_per_s)
        state.refilled_s = mono_s
        if not passes:
            return Rejection("rate_limit", "key", f"more than limits.max_frames_per_s {lim.max_frames_per_s:g} frames/s")
        kind = transport.JSON if encoding in JSON_ENCODINGS else transport.MSGPACK if encoding in MSGPACK_ENCODINGS else None
        if kind is None:
            return Rejection("unknown_encoding", "encoding", f"{encoding!r} is neither JSON nor msgpack")
        try:
            frame = self._decoders[kind].decode(payload)
        except msgspec.ValidationError as exc:
            return _classify_invalid(str(exc), payload, kind)
        except msgspec.DecodeError as exc:
            return _classify_malformed(str(exc), payload, kind)
        if frame.frame_id.lstrip("/") != self._frame:
            return Rejection("wrong_frame", "$.frame_id", f"{frame.frame_id!r}, not the maps' frame {self.frame_id!r} (setting frame_id)")
        if len(frame.persons) > lim.max_persons_per_frame:
            return Rejection("too_many_persons", "$.persons",
                             f"{len(frame.persons)} persons > limits.max_persons_per_frame {lim.max_persons_per_frame}")
        stamp = frame.stamp_s
        if stamp == math.inf:  # msgpack carries it; it passes the schema's only bound, > 0
            return Rejection("non_finite", "$.stamp_s", f"{stamp!r}")
        if stamp < lim.min_stamp_s:
            return Rejection("stamp_too_old", "$.stamp_s",
                             f"{stamp!r} is before limits.min_stamp_s {lim.min_stamp_s!r} (time since boot, not unix time?)")
        if lim.max_stamp_age_s is not None and stamp < now_s - lim.max_stamp_age_s:
            return Rejection("stamp_too_old", "$.stamp_s",
                             f"{stamp!r} is {now_s - stamp:.0f} s behind this host's clock (limits.max_stamp_age_s {lim.max_stamp_age_s:g})")
        if stamp > now_s + lim.max_stamp_ahead_s:
            return Rejection("stamp_in_future", "$.stamp_s",
                             f"{stamp!r} is {stamp - now_s:.0f} s ahead of this host's clock (limits.max_stamp_ahead_s "
                             f"{lim.max_stamp_ahead_s:g}){_unit_hint(stamp, now_s)}")
        order = state.timeline.order(stamp, mono_s, lim.restart_after_s)
        if order == "repeat":
            return Rejection("out_of_order", "$.stamp_s", f"{stamp!r} repeats the stamp of the source's previous frame")
        if order == "behind":
            return Rejection("out_of_order", "$.stamp_s",
                             f"{stamp!r} is not after the source's previous frame {state.timeline.last_stamp_s!r}")
        state.admitted_s = mono_s
        return Admitted(source, frame, restarted=order == "restarted")

    def forget_idle(self, mono_s: float) -> list[str]:
        """Forget the sources silent for ``limits.source_idle_s``; their names."""
        idle = [s for s, st in self._sources.items() if mono_s - st.last_seen_s > self.limits.source_idle_s]
        for s in idle:
            del self._sources[s]
        return idle

    def unserved(self, mono_s: float) -> list[str]:
        """The sources still sending whose frames have all been rejected for
        ``limits.source_idle_s`` (each reported once, until a frame of it is accepted again): what
        was tracked of them is as stale as a silent source's, and replay, which sees only the
        accepted frames, takes them as silent."""
        gone = [s for s, st in self._sources.items()
                if st.admitted_s is not None and mono_s - st.admitted_s > self.limits.source_idle_s]
        for s in gone:
            self._sources[s].admitted_s = None
        return gone


# Trackers stamping in these units instead of seconds (ROS 2 and many C++ clocks count in ns).
_SUBSECOND_UNITS = ((1e3, "milliseconds"), (1e6, "microseconds"), (1e9, "nanoseconds"))
_HINT_WITHIN_S = 365 * 86400.0


def _unit_hint(stamp: float, now_s: float) -> str:
    """What a stamp far ahead is likely to be, when it reads as this host's time in a finer unit
    (the bare "1797273004000 s ahead" left the tracker's engineer to work it out)."""
    for scale, unit in _SUBSECOND_UNITS:
        if abs(stamp / scale - now_s) < _HINT_WITHIN_S:
            return f": {unit} rather than seconds?"
    return ""


def _split(text: str) -> tuple[str, str]:
    """msgspec's message and the path it names ("$" when it names none)."""
    m = _AT.search(text)
    return (text[: m.start()], m.group(1)) if m else (text, "$")


def _classify_invalid(text: str, payload: bytes, kind: str) -> Rejection:
    message, path = _split(text)
    named = _NAMED.search(message)
    if message.startswith("Object missing required field") and named:
        return Rejection("missing_field", f"{path}.{named.group(1)}", message)
    if "unknown field" in message and named:
        return Rejection("unknown_field", f"{path}.{named.group(1)}", message)
    if message.startswith("Number out of range"):  # JSON beyond float64: infinite
        return Rejection("non_finite", path, message)
    if message.startswith("Integer value out of range"):  # beyond what msgspec reads as an int
        return Rejection("out_of_range", path, message)
    if _BOUND.match(message):
        if named:  # a bound checked by the message's own validation names its field
            path = f"{path}.{named.group(1)}"
        # NaN fails every bound; name it for what it is.
        value = _value_at(payload, kind, path)
        if isinstance(value, float) and not math.isfinite(value):
            return Rejection("non_finite", path, f"{value!r} ({message})")
        return Rejection("out_of_range", path, message if value is None else f"{value!r}: {message}")
    if path == "$" and message.startswith("Expected `object`"):
        return Rejection("malformed", "payload", message)  # not a frame at all
    if message.startswith("Expected"):
        return Rejection("wrong_type", path, message)
    return Rejection("malformed", path, message)


def _classify_malformed(text: str, payload: bytes, kind: str) -> Rejection:
    if kind == transport.JSON:
        # JSON has no NaN or Infinity, but Python's json.dumps (and others) write them; the
        # standard library reads them, which tells such a frame from garbage.
        try:
            doc = json.loads(payload)
        except (ValueError, RecursionError):
            doc = None
        if doc is not None:
            path = _non_finite_path(doc, "$")
            if path is not None:
                return Rejection("non_finite", path, "NaN or Infinity (not valid JSON)")
    return Rejection("malformed", "payload", text)


def _value_at(payload: bytes, kind: str, path: str) -> Any:
    try:
        node = (msgspec.json.decode if kind == transport.JSON else msgspec.msgpack.decode)(payload)
        for name, index in _STEP.findall(path[1:]):
            node = node[int(index)] if index else node[name]
        return node
    except (msgspec.DecodeError, KeyError, IndexError, TypeError, ValueError):
        return None


def _non_finite_path(node: Any, path: str) -> str | None:
    if isinstance(node, float):
        return None if math.isfinite(node) else path
    items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
    for k, v in items:
        found = _non_finite_path(v, f"{path}[{k}]" if isinstance(k, int) else f"{path}.{k}")
        if found is not None:
            return found
    return None


# A rejection's detail quotes the sender's key and values, which can be as long as the payload:
# the log line and the status' last_rejection keep this many characters of it.
DETAIL_CHARS = 400


def _clip(text: str, limit: int = DETAIL_CHARS) -> str:
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text):,} characters)"


class RejectionLog:
    """Rejections by reason, each reason logged at most once per ``interval_s`` (the newest one's
    key and field, and how many of that reason went unlogged since; details longer than
    DETAIL_CHARS are cut)."""

    def __init__(self, interval_s: float, clock=time.monotonic) -> None:
        self.interval_s = interval_s
        self.counts: Counter = Counter()
        self.last: str | None = None
        self._clock = clock
        self._logged_at: dict[str, float] = {}
        self._unlogged: Counter = Counter()

    def add(self, reason: str, detail: str, n: int = 1) -> bool:
        """Count ``n`` rejections; True when this one was logged."""
        self.counts[reason] += n
        detail = _clip(detail)
        self.last = f"{reason}: {detail}"
        now = self._clock()
        at = self._logged_at.get(reason)
        if at is not None and now - at < self.interval_s:
            self._unlogged[reason] += n
            return False
        skipped = self._unlogged.pop(reason, 0)
        self._logged_at[reason] = now
        more = f" ({skipped} more since the last report)" if skipped else ""
        log.warning("rejected (%s) %s%s", reason, detail, more)
        return True
