"""The daemon as users run it: `laced serve` in a subprocess, driven over real Zenoh sessions on
127.0.0.1 from this process, then stopped and its recording replayed."""

import json
import signal
import time
from collections import defaultdict
from pathlib import Path

import jsonschema
import msgspec
import numpy as np
import pytest
from typer.testing import CliRunner

from laced import mapfile
from laced.config import Config
from laced.cli import app
from laced.mcaplog import LogContents, read_log, read_track_frames
from laced.messages import MapSummary, PredictionFrame
from laced.replay import ReplayLog, config_for, replay
from laced.service import snapshot_files
from tests.daemon_proc import Daemon, drive, seed_snapshots, settled, wait_until
from tests.walkers import walker_frames

SCHEMAS = Path(__file__).resolve().parents[1] / "schemas"
SETTINGS = ["--set", "predict.horizon_s=6", "--set", "predict.samples=3"]
runner = CliRunner()


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("served")
    d = Daemon(tmp, "--no-learn", *SETTINGS)
    try:
        feeds = {
            "cam1": (walker_frames(seed=1), "application/json"),
            "cam2": (walker_frames(seed=2, n_persons=6), "application/msgpack"),
        }
        got, sub, pubs = drive(d, feeds)
        d.session.put(d.keys.tracks("cam1"), b'{"stamp_s": 1.4e9, "persons": [{"id": 1, "x_m": "left", "y_m": 0}]}')
        d.session.put(d.keys.tracks("cam1"), b"x" * 2_000_000)
        # a DELETE on a track key (a publisher's delete(), a bridge dropping the key) is no frame:
        # it was counted in and rejected as malformed, "Input data was truncated"
        d.session.delete(d.keys.tracks("cam1"))
        n_frames = sum(len(frames) for frames, _ in feeds.values())
        assert wait_until(lambda: settled(d, n_frames, [p for v in got.values() for p in v])
                          and sum(d.status().rejected.values()) >= 2)
        status = d.status()
        summary = [r.ok.payload.to_bytes() for r in d.session.get(d.keys.map, timeout=5) if r.ok]
        map_bytes = [r.ok.payload.to_bytes() for r in d.session.get(d.keys.map + "?format=lace", timeout=10) if r.ok]
        alive = [str(r.ok.key_expr) for r in d.session.liveliness().get(d.keys.alive_all, timeout=5) if r.ok]
        sub.undeclare()
        code, took = d.terminate(signal.SIGTERM)
        yield dict(d=d, feeds=feeds, got=got, status=status, summary=summary, map_bytes=map_bytes, alive=alive,
                   code=code, took=took)
    finally:
        d.close()


def test_tracks_in_schema_valid_predictions_out(served):
    schema = json.loads((SCHEMAS / "laced.PredictionFrame.schema.json").read_text())
    cam1 = served["got"]["cam1"]
    assert len(cam1) > 200
    for enc, data in cam1:
        assert enc.startswith("application/json")
        jsonschema.validate(json.loads(data), schema)
    frame = msgspec.json.decode(cam1[-1][1], type=PredictionFrame)
    assert frame.source == "cam1" and frame.horizon_s == 6.0 and frame.dt_s == 1.0
    person = frame.persons[0]
    assert len(person.trajectories) == 3 and len(person.trajectories[0].points) == 6
    assert person.best == 0 and abs(sum(t.probability for t in person.trajectories) - 1) < 1e-5
    assert any(p.on_map and p.laminar_dominance is not None for p in frame.persons)


def test_msgpack_tracks_get_msgpack_predictions(served):
    cam2 = served["got"]["cam2"]
    assert cam2 and all(enc.startswith("application/msgpack") for enc, _ in cam2)
    frame = msgspec.msgpack.decode(cam2[0][1], type=PredictionFrame)
    assert frame.source == "cam2"


