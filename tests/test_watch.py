"""`laced watch` against a real daemon subprocess: --json lines for real, the live view rendered."""

import io
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import jsonschema
import msgspec
import pytest
from rich.console import Console

from laced.client import Client, predicted_path
from laced.messages import PredictionFrame
from laced import watch as watch_module
from laced.watch import WatchState, render
from tests.daemon_proc import Daemon
from tests.netutil import free_port, laced_command
from tests.walkers import feed, walker_frames

SCHEMA = json.loads((Path(__file__).resolve().parents[1] / "schemas" / "laced.PredictionFrame.schema.json").read_text())


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    d = Daemon(tmp_path_factory.mktemp("watch"), "--no-learn", "--set", "predict.samples=3")
    yield d
    d.close()


def watch(daemon, *args, env=None):
    return subprocess.Popen(laced_command("watch", "--connect", daemon.endpoint, *args), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env={**os.environ, **(env or {})})


@pytest.mark.parametrize("encoding", ["json", "msgpack"])
def test_json_prints_one_decoded_message_per_line(daemon, encoding):
    proc = watch(daemon, "--json", "--count", "5", "--timeout", "30")
    with Client(daemon.endpoint, source=f"w-{encoding}", encoding=encoding) as c:
        c.wait_for_subscriber(10)
        feed(c, walker_frames(seed=6, duration_s=60), until=lambda: proc.poll() is not None)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    lines = out.splitlines()
    assert len(lines) == 5
    for line in lines:
        jsonschema.validate(json.loads(line), SCHEMA)
        frame = msgspec.json.decode(line, type=PredictionFrame)
        assert frame.source == f"w-{encoding}" and frame.persons and frame.horizon_s == 20.0


