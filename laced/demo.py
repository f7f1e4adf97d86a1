"""`laced demo`: a real daemon, a real tracker feed and live scores, all on this machine.

Starts `laced serve` as a subprocess on a free loopback port (default map, recording on),
replays the bundled sample log into it over Zenoh at a high pace, and follows the predictions
coming back: frames, persons, end-to-end latency (track put -> prediction received) and the
rolling ADE/FDE of the live predictions (their single output, as `laced replay` scores
them) against where each person really went (from the log). At the end the daemon is stopped
with SIGTERM, leaving the MCAP recording it wrote. Each run starts from the map it is given: the
snapshots an earlier run left in the state folder are removed first.
"""

from __future__ import annotations

import math
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import msgspec
import numpy as np

from laced.config import Config
from laced.errors import LacedError
from laced.keys import Keys
from laced.mcaplog import frames_to_tracks, source_runs
from laced.messages import PredictionFrame, Status
from laced.replay import ReplayLog, TrackTruth, publish
from laced.service import SNAPSHOT_GLOB, remove_snapshot
from laced.transport import client_settings, open_session

ROLLING = 500  # predictions in the rolling ADE/FDE


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class DemoState:
    """What the demo has seen so far (updated by its main loop only)."""

    frames_sent: int = 0
    frames_total: int = 0
    predictions: int = 0
    persons: int = 0
    latency_ms: deque = field(default_factory=lambda: deque(maxlen=2000))
    ade: deque = field(default_factory=lambda: deque(maxlen=ROLLING))
    fde: deque = field(default_factory=lambda: deque(maxlen=ROLLING))
    status: Status | None = None
    recording: str | None = None
    log_file: str | None = None
    frames_per_s: float = 0.0  # the pace frames are sent at: the log's, times the speed

    def speed_kept_up(self, speed: float) -> float | None:
        """When the daemon dropped frames (its inbox full: they came faster than it predicts
        them), a speed it would keep up with: the share of frames it took, less a fifth, in
        whole steps. None when it dropped none."""
        s = self.status
        if s is None or not s.frames_dropped or not s.frames_in:
            return None
        kept = speed * (s.frames_in - s.frames_dropped) / s.frames_in * 0.8
        return float(math.floor(kept)) if kept >= 1 else round(kept, 2)

    def latency_p(self, q: float) -> float | None:
        return float(np.percentile(self.latency_ms, q)) if self.latency_ms else None

    def rolling(self) -> tuple[float | None, float | None]:
        if not self.ade:
            return None, None
        return float(np.mean(self.ade)), float(np.mean(self.fde))


def wait_for_status(session, keys: Keys, timeout_s: float, process: subprocess.Popen | None = None) -> Status:
    """Query the daemon's status until it answers (it is up) or ``timeout_s`` passes."""
    decoder = msgspec.json.Decoder(Status)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if process is not None and process.poll() is not None:
            raise LacedError(f"the daemon exited with code {process.returncode} before answering")
        for reply in session.get(keys.status, timeout=1.0):
            if reply.ok is not None:
                return decoder.decode(reply.ok.payload.to_bytes())
        time.sleep(0.1)
    raise LacedError(f"the daemon did not answer {keys.status} within {timeout_s:g} s")


QUIET_S = 0.3  # after the last frame sent, nothing arriving for this long ends the demo once all are handled...
DRAIN_S = 10.0  # ...or for this long whatever the daemon says


def run_demo(
    log_path: Path,
    out_dir: Path,
    speed: float = 60.0,
    on_update: Callable[[DemoState], None] | None = None,
    extra_args: list[str] | None = None,
) -> DemoState:
    keys = Keys()
    out_dir.mkdir(parents=True, exist_ok=True)
    record_dir = out_dir / "recordings"
    existing = set(record_dir.glob("*.mcap")) if record_dir.exists() else set()
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    log_ = ReplayLog.read([log_path])
    tracks, keys_of = frames_to_tracks(log_.frames)
    # A person is an id within one run of its source (the log's tracker restarts, as the daemon
    # takes them); each prediction's run is that of the frame it answers.
    number = {key: i for i, key in enumerate(keys_of)}
    state = DemoState(frames_total=len(log_.frames), log_file=str(out_dir / "serve.log"))
    state.frames_per_s = speed * len(log_.frames) / max(1.0, log_.frames[-1].frame.stamp_s - log_.frames[0].frame.stamp_s)
    # The sample comes faster than any tracker would send it: lift the per-source frame limit.
    rate = max(50.0, 4.0 * state.frames_per_s)
    state_dir = out_dir / "state"
    # The daemon loads the newest snapshot of its state folder over any --map: an earlier run's
    # would be served instead (the sample learned again on top of it, or a site's --map ignored).
    for earlier in state_dir.glob(SNAPSHOT_GLOB):
        remove_snapshot(earlier)
    cmd = [
        sys.executable, "-m", "laced", "serve", "--listen", endpoint, "--record", str(record_dir),
        "--state-dir", str(state_dir), "--set", f"limits.max_frames_per_s={rate:.0f}", *(extra_args or []),
    ]
    with open(out_dir / "serve.log", "wb") as serve_log:
        proc = subprocess.Popen(cmd, stdout=serve_log, stderr=subprocess.STDOUT)
        session = None
        try:
            session = open_session(client_settings(endpoint), retry_s=30.0, alive=lambda: proc.poll() is None)
            wait_for_status(session, keys, 30.0, proc)
            state = _follow(session, keys, log_, speed, TrackTruth(tracks, 1.5), number, state, on_update)
            state.status = wait_for_status(session, keys, 5.0, proc)
        finally:
            if session is not None:
                session.close()
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(10)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
    new = sorted(set(record_dir.glob("*.mcap")) - existing)
    state.recording = str(new[-1]) if new else None
    if on_update is not None:
        on_update(state)
    return state


