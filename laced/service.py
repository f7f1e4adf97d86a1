"""`laced serve`: one Service owns the Zenoh session, the model worker and the recorder.

Threads: Zenoh's callbacks only check a sample's size and put it into one bounded inbox (a full
inbox drops the frame and counts it); one worker thread owns the maps and the pipeline (admit
(`laced.intake`), ingest, predict, publish, refine, serialise snapshots, answer queries); the
recorder writes MCAP on its own thread, and each snapshot goes to disk on a thread of its own.
Shutdown (SIGTERM, SIGINT; a second one exits at once) runs in reverse order: stop intake, let
the worker finish its frame, apply the queued learning batch, write the final snapshot, finish
the MCAP file, close the Zenoh session.

Under systemd (`laced.notify`): READY=1 once the map is loaded and every subscription and
queryable is declared; STATUS= with live counters every few seconds; STOPPING=1 when shutdown
begins; WATCHDOG=1 from the worker loop itself (it wakes at least every quarter of the watchdog
timeout), so a worker stuck in a frame or a query stops the pings and is restarted.
"""

from __future__ import annotations

import ctypes
import errno
import fcntl
import gc
import logging
import os
import queue
import re
import socket
import sys
import tempfile
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from laced import foxglove, mapfile, poolfile, transport
from laced.config import Config
from laced.errors import LacedError, MapFileError
from laced.intake import IDLE_CHECK_S, PERSON_REASONS, Intake, Rejection, RejectionLog
from laced.keys import Keys
from laced.mcaplog import (
    MAP_EVENT_SCHEMA, POOL_ATTACHMENT, PREDICTION_SCHEMA, SCENE_SCHEMA, TRACK_SCHEMA, map_attachment, map_events_topic,
    scene_topic,
)
from laced.messages import LatencyStats, MapSummary, SnapshotEvent, Status, TrackFrame
from laced.notify import Notifier
from laced.pipeline import FrameOutput, Pipeline
from laced.recorder import Recorder
from laced.shutdown import stop_on_signals

log = logging.getLogger(__name__)

SNAPSHOT_GLOB = "snapshot-*.lace"
STATE_LOCK = "laced.lock"  # held by the daemon that uses the state folder
_SNAPSHOT_STAMP = re.compile(r"^snapshot-(\d{15})-v\d+\.lace$")
GIL_SWITCH_S = 0.0005
# The worker runs the cyclic collector itself, between frames (see Service.start).
COLLECT_S = 1.0  # young and middle generations
COLLECT_FULL_S = 60.0  # everything not frozen at start
STOP_TIMEOUT_S = 1.5  # of the 2 s a service manager waits after SIGTERM
_QUERY_SLOTS = 64  # inbox room kept for queries beyond limits.queue_frames
WAKE_S = 0.2  # the worker's longest sleep on an empty inbox (shorter under a short watchdog)
STATUS_INTERVAL_S = 2.0  # STATUS= to systemd
CLIENT_CONNECT_S = 60.0  # a client waits this long at start for its router to come up
STARTUP_EXTEND_S = 60.0  # asked of systemd before each slow start step (map load, connect)
ON_MAP_BLOCK = 1000  # persons predicted per judgement of the share of them on the map
ON_MAP_FEW = 0.05  # a share on the map below this is warned about (replaying the bundled log: 88 %)


@dataclass(frozen=True)
class _Frame:
    key: str
    payload: bytes | None  # None: over limits.max_payload_bytes, not kept
    size: int
    encoding: str
    t_recv: float  # perf_counter at arrival


@dataclass(frozen=True)
class _Query:
    kind: str  # "status" | "map"
    query: Any


_STOP = object()


def load_serving_maps(config: Config) -> tuple[dict[str, Any], str, Path | None]:
    """Maps by kind, what the LaCE map came from (said in the log and the status) and the file
    it was loaded from (None: the bundled map), whose growth pool goes with it: the newest
    valid snapshot in the state dir wins over the configured maps (a corrupt one is skipped
    with a warning)."""
    from laced.commands import load_map_files
    from laced.resources import default_map

    maps, files = load_map_files(config.maps or [default_map()])
    source = ", ".join(config.maps) if config.maps else f"bundled default map ({default_map().name})"
    state, loaded = config.snapshot.state_dir, files.get("lace") if config.maps else None
    if state:
        snapshots, others = _snapshot_names(Path(state))
        for path in others:
            log.warning("ignoring %s: not a name laced gives its snapshots (snapshot-<unix ms>-v<version>.lace)", path)
        for path in snapshots:
            try:
                snap = mapfile.load(path)
            except MapFileError as exc:
                log.warning("skipping snapshot: %s", exc)
                continue
            maps[snap.kind] = snap
            source, loaded = f"snapshot {path}", path
            break
    return maps, source, loaded


