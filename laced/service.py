"""`laced serve`: one Service owns the Zenoh session, the model worker and the recorder.

Threads: Zenoh's callbacks only check a sample's size and put it into one bounded inbox (a full
inbox drops the frame and counts it); one worker thread owns the maps and the pipeline (decode,
admit, ingest, predict, publish, refine, snapshot, answer queries); the recorder writes MCAP on
its own thread. Shutdown (SIGTERM, SIGINT; a second one exits at once) runs in reverse order:
stop intake, let the worker finish its frame, apply the queued learning batch, write the final
snapshot, finish the MCAP file, close the Zenoh session.
"""

from __future__ import annotations

import gc
import logging
import queue
import sys
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from laced import foxglove, mapfile, transport
from laced.config import Config
from laced.errors import MapFileError
from laced.keys import Keys
from laced.mcaplog import (
    MAP_EVENT_SCHEMA, PREDICTION_SCHEMA, SCENE_SCHEMA, TRACK_SCHEMA, map_events_topic, scene_topic,
)
from laced.messages import LatencyStats, MapSummary, SnapshotEvent, Status, TrackFrame
from laced.pipeline import FrameOutput, Pipeline
from laced.recorder import Recorder
from laced.shutdown import stop_on_signals

log = logging.getLogger(__name__)

SNAPSHOT_GLOB = "snapshot-*.lace"
GIL_SWITCH_S = 0.0005
# A prediction frame allocates thousands of small lists; collect young objects less often.
GC_YOUNG_THRESHOLD = 20_000
STOP_TIMEOUT_S = 1.5  # of the 2 s a service manager waits after SIGTERM
_QUERY_SLOTS = 64  # inbox room kept for queries beyond limits.queue_frames


@dataclass(frozen=True)
class _Frame:
    key: str
    payload: bytes
    encoding: str
    t_recv: float


@dataclass(frozen=True)
class _Query:
    kind: str  # "status" | "map"
    query: Any


_STOP = object()


def load_serving_maps(config: Config) -> tuple[dict[str, Any], str]:
    """Maps by kind and what the LaCE map came from: the newest valid snapshot in the state dir
    wins over the configured maps (a corrupt one is skipped with a warning)."""
    from laced.commands import load_maps
    from laced.resources import default_map

    maps = load_maps(config.maps or [default_map()])
    source = ", ".join(config.maps) if config.maps else f"bundled default map ({default_map().name})"
    state = config.snapshot.state_dir
    if state:
        for path in sorted(Path(state).glob(SNAPSHOT_GLOB), reverse=True):
            try:
                snap = mapfile.load(path)
            except MapFileError as exc:
                log.warning("skipping snapshot: %s", exc)
                continue
            maps[snap.kind] = snap
            source = f"snapshot {path}"
            break
    return maps, source


def _percentiles(values) -> LatencyStats:
    if not values:
        return LatencyStats()
    a = np.fromiter(values, dtype=float)
    p50, p90, p99 = (round(float(v), 3) for v in np.percentile(a, [50, 90, 99]))
    return LatencyStats(len(a), p50, p90, p99, round(float(a.max()), 3))


class RateLimiter:
    """Token bucket per source: ``rate`` frames per second, bursts of one second's worth."""

    def __init__(self, rate: float) -> None:
        self.rate = rate
        self._tokens: dict[str, tuple[float, float]] = {}

    def allow(self, source: str, now: float) -> bool:
        tokens, last = self._tokens.get(source, (self.rate, now))
        tokens = min(self.rate, tokens + (now - last) * self.rate)
        ok = tokens >= 1.0
        self._tokens[source] = (tokens - 1.0 if ok else tokens, now)
        return ok