def test_json_gives_up_after_the_timeout_with_one_line(daemon):
    r = subprocess.run(laced_command("watch", "--connect", daemon.endpoint, "--site", "nobody", "--json", "--timeout", "0.5"),
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.strip() == "laced: error: no prediction on laced/nobody/predictions/** within 0.5 s"


def test_timeout_without_json_is_refused():
    # The live view ignored it and ran on, for a user who asked it to give up.
    r = subprocess.run(laced_command("watch", "--connect", f"tcp/127.0.0.1:{free_port()}", "--timeout", "0.5"),
                       capture_output=True, text=True, timeout=20)
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.strip() == "laced: error: --timeout: only with --json (the live view runs until Ctrl-C or --count)"


def test_the_live_view_shows_persons_positions_speeds_and_ends(daemon):
    proc = watch(daemon, "--count", "20", env={"COLUMNS": "160"})
    with Client(daemon.endpoint, source="live") as c:
        c.wait_for_subscriber(10)
        feed(c, walker_frames(seed=7, n_persons=4, duration_s=60), until=lambda: proc.poll() is not None, pause_s=0.02)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert "laced watch · laced/default via" in out and "prediction frames" in out
    assert "@5 s" in out and "@20 s" in out and "live" in out
    assert f"daemon {daemon.first_status.instance}: map v1, 500 clusters, learning off" in out


def test_render_joins_tracks_and_predictions(daemon):
    state = WatchState()
    frames = walker_frames(seed=8, n_persons=5, duration_s=12)
    with Client(daemon.endpoint, source="render") as c:
        c.on_tracks(lambda source, frame: state.add_tracks(source, frame, time.monotonic()))
        c.on_predictions(lambda frame: state.add_prediction(frame, time.monotonic()), source="render")
        state.status = c.status()
        c.wait_for_subscriber(10)
        time.sleep(0.3)
        feed(c, frames, until=lambda: False, pause_s=0.02)
        deadline = time.monotonic() + 10
        while state.frames < 1 or state._latest["render"][1].stamp_s != frames[-1].stamp_s:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        latest = state._latest["render"][1]
    now = time.monotonic()
    rows = state.rows(now)
    assert [r.id for r in rows] == sorted((p.id for p in latest.persons), key=lambda i: (len(i), i))
    last = {p.id: p for p in frames[-1].persons}
    for r, p in zip(rows, sorted(latest.persons, key=lambda p: (len(p.id), p.id))):
        assert r.source == "render" and r.position == (last[r.id].x_m, last[r.id].y_m)
        assert 0.9 < r.speed_m_s < 1.6  # the walkers go at 1-1.5 m/s
        points = predicted_path(p)
        assert p.output is not None and r.ends == (tuple(points[4]), tuple(points[9]), tuple(points[19]))
    assert 1 < state.rate_hz(now) < 100 and state.latency_ms(now) is not None
    console = Console(file=io.StringIO(), width=160)
    console.print(render(state, now, "laced watch test"))
    text = console.file.getvalue()
    assert text.startswith("laced watch test") and f"{state.frames:,} prediction frames" in text
    assert f"daemon {state.status.instance}: map v1, 500 clusters, learning off" in text
    for r in rows:
        line = next(line for line in text.splitlines() if f" {r.id} " in line)
        assert f"{r.position[0]:.1f},{r.position[1]:.1f}" in line and f"{r.speed_m_s:.2f}" in line
        assert all(f"{e[0]:.1f},{e[1]:.1f}" in line for e in r.ends)


def test_json_into_a_reader_that_stops_early_ends_quietly(daemon):
    # `laced watch --json | head -n 1`: the reader goes away; watch used to print
    # 'laced: error: [Errno 32] Broken pipe' and exit 2.
    proc = watch(daemon, "--json", "--timeout", "30")
    with Client(daemon.endpoint, source="head") as c:
        c.wait_for_subscriber(10)
        tracker = threading.Thread(target=feed, args=(c, walker_frames(seed=9, duration_s=60), lambda: proc.poll() is not None))
        tracker.start()
        first = proc.stdout.readline()
        proc.stdout.close()
        tracker.join(30)
    assert proc.wait(10) == 0 and proc.stderr.read() == "" and json.loads(first)["source"] == "head"


def test_a_tracker_that_stopped_leaves_the_view_whatever_the_wall_clock_does(daemon, monkeypatch):
    # The view timed what it received by time.time(): after this host's clock was stepped back
    # an hour (NTP), a tracker that had stopped stayed on view, rate and all, for that hour.
    monkeypatch.setattr(watch_module, "STALE_S", 0.5)
    monkeypatch.setattr(watch_module, "WINDOW_S", 0.5)
    state, stop = WatchState(), threading.Event()
    with Client(daemon.endpoint, source="stepped") as c:
        viewer = threading.Thread(target=watch_module.follow, args=(c, state, stop, lambda: None), daemon=True)
        viewer.start()
        c.wait_for_subscriber(10)
        feed(c, walker_frames(seed=9, n_persons=3, duration_s=30), until=lambda: state.frames >= 3, pause_s=0.02)
        real = time.time
        monkeypatch.setattr(time, "time", lambda: real() - 3600.0)
        time.sleep(1.5)
        now = time.monotonic()
        rows, rate = state.rows(now), state.rate_hz(now)
        stop.set()
        viewer.join(10)
    assert state.frames >= 3 and rows == [] and rate == 0.0


def test_the_view_lets_go_of_sources_gone_for_good():
    # A watch left running while trackers come and go: each source's last prediction frame was
    # kept for ever (hidden from the view once stale, but never freed).
    from laced.messages import PersonObservation, PersonPrediction, TrackFrame, Trajectory

    state = WatchState()
    person = PersonPrediction(id="1", on_map=False, laminar_dominance=None, best=0,
                              trajectories=[Trajectory(points=[(0.0, 0.0)] * 20, log_prob=0.0, probability=1.0)])
    t0 = 1.7e9
    for k in range(1000):
        t = t0 + k
        source = f"cam{k:04d}"
        state.add_tracks(source, TrackFrame(stamp_s=t, persons=[PersonObservation(id="1", x_m=0.0, y_m=0.0)]), t)
        state.add_prediction(PredictionFrame(stamp_s=t, frame_id="map", map_version=1, dt_s=1.0, horizon_s=20.0,
                                             persons=[person], source=source), t)
        assert [(r.source, r.id) for r in state.rows(t)][-1] == (source, "1")
    assert len(state._latest) <= 6 and len(state._tracks) <= 6


def test_the_ends_are_where_the_path_is_at_each_horizon_whatever_the_time_step():
    # A map of dt 0.4 s (a 2.5 Hz site): 5 s is step 12.5, and rounding it to step 12 showed the
    # path at 4.8 s under "@5 s". A walker at 1 m/s along x: the path at h s is at x = h.
    from laced.messages import PersonPrediction, Trajectory

    dt = 0.4
    points = [(dt * k, 0.0) for k in range(1, 51)]
    person = PersonPrediction(id="1", on_map=True, laminar_dominance=0.5, best=0,
                              trajectories=[Trajectory(points=points, log_prob=0.0, probability=1.0)])
    state = WatchState()
    state.add_prediction(PredictionFrame(stamp_s=1.7e9, frame_id="map", map_version=1, dt_s=dt, horizon_s=20.0,
                                         persons=[person], source="cam"), 0.0)
    (row,) = state.rows(0.0)
    assert [e[0] for e in row.ends] == pytest.approx([5.0, 10.0, 20.0], abs=1e-9)
    # a horizon beyond the path, or before its first point, has no end
    assert watch_module.path_at(points, 0.5) is None
    assert watch_module.path_at(points, 51.0) is None and watch_module.path_at(points, 50.5) is None


def _state_of(frames_by_source: dict[str, list[str]]) -> tuple[WatchState, float]:
    """A view fed real messages: per source, persons of these ids at (-21.63, -11.42), walking."""
    from laced.messages import PersonObservation, PersonPrediction, TrackFrame, Trajectory

    state, now, t = WatchState(), time.monotonic(), time.time()
    for source, ids in frames_by_source.items():
        persons = [PersonPrediction(id=i, on_map=k % 2 == 0, laminar_dominance=0.93 if k % 2 == 0 else None, best=0,
                                    trajectories=[Trajectory(points=[(-10.0 + j, 11.4 - j) for j in range(20)],
                                                             log_prob=-140.0, probability=0.28)])
                   for k, i in enumerate(ids)]
        state.add_prediction(PredictionFrame(stamp_s=t, frame_id="map", map_version=1, dt_s=1.0, horizon_s=20.0,
                                             persons=persons, source=source), now)
        state.add_tracks(source, TrackFrame(stamp_s=t, persons=[
            PersonObservation(id=i, x_m=-21.63, y_m=-11.42, vx_m_s=1.0, vy_m_s=0.5) for i in ids]), now)
    return state, now


@pytest.mark.parametrize("width", [60, 80, 100])
def test_the_view_fits_the_terminal_without_cutting_a_number(width):
    # At 80 columns every number was cut to "0.…" and "-21.6,…": the table shrank every column.
    state, now = _state_of({"tracker": ["10054900", "9", "person-with-a-long-uuid-like-id-1234"]})
    console = Console(file=io.StringIO(), width=width)
    console.print(render(state, now, "laced watch · laced/default via tcp/127.0.0.1:7447", 40, width))
    lines = console.file.getvalue().splitlines()
    assert max(map(len, lines)) <= width, lines
    assert "3 persons of tracker" in "\n".join(lines[:3])  # the one source, said in the headline
    header = next(line for line in lines if "x,y m" in line)
    assert header.startswith("id ") and "source" not in header
    rows = [line for line in lines if "-21.6,-11.4" in line]
    assert len(rows) == 3 and all("1.12" in r and "0.28" in r and "9.0,-7.6" in r for r in rows)  # the 20 s end stays
    assert sum("0.93" in r for r in rows) == 2 and sum("off map" in r for r in rows) == 1
    assert any(r.startswith("10054900 ") for r in rows) and any(r.startswith("person-w") and "…" in r for r in rows)
    assert ("-6.0,7.4" in rows[0]) is (width >= 100)  # the 5 s end goes first when room is short


def test_the_view_keeps_the_source_column_for_two_sources():
    state, now = _state_of({"cam1": ["1", "2"], "cam2": ["1"]})
    console = Console(file=io.StringIO(), width=100)
    console.print(render(state, now, "laced watch", 40, 100))
    text = console.file.getvalue()
    assert "persons of" not in text and text.count("cam1 ") == 2 and text.count("cam2 ") == 1
