"""Limits of the real daemon: 100k distinct persons streamed through it keep the tracked persons
at limits.max_persons and its memory flat; it listens on loopback only."""

import ipaddress
import signal
import time

import msgspec
import numpy as np
import psutil
import zenoh

from tests.daemon_proc import Daemon, wait_until

MAX_PERSONS = 900
COHORT = 250  # new persons per frame; each is seen in 3 frames, 1 s apart (4 cohorts tracked > MAX_PERSONS)


def crowd_frame(k: int, t0: float, rng) -> bytes:
    """Frame k: cohorts k-2..k, person c*COHORT+i walking 1.2 m/s in its own direction."""
    persons = []
    for c in range(max(0, k - 2), k + 1):
        ids = c * COHORT + np.arange(COHORT)
        heading = (ids * 2.399) % (2 * np.pi)
        start = np.column_stack([-12.5 + 8 * np.cos(ids * 0.7), 2.5 + 8 * np.sin(ids * 1.3)])
        xy = start + 1.2 * (k - c) * np.column_stack([np.cos(heading), np.sin(heading)]) + rng.normal(0, 0.02, (COHORT, 2))
        persons += [{"id": int(i), "x_m": float(x), "y_m": float(y)} for i, (x, y) in zip(ids, xy)]
    return msgspec.json.encode({"stamp_s": t0 + k, "persons": persons})


def test_100k_distinct_persons_keep_tracking_and_memory_bounded(tmp_path):
    d = Daemon(tmp_path, "--learn", "--max-persons", str(MAX_PERSONS), "--track-timeout", "1.5", "--method", "cvm",
               "--set", "predict.horizon_s=5", "--set", "record.scene=false")
    try:
        proc = psutil.Process(d.proc.pid)
        # listening: the one loopback endpoint it was given, nothing on any other address
        bound = [c.laddr for c in proc.net_connections(kind="inet") if c.status in (psutil.CONN_LISTEN, psutil.CONN_NONE)]
        assert bound and all(ipaddress.ip_address(a.ip).is_loopback for a in bound), bound
        assert {a.port for a in bound if a.port} == {d.port}

        # a tracker that never loses a frame (Zenoh's default drops under congestion)
        pub = d.session.declare_publisher(d.keys.tracks("crowd"), congestion_control=zenoh.CongestionControl.BLOCK)
        assert wait_until(lambda: pub.matching_status.matching)
        time.sleep(0.5)
        rng = np.random.default_rng(0)
        n_frames = 100_000 // COHORT
        rss, tracked = {}, []
        for k in range(n_frames):
            pub.put(crowd_frame(k, 1.351e9, rng), encoding="application/json")
            # stay within the daemon's pace (its inbox would drop frames otherwise, and count them)
            if k % 10 == 9:
                assert wait_until(lambda: d.status().frames_accepted >= k - 10, 10)
            if k % 50 == 49:
                s = d.status()
                tracked.append(s.persons_tracked)
                rss[k] = proc.memory_info().rss
        assert wait_until(lambda: d.status().frames_accepted == n_frames, 10)
        s = d.status()
        assert s.frames_dropped == 0 and set(s.rejected) == {"person_persons_limit"}
        assert max(tracked) <= MAX_PERSONS and s.persons_tracked <= MAX_PERSONS
        assert s.persons_predicted > 100_000 and s.refinement_batches > 0
        # 100k ids over the run: memory after the first quarter stays within a few MB
        growth_mb = (max(v for k, v in rss.items() if k >= 100) - rss[99]) / 2**20
        assert growth_mb < 25, {k: round(v / 2**20, 1) for k, v in rss.items()}
        assert d.terminate(signal.SIGTERM)[0] == 0
    finally:
        d.close()


def test_a_flood_beyond_the_inbox_is_dropped_and_counted(tmp_path):
    # A tracker far faster than the worker: the inbox (3 frames here) drops the excess, every
    # frame is processed, counted as dropped or rejected as a frame (here by the rate limit),
    # and the daemon keeps answering.
    d = Daemon(tmp_path, "--no-learn", "--method", "cvm", "--set", "limits.queue_frames=3", "--set", "record.scene=false")
    try:
        pub = d.session.declare_publisher(d.keys.tracks("flood"), congestion_control=zenoh.CongestionControl.BLOCK)
        assert wait_until(lambda: pub.matching_status.matching)
        time.sleep(0.5)
        rng = np.random.default_rng(1)
        frames = [crowd_frame(k, 1.351e9, rng) for k in range(400)]  # stamps 1 s apart: none out of order
        for f in frames:
            pub.put(f, encoding="application/json")
        n = len(frames)
        assert wait_until(lambda: d.status().frames_in == n, 20)

        def accounted(s) -> int:
            frame_rejected = sum(v for reason, v in s.rejected.items() if not reason.startswith("person_"))
            return s.frames_accepted + s.frames_dropped + frame_rejected

        assert wait_until(lambda: accounted(d.status()) == n, 20), d.status()
        s = d.status()
        assert s.frames_dropped > 0 and s.frames_accepted > 0, s
        assert d.terminate(signal.SIGTERM)[0] == 0
    finally:
        d.close()
