"""Daemon figures for tools/bench.py: `laced serve` in its own process, driven over Zenoh on
loopback by this one (see bench.py for the targets)."""

from __future__ import annotations

import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import msgspec
import numpy as np
import psutil

from laced.demo import free_port, wait_for_status
from laced.keys import Keys
from laced.messages import PersonObservation, TrackFrame
from laced.transport import JSON, MSGPACK, client_settings, open_session

AREA = (-24.0, -1.0, -9.0, 14.0)  # inside the bundled map's middle area
PROBE_LOOPS = 300
WARMUP_S = 2.0  # of each load, not measured
# Shorter, the 200-person load measured no frame and stopped with a TypeError once its daemon had run.
MIN_SECONDS = WARMUP_S + 1.0


def cpu_probe_us() -> float:
    """Microseconds of a fixed pure-Python loop, run in this process before each frame is put
    (the second of two runs: the first refills the caches after the sleep). The development
    machine's virtual CPUs run it at two speeds, about 1.7x apart, switching over seconds to
    minutes; the daemon's latency follows the speed, so the figures carry it."""
    for _ in range(2):
        t = time.perf_counter()
        s = 0
        for i in range(PROBE_LOOPS):
            s += i * i
    return (time.perf_counter() - t) * 1e6


class Walkers:
    """``n`` persons walking at 1-1.5 m/s, turning back at the edges of AREA."""

    def __init__(self, n: int, seed: int = 0) -> None:
        rng = np.random.default_rng(seed)
        self.xy = np.column_stack([rng.uniform(AREA[0], AREA[1], n), rng.uniform(AREA[2], AREA[3], n)])
        heading = rng.uniform(0, 2 * np.pi, n)
        self.v = rng.uniform(1.0, 1.5, n)[:, None] * np.column_stack([np.cos(heading), np.sin(heading)])
        self.ids = [f"w{i}" for i in range(n)]

    def step(self, dt: float) -> np.ndarray:
        self.xy += self.v * dt
        for j, (lo, hi) in enumerate(((AREA[0], AREA[1]), (AREA[2], AREA[3]))):
            out = (self.xy[:, j] < lo) | (self.xy[:, j] > hi)
            self.v[out, j] *= -1
            self.xy[:, j] = np.clip(self.xy[:, j], lo, hi)
        return self.xy


def _run(
    session, keys: Keys, proc: psutil.Process, n_persons: int, rate_hz: float, seconds: float, warmup_s: float,
    msgpack: bool = False,
) -> dict:
    """Put ``n_persons`` walkers at ``rate_hz`` for ``seconds`` (JSON, or msgpack, which the
    daemon then answers in) and time each frame to its prediction, after ``warmup_s``."""
    walkers = Walkers(n_persons)
    codec = msgspec.msgpack if msgpack else msgspec.json
    encoding = MSGPACK if msgpack else JSON
    enc = codec.Encoder()
    sent: dict[float, float] = {}
    received: dict[float, float] = {}
    lock = threading.Lock()

    def on_prediction(sample) -> None:
        t = time.perf_counter()
        stamp = codec.decode(sample.payload.to_bytes())["stamp_s"]
        with lock:
            received[stamp] = t

    sub = session.declare_subscriber(keys.predictions("bench"), on_prediction)
    pub = session.declare_publisher(keys.tracks("bench"))
    while not pub.matching_status.matching:
        time.sleep(0.05)
    time.sleep(0.5)
    t0_data = time.time()
    n_frames = int(seconds * rate_hz)
    cpu0, wall0 = None, None
    probes = []
    start = time.perf_counter()
    for k in range(n_frames):
        due = start + k / rate_hz
        delay = due - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        if k / rate_hz >= warmup_s:
            if cpu0 is None:
                c = proc.cpu_times()
                cpu0, wall0 = c.user + c.system, time.perf_counter()
            probes.append(cpu_probe_us())
        xy = walkers.step(1.0 / rate_hz)
        stamp = round(t0_data + k / rate_hz, 3)
        frame = TrackFrame(stamp_s=stamp, persons=[PersonObservation(id=i, x_m=float(x), y_m=float(y)) for i, (x, y) in zip(walkers.ids, xy)])
        data = enc.encode(frame)
        t_put = time.perf_counter()
        pub.put(data, encoding=encoding)
        sent[stamp] = t_put
    time.sleep(1.0)
    c = proc.cpu_times()
    cpu_s, wall_s = c.user + c.system - cpu0, time.perf_counter() - 1.0 - wall0
    sub.undeclare()
    pub.undeclare()
    warm = sorted(sent)[int(warmup_s * rate_hz):]
    lat = np.array([(received[s] - sent[s]) * 1e3 for s in warm if s in received])
    return {
        "persons": n_persons,
        "encoding": encoding,
        "rate_hz": rate_hz,
        "seconds": seconds,
        "frames_sent": n_frames,
        "predictions_received": len(received),
        "latency_ms_p50": round(float(np.percentile(lat, 50)), 2) if len(lat) else None,
        "latency_ms_p99": round(float(np.percentile(lat, 99)), 2) if len(lat) else None,
        "latency_ms_max": round(float(lat.max()), 2) if len(lat) else None,
        "daemon_cpu_percent": round(100 * cpu_s / wall_s, 1),
        "daemon_rss_mb": round(proc.memory_info().rss / 2**20, 1),
        "frame_payload_bytes": len(data),
        "cpu_probe_us_p10_p50_p90": np.percentile(probes, [10, 50, 90]).round(1).tolist() if probes else None,
    }