def _follow(session, keys: Keys, log_: ReplayLog, speed: float, truth: TrackTruth, number: dict, state: DemoState,
            on_update: Callable[[DemoState], None] | None) -> DemoState:
    inbox: queue.Queue = queue.Queue(maxsize=10_000)
    put_times: dict[tuple[str, float], tuple[float, int]] = {}  # (source, stamp) -> (put time, run)
    runs = source_runs(log_.frames)
    lock = threading.Lock()

    def on_prediction(sample) -> None:
        try:
            inbox.put_nowait((time.perf_counter(), sample.payload.to_bytes()))
        except queue.Full:
            pass

    def on_frame(frame, t_put: float) -> None:
        with lock:
            # publish hands over every frame, in log order
            put_times[(frame.source, frame.frame.stamp_s)] = (t_put, runs[state.frames_sent])
            state.frames_sent += 1

    sub = session.declare_subscriber(keys.predictions_all, on_prediction)
    # The daemon runs the default limits but for the frame rate (lifted): the frames of a --log
    # that it rejects after a tracker restart are said before they go out, as `laced replay
    # --publish` says them.
    sender = threading.Thread(target=publish, args=(log_, session, keys, speed), daemon=True,
                              kwargs={"on_frame": on_frame, "restart_after_s": Config().limits.restart_after_s})
    decoder = msgspec.json.Decoder(PredictionFrame)
    sender.start()
    last_update = 0.0
    idle_since = handled_at = None
    try:
        while True:
            try:
                t_recv, data = inbox.get(timeout=0.1)
            except queue.Empty:
                t_recv = None
            if t_recv is not None:
                idle_since = None
                msg = decoder.decode(data)
                with lock:
                    t_put, run = put_times.pop((msg.source, msg.stamp_s), (None, None))
                if t_put is not None:
                    state.latency_ms.append((t_recv - t_put) * 1e3)
                state.predictions += 1
                state.persons += len(msg.persons)
                if run is not None:
                    _score(msg, truth, number, state, run)
            elif not sender.is_alive():
                now = time.monotonic()
                idle_since = idle_since or now
                # Done once the daemon has handled every frame sent and nothing came for a moment
                # since. A second of quiet was taken for the end: a daemon behind on a loaded
                # machine then had its last predictions left unscored.
                if handled_at is None and now - idle_since > QUIET_S and _handled(session, keys) >= state.frames_sent:
                    handled_at = now
                if (handled_at is not None and now - max(handled_at, idle_since) > QUIET_S) or now - idle_since > DRAIN_S:
                    break
            now = time.monotonic()
            if on_update is not None and now - last_update > 0.25:
                on_update(state)
                last_update = now
    finally:
        sub.undeclare()
    return state


def _handled(session, keys: Keys) -> int:
    """Frames the daemon has taken off its inbox: accepted, dropped or rejected (its status is
    answered between frames, so the accepted ones' predictions are out); -1 without an answer."""
    try:
        st = wait_for_status(session, keys, 1.0)
    except LacedError:
        return -1
    frames_rejected = sum(n for reason, n in st.rejected.items() if not reason.startswith("person_"))
    return st.frames_accepted + st.frames_dropped + frames_rejected


def _score(msg: PredictionFrame, truth: TrackTruth, number: dict, state: DemoState, run: int) -> None:
    """ADE/FDE at the full horizon of each person's single ``output`` (as `laced replay` scores
    the recording; the best sample where a frame has none), where the log shows the person long
    enough. ``run``: the run of its source (`laced.mcaplog.source_runs`) of the frame it answers."""
    if not msg.persons:
        return
    who = np.array([number.get((msg.source, p.id, run), -1) for p in msg.persons])
    steps = len(msg.persons[0].trajectories[0].points)
    future, ok = truth.future(np.maximum(who, 0), np.full(len(who), msg.stamp_s), msg.dt_s, steps)
    ok &= who >= 0
    for i in np.flatnonzero(ok):
        p = msg.persons[i]
        path = np.asarray(p.output if p.output is not None else p.trajectories[p.best].points)
        err = np.linalg.norm(path - future[i], axis=1)
        state.ade.append(float(err.mean()))
        state.fde.append(float(err[-1]))