def test_status_map_and_liveliness_answer(served):
    s, d = served["status"], served["d"]
    assert s.frames_dropped == 0 and s.learning is False
    assert s.frames_in == sum(len(f) for f, _ in served["feeds"].values()) + 2
    assert s.rejected == {"wrong_type": 1, "payload_too_large": 1}
    assert s.last_rejection.startswith("payload_too_large: laced/default/tracks/cam1: payload: 2000000 bytes")
    assert s.predictions_out == sum(len(v) for v in served["got"].values())
    assert s.latency.count > 0 and s.latency.p50_ms > 0
    assert s.recorder_file and s.recorder_file.endswith(".mcap")
    assert s.map_source.startswith("bundled default map")
    summary = msgspec.json.decode(served["summary"][0], type=MapSummary)
    assert summary.kind == "lace" and summary.clusters == 500 and summary.has_running_sums
    served_map = mapfile.from_bytes(served["map_bytes"][0])
    assert served_map.n_clusters_ == 500 and served_map.version_ == summary.version
    assert served["alive"] == [d.keys.alive(s.instance)]


def test_sigterm_leaves_a_readable_mcap(served):
    # (and no snapshot: the map learned nothing. A learned one is snapshot at SIGTERM in
    # test_daemon_faults' backlog test and test_deploy_sandbox.)
    d = served["d"]
    assert served["code"] == 0 and served["took"] < 2.0, d.log_text()
    (rec,) = d.recordings()
    contents = LogContents({}, {})
    kinds = defaultdict(int)
    for m in read_log(rec, contents):
        kinds[m.schema] += 1
    assert not contents.truncated
    assert kinds["laced.TrackFrame"] == sum(len(f) for f, _ in served["feeds"].values())
    assert kinds["laced.PredictionFrame"] == served["status"].predictions_out
    # One scene per source every 1 / record.scene_max_hz of data time (the frames' stamps).
    hz = Config().record.scene_max_hz
    expected = 0
    for frames, _ in served["feeds"].values():
        stamps, due = [f.stamp_s for f in frames], 0.0
        for t in stamps:
            if t >= due:
                expected, due = expected + 1, t + 1.0 / hz
    assert kinds["foxglove.SceneUpdate"] == expected < kinds["laced.TrackFrame"]
    assert kinds["laced.MapEvent"] == 0  # a frozen map is not snapshot
    from mcap.reader import make_reader

    with open(rec, "rb") as fh:
        reader = make_reader(fh)
        # every message against the schema stored in the file, as a reader of the file would check
        stored = {s.id: (s.encoding, jsonschema.Draft202012Validator(json.loads(s.data)))
                  for s in reader.get_summary().schemas.values()}
        checked = defaultdict(int)
        for schema, channel, message in reader.iter_messages():
            assert (stored[schema.id][0], channel.message_encoding) == ("jsonschema", "json")
            if checked[schema.id] < 50:  # enough of each kind, and fast
                stored[schema.id][1].validate(json.loads(message.data))
                checked[schema.id] += 1
    assert not list(d.state_dir.glob("snapshot-*.lace"))
    assert "stopped" in d.log_text()


def test_a_map_that_learned_nothing_is_never_snapshot(tmp_path):
    # Its file is on disk already, and a copy in the state dir would win over the map the next
    # start is given: a frozen daemon restarted with a new --map kept serving the old one.
    fast = ("--no-learn", *SETTINGS, "--set", "snapshot.interval_s=0.2")
    d = Daemon(tmp_path, *fast)
    try:
        time.sleep(1.0)  # five intervals
        assert d.status().snapshots_written == 0
        assert d.terminate(signal.SIGTERM)[0] == 0
    finally:
        d.close()
    assert not list(d.state_dir.glob("snapshot-*.lace")), d.log_text()
    newer = tmp_path / "newer.lace"
    seed_snapshots(tmp_path / "maps", ("newer.lace", 7), {}).rename(newer)
    again = Daemon(tmp_path, *fast, "--map", str(newer))  # the same state dir
    try:
        status = again.status()
        assert status.map_source == str(newer) and status.map_version == 7
        assert again.terminate(signal.SIGTERM)[0] == 0
    finally:
        again.close()
    assert not list(d.state_dir.glob("snapshot-*.lace"))


