"""laced.client against a real `laced serve` subprocess on loopback: tracks in from arrays and
frames, predictions out as an iterator and through a callback, status, map and liveliness, and
every failure a clear LacedError."""

import json
import re
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import msgspec
import numpy as np
import pytest
import zenoh

from laced import transport
from laced.client import Client, paced, track_frame
from laced.errors import LacedError
from laced.lace_map import LaceMap
from laced.messages import PersonPrediction, PredictionFrame, TrackFrame, Trajectory
from tests.daemon_proc import Daemon
from tests.netutil import free_port
from tests.walkers import walker_frames


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    d = Daemon(tmp_path_factory.mktemp("client"), "--no-learn", "--set", "predict.samples=3")
    yield d
    d.close()


def _get(cfg: zenoh.Config, key: str):
    return json.loads(cfg.get_json(key))


def test_arguments_map_onto_one_zenoh_config(tmp_path):
    cfg = transport.zenoh_config(transport.client_settings(), default_listen=False)
    assert _get(cfg, "mode") == "client" and _get(cfg, "connect/endpoints") == ["tcp/127.0.0.1:7447"]
    assert _get(cfg, "listen/endpoints") == [] and _get(cfg, "scouting/multicast/enabled") is False
    cfg = transport.zenoh_config(transport.client_settings(listen="tcp/127.0.0.1:9"), default_listen=False)
    assert _get(cfg, "mode") == "peer" and _get(cfg, "connect/endpoints") == []
    f = tmp_path / "z.json5"
    f.write_text('{mode: "peer", connect: {endpoints: ["tcp/127.0.0.1:5"]}, transport: {link: {tx: {lease: 1500}}}}')
    cfg = transport.zenoh_config(transport.client_settings(config_file=str(f)), default_listen=False)
    assert _get(cfg, "mode") == "peer" and _get(cfg, "connect/endpoints") == ["tcp/127.0.0.1:5"]
    assert _get(cfg, "transport/link/tx/lease") == 1500 and _get(cfg, "scouting/multicast/enabled") is False
    cfg = transport.zenoh_config(transport.client_settings(["tcp/127.0.0.1:6"], mode="client", config_file=str(f)))
    assert _get(cfg, "mode") == "client" and _get(cfg, "connect/endpoints") == ["tcp/127.0.0.1:6"]
    with pytest.raises(LacedError, match=r"zenoh settings: Invalid enum value 'router ' - at `\$.mode`"):
        transport.client_settings(mode="router ")


def test_track_frames_from_arrays_are_validated_naming_the_field():
    frame = track_frame(np.array([7, 8]), np.array([[1.0, 2.0], [3.0, 4.0]]), 1.4e9, velocities=[[0.5, 0], [0, -1.2]])
    assert frame == TrackFrame(stamp_s=1.4e9, persons=frame.persons)
    assert [p.id for p in frame.persons] == ["7", "8"] and frame.persons[1].vy_m_s == -1.2
    assert track_frame([], [], 1.0).persons == []
    # numpy integers, as iterating an id array gives them, are integers
    assert [p.id for p in track_frame(list(np.array([7, 8])), np.zeros((2, 2)), 1.0).persons] == ["7", "8"]
    # and numpy strings are strings: the frame encodes (a TypeError at publish, naming nothing)
    frame = track_frame(list(np.array(["a", "b"])), np.zeros((2, 2)), 1.0)
    assert [type(p.id) for p in frame.persons] == [str, str]
    assert transport.encode(frame)[0].startswith(b'{"stamp_s":1.0,"persons":[{"id":"a"')
    for args, message in [
        ((["a"], [[np.nan, 0.0]], 1.0), r"position of person 'a' is not finite: \[nan, 0.0\]"),
        ((["a"], [[2e6, 0.0]], 1.0), r"Expected `float` <= 1000000.0 - at `\$.persons\[0\].x_m`"),
        ((["a", "b"], [[0.0, 0.0]], 1.0), "2 ids but 1 positions"),
        ((["a"], [[0.0, 0.0]], -5.0), r"Expected `float` > 0.0 - at `\$.stamp_s`"),
        (([""], [[0.0, 0.0]], 1.0), r"at `\$.persons\[0\].id`"),
        # x and y as two rows (2 x n): reading it as n pairs scrambled the positions silently
        (([1, 2, 3], [[0.0, 1.0, 2.0], [5.0, 6.0, 7.0]], 1.0), r"^positions must be n x 2 \(x_m, y_m of each id\), got shape \(2, 3\)$"),
        ((["a"], [[0.0, 1.0, 2.0]], 1.0), r"^positions must be n x 2 \(x_m, y_m of each id\), got shape \(1, 3\)$"),
        ((["a", "b"], [0.0, 1.0, 2.0, 3.0], 1.0), r"^positions must be n x 2 .* got shape \(4,\)$"),
        ((["a"], [[0.0, 1.0]], 1.0, [[0.5, 0.0, 0.0]]), r"^velocities must be n x 2 \(vx_m_s, vy_m_s of each id\), got shape \(1, 3\)$"),
        ((["a"], [[0.0, 1.0]], 1.0, [[np.nan, 0.0]]), r"^velocity of person 'a' is not finite: \[nan, 0.0\]$"),
        ((["a"], [[0.0, 1.0]], np.inf), r"^stamp_s is not finite: inf$"),
    ]:
        with pytest.raises(LacedError, match=message):
            track_frame(*args)


