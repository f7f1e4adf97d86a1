import logging
import queue
import time

import msgspec
import numpy as np
from typer.testing import CliRunner

from laced.cli import app
from laced.config import RecordSettings
from laced.framing import write_track_log
from laced.mcaplog import LogContents, read_log, read_track_frames
from laced.messages import PersonObservation, TrackFrame
from laced.recorder import Recorder
from laced.resources import sample_log

runner = CliRunner()


def record_frames(rec: Recorder, frames, maps=lambda n: {}, every: int = 50) -> list[int]:
    """Put the frames as the daemon's worker does, answering the recorder's file_wanted with
    the attachments maps(n) for its n-th new file; every ``every`` frames, a pause lets it flush. Returns the
    frame number each new file was asked at."""
    asked = []
    for i, f in enumerate(frames):
        if rec.file_wanted:
            asked.append(i)
            rec.new_file(maps(len(asked)))
        rec.put("laced/default/tracks/cam", "laced.TrackFrame", f, sequence=i, metadata={"source": "cam"})
        if i % every == 0:
            time.sleep(0.1)
    return asked


def test_recorder_rotates_by_size_and_every_file_reads_back_with_the_maps_given_for_it(tmp_path):
    settings = RecordSettings(dir=str(tmp_path), rotate_bytes=65_536, chunk_bytes=4096, flush_interval_s=0.05)
    rec = Recorder(settings, "test", {"config": "{}"}, start_attachments={"map.lace": b"map bytes"}).start()
    frames = [TrackFrame(stamp_s=1e9 + i, persons=[PersonObservation(id=str(j), x_m=j * 1.5 + i, y_m=-j * 0.7) for j in range(40)])
              for i in range(400)]
    asked = record_frames(rec, frames, maps=lambda n: {"map.lace": f"map {n}".encode()})
    rec.close(5.0)
    assert rec.dropped == 0 and rec.written == len(frames)
    assert len(rec.files) == len(asked) + 1 >= 2
    got = []
    for i, path in enumerate(rec.files):
        contents = LogContents({}, {})
        frames_here = [lf.frame for lf in read_track_frames(path, contents)]
        assert not contents.truncated and contents.metadata["laced"]["file_index"] == str(i)
        assert contents.attachments == {"map.lace": b"map bytes" if i == 0 else f"map {i}".encode()}
        # a new file begins exactly where the owner handed over its maps
        assert frames_here[0] == frames[0 if i == 0 else asked[i - 1]]
        got += frames_here
    assert got == frames


def test_a_replay_takes_the_growth_pool_a_file_began_with_and_warns_of_a_damaged_one(tmp_path, caplog):
    from laced import poolfile
    from laced.observations import Observations
    from laced.replay import ReplayLog

    pool = Observations(t=np.arange(3.0), xy=np.arange(6.0).reshape(3, 2), speed=np.ones(3), direction=np.zeros(3))
    frames = [TrackFrame(stamp_s=1e9 + i, persons=[PersonObservation(id="a", x_m=float(i), y_m=0.0)]) for i in range(5)]
    logs = []
    for name, attached in (("good", poolfile.to_bytes(pool)), ("damaged", b"not a pool"), ("none", None)):
        settings = RecordSettings(dir=str(tmp_path / name), chunk_bytes=4096, flush_interval_s=0.05)
        rec = Recorder(settings, "test", {"config": "{}"}, start_attachments={} if attached is None else {"growth.pool": attached}).start()
        record_frames(rec, frames)
        rec.close(5.0)
        logs.append(ReplayLog.read(rec.files))
    good, damaged, none = logs
    got = good.start_pool()
    assert all(np.array_equal(getattr(got, f), getattr(pool, f)) for f in ("t", "xy", "speed", "direction"))
    with caplog.at_level(logging.WARNING, logger="laced.replay"):
        assert damaged.start_pool() is None
    assert f"{damaged.paths[0]}:growth.pool: not a growth pool laced wrote" in caplog.text
    assert "replaying without it" in caplog.text
    assert none.start_pool() is None