def test_replay_reproduces_the_published_predictions(served):
    d = served["d"]
    (rec,) = d.recordings()
    log_ = ReplayLog.read([rec])
    cfg = config_for(log_)
    assert cfg.predict.samples == 3 and not cfg.learn.enabled
    out = replay(log_, log_.start_maps(), cfg, learn=False, keep_predictions=True)
    by_source = defaultdict(list)
    for p in out.predictions:
        by_source[p.frame.source].append(p)
    assert [data for _, data in served["got"]["cam1"]] == [p.json for p in by_source["cam1"]]
    assert [data for _, data in served["got"]["cam2"]] == [p.msgpack for p in by_source["cam2"]]
    assert out.to_json()["windows"] > 100
    r = runner.invoke(app, ["replay", str(rec), "--json", str(d.tmp / "replay.json")])
    assert r.exit_code == 0, r.output
    assert "LaCE-LHMP" in r.output and "CVM" in r.output and "learning off" in r.output
    result = json.loads((d.tmp / "replay.json").read_text())
    assert set(result) == {"windows", "persons", "horizons_s", "methods", "config"}
    assert result["horizons_s"] == [1.0, 2.0, 3.0, 4.0, 5.0, 6.0] and result["methods"]["lace"]["ade"][-1] > 0
    # A recording of a frozen map refines one offline, but only when asked to learn.
    refined = d.tmp / "refined.lace"
    r = runner.invoke(app, ["replay", str(rec), "--save-map", str(refined)])
    assert r.exit_code == 2 and "recorded with learning off (add --learn), the replay refines nothing" in r.output
    assert not refined.exists()
    r = runner.invoke(app, ["replay", str(rec), "--learn", "--save-map", str(refined)])
    assert r.exit_code == 0, r.output
    served_map = log_.start_maps()["lace"]
    assert mapfile.load(refined).version_ > served_map.version_ and mapfile.load(refined).n_obs_.sum() > served_map.n_obs_.sum()


def test_learning_daemon_killed_hard_loses_at_most_about_a_second(tmp_path):
    d = Daemon(tmp_path, "--learn", *SETTINGS, "--set", "learn.batch_observations=20",
               "--set", "record.flush_interval_s=0.2")
    try:
        frames = walker_frames(seed=3, n_persons=20)
        got, sub, _ = drive(d, {"cam": (frames, "application/json")}, pause_s=0.01)
        assert wait_until(lambda: settled(d, len(frames), got["cam"]))
        status = d.status()
        assert status.refinement_batches > 0 and status.map_version > d.first_status.map_version
        time.sleep(1.0)  # a killed daemon may lose the last flush interval (0.2 s here), no more
        code, _ = d.terminate(signal.SIGKILL)
        assert code == -signal.SIGKILL
        (rec,) = d.recordings()
        log_ = ReplayLog.read([rec])
        assert log_.contents.truncated and len(log_.frames) == len(frames)
        # online refinement depends on the data only: replaying with learning on gives the same
        # predictions, map versions included (the killed daemon never applied the observations
        # it held for its next batch; the replay applies them at the end of the log)
        out = replay(log_, log_.start_maps(), config_for(log_), learn=True, keep_predictions=True)
        assert [data for _, data in got["cam"]] == [p.json for p in out.predictions]
        assert out.flushed > 0 and out.map_version_end == status.map_version + 1
    finally:
        d.close()


