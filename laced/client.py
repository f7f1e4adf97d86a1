"""A typed client of `laced serve`, for the programs around it: trackers that publish tracks,
planners and safety monitors that consume predictions, dashboards that read status.

    from laced.client import Client

    with Client(connect="tcp/10.0.0.5:7447", site="hall", source="lidar1") as c:
        c.wait_for_daemon(timeout_s=10)
        stream = c.predictions(timeout_s=5)     # subscribe before the tracks go out
        while tracking:                         # each tracker frame: ids, x/y in metres
            c.publish_tracks(ids, positions, stamp_s=time.time())
            ...
        frame = stream.get()                    # a PredictionFrame, once persons have history

The messages are `laced.messages`, the keys `laced.keys` and the Zenoh mapping
`laced.transport`: the daemon's own definitions. Samples are decoded once, at the edge; a
sample that does not decode is counted and logged, never passed on. Every wait has a timeout
and ends in a `LacedError` saying what did not answer.
"""

from __future__ import annotations

import argparse
import logging
import math
import queue
import threading
import time
import weakref
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import msgspec
import numpy as np
import zenoh

from laced import mapfile, poolfile, transport
from laced.checks import is_integer, is_number
from laced.errors import LacedError
from laced.keys import DEFAULT_PREFIX, DEFAULT_SITE, Keys, validate_chunk
from laced.messages import MapSummary, PersonPrediction, PredictionFrame, Status, TrackFrame

log = logging.getLogger(__name__)

DEFAULT_SOURCE = "client"
QUERY_TIMEOUT_S = 5.0
MAP_TIMEOUT_S = 30.0


class SavedMap(NamedTuple):
    """What `Client.save_map` wrote: the map as loaded, its growth pool's file (None: the
    daemon pooled nothing) and how many observations that holds."""

    map: Any
    pool_path: Path | None
    pooled: int


_DECODERS: dict[type, tuple[msgspec.json.Decoder, msgspec.msgpack.Decoder]] = {
    t: (msgspec.json.Decoder(t), msgspec.msgpack.Decoder(t)) for t in (TrackFrame, PredictionFrame, Status, MapSummary)
}


def decode(payload: bytes, encoding: Any, type_: type) -> Any:
    """``payload`` as ``type_``, by the sample's encoding (msgpack, else JSON); LacedError if it
    is not one, naming the field."""
    json_dec, msgpack_dec = _DECODERS[type_]
    try:
        obj = (msgpack_dec if transport.is_msgpack(encoding) else json_dec).decode(payload)
    except msgspec.DecodeError as exc:
        raise LacedError(f"not a {type_.__name__}: {exc}") from None
    if type_ is PredictionFrame:
        _check_best(obj)
    return obj


def _check_best(frame: PredictionFrame) -> None:
    """``best`` indexes one of the person's trajectories (the schema bounds it below only):
    checked here, once, instead of an IndexError in `predicted_path` or `laced watch`."""
    for i, p in enumerate(frame.persons):
        if p.trajectories and p.best >= len(p.trajectories):
            raise LacedError(f"not a PredictionFrame: best {p.best} is not the index of one of its "
                             f"{len(p.trajectories)} trajectories - at `$.persons[{i}].best`")


# Zenoh runs Python callbacks on its own non-daemon thread, which the interpreter joins at exit
# before any atexit hook runs: a process that leaves a callback subscriber declared never
# exits. Clients still open when the main thread ends are closed first, from the hook that
# threading runs before it joins threads (what concurrent.futures uses for the same reason).
_OPEN: "weakref.WeakSet[Client]" = weakref.WeakSet()
_CLOSED = object()  # what a closed, drained PredictionStream hands out


def _close_open_clients() -> None:
    for client in list(_OPEN):
        client.close()


getattr(threading, "_register_atexit", lambda fn: None)(_close_open_clients)