def _load(n_persons: int, seconds: float, record: bool, msgpack: bool = False) -> dict:
    """One load against a fresh `laced serve` (its own port, state and recording folders), so
    that its counters and the daemon's own latency percentiles cover this load alone."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    keys = Keys()
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "laced", "serve", "--listen", endpoint, "--state-dir", str(Path(tmp) / "state"), "--learn"]
        if record:
            cmd += ["--record", str(Path(tmp) / "rec")]
        with open(Path(tmp) / "serve.log", "wb") as log:
            daemon = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
            session = open_session(client_settings(endpoint), retry_s=30.0, alive=lambda: daemon.poll() is None)
            try:
                wait_for_status(session, keys, 30.0, daemon)
                figures = _run(session, keys, psutil.Process(daemon.pid), n_persons, 10.0, seconds, WARMUP_S, msgpack)
                st = wait_for_status(session, keys, 5.0, daemon)
            finally:
                session.close()
                daemon.terminate()
                daemon.wait(10)
        rec_bytes = sum(p.stat().st_size for p in (Path(tmp) / "rec").glob("*.mcap"))
    figures.update(
        frames_dropped=st.frames_dropped,
        frames_rejected=sum(st.rejected.values()),
        # Each walker makes one dt = 1 s grid observation per second of data.
        observations_made=int(n_persons * seconds),
        observations_learned=st.observations_learned,
        observations_pooled=st.observations_pooled,
        refinement_batches=st.refinement_batches,
        map_version=st.map_version,
        map_clusters=st.map_clusters,
        recorder_dropped=st.recorder_dropped,
        daemon_latency_ms_p50=st.latency.p50_ms,
        daemon_latency_ms_p99=st.latency.p99_ms,
        recorded_mb=round(rec_bytes / 2**20, 1),
    )
    return figures


def daemon_figures(seconds: float = 60.0, record: bool = True) -> dict:
    return {
        "setup": "laced serve subprocess on 127.0.0.1 (default map, learning + recording on, 5 samples, 20 s horizon), "
                 "one publisher/subscriber session in the bench process; synthetic walkers in the map area; "
                 "a fresh daemon for each load",
        "latency_50_persons": _load(50, 20.0, record),
        # For clients that use msgpack (the daemon answers in it); the targets are read on JSON.
        "latency_50_persons_msgpack": _load(50, 20.0, record, msgpack=True),
        "sustained_200_persons": _load(200, seconds, record),
    }


if __name__ == "__main__":
    import argparse
    import json

    parser = argparse.ArgumentParser(description="Daemon figures of tools/bench.py, printed as JSON (latencies in ms).")
    parser.add_argument("seconds", nargs="?", type=float, default=60.0,
                        help="length of the 200-person load (s; the 50-person loads take 20 s each); default 60")
    parser.add_argument("--no-record", dest="record", action="store_false", help="run the daemon without recording")
    args = parser.parse_args()
    if not MIN_SECONDS <= args.seconds < float("inf"):
        parser.error(f"seconds must be at least {MIN_SECONDS:g} (the first {WARMUP_S:g} s are not measured), got {args.seconds:g}")
    print(json.dumps(daemon_figures(args.seconds, args.record), indent=1))