def test_newest_valid_snapshot_wins_over_the_map_and_corrupt_ones_are_skipped(served, tmp_path, caplog):
    from laced.config import load_config
    from laced.service import load_serving_maps

    served_file = tmp_path / "served.lace"
    served_file.write_bytes(served["map_bytes"][0])  # the map queryable's bytes are a map file
    assert runner.invoke(app, ["info", str(served_file)]).exit_code == 0
    state = tmp_path / "state"
    seed_snapshots(state, ("snapshot-000000000000001-v000000041.lace", 41),
                   {"snapshot-000000000000002-v000000042.lace": b"PK\x03\x04 cut short"})
    cfg = load_config(None, {"maps": [str(served_file)], "snapshot.state_dir": str(state)})
    maps, source, snapshot = load_serving_maps(cfg)
    assert maps["lace"].version_ == 41 and snapshot == state / "snapshot-000000000000001-v000000041.lace"
    assert source == f"snapshot {snapshot}"
    assert "skipping snapshot" in caplog.text and "v000000042" in caplog.text
    # Without a snapshot the map file is what its growth pool would be kept beside.
    maps, source, loaded = load_serving_maps(load_config(None, {"maps": [str(served_file)]}))
    assert source == str(served_file) and loaded == served_file and maps["lace"].n_clusters_ == 500
    assert load_serving_maps(load_config(None, {}))[2] is None  # the bundled map


def test_a_recording_replays_on_its_own_whatever_maps_the_daemon_served(tmp_path):
    # Serving a LaCE and a CLiFF map with method cliff: only the LaCE map was attached, and
    # laced replay REC failed "method 'cliff' needs a CLiFF map".
    from laced.resources import default_map

    cliff = default_map().with_suffix(".cliff")
    d = Daemon(tmp_path, "--no-learn", *SETTINGS, "--map", str(default_map()), "--map", str(cliff),
               "--set", "predict.method=cliff", "--set", "record.scene_max_hz=0.25")
    try:
        frames = walker_frames(seed=4, n_persons=5, duration_s=12)
        got, sub, _ = drive(d, {"cam": (frames, "application/json")})
        assert wait_until(lambda: settled(d, len(frames), got["cam"])) and len(got["cam"]) > 50
        sub.undeclare()
        assert d.terminate(signal.SIGTERM)[0] == 0
        log_ = ReplayLog.read(d.recordings())
        maps = log_.start_maps()
        assert sorted(maps) == ["cliff", "lace"]
        out = replay(log_, maps, config_for(log_), learn=False, keep_predictions=True)
        assert [data for _, data in got["cam"]] == [p.json for p in out.predictions]
        r = runner.invoke(app, ["replay", *map(str, d.recordings())])
        assert r.exit_code == 0 and "CLiFF-LHMP" in r.output, r.output
        # a scene every 4 s: each person drawn until the next (a fixed 1 s left it blank 3 s in 4)
        scenes = [json.loads(m.data) for m in read_log(d.recordings()[0]) if m.schema == "foxglove.SceneUpdate"]
        assert len(scenes) >= 2
        assert {e["lifetime"]["sec"] for s in scenes for e in s["entities"]} == {8}
    finally:
        d.close()


def _later_files_fed(tmp_path, *args, centre=(-12.5, 2.5)):
    """A daemon recording into files of 2 s, fed 30 s of walkers (around ``centre``) over 6 s;
    the files and what each one published (its prediction messages as recorded)."""
    d = Daemon(tmp_path, *args, *SETTINGS, "--set", "record.rotate_s=2")
    try:
        frames = walker_frames(seed=5, n_persons=8, duration_s=30, centre=centre)
        got, sub, _ = drive(d, {"cam": (frames, "application/json")}, pause_s=0.02)
        assert wait_until(lambda: settled(d, len(frames), got["cam"])) and len(got["cam"]) > 100
        sub.undeclare()
        assert d.terminate(signal.SIGTERM)[0] == 0
    finally:
        d.close()
    files = d.recordings()
    assert len(files) >= 3, files
    published = [[m.data for m in read_log(f) if m.schema == "laced.PredictionFrame"] for f in files]
    return files, published