def test_the_maps_a_file_begins_with_do_not_count_for_rotate_bytes(tmp_path):
    # A map larger than rotate_bytes (7 MB for the bundled one) made every file ask for the
    # next one at its first flush, each carrying the map again.
    settings = RecordSettings(dir=str(tmp_path), rotate_bytes=65_536, chunk_bytes=4096, flush_interval_s=0.02)
    big = np.random.default_rng(0).bytes(300_000)
    rec = Recorder(settings, "test", {"config": "{}"}, start_attachments={"map.lace": big}).start()
    frame = TrackFrame(stamp_s=1e9, persons=[PersonObservation(id="1", x_m=1.0, y_m=2.0)])
    for i in range(20):  # about 2 kB of messages
        rec.put("laced/default/tracks/cam", "laced.TrackFrame", frame, sequence=i)
        time.sleep(0.01)
    time.sleep(0.1)
    assert not rec.file_wanted
    rec.close(5.0)
    assert len(rec.files) == 1 and rec.written == 20


class _HandOverFirst(queue.Queue):
    """A real queue whose put_nowait gives the consumer its turn right after the item is in:
    the thread switch that can come at that moment, every time instead of rarely."""

    def put_nowait(self, item):
        super().put_nowait(item)
        time.sleep(0.05)


def test_the_recorder_keeps_asking_for_files_when_it_takes_one_before_new_file_returns(tmp_path):
    # new_file queued the request and then marked it pending: a recorder thread that took the
    # request in between cleared the mark first, and the mark set afterwards stood for good, so
    # no file was ever asked for again (one file growing past rotate_bytes, never pruned; or,
    # after a write error, recording stopped for good).
    settings = RecordSettings(dir=str(tmp_path), rotate_bytes=65_536, chunk_bytes=4096, flush_interval_s=0.02)
    rec = Recorder(settings, "test", {"config": "{}"})
    rec._queue = _HandOverFirst(maxsize=settings.queue_messages)
    rec.start()
    rng = np.random.default_rng(0)  # positions that do not compress
    frames = [TrackFrame(stamp_s=1e9 + i, persons=[PersonObservation(id=str(j), x_m=x, y_m=y) for j, (x, y) in enumerate(rng.uniform(-50, 50, (60, 2)).tolist())])
              for i in range(120)]
    asked = record_frames(rec, frames, every=20)
    rec.close(5.0)
    assert rec.written == len(frames) and len(asked) >= 2 and len(rec.files) == len(asked) + 1