def test_paced_keeps_the_recorded_spacing_divided_by_the_speed():
    stamps = [100.0, 100.1, 100.3, 100.6]
    t0 = time.perf_counter()
    due = [time.perf_counter() - t0 for _ in paced(stamps, speed=2.0)]
    assert np.allclose(due, [0.0, 0.05, 0.15, 0.3], atol=0.03)
    assert list(paced(stamps, 1.0, stop=lambda: True)) == []
    with pytest.raises(ValueError, match="speed must be positive, got 0"):
        list(paced(stamps, 0))


def test_paced_counts_a_recorded_clock_step_back_as_no_time():
    # Log times are the recording host's wall clock: after it was stepped back 20 s, every later
    # frame was 20 s overdue, and the rest of the log (up to 20 s of it) went out at once.
    stamps = [100.0, 100.1, 80.0, 80.1, 80.3]
    t0 = time.perf_counter()
    due = [time.perf_counter() - t0 for _ in paced(stamps, speed=2.0)]
    assert np.allclose(due, [0.0, 0.05, 0.05, 0.1, 0.2], atol=0.03)


def test_tracks_from_arrays_in_predictions_out_as_an_iterator(daemon):
    frames = walker_frames(seed=4, n_persons=5, duration_s=10)
    with Client(daemon.endpoint, source="arrays") as c:
        assert c.wait_for_daemon(10) == daemon.first_status.instance
        assert c.daemons() == [daemon.first_status.instance]
        with c.predictions(source="arrays", queue_size=512, timeout_s=10) as stream:
            c.wait_for_subscriber(10)
            time.sleep(0.3)  # the daemon learns of our subscriber before its first prediction
            sent = {}
            for f in frames:
                ids = [int(p.id) if p.id.isdigit() else p.id for p in f.persons]
                out = c.publish_tracks(ids, np.array([[p.x_m, p.y_m] for p in f.persons]), stamp_s=f.stamp_s)
                sent[out.stamp_s] = {p.id for p in out.persons}
                time.sleep(0.003)
            got = []
            for frame in stream:
                got.append(frame)
                if frame.stamp_s == frames[-1].stamp_s:
                    break
    assert stream.dropped == 0 and stream.invalid == 0 and stream.received == len(got)
    assert len(got) > 0.8 * len(frames)
    assert [f.stamp_s for f in got] == sorted(f.stamp_s for f in got)
    for f in got:
        assert f.source == "arrays" and f.horizon_s == 20.0 and f.dt_s == 1.0
        assert {p.id for p in f.persons} <= sent[f.stamp_s]
        assert all(len(p.trajectories) == 3 and len(p.trajectories[p.best].points) == 20 for p in f.persons)


def test_msgpack_tracks_and_a_callback_subscriber(daemon):
    got, encodings = [], []
    frames = walker_frames(seed=5, n_persons=4, duration_s=6)
    with Client(daemon.endpoint, source="packed", encoding="msgpack") as c:
        raw = c.session.declare_subscriber(c.keys.predictions("packed"), lambda s: encodings.append(str(s.encoding)))
        sub = c.on_predictions(got.append, source="packed")
        c.wait_for_subscriber(10)
        time.sleep(0.3)
        for f in frames:
            c.publish(f)
            time.sleep(0.003)
        deadline = time.monotonic() + 10
        while not (got and got[-1].stamp_s == frames[-1].stamp_s) and time.monotonic() < deadline:
            time.sleep(0.05)
        raw.undeclare()
        received = sub.received
    assert got and got[-1].stamp_s == frames[-1].stamp_s and received == len(got)
    assert all(isinstance(f, PredictionFrame) and f.source == "packed" for f in got)
    assert encodings and all(e.startswith(transport.MSGPACK) for e in encodings)
    assert sub._subscriber is None  # closed with its client