def snapshot_files(state: Path) -> list[Path]:
    """The snapshots in ``state``, newest first. Only the names laced gives them: a copy an
    operator keeps there (snapshot-before-upgrade.lace) sorted after every stamp, so it was
    loaded at every start over the newest, and held a place in the rotation for good."""
    return _snapshot_names(state)[0]


def _snapshot_names(state: Path) -> tuple[list[Path], list[Path]]:
    """The snapshots in ``state`` (newest first) and the other files its glob matches, from one
    listing of the folder."""
    snapshots, others = [], []
    for p in state.glob(SNAPSHOT_GLOB):
        (snapshots if _SNAPSHOT_STAMP.match(p.name) else others).append(p)
    return sorted(snapshots, reverse=True), others


def snapshot_path(state: Path, version: int, now_ms: int | None = None) -> Path:
    """Where the next snapshot goes: named by this host's unix ms, or one ms after the newest
    name already there when that is later (the clock was stepped back, or a corrupt snapshot
    bears a later name). The snapshot written last is so always the newest by name: the one
    loaded at start, and never the one the rotation deletes."""
    now_ms = time.time_ns() // 1_000_000 if now_ms is None else now_ms
    taken = [int(_SNAPSHOT_STAMP.match(p.name).group(1)) + 1 for p in snapshot_files(state)]
    return state / f"snapshot-{max([now_ms, *taken]):015d}-v{version:09d}.lace"


def remove_snapshot(path: Path) -> None:
    """Delete a snapshot and its growth pool."""
    path.unlink(missing_ok=True)
    poolfile.pool_path(path).unlink(missing_ok=True)


def prepare_state_dir(path: str | Path) -> int:
    """Create the state folder, prove it writable and take it for this daemon, or fail the start
    with one clear line (snapshots are how the learned map survives; finding out at the first
    snapshot, minutes later, would be too late). Removes the half-written snapshot a killed
    daemon left. Returns the descriptor of the held lock (`lock_state_dir`): keep it open."""
    p = Path(path)
    try:
        p.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".laced-write-test-", dir=p)
        os.close(fd)
        os.unlink(probe)
        lock = lock_state_dir(p)
        for stale in p.glob(".snapshot-*.tmp"):
            stale.unlink()
        # The pool of a snapshot whose own write then failed (it goes first).
        for pool in p.glob(f"snapshot-*.lace{poolfile.SUFFIX}"):
            if not poolfile.snapshot_of(pool).exists():
                pool.unlink()
    except OSError as exc:
        raise LacedError(
            f"state directory {p} is not writable ({exc.strerror or exc}): the learned map could not be kept"
        ) from None
    return lock


def lock_state_dir(state: Path) -> int:
    """An exclusive lock on ``state``/STATE_LOCK for as long as the descriptor stays open (the
    kernel lets go of it when the process dies, kill -9 too). Two daemons on one state folder
    would delete each other's snapshots in the rotation (and the one being written, as stale)
    and each restart from whichever map the other wrote last, so the second one does not start."""
    path = state / STATE_LOCK
    cloexec = getattr(os, "O_CLOEXEC", 0)
    try:
        fd, writable = os.open(path, os.O_RDWR | os.O_CREAT | cloexec, 0o666), True
    except PermissionError:
        # Left by a daemon of another user (root trying the service's folder by hand): a lock
        # needs no write access, only the note of who holds it does.
        fd, writable = os.open(path, os.O_RDONLY | cloexec), False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = os.pread(fd, 200, 0).decode(errors="replace").strip() or "another process"
        os.close(fd)
        raise LacedError(f"state directory {state} is in use by another laced serve ({holder}); "
                         "give each daemon a state directory of its own") from None
    if writable:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pid {os.getpid()} on {socket.gethostname()}\n".encode(), 0)
    return fd


def _name_native_thread(name: str) -> None:
    """Give the calling thread its name in the OS too (top -H, ps -L, /proc/PID/task/*/comm)."""
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL(None).prctl(15, name.encode()[:15], 0, 0, 0)  # PR_SET_NAME
        except (OSError, AttributeError):
            pass