class Subscription:
    """A declared subscriber; ``received`` and ``invalid`` count its samples, ``failed`` the
    calls of its callback that raised. Undeclared by ``close()``, by its client's close, or as
    a context manager."""

    def __init__(self, client: "Client", key: str) -> None:
        self.key = key
        self.received = 0
        self.invalid = 0
        self.failed = 0
        self.last_error: str | None = None
        self._client = client
        self._subscriber: Any = None

    def _declare(self, on_sample: Callable[[zenoh.Sample], None], indirect: bool) -> "Subscription":
        def on_put(sample: zenoh.Sample) -> None:
            if not transport.is_delete(sample):  # else counted as undecodable
                on_sample(sample)

        handler = zenoh.handlers.Callback(on_put, indirect=indirect)
        self._subscriber = self._client.session.declare_subscriber(self.key, handler)
        self._client._subscriptions.add(self)
        return self

    def _invalid(self, key: str, exc: LacedError) -> None:
        self.invalid += 1
        if self.invalid == 1 or self.invalid % 1000 == 0:
            log.warning("%s: %s (%d undecodable so far)", key, exc, self.invalid)
        self.last_error = f"{key}: {exc}"

    def _callback(self, callback: Callable[..., Any], *args: Any) -> None:
        """``callback(*args)``; what it raises is counted and its traceback logged the first
        time and every 1000th (a callback failing on every frame would fill the log)."""
        try:
            callback(*args)
        except Exception as exc:
            self.failed += 1
            self.last_error = f"{self.key}: the callback raised {exc!r}"
            if self.failed == 1 or self.failed % 1000 == 0:
                log.exception("%s: the callback raised (%d failed calls so far)", self.key, self.failed)

    def close(self) -> None:
        sub, self._subscriber = self._subscriber, None
        self._client._subscriptions.discard(self)
        if sub is not None:
            try:
                sub.undeclare()
            except zenoh.ZError:  # its session is already closed
                pass

    def __enter__(self) -> "Subscription":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass(frozen=True)
class Received:
    """A decoded prediction frame and when it arrived (unix seconds, this host's clock)."""

    frame: PredictionFrame
    key: str
    received_s: float

    @property
    def latency_s(self) -> float:
        """Receive time minus the frame's stamp: tracker, network and daemon together (and any
        clock offset between the tracker's host and this one)."""
        return self.received_s - self.frame.stamp_s


class PredictionStream(Subscription):
    """Prediction frames as an iterator, through a bounded queue: when the consumer falls behind,
    the oldest queued frames are dropped (a planner wants the newest, not a backlog) and
    counted in ``dropped``.

    Iterating yields `PredictionFrame`s until the stream is closed; with ``timeout_s`` set,
    waiting longer than that for the next one raises LacedError. ``receive`` also gives the
    arrival time.
    """

    def __init__(self, client: "Client", key: str, queue_size: int, timeout_s: float | None) -> None:
        super().__init__(client, key)
        # 2.5 never equalled the queue's length: the queue grew without bound behind a slow consumer.
        if not is_integer(queue_size) or queue_size < 1:
            raise ValueError(f"queue_size must be an integer of at least 1, got {queue_size!r}")
        self.timeout_s = timeout_s
        self.dropped = 0
        self._closed = False
        self._size = queue_size
        self._queue: deque = deque()
        self._ready = threading.Condition()

    def _on_sample(self, sample: zenoh.Sample) -> None:
        # Runs on a Zenoh network thread: enqueue only, decode in the consumer.
        item = (time.time(), str(sample.key_expr), sample.encoding, sample.payload.to_bytes())
        with self._ready:
            if len(self._queue) == self._size:
                self._queue.popleft()
                self.dropped += 1
            self._queue.append(item)
            self._ready.notify()

    def _next_item(self, timeout_s: float | None) -> Any:
        """The oldest queued item, _CLOSED once closed and drained, None after ``timeout_s``."""
        with self._ready:
            if not self._ready.wait_for(lambda: self._queue or self._closed, timeout_s):
                return None
            return self._queue.popleft() if self._queue else _CLOSED

    def receive(self, timeout_s: float | None = None) -> Received:
        """The next frame that decodes, waiting at most ``timeout_s`` (None: the stream's)."""
        wait = self.timeout_s if timeout_s is None else timeout_s
        deadline = None if wait is None else time.monotonic() + wait
        while True:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            item = self._next_item(left)
            if item is None:
                raise LacedError(f"no prediction on {self.key} within {wait:g} s")
            if item is _CLOSED:
                raise LacedError("the prediction stream is closed")
            t_recv, key, encoding, payload = item
            try:
                frame = decode(payload, encoding, PredictionFrame)
            except LacedError as exc:
                self._invalid(key, exc)
                continue
            self.received += 1
            return Received(frame, key, t_recv)

    def get(self, timeout_s: float | None = None) -> PredictionFrame:
        return self.receive(timeout_s).frame

    def __iter__(self) -> Iterator[PredictionFrame]:
        """Frames until the stream is closed (those already queued included)."""
        while True:
            try:
                yield self.get()
            except LacedError:
                if self._closed:
                    return
                raise

    def close(self) -> None:
        super().close()
        with self._ready:
            self._closed = True
            self._ready.notify_all()

    def __enter__(self) -> "PredictionStream":
        return self