class Service:
    """The daemon: ``start()``, ``run()`` (blocks until a signal or ``request_stop()``), ``stop()``."""

    def __init__(self, config: Config) -> None:
        self.config = config
        self.keys = Keys(config.prefix, config.site)
        self.instance = config.instance_name
        self._inbox: queue.Queue = queue.Queue(maxsize=config.limits.queue_frames + _QUERY_SLOTS)
        self._stop = threading.Event()
        self._lock = threading.Lock()  # guards the counters the Zenoh threads touch
        self._in = Counter()  # frames_in, frames_dropped, rejected:<reason>, queries_dropped
        self.rejected: Counter = Counter()
        self.counts: Counter = Counter()
        self.latency_ms: deque = deque(maxlen=2048)
        self.last_rejection: str | None = None
        self.last_snapshot: str | None = None
        self.session = None
        self.recorder: Recorder | None = None
        self._worker = threading.Thread(target=self._work, name="laced-worker", daemon=True)
        self._entities: list[Any] = []
        self._token = None
        self._publishers: dict[str, Any] = {}
        self._started = time.monotonic()
        self._stopped = False
        self._decoders = {
            transport.JSON: msgspec.json.Decoder(TrackFrame),
            transport.MSGPACK: msgspec.msgpack.Decoder(TrackFrame),
        }

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> "Service":
        cfg = self.config
        self.maps, self.map_source = load_serving_maps(cfg)
        self.pipeline = Pipeline(self.maps, cfg)
        self.model = self.maps.get("lace") or next(iter(self.maps.values()))
        log.info(
            "loaded %s: %s map v%d, %d clusters", self.map_source, self.model.kind,
            int(getattr(self.model, "version_", 0)), int(getattr(self.model, "n_clusters_", 0)),
        )
        if cfg.snapshot.state_dir:
            Path(cfg.snapshot.state_dir).mkdir(parents=True, exist_ok=True)
        if cfg.record.dir:
            header = {
                "config": msgspec.json.encode(cfg).decode(),
                "instance": self.instance,
                "map_source": self.map_source,
                "started_unix_s": repr(time.time()),
            }
            self.recorder = Recorder(cfg.record, self.instance, header, mapfile.to_bytes(self.model)).start()
        try:
            self.session = transport.open_session(cfg.zenoh)
            self._worker.start()
            s, k = self.session, self.keys
            self._entities.append(s.declare_queryable(k.status, lambda q: self._enqueue_query("status", q)))
            self._entities.append(s.declare_queryable(k.map, lambda q: self._enqueue_query("map", q)))
            self._subscriber = s.declare_subscriber(k.tracks_all, self._on_sample)
            self._token = s.liveliness().declare_token(k.alive(self.instance))
        except BaseException:
            self.stop()
            raise
        log.info(
            "serving %s (zenoh %s): tracks %s -> predictions %s (learning %s, method %s)",
            self.instance, transport.endpoints(cfg.zenoh), k.tracks_all,
            k.predictions_all, "on" if self.pipeline.learning else "off", self.pipeline.method,
        )
        self._next_snapshot = time.monotonic() + cfg.snapshot.interval_s
        # Long-lived objects (modules, the maps) leave the collector's view: a full collection
        # over them would stall a frame by tens of milliseconds. Threads hand over the GIL more
        # often than the 5 ms default so the recorder never holds up a frame for long.
        gc.freeze()
        gc.set_threshold(GC_YOUNG_THRESHOLD, *gc.get_threshold()[1:])
        sys.setswitchinterval(GIL_SWITCH_S)
        return self

    def run(self) -> None:
        """Serve until SIGTERM/SIGINT (a second one exits at once) or request_stop, then stop.
        Main thread only."""
        with stop_on_signals() as signalled:
            try:
                while not (signalled.wait(0.2) or self._stop.is_set()):
                    pass
            finally:
                self.stop()

    def request_stop(self) -> None:
        self._stop.set()

    def stop(self) -> None:
        if self._stopped:
            return
        self._stopped = True
        deadline = time.monotonic() + STOP_TIMEOUT_S
        self._stop.set()
        if self._token is not None:
            self._token.undeclare()
        if getattr(self, "_subscriber", None) is not None:
            self._subscriber.undeclare()  # intake stops here
        if self._worker.is_alive():
            try:
                self._inbox.put(_STOP, timeout=0.2)
            except queue.Full:
                pass
            self._worker.join(max(0.1, deadline - time.monotonic() - 0.5))
            if self._worker.is_alive():
                log.warning("worker still busy at shutdown; skipping the final snapshot")
        if not self._worker.is_alive() and hasattr(self, "pipeline"):
            self._record_events(self.pipeline.flush())
            self._snapshot()
        if self.recorder is not None:
            self.recorder.close(max(0.2, deadline - time.monotonic()))
        for entity in (*self._publishers.values(), *self._entities):
            try:
                entity.undeclare()
            except Exception:  # already gone with a closing session
                pass
        if self.session is not None:
            self.session.close()
        log.info("stopped")

    # ------------------------------------------------------------------ zenoh callbacks
    def _on_sample(self, sample) -> None:
        payload = sample.payload.to_bytes()
        with self._lock:
            self._in["frames_in"] += 1
            if len(payload) > self.config.limits.max_payload_bytes:
                self._in["rejected:payload_too_large"] += 1
                return
            if self._inbox.qsize() >= self.config.limits.queue_frames:
                self._in["frames_dropped"] += 1
                return
        try:
            self._inbox.put_nowait(
                _Frame(str(sample.key_expr), payload, transport.encoding_name(sample.encoding), time.perf_counter())
            )
        except queue.Full:
            with self._lock:
                self._in["frames_dropped"] += 1

    def _enqueue_query(self, kind: str, query) -> None:
        try:
            self._inbox.put_nowait(_Query(kind, query))
        except queue.Full:
            with self._lock:
                self._in["queries_dropped"] += 1

    # ------------------------------------------------------------------ worker
    def _work(self) -> None:
        limiter = RateLimiter(self.config.limits.max_frames_per_s)
        last_stamp: dict[str, float] = {}
        while True:
            try:
                item = self._inbox.get(timeout=0.2)
            except queue.Empty:
                item = None
            if item is _STOP or (item is None and self._stop.is_set()):
                return
            try:
                if isinstance(item, _Frame):
                    self._handle_frame(item, limiter, last_stamp)
                elif isinstance(item, _Query):
                    self._answer(item)
                if time.monotonic() >= self._next_snapshot:
                    self._snapshot()
                    self._next_snapshot = time.monotonic() + self.config.snapshot.interval_s
            except Exception:
                self.rejected["internal_error"] += 1
                log.exception("worker error")

    def _reject(self, reason: str, detail: str) -> None:
        self.rejected[reason] += 1
        self.last_rejection = detail
        log.debug("rejected frame: %s", detail)

    def _handle_frame(self, item: _Frame, limiter: RateLimiter, last_stamp: dict[str, float]) -> None:
        cfg = self.config
        try:
            source = self.keys.source_of(item.key, "tracks")
        except ValueError as exc:
            return self._reject("bad_key", str(exc))
        decoder = self._decoders[transport.MSGPACK if item.encoding == transport.MSGPACK else transport.JSON]
        try:
            frame = decoder.decode(item.payload)
        except msgspec.DecodeError as exc:
            return self._reject("invalid", f"{item.key}: {exc}")
        if len(frame.persons) > cfg.limits.max_persons_per_frame:
            return self._reject(
                "too_many_persons", f"{item.key}: {len(frame.persons)} persons > {cfg.limits.max_persons_per_frame}"
            )
        if source not in last_stamp and self.pipeline.source_id(source) is None:
            return self._reject("too_many_sources", f"{item.key}: more than {cfg.limits.max_sources} sources")
        if not limiter.allow(source, item.t_recv):
            return self._reject("rate_limit", f"{item.key}: more than {cfg.limits.max_frames_per_s:g} frames/s")
        if frame.stamp_s <= last_stamp.get(source, 0.0):
            return self._reject("out_of_order", f"{item.key}: stamp {frame.stamp_s} not after {last_stamp[source]}")
        last_stamp[source] = frame.stamp_s
        index = self.counts["frames_processed"]
        self.counts["frames_processed"] += 1
        out = self.pipeline.process(source, frame, index)
        self.rejected.update({f"person_{k}": v for k, v in out.rejected.items()})
        if out.message is not None:
            self._publish(source, out, item.encoding)
        self.latency_ms.append((time.perf_counter() - item.t_recv) * 1e3)
        self._record_frame(item.key, source, frame, out)
        events = self.pipeline.learn(out.observations)
        self._record_events(events)

    def _publish(self, source: str, out: FrameOutput, in_encoding: str) -> None:
        want = self.config.predict.encoding
        msgpack = want == "msgpack" or (want == "auto" and in_encoding == transport.MSGPACK)
        data, enc = transport.encode(out.message, msgpack)
        pub = self._publishers.get(source)
        if pub is None:
            pub = self._publishers[source] = self.session.declare_publisher(self.keys.predictions(source))
        pub.put(data, encoding=enc)
        self.counts["predictions_out"] += 1
        self.counts["persons_predicted"] += len(out.ids)
        out.encoded = data if enc == transport.JSON else None

    def _record_frame(self, key: str, source: str, frame: TrackFrame, out: FrameOutput) -> None:
        rec = self.recorder
        if rec is None:
            return
        meta = {"source": source}
        now = time.time_ns()
        rec.put(key, TRACK_SCHEMA, frame, now, out.index, meta)
        if out.message is not None:
            rec.put(self.keys.predictions(source), PREDICTION_SCHEMA, out.encoded or out.message,
                    now, out.index, meta)
        if self.config.record.scene:
            msg, hist = out.message, out.history
            rec.put(scene_topic(self.keys), SCENE_SCHEMA, lambda: foxglove.scene_update(source, frame, msg, hist), now, out.index)

    def _record_events(self, events) -> None:
        for e in events:
            self.counts["clusters_added"] += len(getattr(e, "centers", ()))
            if self.recorder is not None:
                self.recorder.put(map_events_topic(self.keys), MAP_EVENT_SCHEMA, e)

    def _snapshot(self) -> None:
        state = self.config.snapshot.state_dir
        model = self.maps.get("lace")
        if not state or model is None or not getattr(model, "has_running_sums_", False):
            return
        path = Path(state) / f"snapshot-{time.time_ns() // 1_000_000:015d}-v{int(model.version_):09d}.lace"
        try:
            mapfile.save(model, path)
        except OSError as exc:
            self._reject("snapshot_failed", f"{path}: {exc}")
            return
        self.last_snapshot = str(path)
        self.counts["snapshots_written"] += 1
        for old in sorted(Path(state).glob(SNAPSHOT_GLOB), reverse=True)[self.config.snapshot.keep :]:
            old.unlink(missing_ok=True)
        self._record_events([SnapshotEvent(stamp_s=time.time(), map_version=int(model.version_), path=str(path))])
        log.info("snapshot %s", path)

    # ------------------------------------------------------------------ queries
    def status(self) -> Status:
        with self._lock:
            incoming = Counter(self._in)
        rejected = Counter({k.split(":", 1)[1]: v for k, v in incoming.items() if k.startswith("rejected:")})
        rejected.update(self.rejected)
        ref = self.pipeline.refiner
        rec = self.recorder
        return Status(
            instance=self.instance,
            uptime_s=round(time.monotonic() - self._started, 3),
            map_version=self.pipeline.map_version,
            map_clusters=int(getattr(self.model, "n_clusters_", 0)),
            map_source=self.map_source,
            learning=self.pipeline.learning,
            frames_in=incoming["frames_in"],
            frames_dropped=incoming["frames_dropped"],
            rejected=dict(rejected),
            persons_tracked=self.pipeline.buffers.n_tracked,
            predictions_out=self.counts["predictions_out"],
            persons_predicted=self.counts["persons_predicted"],
            observations_learned=ref.learned if ref else 0,
            observations_pooled=ref.pooled if ref else 0,
            refinement_batches=ref.batches if ref else 0,
            clusters_added=ref.clusters_added if ref else 0,
            snapshots_written=self.counts["snapshots_written"],
            last_snapshot=self.last_snapshot,
            recorder_file=rec.current_file if rec else None,
            recorder_dropped=rec.dropped if rec else 0,
            latency=_percentiles(list(self.latency_ms)),
            last_rejection=self.last_rejection,
        )

    def map_summary(self) -> MapSummary:
        m = self.model
        s = m.summary()
        span = s.get("time_span_s", [None, None])
        return MapSummary(
            kind=s["kind"], version=int(s.get("version", 0)), clusters=int(s.get("clusters", 0)),
            bounds_m=tuple(s["bounds_m"]), dt_s=float(getattr(m, "dt_s", 1.0)), observations=int(s.get("observations", 0)),
            time_span_s=tuple(None if v is None or not np.isfinite(v) else float(v) for v in span),
            kl_nats_median=(s.get("kl_nats") or {}).get("median"), has_running_sums=bool(s.get("has_running_sums", False)),
            sources=[str(x) for x in s.get("sources", [])],
        )

    def _answer(self, item: _Query) -> None:
        q = item.query
        params = q.parameters
        try:
            if item.kind == "map" and params.get("format") == "lace":
                q.reply(q.key_expr, mapfile.to_bytes(self.model), encoding=transport.OCTET)
            else:
                obj = self.status() if item.kind == "status" else self.map_summary()
                data, enc = transport.encode(obj, params.get("encoding") == "msgpack" or transport.is_msgpack(q.encoding))
                q.reply(q.key_expr, data, encoding=enc)
        finally:
            q.drop()


def serve(config: Config) -> None:
    """Run the daemon until a signal arrives."""
    Service(config).start().run()