def test_every_recorded_file_replays_on_its_own_with_the_maps_it_began_with(tmp_path):
    # record.keep_bytes deletes a long run's oldest files, the first one with them, and only that
    # one carried the map: every later file was replayed on the bundled map (with a warning).
    files, published = _later_files_fed(tmp_path, "--no-learn")
    compared = 0
    for f, sent in zip(files[1:], published[1:]):
        log_ = ReplayLog.read([f])
        maps = log_.start_maps()
        assert sorted(maps) == ["lace"]
        # Once the persons' observed window (obs_steps dt = 3 s) lies inside the file, its
        # predictions are the published ones, byte for byte. (On a loaded machine the last file
        # can hold less data than that: a frame or two before the daemon stopped.)
        start = min(lf.frame.stamp_s for lf in log_.frames)
        late = [data for data in sent if msgspec.json.decode(data)["stamp_s"] >= start + 4.0]
        if not late:
            continue
        out = replay(log_, maps, config_for(log_), learn=False, keep_predictions=True)
        mine = {p.frame.stamp_s: p.json for p in out.predictions}
        assert [mine[msgspec.json.decode(data)["stamp_s"]] for data in late] == late
        compared += 1
    assert compared >= 1 and compared >= len(files) - 2, (compared, len(files))


def test_a_learning_daemon_s_files_carry_the_map_as_it_was_when_each_began(tmp_path):
    files, published = _later_files_fed(tmp_path, "--learn", "--set", "learn.batch_observations=20")
    versions = []
    for f, sent in zip(files, published):
        log_ = ReplayLog.read([f])
        (m,) = log_.start_maps().values()
        if sent:  # the map the first prediction of the file came from is the attached one
            assert msgspec.json.decode(sent[0])["map_version"] == m.version_, f
        versions.append(m.version_)
    assert versions[-1] > versions[0] and versions == sorted(versions)


def test_a_learning_daemon_s_files_carry_the_growth_pool_as_it_was_when_each_began(tmp_path):
    from laced import poolfile
    from laced.resources import default_map

    b = mapfile.load(default_map()).bounds_
    # Walkers 40 m east of the map: everything they make is pooled, and nothing grows from it.
    _later_files_fed(tmp_path, "--learn", "--set", "learn.growth_min_observations=100000",
                     "--set", "learn.max_pooled=100000", centre=(b.xmax + 40.0, 0.5 * (b.ymin + b.ymax)))
    files = sorted((tmp_path / "rec").glob("*.mcap"))
    pools = [ReplayLog.read([f]).start_pool() for f in files]
    assert pools[0] is None  # nothing was pooled yet when the first file began
    sizes = [len(p) for p in pools[1:] if p is not None]
    assert len(sizes) >= 2 and sizes == sorted(set(sizes)), sizes
    # Nothing grew, so each file's pool goes on from the one before, and the final snapshot's
    # from the last file's: the pool as it was when each file began.
    (snap,) = (tmp_path / "state").glob("snapshot-*.lace")
    chain = [p for p in pools if p is not None] + [poolfile.load(poolfile.pool_path(snap))]
    for before, after in zip(chain, chain[1:]):
        assert len(after) > len(before)
        assert all(np.array_equal(getattr(after, f)[: len(before)], getattr(before, f)) for f in ("t", "xy", "speed", "direction"))


def test_a_daemon_gone_quiet_begins_no_file_until_a_frame_comes(tmp_path):
    # A file was renewed as soon as it was record.rotate_s old: a daemon whose trackers went
    # quiet began one holding the maps (7 MB) and nothing else, and the run's last events (its
    # final batch, its snapshot) went there, apart from the frames; that file alone did not
    # replay ("no track frames in the log").
    d = Daemon(tmp_path, "--learn", "--set", "learn.batch_observations=20", *SETTINGS, "--set", "record.rotate_s=1")
    try:
        frames = walker_frames(seed=6, n_persons=4, duration_s=8)
        got, sub, _ = drive(d, {"cam": (frames, "application/json")})
        assert wait_until(lambda: settled(d, len(frames), got["cam"])) and len(got["cam"]) > 20
        sub.undeclare()
        time.sleep(2.5)  # quiet for over two rotate_s (the age is checked at every flush, 0.5 s)
        assert d.terminate(signal.SIGTERM)[0] == 0
    finally:
        d.close()
    files = d.recordings()
    assert files and all(read_track_frames(f) for f in files), [len(read_track_frames(f)) for f in files]