def test_a_file_that_holds_no_message_is_not_renewed_by_age(tmp_path):
    # An idle daemon (trackers off over a weekend) began a new file every rotate_s, each one
    # holding nothing but the maps (7 MB for the bundled one): 1 GB a week, and keep_bytes then
    # deleted the real recordings to make room for copies of the map.
    settings = RecordSettings(dir=str(tmp_path), rotate_s=0.1, chunk_bytes=4096, flush_interval_s=0.02)
    rec = Recorder(settings, "test", {"config": "{}"}, start_attachments={"map.lace": b"map"}).start()

    def idle(seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            if rec.file_wanted:
                rec.new_file({"map.lace": b"map"})
            time.sleep(0.01)

    idle(0.6)
    assert len(rec.files) == 1
    rec.put("laced/default/tracks/cam", "laced.TrackFrame", TrackFrame(stamp_s=1e9, persons=[]))
    idle(0.3)  # a file old enough and not empty: the next one begins, and stays while idle
    rec.close(5.0)
    assert len(rec.files) == 2 and rec.written == 1


def test_a_new_file_asked_for_as_the_recorder_closes_is_not_begun(tmp_path):
    # It would hold only the maps (7 MB for the bundled one), and keep_bytes would delete an
    # older recording for it.
    import threading

    settings = RecordSettings(dir=str(tmp_path), chunk_bytes=4096, flush_interval_s=0.05)
    rec = Recorder(settings, "test", {"config": "{}"}, start_attachments={"map.lace": b"map 0"}).start()
    gate = threading.Event()
    frame = TrackFrame(stamp_s=1e9, persons=[PersonObservation(id="1", x_m=1.0, y_m=2.0)])
    # holds the recorder's thread in this message until the stop is on its way
    rec.put("laced/default/tracks/cam", "laced.TrackFrame", lambda: gate.wait() and frame)
    rec.new_file({"map.lace": b"map 1"})
    closing = threading.Thread(target=rec.close, args=(5.0,))
    closing.start()
    while not rec._closing:
        time.sleep(0.01)
    gate.set()
    closing.join()
    assert len(rec.files) == 1 and rec.written == 1
    assert len(read_track_frames(rec.files[0])) == 1


def test_old_recordings_are_deleted_beyond_keep_bytes(tmp_path, caplog):
    # A daemon recording for months must not fill its disk (/var/log under the unit): the
    # oldest recordings in the folder go, those of earlier runs too; other files stay.
    caplog.set_level(logging.INFO, "laced.recorder")
    old = [tmp_path / f"laced-20260101T00000{k}Z-host-1-000.mcap" for k in range(3)]
    for path in old:
        path.write_bytes(b"\0" * 100_000)
    other = tmp_path / "notes.txt"
    other.write_text("kept")
    settings = RecordSettings(dir=str(tmp_path), rotate_bytes=65_536, chunk_bytes=4096, flush_interval_s=0.05,
                              keep_bytes=150_000)
    rec = Recorder(settings, "test", {"config": "{}"}).start()
    assert [p.exists() for p in old] == [False, False, True]  # 300 kB: the oldest go first
    frame = TrackFrame(stamp_s=1e9, persons=[PersonObservation(id=str(j), x_m=j * 1.5, y_m=-j * 0.7) for j in range(120)])
    record_frames(rec, [frame] * 600)
    rec.close(5.0)
    assert len(rec.files) >= 4 and other.read_text() == "kept"
    left = sorted(tmp_path.glob("laced-*.mcap"))
    assert not any(p.exists() for p in old) and not rec.files[0].exists() and left[-1] == rec.files[-1]
    assert sum(p.stat().st_size for p in left[:-1]) <= 150_000  # the finished ones; the last on top
    assert "removed old recording" in caplog.text


def test_recordings_begun_after_the_clock_went_back_sort_after_the_older_ones(tmp_path):
    # Files are named by this host's UTC time; one begun after the clock was stepped back was
    # named before the files already there, so keep_bytes (oldest name first) deleted the new
    # recordings and kept the old one, and the newest file by name was not the one written last.
    ahead = tmp_path / "laced-20991231T235959Z-host-1-000.mcap"  # while the clock was far ahead
    ahead.write_bytes(b"\0" * 100_000)
    settings = RecordSettings(dir=str(tmp_path), rotate_bytes=65_536, chunk_bytes=4096, flush_interval_s=0.05,
                              keep_bytes=150_000)
    rec = Recorder(settings, "test", {"config": "{}"}).start()
    frame = TrackFrame(stamp_s=1e9, persons=[PersonObservation(id=str(j), x_m=j * 1.5, y_m=-j * 0.7) for j in range(120)])
    record_frames(rec, [frame] * 600)
    rec.close(5.0)
    assert len(rec.files) >= 4 and sorted(rec.files) == rec.files
    left = sorted(tmp_path.glob("laced-*.mcap"))
    assert not ahead.exists() and left[-1] == rec.files[-1] and rec.files[0].name > ahead.name


def test_a_restart_within_the_same_second_begins_a_file_of_its_own(tmp_path):
    # Names have one-second resolution: a daemon restarted within a second (same instance)
    # would name its first file like the one just finished and fail to create it.
    settings = RecordSettings(dir=str(tmp_path), chunk_bytes=4096, flush_interval_s=0.05)
    frame = TrackFrame(stamp_s=1e9, persons=[PersonObservation(id="1", x_m=1.0, y_m=2.0)])
    files = []
    for _ in range(3):
        rec = Recorder(settings, "test", {"config": "{}"}).start()
        record_frames(rec, [frame] * 3)
        rec.close(5.0)
        files += rec.files
    assert len(set(files)) == 3 and sorted(files) == files
    assert [len(list(read_track_frames(f))) for f in files] == [3, 3, 3]


def test_a_file_s_age_is_not_read_off_the_wall_clock(tmp_path, monkeypatch):
    # rotate_s was measured on time.time(): a clock stepped a day forward (NTP after a bad RTC)
    # renewed the file at once, one stepped back kept it for a day more than rotate_s.
    frame = TrackFrame(stamp_s=1e9, persons=[PersonObservation(id="1", x_m=1.0, y_m=2.0)])
    real = time.time
    for rotate_s, step_s, renewed in [(3600.0, 86_400.0, False), (0.2, -86_400.0, True)]:
        folder = tmp_path / f"rotate-{rotate_s:g}"
        rec = Recorder(RecordSettings(dir=str(folder), rotate_s=rotate_s, chunk_bytes=4096, flush_interval_s=0.02),
                       "test", {"config": "{}"}).start()
        monkeypatch.setattr(time, "time", lambda: real() + step_s)
        rec.put("laced/default/tracks/cam", "laced.TrackFrame", frame, time.time_ns())
        end = time.monotonic() + (5.0 if renewed else 0.6)  # 0.6 s: 30 flushes, each checks the age
        while time.monotonic() < end and not rec.file_wanted:
            time.sleep(0.01)
        monkeypatch.setattr(time, "time", real)
        rec.close(5.0)
        assert rec.file_wanted is renewed, (rotate_s, step_s)


def test_demo_runs_the_daemon_on_a_log_and_leaves_a_replayable_recording(tmp_path):
    frames = [lf.frame for lf in read_track_frames(sample_log())][2000:2600]
    small = tmp_path / "small.mcap"
    write_track_log(frames, small)
    out = tmp_path / "demo"
    # 40x: 140 frames/s on average, in bursts. At 100x a machine loaded by other work had the
    # daemon's inbox overflow (frames dropped, as they should be), which this test does not test.
    r = runner.invoke(app, ["demo", "--log", str(small), "--speed", "40", "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert "recorded " in r.output and "laced replay" in r.output and "0 dropped" in r.output
    assert "fell behind" not in r.output
    assert "small.mcap at 40x" in r.output and "sample log" not in r.output  # the log it was given
    (rec,) = sorted((out / "recordings").glob("*.mcap"))
    recorded = [lf.frame for lf in read_track_frames(rec)]
    assert recorded == frames  # every frame went over Zenoh, through the daemon and into the log
    kinds = {m.schema for m in read_log(rec)}
    assert {"laced.TrackFrame", "laced.PredictionFrame", "foxglove.SceneUpdate"} <= kinds
    assert list((out / "state").glob("snapshot-*.lace"))


def test_a_demo_faster_than_its_daemon_says_what_speed_keeps_up(tmp_path):
    # An overloaded demo showed its dropped frames and the latency of a full inbox as if they
    # were the daemon's figures. An inbox of one frame, at 1,400 frames/s, overflows on any machine.
    from laced.demo import run_demo

    frames = [lf.frame for lf in read_track_frames(sample_log())][2000:2600]
    small = tmp_path / "small.mcap"
    write_track_log(frames, small)
    state = run_demo(small, tmp_path / "demo", speed=400, extra_args=["--set", "limits.queue_frames=1"])
    s = state.status
    assert s.frames_dropped > 0 and s.frames_in == len(frames)
    assert state.frames_per_s == 400 * len(frames) / (frames[-1].stamp_s - frames[0].stamp_s)  # 173 s of log
    slower = state.speed_kept_up(400)
    assert slower == int(400 * (s.frames_in - s.frames_dropped) / s.frames_in * 0.8) and slower < 400
    state.status = msgspec.structs.replace(s, frames_dropped=0)
    assert state.speed_kept_up(400) is None


def test_demo_serves_the_maps_it_is_given(tmp_path):
    # A site's own log was always served on the bundled ATC map: demo had no --map.
    from laced.mcaplog import LogContents
    from laced.resources import default_cliff_map, default_map

    small = tmp_path / "small.mcap"
    write_track_log([lf.frame for lf in read_track_frames(sample_log())][2000:2200], small)
    out = tmp_path / "demo"
    args = ["demo", "--log", str(small), "--speed", "100", "--out", str(out)]
    r = runner.invoke(app, [*args, "--map", str(default_map()), "--map", str(default_cliff_map())])
    assert r.exit_code == 0, r.output
    (rec,) = sorted((out / "recordings").glob("*.mcap"))
    contents = LogContents({}, {})
    read_track_frames(rec, contents)
    assert sorted(contents.attachments) == ["map.cliff", "map.lace"]  # the bundled default serves LaCE alone
    r = runner.invoke(app, [*args, "--map", str(tmp_path / "nowhere.lace")])
    assert r.exit_code == 2 and "nowhere.lace" in r.output


def test_a_demo_starts_from_its_map_not_from_an_earlier_demo_s_snapshot(tmp_path):
    # The daemon loads the newest snapshot of its state folder over any --map: a second `make run`
    # served the map the first had learned (the sample log learned again on top of it), and
    # `laced demo --map site.lace` after a default run served the bundled map's snapshot.
    import shutil

    from laced.resources import default_map
    from laced.service import snapshot_path

    small = tmp_path / "small.mcap"
    write_track_log([lf.frame for lf in read_track_frames(sample_log())][2000:2200], small)
    out = tmp_path / "demo"
    (out / "state").mkdir(parents=True)
    earlier = snapshot_path(out / "state", 7, now_ms=1_700_000_000_000)
    shutil.copyfile(default_map(), earlier)
    r = runner.invoke(app, ["demo", "--log", str(small), "--speed", "100", "--out", str(out)])
    assert r.exit_code == 0, r.output
    served = (out / "serve.log").read_text()
    assert "loaded bundled default map" in served and "loaded snapshot" not in served
    assert not earlier.exists()


def test_replay_takes_one_run_s_rotated_files_in_order_and_says_when_the_start_map_is_missing(tmp_path, caplog):
    import pytest

    from laced.errors import DataError
    from laced.replay import ReplayLog

    settings = RecordSettings(dir=str(tmp_path), rotate_bytes=65_536, chunk_bytes=4096, flush_interval_s=0.02)
    rng = np.random.default_rng(0)  # positions that do not compress: several files
    runs = []
    for run in ("a", "b"):
        header = {"instance": run, "started_unix_s": "1.5e9", "map_source": f"snapshot of run {run}"}
        rec = Recorder(settings, run, header, start_attachments={"map.lace": b"map"}).start()
        frames = [TrackFrame(stamp_s=1e9 + i, persons=[PersonObservation(id=str(j), x_m=x, y_m=y) for j, (x, y) in enumerate(rng.uniform(-50, 50, (60, 2)).tolist())])
                  for i in range(120)]
        record_frames(rec, frames, every=20)  # later files get no maps, as older laced versions wrote them
        rec.close(5.0)
        assert len(rec.files) >= 3
        runs.append(rec.files)
    a, b = runs
    assert len(ReplayLog.read(a).frames) == 120
    with pytest.raises(DataError, match=r"-001.mcap: file 1 of its recording, given after file 2 .*give rotated files in order"):
        ReplayLog.read([a[0], a[2], a[1]])  # a reversed pair replayed as a restart of every source
    with pytest.raises(DataError, match=r"recorded by another daemon run \(b\) than .* \(a\); replay each run's files on their own"):
        ReplayLog.read([*a, *b])  # b would have been replayed with a's settings and map
    with caplog.at_level("WARNING", logger="laced.replay"):
        ReplayLog.read([a[0], a[2]])
    assert "-002.mcap: file 2 of its recording follows file 0 " in caplog.text and "file 1 of the run not given" in caplog.text
    caplog.clear()
    later = ReplayLog.read(a[1:])
    with caplog.at_level("WARNING", logger="laced.replay"):
        assert later.start_maps() == {}  # replayed on the bundled map, silently, before
    assert "-001.mcap is file 1 of its recording and carries no map (older laced versions attached the maps served (snapshot of run a) to file 0 only)" in caplog.text


def test_demo_scores_the_single_output_as_replay_does():
    from laced.demo import DemoState, _score
    from laced.messages import PersonPrediction, PredictionFrame, Trajectory
    from laced.replay import TrackTruth
    from laced.tracks import Tracks

    t = np.arange(0.0, 4.0)
    truth = TrackTruth(Tracks(1e9 + t, np.zeros(4, dtype=np.int64), np.column_stack([t, 0 * t])), 1.5)
    sample = Trajectory(points=[(1.0, 5.0), (2.0, 5.0)], log_prob=-1.0, probability=1.0)
    person = PersonPrediction(id="7", on_map=True, laminar_dominance=None, best=0, trajectories=[sample],
                              output=[(1.0, 1.0), (2.0, 2.0)])
    frame = PredictionFrame(stamp_s=1e9, frame_id="map", map_version=1, dt_s=1.0, horizon_s=2.0, persons=[person], source="cam")
    state = DemoState()
    _score(frame, truth, {("cam", "7", 0): 0}, state, run=0)
    assert (list(state.ade), list(state.fde)) == ([1.5], [2.0])  # the output's errors; the sample's are 5


def test_demo_scores_a_prediction_against_the_run_of_its_source_it_came_from():
    # The tracker restarted with its clock behind: the same id, the same stamps, another walk.
    # Scored by (source, id), every prediction of the first run was held against the last run's walk.
    from laced.demo import DemoState, _score
    from laced.messages import PersonPrediction, PredictionFrame, Trajectory
    from laced.replay import TrackTruth
    from laced.tracks import Tracks

    t = np.arange(0.0, 4.0)
    walks = np.concatenate([np.column_stack([t, 0 * t]), np.column_stack([0 * t, 10 + t])])
    truth = TrackTruth(Tracks(1e9 + np.concatenate([t, t]), np.repeat([0, 1], 4), walks), 1.5)
    path = [(1.0, 0.0), (2.0, 0.0)]
    person = PersonPrediction(id="7", on_map=True, laminar_dominance=None, best=0,
                              trajectories=[Trajectory(points=path, log_prob=-1.0, probability=1.0)], output=path)
    frame = PredictionFrame(stamp_s=1e9, frame_id="map", map_version=1, dt_s=1.0, horizon_s=2.0, persons=[person], source="cam")
    state = DemoState()
    _score(frame, truth, {("cam", "7", 0): 0, ("cam", "7", 1): 1}, state, run=0)
    assert (list(state.ade), list(state.fde)) == ([0.0], [0.0])


def test_publish_paces_by_the_recorded_times_not_each_tracker_s_clock(tmp_path):
    # Two trackers, one clock 20 s ahead: paced by frame stamps, the replay slept 20 s / speed
    # after the first frame of the second tracker, then sent everything after it at once.
    from laced.keys import Keys
    from laced.mcaplog import TRACK_SCHEMA, LogWriter
    from laced.replay import ReplayLog, publish
    from laced.transport import client_settings, open_session
    from tests.netutil import free_port

    keys, enc, t0 = Keys(), msgspec.json.Encoder(), 1e9
    path = tmp_path / "two.mcap"
    with open(path, "wb") as fh:
        w = LogWriter(fh, 4096)
        for i in range(40):  # a frame every 50 ms, alternating between the trackers
            source, ahead = ("a", 0.0) if i % 2 == 0 else ("b", 20.0)
            frame = TrackFrame(stamp_s=t0 + ahead + 0.05 * i, persons=[PersonObservation(id="p", x_m=0.0, y_m=0.0)])
            w.write(keys.tracks(source), TRACK_SCHEMA, enc.encode(frame), int((t0 + 0.05 * i) * 1e9), i, metadata={"source": source})
        w.finish()
    log_ = ReplayLog.read([path])
    session = open_session(client_settings(listen=f"tcp/127.0.0.1:{free_port()}"))  # a peer, alone
    try:
        start = time.perf_counter()
        assert publish(log_, session, keys, speed=4.0) == 40
        elapsed = time.perf_counter() - start
    finally:
        session.close()
    assert 39 * 0.05 / 4.0 <= elapsed < 2.5  # the recorded pace: 0.49 s (by stamps: over 5 s)


def test_publish_hands_each_frame_over_before_an_answer_to_it_can_come(tmp_path):
    # The demo matches each prediction to the frame it answers by what on_frame recorded; called
    # after put(), an answer could come first, and the demo left about one prediction in eight of
    # the bundled log unscored (and out of its latency), a different share in every run.
    from laced.keys import Keys
    from laced.replay import ReplayLog, publish
    from laced.transport import client_settings, open_session
    from tests.netutil import free_port

    frames = [lf.frame for lf in read_track_frames(sample_log())][:20]
    path = tmp_path / "small.mcap"
    write_track_log(frames, path)
    keys, handed, early = Keys(), set(), []
    session = open_session(client_settings(listen=f"tcp/127.0.0.1:{free_port()}"))  # a peer, alone
    try:
        # A subscriber of the same session, which Zenoh delivers to within a millisecond or so of
        # put(). on_frame takes 20 ms before it notes the frame: called after put(), it would note
        # it after the subscriber saw it (early True); called before, the frame is noted first.
        sub = session.declare_subscriber(keys.tracks_all, lambda sample: early.append(
            msgspec.json.decode(sample.payload.to_bytes(), type=TrackFrame).stamp_s not in handed))
        assert publish(ReplayLog.read([path]), session, keys, speed=1000.0,
                       on_frame=lambda f, t_put: (time.sleep(0.02), handed.add(f.frame.stamp_s))) == 20
        deadline = time.monotonic() + 5.0  # the last samples may still be on their way
        while len(early) < 20 and time.monotonic() < deadline:
            time.sleep(0.01)
        sub.undeclare()
    finally:
        session.close()
    assert early == [False] * 20


def test_the_recorder_error_is_cleared_once_recording_resumes(tmp_path):
    # The status kept saying what stopped recording long after a new file was recording (a
    # snapshot's error is cleared by the next snapshot written).
    blocked = tmp_path / "rec"
    blocked.write_text("a file where the folder should be")
    settings = RecordSettings(dir=str(blocked), chunk_bytes=4096, flush_interval_s=0.02, retry_s=0.1)
    rec = Recorder(settings, "test", {"config": "{}"}, start_attachments={"map.lace": b"map"}).start()
    try:
        assert rec.errors == 1 and "rec" in rec.error and not rec.recording
        blocked.unlink()
        deadline = time.monotonic() + 5
        while not rec.recording and time.monotonic() < deadline:
            if rec.file_wanted:
                rec.new_file({"map.lace": b"map"})
            rec.put("laced/default/tracks/cam", "laced.TrackFrame", TrackFrame(stamp_s=1e9, persons=[]))
            time.sleep(0.02)
        assert rec.recording and rec.current_file is not None
        assert rec.errors == 1 and rec.error is None
    finally:
        rec.close(5.0)


def test_the_demo_scores_a_log_whose_tracker_restarted_against_the_right_walks(tmp_path, caplog):
    # The log's tracker restarted with its clock back at the start, its persons 30 m away: scored
    # by (source, id), the first run's predictions were held against the second run's walks.
    # That the daemon rejects the frames of the first 2 s after the restart is said, as `laced
    # replay --publish` says it.
    from laced.demo import run_demo

    frames = [lf.frame for lf in read_track_frames(sample_log())][2000:2400]
    moved = [TrackFrame(f.stamp_s, [PersonObservation(id=p.id, x_m=p.x_m, y_m=p.y_m + 30.0) for p in f.persons])
             for f in frames[:200]]
    log = tmp_path / "restarted.mcap"
    write_track_log(frames + moved, log)
    with caplog.at_level("WARNING", logger="laced.replay"):
        state = run_demo(log, tmp_path / "demo", speed=100)
    ade, fde = state.rolling()
    assert len(state.ade) > 100 and ade < 5.0 and fde < 10.0, (len(state.ade), ade, fde)
    said = " ".join(r.getMessage() for r in caplog.records)
    assert "come after a tracker restarted in the log (stamps going back)" in said, said
