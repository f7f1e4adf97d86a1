"""tools/examples against a real daemon subprocess on loopback: the tracker bridge publishing a
CSV and an MCAP log, the proximity consumer reporting a walker heading at the robot."""

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from laced.client import Client
from laced.mcaplog import read_track_frames
from laced.resources import sample_log
from tests.daemon_proc import Daemon
from tests.netutil import free_port

EXAMPLES = Path(__file__).resolve().parents[1] / "tools" / "examples"
ROBOT, RADIUS, SPEED_M_S, X0, T0 = (-12.5, 2.5), 1.5, 1.2, -28.0, 1.36e9


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    d = Daemon(tmp_path_factory.mktemp("examples"), "--no-learn", "--set", "predict.samples=5")
    yield d
    d.close()


def example(name: str, *args: str, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, str(EXAMPLES / name), *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kw)


def walkers_csv(path: Path) -> Path:
    """Person 1 walks east at 1.2 m/s straight at the robot; person 2 walks north, away from it."""
    k = np.arange(26)
    rows = [(T0 + k, 1, X0 + SPEED_M_S * k, np.full(26, ROBOT[1])), (T0 + k, 2, np.full(26, -10.0), 5.0 + 1.1 * k)]
    lines = [f"{t:.3f},{p},{x:.3f},{y:.3f}\n" for ts, p, xs, ys in rows for t, x, y in zip(ts, xs, ys)]
    path.write_text("".join(sorted(lines)))
    return path


def test_a_walker_heading_at_the_robot_is_reported_with_a_plausible_time(daemon, tmp_path):
    csv = walkers_csv(tmp_path / "walkers.csv")
    robot = f"--robot={ROBOT[0]},{ROBOT[1]}"
    common = (robot, "--radius", str(RADIUS), "--connect", daemon.endpoint, "--duration", "6")
    alerts = [example("proximity_alert.py", *common, "--json", "--any"), example("proximity_alert.py", *common)]
    for a in alerts:
        assert a.stderr.readline() == "listening on laced/default/predictions/**\n"
    time.sleep(0.3)  # the subscriptions reach the daemon
    before = daemon.status().frames_in
    bridge = subprocess.run([sys.executable, str(EXAMPLES / "tracker_bridge.py"), str(csv), "--connect", daemon.endpoint,
                             "--speed", "10", "--keep-stamps", "--source", "cam"], capture_output=True, text=True, timeout=60)
    assert bridge.returncode == 0, bridge.stderr
    assert bridge.stdout.startswith(f"published 251 frames (502 person observations) from {csv} to laced/default/tracks/cam in ")
    assert daemon.status().frames_in - before == 251
    (json_out, json_err), (text_out, text_err) = (a.communicate(timeout=30) for a in alerts)
    assert [a.returncode for a in alerts] == [0, 0], json_err + text_err

    rows = [json.loads(line) for line in json_out.splitlines()]
    assert rows and {r["id"] for r in rows} == {"1"} and {r["source"] for r in rows} == {"cam"}
    t = np.array([r["stamp_s"] - T0 for r in rows])
    truth = np.maximum((ROBOT[0] - RADIUS - (X0 + SPEED_M_S * t)) / SPEED_M_S, 0.0)
    ahead = (truth >= 1.0) & (truth <= 18.0)
    assert ahead.sum() > 80  # 10 frames/s for the ~11 s the walker is 1-18 s away
    best = np.array([np.nan if r["in_s"] is None else r["in_s"] for r in rows])
    hit = ahead & np.isfinite(best)
    assert hit.sum() > 0.6 * ahead.sum()  # the predicted path comes that close in most frames
    err = np.abs(best[hit] - truth[hit])
    print(f"\nwalker at the robot: {hit.sum()} of {ahead.sum()} frames 1-18 s away reported, |error| median "
          f"{np.median(err):.2f} s, 90th percentile {np.percentile(err, 90):.2f} s")
    assert np.median(err) < 0.5 and np.mean(err < 1.5) > 0.8, (np.median(err), np.mean(err < 1.5))
    near_now = truth == 0.0  # already within the radius: reported at once
    assert near_now.any() and np.all(best[near_now] == 0.0)
    for r in rows:
        assert 0.0 <= r["any_probability"] <= 1.0 + 1e-6
        assert r["any_in_s"] is not None or r["any_probability"] == 0
        assert r["in_s"] is None or r["at_s"] == pytest.approx(r["stamp_s"] + r["in_s"], abs=0.02)
    # the sampled trajectories mostly agree: where the path comes near, most of the probability does
    assert np.median([r["any_probability"] for r in rows if r["in_s"] is not None]) > 0.5

    lines = text_out.splitlines()
    assert lines and all(" cam/1: " in line for line in lines)
    assert "cam/1: predicted within 1.5 m of the robot in " in lines[0]
    assert "cam/1: no longer predicted within 1.5 m" in lines[-1]  # once the walker has passed