def test_tracks_that_stand_off_the_map_are_counted_and_said(tmp_path):
    # Tracks of another site (or in another frame under the map's frame_id) were served without a
    # word: every prediction a constant-velocity one, the status saying nothing of it.
    d = Daemon(tmp_path, "--no-learn", *SETTINGS)
    try:
        seen = []
        accepted = 0
        for source, centre in (("here", (-12.5, 2.5)), ("elsewhere", (5000.0, 5000.0))):
            # over 2000 persons predicted each: the judged blocks of 1000 include one of these alone
            frames = walker_frames(seed=7, n_persons=16, duration_s=20, centre=centre)
            accepted += len(frames)
            got, sub, _ = drive(d, {source: (frames, "application/json")}, pause_s=0.002)
            assert wait_until(lambda: d.status().frames_accepted == accepted)
            sub.undeclare()
            seen.append(d.status())
            assert ("stood on the map" in d.log_text()) is (source == "elsewhere")
        here, both = seen
        assert here.persons_predicted > 2000 and 0.8 * here.persons_predicted < here.persons_on_map
        assert both.persons_predicted > 2 * here.persons_predicted - 100 and both.persons_on_map == here.persons_on_map
        assert d.log_text().count("stood on the map") == 1  # once per streak
    finally:
        d.close()