def test_status_map_summary_and_the_current_map(daemon):
    with Client(daemon.endpoint, encoding="msgpack") as c:  # queries answered in msgpack too
        status = c.status()
        summary = c.map_summary()
        model = c.fetch_map()
    assert status.instance == daemon.first_status.instance and status.map_clusters == 500 and not status.learning
    assert summary.kind == "lace" and summary.clusters == 500
    assert isinstance(model, LaceMap) and model.n_clusters_ == 500 and model.version_ == summary.version == status.map_version


def test_save_map_writes_the_served_map_and_no_pool_where_the_daemon_pools_none(daemon, tmp_path):
    # (The pool of a daemon that pools: test_daemon, the growth pool test.)
    from laced import mapfile, poolfile

    out = tmp_path / "site.lace"
    poolfile.pool_path(out).write_bytes(b"an older map's pool")
    with Client(daemon.endpoint) as c:
        saved = c.save_map(out)
        assert c.fetch_map_file()[1] is None  # a daemon that does not learn pools nothing
    assert saved.pool_path is None and saved.pooled == 0 and not poolfile.pool_path(out).exists()
    assert mapfile.load(out).n_clusters_ == saved.map.n_clusters_ == 500


def test_a_wildcard_query_gets_one_reply_per_queryable_on_its_own_key(daemon):
    # A dashboard asking laced/*/status or laced/default/** (all sites, everything of one site):
    # each queryable answers on its own key, so no reply is consolidated away and each names its source.
    base = daemon.keys.base
    with Client(daemon.endpoint) as c:
        for selector, expected in ((f"{base}/**", {f"{base}/status", f"{base}/map"}),
                                   ("laced/*/status", {f"{base}/status"})):
            keys = [str(r.ok.key_expr) for r in c.session.get(selector, timeout=5) if r.ok]
            assert sorted(keys) == sorted(expected), selector


def _prediction(stamp_s: float) -> PredictionFrame:
    traj = Trajectory(points=[(1.0, 2.0)], log_prob=0.0, probability=1.0)
    person = PersonPrediction(id="a", on_map=True, laminar_dominance=0.5, best=0, trajectories=[traj])
    return PredictionFrame(stamp_s=stamp_s, frame_id="map", map_version=1, dt_s=1.0, horizon_s=1.0, persons=[person], source="x")


def test_every_wait_times_out_with_a_clear_error(daemon):
    with Client(daemon.endpoint, site="nobody") as c:
        t0 = time.monotonic()
        with pytest.raises(LacedError, match=r"no laced daemon answered laced/nobody/status within 0.5 s"):
            c.status(timeout_s=0.5)
        with pytest.raises(LacedError, match=r"no laced daemon appeared on laced/nobody/alive/\* within 0.5 s"):
            c.wait_for_daemon(0.5)
        with pytest.raises(LacedError, match=r"no prediction on laced/nobody/predictions/\*\* within 0.3 s"):
            c.predictions(timeout_s=0.3).get()
        with pytest.raises(LacedError, match=r"nothing subscribes to laced/nobody/tracks/client within 0.3 s"):
            c.wait_for_subscriber(0.3)
        assert time.monotonic() - t0 < 4.0
    with pytest.raises(LacedError, match="cannot open the zenoh session"):
        Client(f"tcp/127.0.0.1:{free_port()}")
    with pytest.raises(LacedError, match="the client is closed"):
        c.publish(_prediction(1.0))


@pytest.mark.parametrize("encoding", ["json", "msgpack"])
def test_publish_refuses_an_infinite_stamp_in_either_encoding(encoding):
    # JSON turned it into null ('Expected `float`, got `null`'); msgpack sent it, and the
    # daemon dropped the frame as non_finite without the tracker knowing.
    frame = TrackFrame(stamp_s=float("inf"), persons=[])
    with Client(listen=f"tcp/127.0.0.1:{free_port()}", encoding=encoding) as c:
        with pytest.raises(LacedError, match=r"^stamp_s is not finite: inf$"):
            c.publish(frame)