def test_the_bridge_publishes_an_mcap_log_in_real_time_restamped(daemon):
    logged = [f.frame.stamp_s for f in read_track_frames(sample_log())]
    window = [t for t in logged if t <= logged[0] + 30]
    span = window[-1] - window[0]
    with Client(daemon.endpoint) as c:
        before = c.status().frames_in
        with c.predictions(source="tracker", queue_size=10_000) as stream:
            t_start = time.time()
            bridge = subprocess.run([sys.executable, str(EXAMPLES / "tracker_bridge.py"), str(sample_log()), "--connect",
                                     daemon.endpoint, "--duration", "30", "--speed", "10"], capture_output=True, text=True, timeout=60)
            t_end = time.time()
            assert bridge.returncode == 0, bridge.stderr
            head, took = bridge.stdout.rsplit(" in ", 1)
            sent = int(head.split()[1])
            assert head.startswith(f"published {len(window)} frames") and head.endswith("to laced/default/tracks/tracker")
            assert float(took.split()[0]) == pytest.approx(span / 10, abs=0.3)  # 30 s of data at 10 times the pace
            deadline = time.monotonic() + 10
            while c.status().frames_in - before < sent and time.monotonic() < deadline:
                time.sleep(0.1)
            assert c.status().frames_in - before == sent
            got = []
            while True:
                try:
                    got.append(stream.get(1.0))
                except Exception:
                    break
    assert len(got) > 0.5 * sent
    stamps = np.array([f.stamp_s for f in got])
    # stamped from the moment the bridge started sending, spaced in data time (10 x wall time)
    assert stamps.min() >= t_start - 1 and stamps.min() <= t_end
    assert stamps.max() - stamps.min() > 0.5 * span and stamps.max() > t_end + 0.4 * span