class Client:
    """One Zenoh session to a laced site: publish tracks, receive predictions, query the daemon.

    The session comes from a few arguments or a Zenoh config file (``zenoh_config``; the other
    arguments given apply on top). Without either: client mode, connecting to the daemon's
    default endpoint tcp/127.0.0.1:7447; with ``listen`` endpoints and no ``mode``: a peer.
    Multicast scouting stays off unless asked for. A client-mode session cannot open until its
    router (or daemon) is reachable: ``open_timeout_s`` keeps trying that long.

    ``source`` is the key chunk the tracks are published under (one per tracker), ``encoding``
    "json" or "msgpack" (the daemon answers in the encoding it received).
    Use as a context manager, or call ``close()``: it undeclares everything and closes the session.
    """

    def __init__(
        self,
        connect: str | Sequence[str] | None = None,
        *,
        listen: str | Sequence[str] | None = None,
        mode: str | None = None,
        site: str = DEFAULT_SITE,
        prefix: str = DEFAULT_PREFIX,
        zenoh_config: str | None = None,
        multicast_scouting: bool = False,
        source: str = DEFAULT_SOURCE,
        encoding: str = "json",
        open_timeout_s: float = 0.0,
    ) -> None:
        if encoding not in transport.ENCODINGS:
            raise ValueError(f"encoding must be one of {', '.join(transport.ENCODINGS)}, got {encoding!r}")
        self.keys = Keys(prefix, site)
        self.source = validate_chunk(source, "source")
        self.msgpack = encoding == "msgpack"
        self.settings = transport.client_settings(
            connect, listen, mode, str(zenoh_config) if zenoh_config else None, multicast_scouting
        )
        self._publishers: dict[str, Any] = {}
        # Held around every use of a publisher: undeclaring one in the middle of another
        # thread's put raises RuntimeError (the binding's object is borrowed).
        self._publishing = threading.Lock()
        self._subscriptions: set[Subscription] = set()
        self._lock = threading.Lock()
        self._closed = False
        self.session = transport.open_session(self.settings, default_listen=False, retry_s=open_timeout_s)
        _OPEN.add(self)

    # ------------------------------------------------------------------ lifecycle
    def close(self) -> None:
        """Undeclare subscribers and publishers, close the session. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        _OPEN.discard(self)
        try:
            for sub in list(self._subscriptions):
                sub.close()
            with self._publishing:
                for pub in self._publishers.values():
                    try:
                        pub.undeclare()
                    except zenoh.ZError:
                        pass
                self._publishers.clear()
        finally:
            self.session.close()

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _check_open(self) -> None:
        if self._closed:
            raise LacedError("the client is closed")

    # ------------------------------------------------------------------ tracks out
    def publish(self, frame: TrackFrame, source: str | None = None) -> None:
        """Put one TrackFrame on ``{prefix}/{site}/tracks/{source}``. It is validated as the
        daemon will decode it, so a bad value fails here, naming the field."""
        self._check_open()
        _finite_stamp(frame.stamp_s)
        data, enc = transport.encode(frame, self.msgpack)
        decode(data, enc, TrackFrame)
        with self._publishing:
            self._publisher(source).put(data, encoding=enc)

    def _publisher(self, source: str | None) -> Any:
        """The publisher of ``source``'s track key, declared on first use; with ``_publishing`` held."""
        self._check_open()  # again: a close may have come since the caller's check
        src = self.source if source is None else source
        pub = self._publishers.get(src)
        if pub is None:
            pub = self._publishers[src] = self.session.declare_publisher(self.keys.tracks(src))
        return pub

    def publish_tracks(
        self,
        ids: Sequence[str | int] | np.ndarray,
        positions: Sequence[Sequence[float]] | np.ndarray,
        stamp_s: float | None = None,
        velocities: Sequence[Sequence[float]] | np.ndarray | None = None,
        source: str | None = None,
        frame_id: str = "map",
    ) -> TrackFrame:
        """Publish the persons ``ids`` at ``positions`` (n x 2, metres in ``frame_id``), with
        optional ``velocities`` (n x 2, m/s), observed at ``stamp_s`` (unix seconds; default
        now). Returns the frame sent."""
        frame = track_frame(ids, positions, time.time() if stamp_s is None else stamp_s, velocities, frame_id)
        self.publish(frame, source)
        return frame

    def wait_for_subscriber(self, timeout_s: float = 10.0, source: str | None = None) -> None:
        """Wait until a subscriber matches this client's track key: frames put before that are
        lost. Any subscriber counts, a daemon's or another consumer's (`laced watch` subscribes
        to the tracks too): `wait_for_daemon` first to know a daemon is there. LacedError after
        ``timeout_s``."""
        _check_timeout(timeout_s)
        deadline = time.monotonic() + timeout_s
        while True:
            with self._publishing:
                if self._publisher(source).matching_status.matching:
                    return
            if time.monotonic() >= deadline:
                key = self.keys.tracks(self.source if source is None else source)
                raise LacedError(f"nothing subscribes to {key} within {timeout_s:g} s")
            time.sleep(0.05)

    # ------------------------------------------------------------------ predictions in
    def _prediction_key(self, source: str | None) -> str:
        return self.keys.predictions_all if source is None else self.keys.predictions(source)

    def on_predictions(self, callback: Callable[[PredictionFrame], Any], source: str | None = None) -> Subscription:
        """Call ``callback(frame)`` for every prediction frame (of ``source``, default all), on a
        thread of Zenoh's: keep it short, or hand the frame to your own queue."""
        self._check_open()
        sub = Subscription(self, self._prediction_key(source))

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                frame = decode(sample.payload.to_bytes(), sample.encoding, PredictionFrame)
            except LacedError as exc:
                sub._invalid(str(sample.key_expr), exc)
                return
            sub.received += 1
            sub._callback(callback, frame)

        return sub._declare(on_sample, indirect=True)

    def predictions(self, source: str | None = None, queue_size: int = 64, timeout_s: float | None = None) -> PredictionStream:
        """Prediction frames (of ``source``, default all) as an iterator; see PredictionStream."""
        self._check_open()
        stream = PredictionStream(self, self._prediction_key(source), queue_size, timeout_s)
        return stream._declare(stream._on_sample, indirect=False)

    def on_tracks(self, callback: Callable[[str, TrackFrame], Any]) -> Subscription:
        """Call ``callback(source, frame)`` for every track frame any tracker of the site puts."""
        self._check_open()
        sub = Subscription(self, self.keys.tracks_all)

        def on_sample(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            try:
                source = self.keys.source_of(key, "tracks")
                frame = decode(sample.payload.to_bytes(), sample.encoding, TrackFrame)
            except (LacedError, ValueError) as exc:
                sub._invalid(key, LacedError(str(exc)))
                return
            sub.received += 1
            sub._callback(callback, source, frame)

        return sub._declare(on_sample, indirect=True)

    # ------------------------------------------------------------------ queries
    def _query(self, selector: str, timeout_s: float) -> zenoh.Sample:
        self._check_open()
        _check_timeout(timeout_s)
        errors = []
        for reply in self.session.get(selector, timeout=timeout_s, encoding=transport.MSGPACK if self.msgpack else transport.JSON):
            if reply.ok is not None:
                return reply.ok
            errors.append(reply.err.payload.to_string())
        if errors:
            raise LacedError(f"{selector}: the daemon answered with an error: {errors[0]}")
        raise LacedError(f"no laced daemon answered {selector} within {timeout_s:g} s")

    def _query_as(self, selector: str, type_: type, timeout_s: float) -> Any:
        sample = self._query(selector, timeout_s)
        try:
            return decode(sample.payload.to_bytes(), sample.encoding, type_)
        except LacedError as exc:
            raise LacedError(f"{selector}: {exc}") from None

    def status(self, timeout_s: float = QUERY_TIMEOUT_S) -> Status:
        """The daemon's counters, latency and map version (the first daemon that answers)."""
        return self._query_as(self.keys.status, Status, timeout_s)

    def map_summary(self, timeout_s: float = QUERY_TIMEOUT_S) -> MapSummary:
        return self._query_as(self.keys.map, MapSummary, timeout_s)

    def fetch_map(self, timeout_s: float = MAP_TIMEOUT_S) -> Any:
        """The map the daemon serves now (refined so far), loaded: a LaceMap (or CliffMap)."""
        return mapfile.from_bytes(self.fetch_map_file(timeout_s)[0], self.keys.map + "?format=lace")

    def fetch_map_file(self, timeout_s: float = MAP_TIMEOUT_S) -> tuple[bytes, bytes | None]:
        """The file bytes of the map the daemon serves now and of its growth pool (None when
        it pools nothing), of one instant: the pool comes as the answer's attachment."""
        sample = self._query(self.keys.map + "?format=lace", timeout_s)
        attachment = sample.attachment
        return sample.payload.to_bytes(), None if attachment is None else attachment.to_bytes()

    def save_map(self, path: str | Path, timeout_s: float = MAP_TIMEOUT_S) -> SavedMap:
        """Write the map the daemon serves now at ``path``, with its growth pool beside it
        (`laced.poolfile`): a map file for `laced serve --map` and `laced replay --map`, which
        go on growing from the pool. Both are checked before either is written."""
        selector = self.keys.map + "?format=lace"
        data, pool_bytes = self.fetch_map_file(timeout_s)
        model = mapfile.from_bytes(data, selector)
        pool = None if pool_bytes is None else poolfile.check_names(pool_bytes, data, f"{selector}: its attachment")
        written = poolfile.write_with_map(data, pool_bytes, Path(path))
        return SavedMap(model, written, 0 if pool is None else len(pool))

    # ------------------------------------------------------------------ liveliness
    def daemons(self, timeout_s: float = QUERY_TIMEOUT_S) -> list[str]:
        """Instance names of the daemons alive on this site now."""
        self._check_open()
        _check_timeout(timeout_s)
        head = self.keys.alive_all[:-1]
        return sorted(str(r.ok.key_expr)[len(head):] for r in self.session.liveliness().get(self.keys.alive_all, timeout=timeout_s) if r.ok)

    def wait_for_daemon(self, timeout_s: float = 30.0) -> str:
        """Wait until a daemon's liveliness token ``{prefix}/{site}/alive/{instance}`` is
        there; its instance name. LacedError after ``timeout_s``."""
        self._check_open()
        _check_timeout(timeout_s)
        appeared: queue.Queue[str] = queue.Queue()

        def on_token(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.PUT:
                appeared.put(str(sample.key_expr).rsplit("/", 1)[1])

        # New tokens come to the subscriber, those already there from a query. Not the
        # subscriber's own history: with eclipse-zenoh 1.10 a liveliness subscriber declared
        # with history=True makes the session's later liveliness queries come back empty now
        # and then (about 1 in 1,000 `daemons()` calls, in bursts), while a daemon is alive.
        handler = zenoh.handlers.Callback(on_token, indirect=False)
        sub = self.session.liveliness().declare_subscriber(self.keys.alive_all, handler)
        deadline = time.monotonic() + timeout_s
        try:
            while True:
                left = deadline - time.monotonic()
                alive = self.daemons(timeout_s=max(min(left, QUERY_TIMEOUT_S), 0.01))
                if alive:
                    return alive[0]
                try:
                    # The query again now and then, should a token's arrival have crossed it.
                    return appeared.get(timeout=max(min(deadline - time.monotonic(), 1.0), 0.0))
                except queue.Empty:
                    if time.monotonic() >= deadline:
                        raise LacedError(f"no laced daemon appeared on {self.keys.alive_all} within {timeout_s:g} s") from None
        finally:
            sub.undeclare()


def predicted_path(person: PersonPrediction) -> list[tuple[float, float]]:
    """The one trajectory to act on: the method's single output when the frame carries it (what
    `laced eval` scores), else the best-ranked sample; points at stamp_s + k dt, k = 1, 2, ..."""
    if person.output is not None:
        return person.output
    return person.trajectories[person.best].points if person.trajectories else []


def forward_elapsed(times: Sequence[float]) -> np.ndarray:
    """The time elapsed at each of ``times`` since the first, a time before the previous one
    counting as no time: log times are a wall clock, which can be stepped back (NTP, by hand),
    and after a step back every later time would seem long past."""
    t = np.asarray(times)
    if t.size == 0:
        return t
    return np.concatenate([np.zeros(1, dtype=t.dtype), np.cumsum(np.maximum(np.diff(t), 0))])


def paced(stamps_s: Sequence[float], speed: float = 1.0, stop: Callable[[], bool] | None = None) -> Iterator[int]:
    """Indices into ``stamps_s`` (unix seconds) as each falls due: the first at once, each later
    one (stamp - previous stamp) / ``speed`` seconds of wall time after the previous one. Ends
    early when ``stop()`` holds. The pace of a recorded feed replayed as a live tracker would
    send it. A stamp before the previous one counts as no time (`forward_elapsed`)."""
    if not speed > 0:
        raise ValueError(f"speed must be positive, got {speed}")
    wall0 = time.perf_counter()
    for i, since in enumerate(forward_elapsed(stamps_s).tolist()):
        if stop is not None and stop():
            return
        delay = wall0 + since / speed - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        yield i


def track_frame(
    ids: Sequence[str | int] | np.ndarray,
    positions: Sequence[Sequence[float]] | np.ndarray,
    stamp_s: float,
    velocities: Sequence[Sequence[float]] | np.ndarray | None = None,
    frame_id: str = "map",
) -> TrackFrame:
    """A validated TrackFrame from arrays: ``ids`` (n, strings or integers), ``positions``
    (n x 2, metres), ``velocities`` (n x 2, m/s, optional). LacedError names the bad field."""
    # Numpy scalars (iterating an id array gives them) as the Python values they hold: a numpy
    # string is a str to msgspec's checks but not to its encoder, and failed at publish.
    ids = np.asarray(ids).tolist() if isinstance(ids, np.ndarray) else [i.item() if isinstance(i, np.generic) else i for i in ids]
    xy = _per_person(positions, "positions", "x_m, y_m", len(ids))
    if len(ids) != len(xy):
        raise LacedError(f"{len(ids)} ids but {len(xy)} positions")
    _check_finite(xy, ids, "position")
    stamp_s = _finite_stamp(float(stamp_s))
    persons: list[dict[str, Any]] = [{"id": i, "x_m": x, "y_m": y} for i, (x, y) in zip(ids, xy.tolist())]
    if velocities is not None:
        v = _per_person(velocities, "velocities", "vx_m_s, vy_m_s", len(ids))
        if len(v) != len(xy):
            raise LacedError(f"{len(xy)} positions but {len(v)} velocities")
        for p, (vx, vy) in zip(persons, v.tolist()):
            p["vx_m_s"], p["vy_m_s"] = vx, vy
        _check_finite(v, ids, "velocity")
    try:
        return msgspec.convert({"stamp_s": stamp_s, "frame_id": frame_id, "persons": persons}, TrackFrame)
    except msgspec.ValidationError as exc:
        raise LacedError(f"not a valid TrackFrame: {exc}") from None


def _per_person(values: Any, what: str, columns: str, n: int) -> np.ndarray:
    """``values`` as an n x 2 float array. Only that shape: x and y given as two rows (2 x n),
    or flat, would otherwise be read as pairs of the wrong numbers."""
    try:
        a = np.asarray(values, dtype=float)
    except (TypeError, ValueError) as exc:
        raise LacedError(f"{what} are not numbers in n x 2 ({columns} of each id): {exc}") from None
    if n == 0 and a.size == 0:
        return np.empty((0, 2))
    if a.ndim != 2 or a.shape[1] != 2:
        raise LacedError(f"{what} must be n x 2 ({columns} of each id), got shape {a.shape}")
    return a


def _check_timeout(timeout_s: float) -> None:
    """A wait's timeout, seconds >= 0: zenoh took None for its own default (and the error after
    it failed to format), and refused a negative or NaN one as a bare 'negative timeout'; the
    waits failed on None adding it to the clock."""
    if not (is_number(timeout_s) and 0 <= timeout_s < math.inf):
        raise ValueError(f"timeout_s must be a finite number of seconds >= 0, got {timeout_s!r}")


def _finite_stamp(stamp_s: float) -> float:
    # JSON writes inf as null, a decoding error far from the cause; msgpack carries it to the
    # daemon, which rejects the frame unseen by the sender.
    if not math.isfinite(stamp_s):
        raise LacedError(f"stamp_s is not finite: {stamp_s!r}")
    return stamp_s


def _check_finite(a: np.ndarray, ids: list, what: str) -> None:
    bad = np.flatnonzero(~np.isfinite(a).all(axis=1))
    if len(bad):
        raise LacedError(f"{what} of person {ids[bad[0]]!r} is not finite: {a[bad[0]].tolist()}")


# ---------------------------------------------------------------------------- command-line tools
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options every laced client program takes to reach its daemon (argparse)."""
    parser.add_argument("--connect", action="append",
                        help="Zenoh endpoint of the daemon or a router (repeatable; default tcp/127.0.0.1:7447)")
    parser.add_argument("--listen", action="append", help="endpoint to listen on (makes this a peer)")
    parser.add_argument("--mode", choices=["client", "peer"], help="Zenoh mode (default client)")
    parser.add_argument("--zenoh-config", help="Zenoh JSON5 config file (the flags above apply on top)")
    parser.add_argument("--site", default=DEFAULT_SITE, help=f"site key chunk (default {DEFAULT_SITE})")
    parser.add_argument("--prefix", default=DEFAULT_PREFIX, help=f"key prefix (default {DEFAULT_PREFIX})")
    parser.add_argument("--wait", type=float, default=10.0, help="seconds to wait for the endpoint (and the daemon) to be up")


def from_arguments(args: argparse.Namespace, **kwargs: Any) -> Client:
    """A Client from the options of `add_arguments` (``kwargs``: the other Client arguments)."""
    return Client(args.connect, listen=args.listen, mode=args.mode, site=args.site, prefix=args.prefix,
                  zenoh_config=args.zenoh_config, open_timeout_s=args.wait, **kwargs)