def test_undecodable_replies_and_samples_are_errors_not_values(daemon):
    with Client(daemon.endpoint, site="fake") as c:
        q = c.session.declare_queryable(c.keys.status, lambda query: query.reply(query.key_expr, b"{not json"))
        with pytest.raises(LacedError, match=r"laced/fake/status: not a Status: JSON is malformed"):
            c.status(timeout_s=2)
        q.undeclare()
        with c.predictions(timeout_s=2) as stream:
            c.session.delete(c.keys.predictions("x"))  # no message: skipped, not undecodable
            c.session.put(c.keys.predictions("x"), b'{"stamp_s": "soon"}')
            c.session.put(c.keys.predictions("x"), msgspec.json.encode(_prediction(7.0)))
            assert stream.get() == _prediction(7.0)
        assert stream.invalid == 1 and "Expected `float`, got `str` - at `$.stamp_s`" in stream.last_error
        # a best index past the trajectories was passed on, an IndexError in predicted_path
        frame = _prediction(8.0)
        beyond = msgspec.structs.replace(frame, persons=[msgspec.structs.replace(frame.persons[0], best=1)])
        with c.predictions(timeout_s=2) as stream:
            c.session.put(c.keys.predictions("x"), msgspec.json.encode(beyond))
            c.session.put(c.keys.predictions("x"), msgspec.json.encode(frame))
            assert stream.get() == frame
        assert stream.invalid == 1 and stream.last_error == (
            "laced/fake/predictions/x: not a PredictionFrame: best 1 is not the index of one of its 1 trajectories - at `$.persons[0].best`")


def test_a_callback_that_raises_is_counted_and_logged_once(daemon, caplog):
    # It used to be logged with its traceback on every frame and counted nowhere.
    with Client(daemon.endpoint, site="fake") as c:
        sub = c.on_predictions(lambda frame: 1 / 0)
        time.sleep(0.3)
        for k in range(1, 6):
            c.session.put(c.keys.predictions("x"), msgspec.json.encode(_prediction(float(k))))
        deadline = time.monotonic() + 5
        while sub.failed < 5 and time.monotonic() < deadline:
            time.sleep(0.02)
    assert sub.received == sub.failed == 5 and sub.last_error == "laced/fake/predictions/**: the callback raised ZeroDivisionError('division by zero')"
    logged = [r for r in caplog.records if r.name == "laced.client"]
    assert len(logged) == 1 and logged[0].exc_info and "the callback raised (1 failed calls so far)" in logged[0].getMessage()


def test_a_full_stream_drops_the_oldest_and_ends_when_closed(daemon):
    with Client(daemon.endpoint, site="fake") as c:
        stream = c.predictions(queue_size=3)
        for k in range(1, 11):
            c.session.put(c.keys.predictions("x"), msgspec.json.encode(_prediction(float(k))))
        deadline = time.monotonic() + 5
        while stream.dropped < 7 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert stream.dropped == 7
        stream.close()
        assert [f.stamp_s for f in stream] == [8.0, 9.0, 10.0]
        with pytest.raises(LacedError, match="the prediction stream is closed"):
            stream.get(0.1)


EXIT_SCRIPT = textwrap.dedent("""
    import sys, zenoh
    from laced.client import Client
    endpoint, use_client = sys.argv[1], sys.argv[2] == "client"
    if use_client:
        c = Client(listen=endpoint)
        c.on_predictions(lambda frame: None)
        c.on_tracks(lambda source, frame: None)
    else:
        cfg = zenoh.Config()
        cfg.insert_json5("listen/endpoints", '["%s"]' % endpoint)
        cfg.insert_json5("scouting/multicast/enabled", "false")
        session = zenoh.open(cfg)
        session.declare_subscriber("laced/**", lambda sample: None)
    print("subscribed", flush=True)
""")


def test_a_process_that_forgets_to_close_still_exits():
    """A callback subscriber left declared keeps a bare zenoh process alive at exit (the
    control); a Client left open is closed for it."""
    for kind, exits in (("client", True), ("zenoh", False)):
        proc = subprocess.Popen([sys.executable, "-c", EXIT_SCRIPT, f"tcp/127.0.0.1:{free_port()}", kind],
                                stdout=subprocess.PIPE, text=True)
        try:
            assert proc.stdout.readline() == "subscribed\n"
            try:
                code = proc.wait(10 if exits else 2)
            except subprocess.TimeoutExpired:
                code = None
            assert (code == 0) if exits else (code is None), kind
        finally:
            proc.kill()
            proc.wait()


