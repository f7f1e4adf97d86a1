"""Soak test of `laced serve` (not in CI): many persons at a steady rate for a long time.

    python tools/soak.py                       # 500 persons at 10 Hz for 10 minutes
    python tools/soak.py --minutes 1 --json soak.json

Three processes on loopback: the daemon (`laced serve`, default map, learning and recording on),
a publisher standing in for the tracker (this file with --publisher: walkers in the bundled map's
area, stamped with this host's clock, each leaving after 10-40 s for a new person with a new id)
and this one, which subscribes to the predictions and queries the daemon's status. Every report
interval it prints frames in and out, drops and rejections, latency percentiles (end to end: the
tracker's stamp to the prediction's arrival here; and the daemon's own, arrival to published),
the daemon's RSS and CPU. At the end it checks the targets: no frame dropped or rejected, every
frame predicted, p99 end-to-end latency <= 50 ms in every interval after the first minute, RSS
after the first minute within 16 MB of its value at one minute. Exit code 0 if met, 1 if not.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import msgspec
import numpy as np
import psutil

from daemon_bench import AREA, Walkers
from laced.demo import free_port, wait_for_status
from laced.keys import Keys
from laced.transport import client_settings, open_session
from toolargs import json_output

SOURCE = "soak"
P99_TARGET_MS = 50.0
RSS_FLAT_MB = 16.0
WARMUP_S = 60.0


class _Stamp(msgspec.Struct):
    stamp_s: float


# ---------------------------------------------------------------------------- publisher process
def publish(endpoint: str, persons: int, rate_hz: float, seconds: float, seed: int, msgpack: bool = False) -> None:
    """The tracker: frames at rate_hz until ``seconds`` pass; prints what it sent as JSON."""
    rng = np.random.default_rng(seed)
    walkers = Walkers(persons, seed)
    leave_at = rng.uniform(10, 40, persons)
    next_id = persons
    session = open_session(client_settings(endpoint), retry_s=30.0)
    pub = session.declare_publisher(Keys().tracks(SOURCE))
    while not pub.matching_status.matching:
        time.sleep(0.05)
    time.sleep(0.5)
    enc = msgspec.msgpack.Encoder() if msgpack else msgspec.json.Encoder()
    encoding = "application/msgpack" if msgpack else "application/json"
    dt = 1.0 / rate_hz
    start = time.monotonic()
    n, late = 0, []
    while (k_t := n * dt) < seconds:
        delay = start + k_t - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        else:
            late.append(-delay)
        xy = walkers.step(dt)
        gone = np.flatnonzero(k_t >= leave_at)
        for i in gone.tolist():  # someone leaves; a new person enters somewhere else
            walkers.ids[i] = f"w{next_id}"
            next_id += 1
            xy[i] = rng.uniform(AREA[0], AREA[1]), rng.uniform(AREA[2], AREA[3])
            leave_at[i] = k_t + rng.uniform(10, 40)
        persons_ = [{"id": pid, "x_m": round(float(x), 3), "y_m": round(float(y), 3)} for pid, (x, y) in zip(walkers.ids, xy)]
        pub.put(enc.encode({"stamp_s": time.time(), "persons": persons_}), encoding=encoding)
        n += 1
    session.close()
    print(json.dumps({"frames_sent": n, "distinct_ids": next_id, "late_frames": len(late),
                      "max_late_ms": round(max(late, default=0.0) * 1e3, 1)}))


# ---------------------------------------------------------------------------- soak driver
def _pct(values, q) -> float | None:
    return round(float(np.percentile(values, q)), 1) if len(values) else None


def soak(persons: int, rate_hz: float, minutes: float, interval_s: float, keep: Path | None, seed: int,
         settings: list[str] = (), msgpack: bool = False) -> dict:
    seconds = minutes * 60.0
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    keys = Keys()
    tmp_ctx = tempfile.TemporaryDirectory(prefix="laced-soak-")
    tmp = keep or Path(tmp_ctx.name)
    tmp.mkdir(parents=True, exist_ok=True)
    log = open(tmp / "serve.log", "wb")
    daemon = subprocess.Popen(
        [sys.executable, "-m", "laced", "serve", "--listen", endpoint, "--learn", "--state-dir", str(tmp / "state"),
         "--record", str(tmp / "rec"), *(a for kv in settings for a in ("--set", kv))], stdout=log, stderr=subprocess.STDOUT)
    session = open_session(client_settings(endpoint), retry_s=30.0, alive=lambda: daemon.poll() is None)
    rows, e2e, lock = [], [], threading.Lock()
    # The daemon answers in the encoding of the tracks (predict.encoding = auto).
    decode = (msgspec.msgpack.Decoder if msgpack else msgspec.json.Decoder)(_Stamp).decode
    received = [0]

    def on_prediction(sample) -> None:
        now = time.time()
        stamp = decode(sample.payload.to_bytes()).stamp_s
        with lock:
            e2e.append((now - stamp) * 1e3)
            received[0] += 1

    publisher = None
    try:
        wait_for_status(session, keys, 60.0, daemon)
        proc = psutil.Process(daemon.pid)
        sub = session.declare_subscriber(keys.predictions(SOURCE), on_prediction)
        publisher = subprocess.Popen([sys.executable, __file__, "--publisher", endpoint, "--persons", str(persons),
                                      "--rate", str(rate_hz), "--seconds", str(seconds), "--seed", str(seed),
                                      *(["--msgpack"] if msgpack else [])],
                                     stdout=subprocess.PIPE, text=True)
        print(f"soak: {persons} persons at {rate_hz:g} Hz for {minutes:g} min; daemon log {tmp / 'serve.log'}", flush=True)
        print(f"{'t_s':>6} {'in':>7} {'out':>7} {'drop':>5} {'rej':>5} {'e2e p50':>8} {'p90':>6} {'p99':>6} {'max':>6}"
              f" {'daemon p99':>10} {'rss_mb':>7} {'cpu_%':>6} {'persons':>7} {'map_v':>6}", flush=True)
        t0 = time.monotonic()
        cpu_prev, t_prev = sum(proc.cpu_times()[:2]), t0
        for i in range(1, int(np.ceil(seconds / interval_s)) + 1):
            time.sleep(max(0.0, t0 + i * interval_s - time.monotonic()))
            now = time.monotonic()
            with lock:
                lat, e2e[:] = np.array(e2e), []
                out = received[0]
            s = wait_for_status(session, keys, 10.0, daemon)
            cpu = sum(proc.cpu_times()[:2])
            row = {
                "t_s": round(now - t0, 1), "frames_in": s.frames_in, "frames_out": out, "dropped": s.frames_dropped,
                "rejected": sum(s.rejected.values()), "e2e_p50_ms": _pct(lat, 50), "e2e_p90_ms": _pct(lat, 90),
                "e2e_p99_ms": _pct(lat, 99), "e2e_max_ms": _pct(lat, 100), "daemon_p99_ms": s.latency.p99_ms,
                "rss_mb": round(proc.memory_info().rss / 2**20, 1), "cpu_percent": round(100 * (cpu - cpu_prev) / (now - t_prev), 1),
                "persons_tracked": s.persons_tracked, "map_version": s.map_version, "recorder_dropped": s.recorder_dropped,
            }
            cpu_prev, t_prev = cpu, now
            rows.append(row)
            print(f"{row['t_s']:>6} {row['frames_in']:>7} {row['frames_out']:>7} {row['dropped']:>5} {row['rejected']:>5}"
                  f" {row['e2e_p50_ms']!s:>8} {row['e2e_p90_ms']!s:>6} {row['e2e_p99_ms']!s:>6} {row['e2e_max_ms']!s:>6}"
                  f" {row['daemon_p99_ms']!s:>10} {row['rss_mb']:>7} {row['cpu_percent']:>6} {row['persons_tracked']:>7}"
                  f" {row['map_version']:>6}", flush=True)
        sent = json.loads(publisher.communicate(timeout=60)[0] or "{}")
        time.sleep(1.0)
        final = wait_for_status(session, keys, 10.0, daemon)
        sub.undeclare()
    finally:
        if publisher is not None and publisher.poll() is None:
            publisher.kill()
        session.close()
        daemon.terminate()
        daemon.wait(20)
        log.close()
    rec_mb = sum(p.stat().st_size for p in (tmp / "rec").glob("*.mcap")) / 2**20
    if keep is None:
        tmp_ctx.cleanup()
    steady = [r for r in rows if r["t_s"] > WARMUP_S]
    base = next((r["rss_mb"] for r in rows if r["t_s"] >= WARMUP_S), rows[-1]["rss_mb"])
    result = {
        "setup": f"{persons} persons at {rate_hz:g} Hz for {minutes:g} min, laced serve (default map and method, learning "
                 f"and recording on), publisher and subscriber in separate processes, loopback, "
                 f"{'msgpack' if msgpack else 'JSON'} on the wire",
        "settings": list(settings),
        "publisher": sent,
        "frames_in": final.frames_in, "frames_accepted": final.frames_accepted, "predictions_out": final.predictions_out,
        "predictions_received": received[0], "frames_dropped": final.frames_dropped, "rejected": final.rejected,
        "recorder_dropped": final.recorder_dropped, "recorder_errors": final.recorder_errors,
        "recorded_mb": round(rec_mb, 1), "map_version": final.map_version, "map_clusters": final.map_clusters,
        "observations_learned": final.observations_learned, "clusters_added": final.clusters_added,
        "worst_e2e_p99_ms_after_warmup": max((r["e2e_p99_ms"] or 0 for r in steady), default=None),
        "rss_mb_at_warmup": base, "rss_mb_max_after_warmup": max((r["rss_mb"] for r in steady), default=None),
        "cpu_percent_mean": round(float(np.mean([r["cpu_percent"] for r in rows])), 1),
        "rows": rows,
    }
    targets = {
        "no_drops": final.frames_dropped == 0 and not final.rejected and final.recorder_dropped == 0
                    and final.frames_accepted == sent.get("frames_sent") and received[0] == final.predictions_out,
        "p99_le_50ms": bool(steady) and all((r["e2e_p99_ms"] or 0) <= P99_TARGET_MS for r in steady),
        "rss_flat": bool(steady) and result["rss_mb_max_after_warmup"] - base <= RSS_FLAT_MB,
    }
    result["targets"] = targets
    return result


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--persons", type=int, default=500, help="persons in every frame (default: %(default)s)")
    ap.add_argument("--rate", type=float, default=10.0, help="frames per second (Hz; default: %(default)s)")
    ap.add_argument("--minutes", type=float, default=10.0, help="length of the run (min; default: %(default)s)")
    ap.add_argument("--interval", type=float, default=30.0, help="seconds between report rows (s; default: %(default)s)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the walkers (default: %(default)s)")
    ap.add_argument("--keep", type=Path, help="keep the daemon's log, snapshots and recordings here")
    ap.add_argument("--set", dest="settings", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="a setting of laced serve (repeatable), e.g. record.scene=false")
    ap.add_argument("--msgpack", action="store_true", help="tracks and predictions in msgpack instead of JSON")
    ap.add_argument("--json", type=json_output, help="write the figures here")
    ap.add_argument("--publisher", metavar="ENDPOINT", help=argparse.SUPPRESS)
    ap.add_argument("--seconds", type=float, help=argparse.SUPPRESS)
    args = ap.parse_args()
    # Checked before the daemon starts: --rate 0 stopped the publisher with a ZeroDivisionError
    # (the soak then ran its minutes without a frame), --minutes 0 ended in an IndexError
    # (--json's folder is checked as it is read).
    for name, value in (("--persons", args.persons), ("--rate", args.rate), ("--minutes", args.minutes),
                        ("--interval", args.interval)):
        if not 0 < value < float("inf"):
            ap.error(f"{name} must be positive and finite, got {value:g}")
    if args.publisher:
        publish(args.publisher, args.persons, args.rate, args.seconds, args.seed, args.msgpack)
        return 0
    result = soak(args.persons, args.rate, args.minutes, args.interval, args.keep, args.seed, args.settings, args.msgpack)
    summary = {k: v for k, v in result.items() if k != "rows"}
    print(json.dumps(summary, indent=1))
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))
    return 0 if all(result["targets"].values()) else 1


if __name__ == "__main__":
    sys.exit(main())