def test_the_growth_pool_is_snapshot_and_pooled_again_at_the_next_start(tmp_path):
    """Observations pooled beyond the map, too few to grow, are kept with the snapshot at
    SIGTERM (the map itself learned nothing); the next start pools them again, and a few more
    grow a cluster there."""
    from laced import poolfile
    from laced.messages import PersonObservation, TrackFrame
    from laced.resources import default_map

    b = mapfile.load(default_map()).bounds_
    x0, y0 = 2.0 * ((b.xmax + 30.0) // 2.0) + 0.3, 2.0 * (b.ymin // 2.0) + 0.3  # inside one 2-m growth cell

    def frames(first: int, n: int) -> list:  # 10 persons walking slowly east, 10 Hz
        return [TrackFrame(stamp_s=1.7e9 + k / 10, persons=[
            PersonObservation(id=i, x_m=x0 + 0.02 * k, y_m=y0 + 0.1 * i) for i in range(10)]) for k in range(first, first + n)]

    d = Daemon(tmp_path, "--learn", *SETTINGS)
    try:
        drive(d, {"cam": (frames(0, 45), "application/json")})
        assert wait_until(lambda: d.status().frames_accepted == 45)
        status = d.status()
        assert 30 <= status.observations_pooled < 50 and status.map_version == d.first_status.map_version
        # The map fetched from the running daemon comes with its pool, for another daemon.
        fetched = tmp_path / "fetched.lace"
        r = runner.invoke(app, ["fetch-map", "--connect", d.endpoint, "-o", str(fetched)])
        assert r.exit_code == 0, r.output
        assert (f"wrote {fetched}: the lace map laced/default serves, version {status.map_version}, {status.map_clusters:,} "
                f"clusters, and {poolfile.pool_path(fetched)}: the {status.observations_pooled} observations it pooled") in " ".join(r.output.split())
        assert len(poolfile.load_beside(fetched)) == status.observations_pooled
        assert d.terminate(signal.SIGTERM)[0] == 0
    finally:
        d.close()
    (snap,) = d.state_dir.glob("snapshot-*.lace")
    kept = poolfile.load(poolfile.pool_path(snap))
    assert len(kept) == status.observations_pooled
    # Refined offline, the first run's recording gives a map with the same pool beside it,
    # which a daemon serving that map (no snapshot of its own) pools again. (A 2-s horizon
    # leaves the 4.5-s run predictions to score; the horizon changes nothing learned.)
    offline = tmp_path / "offline.lace"
    r = runner.invoke(app, ["replay", *map(str, d.recordings()), "--learn", "--save-map", str(offline),
                            "--set", "predict.horizon_s=2"])
    assert r.exit_code == 0, r.output
    assert f"and {poolfile.pool_path(offline)}: the {len(kept)} observations it pooled for growth" in r.output
    for name in ("t", "xy", "speed", "direction"):
        np.testing.assert_array_equal(getattr(poolfile.load(poolfile.pool_path(offline)), name), getattr(kept, name))
    (tmp_path / "offline").mkdir()
    served = Daemon(tmp_path / "offline", "--learn", *SETTINGS, "--map", str(offline))
    try:
        assert served.first_status.observations_pooled == len(kept)
        assert f"restored {len(kept)} of the {len(kept)} observations pooled for growth in {poolfile.pool_path(offline)}" in served.log_text()
        assert served.terminate(signal.SIGTERM)[0] == 0
    finally:
        served.close()
    # ... as does the one fetched from the running daemon.
    (tmp_path / "fetched").mkdir()
    served = Daemon(tmp_path / "fetched", "--learn", *SETTINGS, "--map", str(fetched))
    try:
        assert served.first_status.observations_pooled == len(kept)
        assert served.terminate(signal.SIGTERM)[0] == 0
    finally:
        served.close()
    again = Daemon(tmp_path, "--learn", *SETTINGS)
    try:
        assert again.first_status.observations_pooled == status.observations_pooled
        n = status.observations_pooled
        assert f"restored {n} of the {n} observations pooled for growth in {poolfile.pool_path(snap)}" in again.log_text()
        # 9 s: 3 to grow, and the rest to score predictions over the 6 s horizon in the replay
        got, _, _ = drive(again, {"cam": (frames(45, 90), "application/json")})
        assert wait_until(lambda: again.status().map_clusters == status.map_clusters + 1), again.log_text()
        assert wait_until(lambda: settled(again, 90, got["cam"]))
        assert again.terminate(signal.SIGTERM)[0] == 0
    finally:
        again.close()
    final = mapfile.load(snapshot_files(again.state_dir)[0])  # after the batch applied at stop
    # The second run's recording carries the pool it began with, so a replay that learns grows
    # the map as the daemon did and reproduces what it published; without the pool it does not.
    log_ = ReplayLog.read([again.recordings()[-1]])
    pool = log_.start_pool()
    assert len(pool) == n
    published = [data for _, data in got["cam"]]
    out = replay(log_, log_.start_maps(), config_for(log_), learn=True, keep_predictions=True, pool=pool)
    assert out.pool_restored == n and out.flushed > 0 and out.map_version_end == final.version_
    assert [p.json for p in out.predictions] == published
    flushed = out.flushed
    out = replay(log_, log_.start_maps(), config_for(log_), learn=True, keep_predictions=True)
    assert out.map_version_end < final.version_ and [p.json for p in out.predictions] != published
    # ... and the map it writes is the daemon's final snapshot (to the rounding of a map file's
    # sums read back: the recording carries the map as loaded, not the snapshot's own bytes).
    refined = tmp_path / "refined.lace"
    r = runner.invoke(app, ["replay", str(again.recordings()[-1]), "--learn", "--save-map", str(refined)])
    assert r.exit_code == 0, r.output
    assert (f"-> {final.version_} (learning on, {n} observations of its growth pool pooled again, the {flushed} "
            f"observations still queued applied at the end of the log)") in r.output
    assert f"wrote {refined}: the refined map, version {final.version_}" in r.output
    mine = mapfile.load(refined)
    assert (mine.version_, mine.n_clusters_) == (final.version_, final.n_clusters_) == (final.version_, status.map_clusters + 1)
    np.testing.assert_array_equal(mine.cluster_centers_, final.cluster_centers_)
    np.testing.assert_allclose(mine.laminar_, final.laminar_, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(mine.kl_, final.kl_, rtol=1e-12, atol=1e-15)
    # Its growth pool is the final snapshot's too: here none, all taken by the new cluster.
    assert not poolfile.pool_path(snapshot_files(again.state_dir)[0]).exists()
    assert not poolfile.pool_path(refined).exists() and "pooled for growth" not in r.output.split("wrote")[-1]