def test_the_readme_example_runs(daemon, capsys, tmp_path, monkeypatch):
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    code = re.search(r"```python\n(.*?)```", readme[readme.index("## Clients"):], re.S).group(1)
    code = code.replace('connect="tcp/10.0.0.5:7447", site="hall"', f'connect="{daemon.endpoint}"')
    namespace: dict = {}
    monkeypatch.chdir(tmp_path)  # it saves the map as site.lace
    exec(compile(code, "README.md", "exec"), namespace)
    printed = capsys.readouterr().out.splitlines()
    assert printed[0].startswith("7 ") and printed[1].startswith("LatencyStats(count=")
    assert isinstance(namespace["lace_map"], LaceMap)
    assert (tmp_path / "site.lace").stat().st_size > 0


def test_wait_for_daemon_sees_one_that_starts_later(tmp_path):
    # A peer client listening for the daemon, which connects to it once it is up.
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with Client(listen=endpoint) as c:
        with pytest.raises(LacedError, match="no laced daemon appeared"):
            c.wait_for_daemon(0.2)
        d = Daemon(tmp_path, "--no-learn", "--set", "instance=late-daemon", zenoh_args=("--listen", f"tcp/127.0.0.1:{free_port()}", "--connect", endpoint), probe=None)
        try:
            t0 = time.monotonic()
            assert c.wait_for_daemon(30) == "late-daemon"
            assert time.monotonic() - t0 > 0.2  # it really was not there yet
            assert c.status(timeout_s=10).instance == "late-daemon"
        finally:
            d.close()


def test_the_daemon_stays_listed_after_waiting_for_it(daemon):
    # eclipse-zenoh 1.10: once a session has declared a liveliness subscriber with history, its
    # liveliness queries come back empty now and then (in bursts, about 1 in 1,000, seconds
    # apart); wait_for_daemon must leave the session answering every time.
    with Client(daemon.endpoint) as c:
        name = c.wait_for_daemon(10)
        calls, missed, t0 = 0, 0, time.monotonic()
        while time.monotonic() - t0 < 6.0:
            missed += c.daemons() != [name]
            calls += 1
        assert missed == 0, f"{missed} of {calls} liveliness queries missed the daemon"


def test_closing_while_another_thread_publishes():
    # A tracker publishing from its own thread, closed from the main one (a signal handler):
    # close() used to raise RuntimeError 'Already borrowed' from undeclaring the publisher in
    # the middle of a put, leaving the session open.
    for _ in range(5):
        c = Client(listen=f"tcp/127.0.0.1:{free_port()}", source="busy")
        ended: list[BaseException] = []

        def publish_until_closed() -> None:
            try:
                for k in range(10**7):
                    c.publish_tracks(["a"], [[0.0, 0.0]], stamp_s=1e9 + k)
            except BaseException as exc:
                ended.append(exc)

        t = threading.Thread(target=publish_until_closed)
        t.start()
        time.sleep(0.05)
        c.close()
        t.join(5)
        assert c.session.is_closed()
        assert len(ended) == 1 and isinstance(ended[0], LacedError) and str(ended[0]) == "the client is closed", ended


def test_a_prediction_queue_size_that_is_no_integer_is_refused():
    # 2.5 never equalled the queue's length: the queue of a consumer falling behind grew without bound.
    with Client(listen=f"tcp/127.0.0.1:{free_port()}") as c:
        with pytest.raises(ValueError, match=r"queue_size must be an integer of at least 1, got 2.5"):
            c.predictions(queue_size=2.5)
        with pytest.raises(ValueError, match=r"queue_size must be an integer of at least 1, got True"):
            c.predictions(queue_size=True)
        assert c.predictions(queue_size=np.int64(3))._size == 3


@pytest.mark.parametrize("timeout", [-1.0, float("nan"), None])
def test_a_query_timeout_that_is_no_number_of_seconds_is_refused_by_name(timeout):
    # zenoh refused -1 and NaN as a bare "negative timeout"; None waited zenoh's default and
    # then failed formatting the message (a TypeError); the waits failed adding None to the clock.
    with Client(listen=f"tcp/127.0.0.1:{free_port()}") as c:
        for query in (c.status, c.map_summary, c.fetch_map, c.daemons, c.wait_for_daemon, c.wait_for_subscriber):
            with pytest.raises(ValueError, match="timeout_s must be a finite number of seconds"):
                query(timeout_s=timeout)
