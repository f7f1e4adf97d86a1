import logging
import time

import msgspec
from typer.testing import CliRunner

from laced.cli import app
from laced.config import RecordSettings
from laced.framing import write_track_log
from laced.mcaplog import LogContents, read_log, read_track_frames
from laced.messages import PersonObservation, TrackFrame
from laced.recorder import Recorder
from laced.resources import sample_log

runner = CliRunner()


def test_recorder_rotates_by_size_and_every_file_reads_back(tmp_path):
    settings = RecordSettings(dir=str(tmp_path), rotate_bytes=65_536, chunk_bytes=4096, flush_interval_s=0.05)
    rec = Recorder(settings, "test", {"config": "{}"}, start_map=b"map bytes").start()
    frames = [TrackFrame(stamp_s=1e9 + i, persons=[PersonObservation(id=str(j), x_m=j * 1.5 + i, y_m=-j * 0.7) for j in range(40)])
              for i in range(400)]
    for i, f in enumerate(frames):
        rec.put("laced/default/tracks/cam", "laced.TrackFrame", f, sequence=i, metadata={"source": "cam"})
        if i % 50 == 0:
            time.sleep(0.1)  # let the writer flush and rotate
    rec.close(5.0)
    assert rec.dropped == 0 and rec.written == len(frames)
    assert len(rec.files) >= 2
    got = []
    for i, path in enumerate(rec.files):
        contents = LogContents({}, {})
        got += [lf.frame for lf in read_track_frames(path, contents)]
        assert not contents.truncated and contents.metadata["laced"]["file_index"] == str(i)
        assert ("map.lace" in contents.attachments) == (i == 0)
    assert got == frames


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
    for i in range(600):
        rec.put("laced/default/tracks/cam", "laced.TrackFrame", frame, sequence=i)
        if i % 50 == 0:
            time.sleep(0.1)  # let the writer flush and rotate
    rec.close(5.0)
    assert len(rec.files) >= 4 and other.read_text() == "kept"
    left = sorted(tmp_path.glob("laced-*.mcap"))
    assert not any(p.exists() for p in old) and not rec.files[0].exists() and left[-1] == rec.files[-1]
    assert sum(p.stat().st_size for p in left[:-1]) <= 150_000  # the finished ones; the last on top
    assert "removed old recording" in caplog.text


def test_replaying_a_later_file_without_the_map_says_so(tmp_path):
    # Only the first file of a daemon's run carries the map it served (the older ones may be
    # gone, record.keep_bytes): a later file alone was scored on the bundled map, silently.
    from laced.config import Config
    from laced.resources import default_map

    served = "snapshot /var/lib/laced/snapshot-001797251054697-v000000009.lace"
    header = {"config": msgspec.json.encode(Config()).decode(), "map_source": served}
    settings = RecordSettings(dir=str(tmp_path), rotate_bytes=65_536, chunk_bytes=4096, flush_interval_s=0.05)
    rec = Recorder(settings, "test", header, start_map=default_map().read_bytes()).start()
    for i, lf in enumerate(list(read_track_frames(sample_log()))[2000:2400]):
        rec.put(f"laced/default/tracks/{lf.source}", "laced.TrackFrame", lf.frame, sequence=i, metadata={"source": lf.source})
        if i % 20 == 0:
            time.sleep(0.06)  # let the writer flush and rotate
    rec.close(5.0)
    assert len(rec.files) >= 2  # the first rotates at once: it holds the map
    r = runner.invoke(app, ["replay", str(rec.files[1])])
    assert r.exit_code == 0, r.output
    assert "no map attached" in r.output and served in r.output and "--map" in r.output
    r = runner.invoke(app, ["replay", *map(str, rec.files[:2])])
    assert r.exit_code == 0 and "no map attached" not in r.output, r.output


def test_demo_runs_the_daemon_on_a_log_and_leaves_a_replayable_recording(tmp_path):
    frames = [lf.frame for lf in read_track_frames(sample_log())][2000:2600]
    small = tmp_path / "small.mcap"
    write_track_log(frames, small)
    out = tmp_path / "demo"
    r = runner.invoke(app, ["demo", "--log", str(small), "--speed", "100", "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert "recorded " in r.output and "laced replay" in r.output and "0 dropped" in r.output
    (rec,) = sorted((out / "recordings").glob("*.mcap"))
    recorded = [lf.frame for lf in read_track_frames(rec)]
    assert recorded == frames  # every frame went over Zenoh, through the daemon and into the log
    kinds = {m.schema for m in read_log(rec)}
    assert {"laced.TrackFrame", "laced.PredictionFrame", "foxglove.SceneUpdate"} <= kinds
    assert list((out / "state").glob("snapshot-*.lace"))