def test_the_bridge_reports_a_bad_log_in_one_line(tmp_path):
    bad = tmp_path / "tracks.csv"
    bad.write_text("1.0,1,2.0\n")
    r = subprocess.run([sys.executable, str(EXAMPLES / "tracker_bridge.py"), str(bad)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.startswith(f"tracker_bridge: error: {bad}") and "Traceback" not in r.stderr


def test_the_bridge_waits_for_a_daemon_not_for_any_subscriber(tmp_path):
    # `laced watch` (or any consumer of the tracks) was up but no daemon: the bridge took the
    # watcher's subscriber for the daemon's and published every frame into the void.
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with Client(listen=endpoint) as watcher:
        watcher.on_tracks(lambda source, frame: None)
        r = subprocess.run([sys.executable, str(EXAMPLES / "tracker_bridge.py"), str(sample_log()), "--connect", endpoint,
                            "--duration", "1", "--wait", "1"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr == "tracker_bridge: error: no laced daemon appeared on laced/default/alive/* within 1 s\n"


def test_the_bridge_paces_an_mcap_log_by_its_log_times_across_a_tracker_restart(daemon, tmp_path):
    # The tracker restarted with its clock 100 s behind: by stamps, the bridge dropped every frame
    # after the restart (stamped before the log's first frame) and would have sent any others at once.
    import msgspec

    from laced.keys import Keys
    from laced.mcaplog import TRACK_SCHEMA, LogWriter
    from laced.messages import PersonObservation, TrackFrame

    keys, enc, t0, path = Keys(), msgspec.json.Encoder(), 1.36e9, tmp_path / "restart.mcap"
    with open(path, "wb") as fh:
        w = LogWriter(fh, 4096)
        for i in range(40):
            frame = TrackFrame(stamp_s=t0 + 0.1 * i - 100.0 * (i >= 20), persons=[PersonObservation(id="p", x_m=0.1 * i, y_m=0.0)])
            w.write(keys.tracks("cam"), TRACK_SCHEMA, enc.encode(frame), int((t0 + 0.1 * i) * 1e9), i, metadata={"source": "cam"})
        w.finish()
    before = daemon.status().frames_in
    bridge = subprocess.run([sys.executable, str(EXAMPLES / "tracker_bridge.py"), str(path), "--connect", daemon.endpoint,
                             "--speed", "4"], capture_output=True, text=True, timeout=60)
    assert bridge.returncode == 0, bridge.stderr
    head, took = bridge.stdout.rsplit(" in ", 1)
    assert head == f"published 40 frames (40 person observations) from {path} to laced/default/tracks/cam"
    assert float(took.split()[0]) == pytest.approx(3.9 / 4, abs=0.3)
    deadline = time.monotonic() + 10
    while daemon.status().frames_in - before < 40 and time.monotonic() < deadline:
        time.sleep(0.1)
    assert daemon.status().frames_in - before == 40


def test_the_bridge_warns_when_its_stamps_run_past_what_the_daemon_takes(daemon, tmp_path):
    # Restamped from the first frame's send time, the stamps keep the log's spacing: sent faster,
    # they run ahead of the clock, and beyond limits.max_stamp_ahead_s (300 s) the daemon rejects
    # every frame (stamp_in_future). The bridge said only "published 40 frames" (an hour's log at
    # --speed 2 lost everything after its first ten minutes).
    import msgspec

    from laced.keys import Keys
    from laced.mcaplog import TRACK_SCHEMA, LogWriter
    from laced.messages import PersonObservation, TrackFrame

    keys, enc, t0, path = Keys(), msgspec.json.Encoder(), 1.36e9, tmp_path / "slow.mcap"
    with open(path, "wb") as fh:
        w = LogWriter(fh, 4096)
        for i in range(40):  # a frame every 10 s: 390 s of data, sent in 3.9 s
            frame = TrackFrame(stamp_s=t0 + 10.0 * i, persons=[PersonObservation(id="p", x_m=0.1 * i, y_m=0.0)])
            w.write(keys.tracks("slow"), TRACK_SCHEMA, enc.encode(frame), int((t0 + 10.0 * i) * 1e9), i, metadata={"source": "slow"})
        w.finish()
    before = daemon.status().rejected.get("stamp_in_future", 0)
    bridge = subprocess.run([sys.executable, str(EXAMPLES / "tracker_bridge.py"), str(path), "--connect", daemon.endpoint,
                             "--speed", "100"], capture_output=True, text=True, timeout=60)
    assert bridge.returncode == 0, bridge.stderr
    # frame i is 9.9 i s ahead of the clock as it goes out: 31..39 beyond 300 s
    assert bridge.stderr.startswith("tracker_bridge: warning: at --speed 100 the stamps run ahead of the clock: 9 of "
                                    "the 40 frames go out more than limits.max_stamp_ahead_s = 300 s ahead")
    deadline = time.monotonic() + 10
    while daemon.status().rejected.get("stamp_in_future", 0) - before < 9 and time.monotonic() < deadline:
        time.sleep(0.1)
    assert daemon.status().rejected.get("stamp_in_future", 0) - before == 9


def test_the_proximity_consumer_lets_go_of_trackers_gone_for_good():
    # Running for months while trackers come and go, it kept the last 64 frames of every source
    # it had ever heard of.
    from laced.messages import PersonObservation, TrackFrame
    from tools.examples.proximity_alert import TrackPositions

    now = [0.0]
    positions = TrackPositions(clock=lambda: now[0])
    for k in range(500):
        now[0] = float(k)
        for j in range(3):
            positions.add(f"cam{k}", TrackFrame(stamp_s=T0 + k + 0.1 * j, persons=[PersonObservation(id="1", x_m=1.0, y_m=2.0)]))
        assert positions.at(f"cam{k}", T0 + k + 0.1, wait_s=0.0) == {"1": (1.0, 2.0)}
    assert len(positions._frames) <= 62 and len(positions._heard) <= 62


def test_the_proximity_window_is_within_s_whatever_the_time_step():
    # At dt 0.4 s (a 2.5 Hz site) --within 5 looked round(12.5) = 12 steps, 4.8 s, ahead: a walker
    # entering the radius at 4.9 s was not reported; --within 3 looked 3.2 s ahead and reported
    # one entering at 3.1 s.
    from laced.messages import PersonPrediction, PredictionFrame, Trajectory
    from tools.examples.proximity_alert import near

    dt = 0.4
    points = [(10.0 - 1.0 * dt * k, 0.0) for k in range(1, 51)]  # 1 m/s towards the robot at 0, 0
    person = PersonPrediction(id="1", on_map=True, laminar_dominance=0.5, best=0,
                              trajectories=[Trajectory(points=points, log_prob=0.0, probability=1.0)])
    frame = PredictionFrame(stamp_s=1.7e9, frame_id="map", map_version=1, dt_s=dt, horizon_s=20.0,
                            persons=[person], source="cam")
    robot = np.zeros(2)
    (row,) = near(frame, robot, 5.1, 5.0)  # enters at 4.9 s
    assert row["in_s"] == pytest.approx(4.9, abs=1e-6)
    assert near(frame, robot, 6.9, 3.0) == []  # enters at 3.1 s, after the 3 s asked for
    (row,) = near(frame, robot, 7.1, 3.0)
    assert row["in_s"] == pytest.approx(2.9, abs=1e-6)