def _percentiles(values) -> LatencyStats:
    if not values:
        return LatencyStats()
    a = np.fromiter(values, dtype=float)
    p50, p90, p99 = (round(float(v), 3) for v in np.percentile(a, [50, 90, 99]))
    return LatencyStats(len(a), p50, p90, p99, round(float(a.max()), 3))


class Service:
    """The daemon: ``start()``, ``run()`` (blocks until a signal or ``request_stop()``), ``stop()``."""

    def __init__(self, config: Config, notifier: Notifier | None = None) -> None:
        self.config = config
        self.keys = Keys(config.prefix, config.site)
        self.instance = config.instance_name
        self.notifier = notifier or Notifier()
        # A SimpleQueue hands an item to the waiting worker in half the time of queue.Queue; it is
        # unbounded, so the callbacks bound it themselves (check and put under one lock).
        self._inbox: queue.SimpleQueue = queue.SimpleQueue()
        # Every query is in the inbox too (it wakes an idle worker) but is answered from here,
        # before the next frame: under a backlog of frames, status is what an operator asks for,
        # and behind a few hundred heavy frames it would time out.
        self._queries: deque[_Query] = deque()
        self._stop = threading.Event()
        self._lock = threading.Lock()  # guards the counters the Zenoh threads touch
        self._in = Counter()  # frames_in, frames_dropped, queries_dropped
        self.intake = Intake(self.keys, config.limits, config.frame_id)
        self.rejections = RejectionLog(config.limits.log_interval_s)
        self.counts: Counter = Counter()
        self._on_map_block = [0, 0]  # persons predicted, of them on the map, since the last judgement
        self._few_on_map = False
        self.latency_ms: deque = deque(maxlen=2048)
        # written by the snapshot thread, read by the worker's status
        self.last_snapshot: str | None = None
        self.snapshot_error: str | None = None
        self.snapshots_written = 0
        # The map version already on disk (the map as loaded, from the state dir or from its own
        # file, or the snapshot written last): unchanged, the next snapshot would be a copy, and a
        # copy of the configured map would win over another --map at the next start.
        self._saved_version: int | None = None
        self._saved_pool = 0  # the refiner's pool_changes on disk: the growth pool changes alone too
        self.snapshot_errors = 0
        self._snapshot_thread: threading.Thread | None = None
        self._state_lock: int | None = None  # descriptor holding the state folder (lock_state_dir)
        ping = self.notifier.watchdog_interval_s
        self._wake_s = WAKE_S if ping is None else min(WAKE_S, ping / 2)
        self.session = None
        self.recorder: Recorder | None = None
        self._worker = threading.Thread(target=self._work, name="laced-worker", daemon=True)
        self._entities: list[Any] = []
        self._token = None
        self._publishers: dict[str, Any] = {}
        self._map_bytes: dict[str, tuple[int, bytes]] = {}  # kind -> (version, file bytes)
        self._pool_bytes: tuple[tuple[int, int], bytes] | None = None  # ((pool_changes, map version), file bytes)
        self._next_scene: dict[str, float] = {}  # data time of the next scene per source
        self._started = time.monotonic()
        self._stopped = False
        self._closing = False  # set when stop() undeclares and closes the session

    # ------------------------------------------------------------------ lifecycle
    def start(self, alive: Callable[[], bool] | None = None) -> "Service":
        """Load the map, open the session, declare everything; a client waiting for its router
        gives up as soon as ``alive()`` no longer holds (a signal came)."""
        cfg = self.config
        if cfg.snapshot.state_dir:
            self._state_lock = prepare_state_dir(cfg.snapshot.state_dir)
        self.notifier.extend_timeout(STARTUP_EXTEND_S)
        self.notifier.status("loading the map")
        self.maps, self.map_source, map_file = load_serving_maps(cfg)
        self.pipeline = Pipeline(self.maps, cfg)
        self.model = self.maps.get("lace") or next(iter(self.maps.values()))
        if "lace" in self.maps:
            self._saved_version = int(self.maps["lace"].version_)
        self._restore_pool(map_file)
        log.info(
            "loaded %s: %s map v%d, %d clusters", self.map_source, self.model.kind,
            int(getattr(self.model, "version_", 0)), int(getattr(self.model, "n_clusters_", 0)),
        )
        if cfg.record.dir:
            header = {
                "config": msgspec.json.encode(cfg).decode(),
                "instance": self.instance,
                "map_source": self.map_source,
                "started_unix_s": repr(time.time()),
            }
            self.recorder = Recorder(cfg.record, self.instance, header, self._attachments()).start()
        try:
            client = transport.zenoh_mode(cfg.zenoh) == "client"
            if client:
                self.notifier.extend_timeout(CLIENT_CONNECT_S + STARTUP_EXTEND_S)
                self.notifier.status(f"connecting to {transport.endpoints(cfg.zenoh)}")
                log.info("client mode (%s): waiting up to %g s for the router", transport.endpoints(cfg.zenoh), CLIENT_CONNECT_S)
            self.session = transport.open_session(cfg.zenoh, retry_s=CLIENT_CONNECT_S if client else 0.0, alive=alive)
            self._worker.start()
            s, k = self.session, self.keys
            self._entities.append(s.declare_queryable(k.status, lambda q: self._enqueue_query("status", q)))
            self._entities.append(s.declare_queryable(k.map, lambda q: self._enqueue_query("map", q)))
            self._subscriber = s.declare_subscriber(k.tracks_all, self._on_sample)
            self._token = s.liveliness().declare_token(k.alive(self.instance))
        except BaseException:
            self.stop()
            # Nothing was served: a start that fails (endpoint in use, bad zenoh config, no
            # router), restarted by a service manager again and again, must not leave a
            # recording (the map: several MB) each time.
            for path in self.recorder.files if self.recorder is not None else ():
                path.unlink(missing_ok=True)
            raise
        log.info(
            "serving %s (zenoh %s): tracks %s -> predictions %s (learning %s, method %s)",
            self.instance, transport.endpoints(cfg.zenoh), k.tracks_all,
            k.predictions_all, "on" if self.pipeline.learning else "off", self.pipeline.method,
        )
        self._next_snapshot = time.monotonic() + cfg.snapshot.interval_s
        # The cyclic collector runs only when the worker calls it, between frames. A prediction
        # message is thousands of small lists (60,000 at 500 persons), alive until published or,
        # for the recorder, written; automatic young collections among them cost a millisecond a
        # frame at 50 persons and several at 500, from whichever thread allocated. Reference
        # counting frees nearly all garbage here anyway. Long-lived objects (modules, the maps)
        # leave the collector's view: a full collection over them would take tens of ms.
        # Threads hand over the GIL more often than the 5 ms default so the recorder never
        # holds up a frame for long.
        gc.disable()
        gc.freeze()
        sys.setswitchinterval(GIL_SWITCH_S)
        self.notifier.ready(self.status_line())
        return self

    def run(self, signalled: threading.Event) -> None:
        """Serve until ``signalled`` (SIGTERM/SIGINT, see `serve`) or request_stop, then stop."""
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
        self.notifier.stopping("stopping: final snapshot, closing the recording")
        self._stop.set()
        if self._token is not None:
            self._token.undeclare()
        if getattr(self, "_subscriber", None) is not None:
            self._subscriber.undeclare()  # intake stops here
        if self._worker.is_alive():
            self._inbox.put(_STOP)
            self._worker.join(max(0.1, deadline - time.monotonic() - 0.5))
            if self._worker.is_alive():
                log.warning("worker still busy at shutdown; skipping the final snapshot")
        if self.counts["frames_left_at_stop"]:
            log.info("%d queued frames left unprocessed at shutdown", self.counts["frames_left_at_stop"])
        if not self._worker.is_alive() and hasattr(self, "pipeline"):
            self._record_events(self.pipeline.flush())
            self._snapshot(final=True)
        if self.recorder is not None:
            self.recorder.close(max(0.2, deadline - time.monotonic()))
        self._closing = True
        for entity in (*self._publishers.values(), *self._entities):
            try:
                entity.undeclare()
            except Exception:  # already gone with a closing session
                pass
        if self.session is not None:
            self.session.close()
        if self._state_lock is not None:
            os.close(self._state_lock)  # after the final snapshot: the folder is free for the next daemon
            self._state_lock = None
        log.info("stopped")

    # ------------------------------------------------------------------ zenoh callbacks
    def _on_sample(self, sample) -> None:
        if transport.is_delete(sample):  # counted as a malformed frame, "Input data was truncated"
            return
        t_recv = time.perf_counter()
        size = len(sample.payload)
        with self._lock:
            self._in["frames_in"] += 1
            if self._inbox.qsize() >= self.config.limits.queue_frames:
                self._in["frames_dropped"] += 1
                return
        # An oversized payload is not copied out of Zenoh; the worker counts and logs it.
        payload = sample.payload.to_bytes() if size <= self.config.limits.max_payload_bytes else None
        frame = _Frame(str(sample.key_expr), payload, size, transport.encoding_name(sample.encoding), t_recv)
        # Checked again: another callback may have filled the inbox meanwhile.
        self._offer(frame, self.config.limits.queue_frames, "frames_dropped")

    def _enqueue_query(self, kind: str, query) -> None:
        self._offer(_Query(kind, query), self.config.limits.queue_frames + _QUERY_SLOTS, "queries_dropped")

    def _offer(self, item, limit: int, dropped: str) -> None:
        """Put ``item`` in the inbox unless it holds ``limit`` items already (then count it as
        ``dropped``): the SimpleQueue is unbounded, so check and put happen under one lock."""
        with self._lock:
            if self._inbox.qsize() >= limit:
                self._in[dropped] += 1
                return
            if isinstance(item, _Query):
                self._queries.append(item)
            self._inbox.put(item)

    def _answer_queries(self) -> None:
        """Every query waiting, whatever frames came before it (its inbox entry then finds none)."""
        while self._queries:
            item = self._queries.popleft()
            try:
                self._answer(item)
            except Exception:
                if self._closing:
                    raise
                self._worker_failed(f"{item.kind} query")  # and the frame at hand still goes through

    def _worker_failed(self, what: str) -> None:
        """Count a failure of the worker's work on ``what`` (with the exception being handled);
        its traceback is logged once per interval."""
        if self.rejections.add("internal_error", f"{what}: see the traceback"):
            log.exception("worker error")

    # ------------------------------------------------------------------ worker
    def _work(self) -> None:
        _name_native_thread("laced-worker")
        next_ping = next_status = next_idle = 0.0
        next_collect, next_full = time.monotonic() + COLLECT_S, time.monotonic() + COLLECT_FULL_S
        while True:
            try:
                item = self._inbox.get(timeout=self._wake_s)
            except queue.Empty:
                item = None
            if item is _STOP or (item is None and self._stop.is_set()):
                return
            if isinstance(item, _Frame) and self._stop.is_set():
                # Stopping: the frames still queued are left, so that the final learning batch
                # and snapshot fit in the stop timeout however long the backlog.
                self.counts["frames_left_at_stop"] += 1
                continue
            try:
                self._answer_queries()
                rec = self.recorder
                # A full or old file is renewed as the next frame comes, not as soon as it is due:
                # a daemon gone quiet would begin one holding the maps and nothing else (7 MB),
                # and a run's last events would end up apart from its frames. After a write
                # error there is no file: the retry is answered at once (recorder_error clears).
                if rec is not None and rec.file_wanted and (isinstance(item, _Frame) or not rec.recording):
                    rec.new_file(self._attachments())
                if isinstance(item, _Frame):
                    self._handle_frame(item)
                now = time.monotonic()
                if now >= self._next_snapshot:
                    self._snapshot()
                    self._next_snapshot = time.monotonic() + self.config.snapshot.interval_s
                if now >= next_idle:
                    self._forget_idle_sources()
                    next_idle = now + IDLE_CHECK_S
                # Between frames when the inbox is empty; under an overload that never empties
                # it, once a full period late, so cyclic garbage stays bounded.
                if now >= next_collect and (self._inbox.empty() or now >= next_collect + COLLECT_FULL_S):
                    full = now >= next_full
                    gc.collect(2 if full else 1)
                    next_collect = now + COLLECT_S
                    next_full = now + COLLECT_FULL_S if full else next_full
            except Exception:
                if self._closing:  # the session is closing under a frame that overran the stop timeout
                    return
                self._worker_failed(getattr(item, "key", "query"))
            # The pings come from here, after the work: a frame or a query that hangs stops
            # them, and systemd restarts the daemon.
            now = time.monotonic()
            if now >= next_ping and self.notifier.watchdog_interval_s is not None:
                self.notifier.watchdog()
                next_ping = now + self.notifier.watchdog_interval_s
            if now >= next_status and self.notifier.enabled:
                self.notifier.status(self.status_line())
                next_status = now + STATUS_INTERVAL_S

    def _reject(self, key: str, r: Rejection) -> None:
        self.rejections.add(r.reason, r.detail(key))

    def _handle_frame(self, item: _Frame) -> None:
        admitted = self.intake.admit(item.key, item.payload, item.size, item.encoding, time.time(), item.t_recv)
        if isinstance(admitted, Rejection):
            return self._reject(item.key, admitted)
        source, frame, restarted = admitted
        if restarted:
            log.warning("source %s went back in time (frames stamped before its previous one for %g s): taken as "
                        "restarted, its %d persons forgotten", source, self.config.limits.restart_after_s,
                        self._forget_tracked(source))
        index = self.counts["frames_processed"]
        self.counts["frames_processed"] += 1
        out = self.pipeline.process(source, frame, index)
        for reason, n in out.rejected.items():
            i = out.first_rejected[reason]
            self.rejections.add(f"person_{reason}", f"{item.key}: $.persons[{i}].id: {frame.persons[i].id!r} (the first of {n} "
                                f"in the frame at {frame.stamp_s!r}): {PERSON_REASONS[f'person_{reason}']}", n)
        if out.outgoing is not None:
            self._publish(source, out, item.encoding)
        self.latency_ms.append((time.perf_counter() - item.t_recv) * 1e3)
        self._record_frame(item.key, source, frame, out)
        events = self.pipeline.learn(out.observations)
        self._record_events(events)
        self.pipeline.prepare(index + 1)

    def _forget_idle_sources(self) -> None:
        now = time.perf_counter()
        for source in self.intake.forget_idle(now):
            persons = self._forget_tracked(source)
            pub = self._publishers.pop(source, None)
            if pub is not None:
                pub.undeclare()
            log.info("source %s silent for %g s: forgotten with its %d persons", source,
                     self.config.limits.source_idle_s, persons)
        for source in self.intake.unserved(now):
            log.info("source %s: no frame accepted for %g s: its %d persons forgotten", source,
                     self.config.limits.source_idle_s, self._forget_tracked(source))

    def _forget_tracked(self, source: str) -> int:
        """Forget what was tracked of ``source`` (restarted, silent, or only rejected): its
        persons and its scene timing, a data time of its old timeline; how many persons."""
        self._next_scene.pop(source, None)
        return self.pipeline.forget_source(source)

    def _publish(self, source: str, out: FrameOutput, in_encoding: str) -> None:
        want = self.config.predict.encoding
        msgpack = want == "msgpack" or (want == "auto" and in_encoding == transport.MSGPACK)
        data, enc = (out.outgoing.msgpack, transport.MSGPACK) if msgpack else (out.outgoing.json, transport.JSON)
        pub = self._publishers.get(source)
        if pub is None:
            pub = self._publishers[source] = self.session.declare_publisher(self.keys.predictions(source))
        pub.put(data, encoding=enc)
        self.counts["predictions_out"] += 1
        self._count_on_map(len(out.ids), int(np.count_nonzero(out.outgoing.on_map)))

    def _count_on_map(self, predicted: int, on_map: int) -> None:
        """Count the persons predicted and those on the map, and judge each ON_MAP_BLOCK of them:
        a map of another site, or tracks in another frame under the map's frame_id, was served
        without a word (every prediction then a constant-velocity one). Said once per streak."""
        self.counts["persons_predicted"] += predicted
        self.counts["persons_on_map"] += on_map
        block = self._on_map_block
        block[0] += predicted
        block[1] += on_map
        if block[0] < ON_MAP_BLOCK:
            return
        few = block[1] < ON_MAP_FEW * block[0]
        if few and not self._few_on_map:
            log.warning("only %.1f %% of the last %d persons predicted stood on the map (within predict.radius_m "
                        "%g m of it): is %s the map of this site, and are the tracks in its frame?",
                        100.0 * block[1] / block[0], block[0], self.config.predict.radius_m, self.map_source)
        self._few_on_map = few
        block[:] = [0, 0]

    def _record_frame(self, key: str, source: str, frame: TrackFrame, out: FrameOutput) -> None:
        rec = self.recorder
        if rec is None:
            return
        meta = {"source": source}
        now = time.time_ns()
        rec.put(key, TRACK_SCHEMA, frame, now, out.index, meta)
        if out.outgoing is not None:
            rec.put(self.keys.predictions(source), PREDICTION_SCHEMA, out.outgoing.json, now, out.index, meta)
        rc = self.config.record
        if rc.scene and frame.stamp_s >= self._next_scene.get(source, 0.0):
            self._next_scene[source] = frame.stamp_s + 1.0 / rc.scene_max_hz
            o = out.outgoing
            predicted = () if o is None else (o.ids, o.output, o.on_map, out.history)
            # Two scene intervals: a person drawn in one scene stays until the next (it vanished
            # between scenes below 1 Hz with a fixed 1 s).
            life = 2.0 / rc.scene_max_hz
            rec.put(scene_topic(self.keys), SCENE_SCHEMA,
                    lambda: foxglove.scene_update(source, frame, *predicted, lifetime_s=life), now, out.index)

    def _record_events(self, events) -> None:
        if self.recorder is not None:
            for e in events:
                self.recorder.put(map_events_topic(self.keys), MAP_EVENT_SCHEMA, e)

    def _snapshot(self, final: bool = False) -> None:
        """Serialise the map here (the worker owns it) and write it on a thread of its own: a
        disk slowed by the recorder's writes must not hold up frames. The final one is waited for."""
        state = self.config.snapshot.state_dir
        model = self.maps.get("lace")
        if not state or model is None or not getattr(model, "has_running_sums_", False):
            return
        ref = self.pipeline.refiner
        pool_changes = ref.pool_changes if ref is not None else 0
        if int(model.version_) == self._saved_version and pool_changes == self._saved_pool:
            return
        busy = self._snapshot_thread is not None and self._snapshot_thread.is_alive()
        if busy and not final:
            log.warning("the previous snapshot is still being written; skipping this one")
            return
        if busy:
            self._snapshot_thread.join()
        data, version = self._map_file("lace"), int(model.version_)
        pool = self._pool_file()
        self._snapshot_thread = threading.Thread(target=self._write_snapshot,
                                                 args=(data, pool, Path(state), version, pool_changes),
                                                 name="laced-snapshot", daemon=True)
        self._snapshot_thread.start()
        if final:
            self._snapshot_thread.join()

    def _restore_pool(self, map_file: Path | None) -> None:
        """Pool again what the growth pool beside the loaded ``map_file`` (a snapshot, or a map
        `laced replay --save-map` wrote) holds, when it has one."""
        ref = self.pipeline.refiner
        if ref is None or map_file is None:
            return
        try:
            pool = poolfile.load_beside(map_file)
        except LacedError as exc:
            log.warning("skipping the growth pool: %s", exc)
            return
        if pool is None:
            return
        pooled = ref.restore_pool(pool)  # none with growth off or at learn.max_clusters
        self._saved_pool = ref.pool_changes
        log.info("restored %d of the %d observations pooled for growth in %s", pooled, len(pool), poolfile.pool_path(map_file))

    def _map_file(self, kind: str) -> bytes:
        """The file bytes of the served map ``kind`` as it is now (worker only, or before it
        starts). Kept until the map's version moves on: a map that does not learn is written
        once, and a snapshot, a new recording file and a map query in between share the bytes."""
        model = self.maps[kind]
        version = int(getattr(model, "version_", 0))
        cached = self._map_bytes.get(kind)
        if cached is None or cached[0] != version:
            cached = self._map_bytes[kind] = (version, mapfile.to_bytes(model))
        return cached[1]

    def _attachments(self) -> dict[str, bytes]:
        """What a new recording file carries: every served map, not only the LaCE one (the
        method may use another: cliff), and the growth pool if it holds any (worker only, or
        before it starts)."""
        out = {map_attachment(kind): self._map_file(kind) for kind in self.maps}
        pool = self._pool_file()
        if pool is not None:
            out[POOL_ATTACHMENT] = pool
        return out

    def _pool_file(self) -> bytes | None:
        """The growth pool's file bytes as it is now, naming the LaCE map's file bytes as they
        are now (`_map_file`: what a snapshot, a new recording file or a map query gets with
        it), or None when it holds nothing (worker only, or before it starts); kept until the
        pool or the map changes."""
        ref = self.pipeline.refiner
        if ref is None or not ref.pooled:
            return None
        key = (ref.pool_changes, int(self.maps["lace"].version_))
        if self._pool_bytes is None or self._pool_bytes[0] != key:
            self._pool_bytes = (key, poolfile.to_bytes(ref.pool, self._map_file("lace")))
        return self._pool_bytes[1]

    def _write_snapshot(self, data: bytes, pool: bytes | None, state: Path, version: int, pool_changes: int) -> None:
        _name_native_thread("laced-snapshot")
        path = snapshot_path(state, version)
        while True:
            try:
                if pool is not None:  # first: a snapshot on disk has its pool, or had none
                    mapfile.write_atomic(pool, poolfile.pool_path(path))
                mapfile.write_atomic(data, path)
                break
            except OSError as exc:
                # A folder with room for fewer than snapshot.keep kept its old snapshots and
                # failed every new one: the learning since was lost at the next start. The oldest
                # make room instead; the newest on disk stays until the new one is written.
                older = snapshot_files(state)[1:]
                if exc.errno in (errno.ENOSPC, errno.EDQUOT) and older:
                    log.warning("state folder full: deleting the oldest snapshot %s to make room", older[-1])
                    remove_snapshot(older[-1])
                    continue
                self.snapshot_errors += 1
                self.snapshot_error = f"{path}: {exc}"
                log.error("snapshot failed (%d so far): %s", self.snapshot_errors, self.snapshot_error)
                return
        self.snapshot_error = None
        self._saved_version, self._saved_pool = version, pool_changes
        self.last_snapshot = str(path)
        self.snapshots_written += 1
        others = [p for p in snapshot_files(state) if p != path]
        for old in others[self.config.snapshot.keep - 1 :]:
            remove_snapshot(old)
        if self.recorder is not None:
            self.recorder.put(map_events_topic(self.keys), MAP_EVENT_SCHEMA,
                              SnapshotEvent(stamp_s=time.time(), map_version=version, path=str(path)))
        log.info("snapshot %s", path)

    # ------------------------------------------------------------------ queries
    def status(self) -> Status:
        with self._lock:
            incoming = Counter(self._in)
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
            rejected=dict(self.rejections.counts),
            persons_tracked=self.pipeline.buffers.n_tracked,
            predictions_out=self.counts["predictions_out"],
            persons_predicted=self.counts["persons_predicted"],
            persons_on_map=self.counts["persons_on_map"],
            observations_learned=ref.learned if ref else 0,
            observations_pooled=ref.pooled if ref else 0,
            refinement_batches=ref.batches if ref else 0,
            clusters_added=ref.clusters_added if ref else 0,
            snapshots_written=self.snapshots_written,
            last_snapshot=self.last_snapshot,
            recorder_file=rec.current_file if rec else None,
            recorder_dropped=rec.dropped if rec else 0,
            latency=_percentiles(list(self.latency_ms)),
            last_rejection=self.rejections.last,
            frames_accepted=self.counts["frames_processed"],
            sources=len(self.intake.sources),
            recorder_errors=rec.errors if rec else 0,
            recorder_error=rec.error if rec else None,
            snapshot_errors=self.snapshot_errors,
            snapshot_error=self.snapshot_error,
        )

    def status_line(self) -> str:
        """One line of live counters, for systemd's STATUS= (``systemctl status laced``)."""
        s = self.status()
        parts = [
            f"map v{s.map_version} ({s.map_clusters} clusters)", f"{s.frames_in} frames in",
            f"{s.predictions_out} predictions out", f"{s.persons_tracked} persons",
            f"{sum(s.rejected.values())} rejected", f"{s.frames_dropped} dropped",
        ]
        if s.latency.p99_ms is not None:
            parts.append(f"p99 {s.latency.p99_ms:.1f} ms")
        if self.recorder is not None and not self.recorder.recording:
            parts.append(f"recording stopped: {s.recorder_error}")
        if s.snapshot_error:
            parts.append(f"snapshot failing: {s.snapshot_error}")
        return ", ".join(parts)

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
        # Answered on this daemon's own key, never the query's: a query with wildcards
        # (laced/*/status, laced/hall/**) gets one reply per daemon and queryable, each saying
        # where it came from; replies on the same wildcard key are consolidated into one.
        key = self.keys.status if item.kind == "status" else self.keys.map
        try:
            if item.kind == "map" and params.get("format") == "lace":
                # The growth pool rides along as the attachment, of the same instant: saved
                # beside the map (`laced fetch-map`), another daemon goes on growing from it.
                # (Only a LaCE map pools: with one, it is the served model.)
                q.reply(key, self._map_file(self.model.kind), encoding=transport.OCTET, attachment=self._pool_file())
            else:
                obj = self.status() if item.kind == "status" else self.map_summary()
                data, enc = transport.encode(obj, params.get("encoding") == "msgpack" or transport.is_msgpack(q.encoding))
                q.reply(key, data, encoding=enc)
        finally:
            q.drop()


def serve(config: Config) -> None:
    """Run the daemon until a signal arrives, reporting to systemd when it runs under it.
    Signals are caught from the start: one that comes while a client still waits for its
    router ends the wait, and the daemon exits 0 as after serving."""
    with Notifier.from_env() as notifier, stop_on_signals() as signalled:
        service = Service(config, notifier)
        try:
            service.start(alive=lambda: not signalled.is_set())
        except LacedError:
            if not signalled.is_set():
                raise
            log.info("stopped while starting")
            return
        service.run(signalled)
