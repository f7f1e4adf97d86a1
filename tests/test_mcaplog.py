import io
import json
import subprocess
import sys
from pathlib import Path

import jsonschema
import msgspec
import numpy as np
import pytest
from typer.testing import CliRunner

from laced import schemas
from laced.cli import app
from laced.datasets import load_tracks
from laced.errors import DataError
from laced.foxglove import scene_update
from laced.framing import frames_from_tracks, write_track_log
from laced.mcaplog import LogContents, read_log, read_track_frames
from laced.replay import ReplayLog
from laced.resources import sample_log
from laced.tracks import Tracks
from tests.test_cli import write_csv
from tests.synthetic import l_corridor_tracks

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()


def test_frames_interpolate_each_person_at_the_frame_times():
    tracks = Tracks(np.array([0.0, 1.0, 2.0, 0.5, 1.5]), np.array([1, 1, 1, 2, 2]),
                    np.array([[0, 0], [1, 0], [2, 0], [0, 0], [0, 2.0]]))
    frames = list(frames_from_tracks(tracks, rate_hz=4.0))
    assert [f.stamp_s for f in frames] == [k / 4 for k in range(9)]
    at_1 = {p.id: (p.x_m, p.y_m) for p in frames[4].persons}
    assert at_1 == {"1": (1.0, 0.0), "2": (0.0, 1.0)}
    assert [p.id for p in frames[0].persons] == ["1"]


def test_converter_tool_writes_a_log_that_reads_back(tmp_path):
    csv = write_csv(tmp_path / "c.csv", l_corridor_tracks(n_persons=5, seed=0))
    out = tmp_path / "c.mcap"
    r = subprocess.run([sys.executable, str(ROOT / "tools" / "csv_to_mcap.py"), str(csv), "-o", str(out), "--rate", "10"],
                       capture_output=True, text=True, check=True)
    assert "frames at 10 Hz from 5 persons" in r.stdout
    frames = read_track_frames(out)
    assert len(frames) > 300 and frames[0].source == "tracker"
    assert [f.sequence for f in frames] == list(range(len(frames)))
    raw = load_tracks([csv])
    assert abs(frames[0].frame.stamp_s - raw.t.min()) < 0.1


@pytest.mark.parametrize("arg, message", [
    (("--max-gap", "0"), "--max-gap must be positive and finite (s), got 0"),
    (("--rate", "inf"), "--rate must be positive and finite (Hz), got inf"),
])
def test_converter_refuses_a_rate_or_gap_that_leaves_one_frame(tmp_path, arg, message):
    csv = write_csv(tmp_path / "c.csv", l_corridor_tracks(n_persons=2, seed=0))
    r = subprocess.run([sys.executable, str(ROOT / "tools" / "csv_to_mcap.py"), str(csv), "-o", str(tmp_path / "c.mcap"), *arg],
                       capture_output=True, text=True)
    assert (r.returncode, r.stderr) == (2, f"csv_to_mcap: error: {message}\n")  # it wrote one frame
    assert not (tmp_path / "c.mcap").exists()


def test_log_schemas_are_the_wire_schemas_and_a_cut_file_reads_to_the_last_chunk(tmp_path):
    frames = list(frames_from_tracks(l_corridor_tracks(n_persons=8, seed=1), rate_hz=10.0))
    path = tmp_path / "x.mcap"
    n = write_track_log(frames, path, chunk_bytes=2048)
    full = read_track_frames(path)
    assert len(full) == n
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        (schema,) = summary.schemas.values()
        assert schema.encoding == "jsonschema" and schema.name == "laced.TrackFrame"
        assert json.loads(schema.data) == schemas.generate_one("laced.TrackFrame")
        assert {c.message_encoding for c in summary.channels.values()} == {"json"}
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    contents = LogContents({}, {})
    part = read_track_frames(cut, contents)
    assert contents.truncated and 0.4 * n < len(part) < 0.75 * n
    assert [f.frame for f in part] == [f.frame for f in full[: len(part)]]
    garbage = tmp_path / "g.mcap"
    garbage.write_bytes(b"not an mcap file at all")
    with pytest.raises(DataError, match="not a readable MCAP"):
        list(read_log(garbage))
    # cut just after its header (a recorder killed in its first moments): a cut recording
    # without frames, not another format (it said "not a readable MCAP file ()")
    header_end = 8 + 1 + 8 + int.from_bytes(data[9:17], "little")
    early = tmp_path / "early.mcap"
    early.write_bytes(data[: header_end + 5])
    contents = LogContents({}, {})
    assert read_track_frames(early, contents) == [] and contents.truncated
    with pytest.raises(DataError, match=r"early.mcap: no track frames in the log \(it ends early: cut short by a crash\?\)"):
        ReplayLog.read([early])


def test_eval_accepts_an_mcap_track_log():
    r = runner.invoke(app, ["eval", str(sample_log()), "--seeds", "1", "--samples", "2", "--horizon", "10"])
    assert r.exit_code == 0, r.output
    assert "LaCE-LHMP" in r.output and "windows" in r.output


def test_scene_update_is_valid_foxglove_json():
    frames = list(frames_from_tracks(l_corridor_tracks(n_persons=2, seed=1), rate_hz=1.0))
    tf = frames[5]
    import msgspec

    paths = np.array([[(1.0, 2.0), (2.0, 3.0)]])
    doc = json.loads(msgspec.json.encode(scene_update("cam", tf, [tf.persons[0].id], paths, [True], np.zeros((1, 4, 2)))))
    jsonschema.validate(doc, schemas.generate_one("foxglove.SceneUpdate"))
    entity = doc["entities"][0]
    assert entity["id"] == f"cam/{tf.persons[0].id}" and len(entity["lines"]) == 2
    assert entity["lines"][1]["points"][1] == {"x": 1.0, "y": 2.0, "z": 0.0}
    assert {"arrows", "cubes", "cylinders", "triangles", "texts", "models", "metadata"} <= set(entity)


def test_scene_stamps_carry_a_fraction_that_rounds_to_a_whole_second():
    from laced.foxglove import Time, stamp

    assert stamp(12345.9999999999) == Time(12346, 0)  # was Time(12345, 0): a second early
    assert stamp(1.5e9 + 0.25) == Time(1_500_000_000, 250_000_000)


def foxglove_reads(schema: dict, where: str = "$") -> None:
    """Raise unless Foxglove's JSON Schema reader takes ``schema`` (the rules of its
    parseJsonSchema, packages/mcap-support): every object, the root too, says "type": "object"
    and has "properties"; a field is a boolean, string, number, integer, object, an array of
    one of those, or a oneOf of numeric consts. No $ref, anyOf or null."""
    assert schema.get("type") == "object", f"{where}: expected type object, got {schema.get('type')!r}"
    assert isinstance(schema.get("properties"), dict), f"{where}: no properties"
    for name, field in schema["properties"].items():
        at = f"{where}.{name}"
        if isinstance(field.get("oneOf"), list):
            assert all(isinstance(a.get("const"), (int, float)) for a in field["oneOf"]), f"{at}: oneOf of non-numbers"
            continue
        if field.get("type") == "array":
            field, at = field.get("items", {}), at + "[]"
        if field.get("type") == "object":
            foxglove_reads(field, at)
        else:
            assert field.get("type") in ("boolean", "string", "number", "integer"), f"{at}: type {field.get('type')!r}"


def test_the_recorded_scene_channel_opens_in_foxglove_and_its_messages_match_its_schema(tmp_path):
    from mcap.reader import make_reader

    from laced.config import RecordSettings
    from laced.recorder import Recorder

    frames = list(frames_from_tracks(l_corridor_tracks(n_persons=3, seed=2), rate_hz=1.0))[4:8]
    rec = Recorder(RecordSettings(dir=str(tmp_path)), "test", {}).start()
    for i, tf in enumerate(frames):
        paths = np.full((1, 3, 2), float(i))
        rec.put("laced/default/scene", "foxglove.SceneUpdate", scene_update("cam", tf, [tf.persons[0].id], paths, [i % 2 == 0], np.ones((1, 4, 2))))
    rec.close(5.0)
    (path,) = rec.files
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        (schema,) = reader.get_summary().schemas.values()
        assert (schema.name, schema.encoding) == ("foxglove.SceneUpdate", "jsonschema")
        stored = json.loads(schema.data)
        foxglove_reads(stored)
        n = 0
        for _, channel, message in reader.iter_messages():
            assert channel.message_encoding == "json"
            jsonschema.validate(json.loads(message.data), stored)
            n += 1
    assert n == len(frames)


def test_a_tracker_restarted_in_the_log_gives_new_persons_to_scoring_and_eval():
    # A tracker runs 40 s, restarts with its clock 30 s behind and runs 40 s more; person 1
    # walks straight along x, then (the same id after the restart) along y. The daemon forgets
    # the source's persons at the restart; the ground truth and `laced eval`'s tracks of the log
    # must not interleave the two timelines (they did: CVM, exact on straight walks, scored 4.4 m).
    from laced import mapfile
    from laced.config import Config
    from laced.mcaplog import LoggedFrame, frames_to_tracks
    from laced.messages import PersonObservation, TrackFrame
    from laced.replay import replay
    from laced.resources import default_map
    from laced.tracks import resample

    def walk(t0, origin, v):
        return [TrackFrame(stamp_s=t0 + k / 5, persons=[PersonObservation(id=1, x_m=origin[0] + v[0] * k / 5,
                                                                          y_m=origin[1] + v[1] * k / 5)]) for k in range(200)]

    frames = walk(1.351e9, (-25.0, 2.5), (1.0, 0.0)) + walk(1.351e9 + 10, (-12.5, -10.0), (0.0, 1.0))
    logged = [LoggedFrame("cam", i, int(f.stamp_s * 1e9), f) for i, f in enumerate(frames)]
    out = replay(ReplayLog([], logged, LogContents({}, {})), {"lace": mapfile.load(default_map())}, Config(), learn=False)
    cvm = out.to_json()["methods"]["cvm"]
    assert max(cvm["ade"]) < 1e-6, cvm["ade"][:3]
    assert len(out.result.windows) == 2 * (200 - 5 - 20 * 5) and out.result.windows.n_persons == 2
    tracks, keys = frames_to_tracks(logged)
    assert keys == [("cam", "1", 0), ("cam", "1", 1)]
    seg = resample(tracks, 1.0, 1.5)
    assert seg.n_segments == 2
    for a, b, v in zip(seg.start[:-1], seg.start[1:], ([1.0, 0.0], [0.0, 1.0])):
        np.testing.assert_allclose(np.diff(seg.xy[a:b], axis=0), np.broadcast_to(v, (b - a - 1, 2)), atol=1e-6)


def _churning_sources(n: int) -> list:
    """The frames of ``n`` trackers in log order (log times = stamps), one starting every 5 s,
    each on for 30 s with one walker and then gone for good."""
    from laced.mcaplog import LoggedFrame
    from laced.messages import PersonObservation, TrackFrame

    t0, logged = 1.351e9, []
    for src in range(n):
        for k in range(30):
            t = t0 + 5.0 * src + k
            frame = TrackFrame(stamp_s=t, persons=[PersonObservation(id=1, x_m=-25.0 + 0.8 * k, y_m=2.5)])
            logged.append((int(t * 1e9), f"cam{src}", frame))
    logged.sort(key=lambda x: x[0])
    return [LoggedFrame(source, i, log_ns, frame) for i, (log_ns, source, frame) in enumerate(logged)]


def _published(frames, config) -> list[bytes]:
    """The prediction messages a replay of ``frames`` on the bundled map makes, learning off."""
    from laced import mapfile
    from laced.replay import replay
    from laced.resources import default_map

    maps = {"lace": mapfile.load(default_map())}
    out = replay(ReplayLog([], frames, LogContents({}, {})), maps, config, learn=False, keep_predictions=True)
    return [p.json for p in out.predictions]


def test_replay_forgets_silent_sources_as_the_daemon_does():
    # 70 trackers over a 6-minute log, each on for 30 s and then gone for good: the daemon never
    # holds more than 18 (it forgets a source silent for limits.source_idle_s), so its log
    # holds more than limits.max_sources (64) over time. Replay stopped at the 65th. Forgetting
    # changes no prediction: the persons of a silent source had timed out anyway.
    from laced.config import Config, with_overrides

    logged = _churning_sources(70)
    forgetting = _published(logged, Config())
    assert len(forgetting) == 70 * (30 - 1)  # every frame from each source's second on
    assert forgetting == _published(logged, with_overrides(Config(), {"limits.max_sources": 100}))


def test_replay_forgets_silent_sources_after_the_recording_host_s_clock_stepped_back():
    # The log times are the recording host's wall clock: stepped back 10 minutes (NTP), the next
    # idle check came 10 minutes of log time later, and the sources gone since piled up past
    # limits.max_sources ('more than 64 sources'); the daemon's monotonic clock never went back.
    from laced.config import Config, with_overrides
    from laced.mcaplog import LoggedFrame

    logged = _churning_sources(80)
    step_at = logged[0].log_time_ns + 50_000_000_000
    stepped = [LoggedFrame(f.source, f.sequence, f.log_time_ns - 600_000_000_000 * (f.log_time_ns >= step_at), f.frame)
               for f in logged]
    assert _published(stepped, Config()) == _published(logged, with_overrides(Config(), {"limits.max_sources": 100}))


def test_replay_takes_a_new_source_the_daemon_took_at_max_sources_between_two_idle_checks():
    # 63 trackers on all along, one ("old") heard once at the start, a new one 60.5 s later: the
    # daemon's idle check (every second, at moments of its own: say 60.2 s) forgot "old" and
    # took "new" as the 64th source. Replay checked at 60.0 s (not yet idle) and next at 61 s,
    # so "new" came as a 65th: 'more than 64 sources', and the log could not be replayed.
    from laced.config import Config, with_overrides
    from laced.mcaplog import LoggedFrame
    from laced.messages import PersonObservation, TrackFrame

    t0, timed = 1.351e9, []
    for t, src, k in [(0.0, "old", 0), *((float(k), f"cam{s}", k) for k in range(63) for s in range(63)),
                      *((60.5 + k, "new", k) for k in range(3))]:
        timed.append((t, src, TrackFrame(stamp_s=t0 + t, persons=[PersonObservation(id=1, x_m=-25.0 + 0.8 * k, y_m=2.5)])))
    timed.sort(key=lambda x: x[0])
    logged = [LoggedFrame(src, i, int((t0 + t) * 1e9), f) for i, (t, src, f) in enumerate(timed)]
    published = _published(logged, Config())
    assert len(published) == 63 * 62 + 2  # every frame from its source's second on
    assert published == _published(logged, with_overrides(Config(), {"limits.max_sources": 100}))


def test_a_log_that_gave_no_prediction_says_why_not_that_its_predictions_went_unobserved(tmp_path):
    # A 0.5 Hz tracker (every sample a new track) or frames without persons: replay said "no
    # person was observed for the 20 s after a prediction", of logs in which none was made.
    from laced.messages import PersonObservation, TrackFrame

    slow = [TrackFrame(stamp_s=1.4e9 + 2 * k, persons=[PersonObservation(id=1, x_m=-20 + 2.0 * k, y_m=2.0)])
            for k in range(40)]
    short = [TrackFrame(stamp_s=1.4e9 + 0.1 * k, persons=[PersonObservation(id=1, x_m=-20 + 0.1 * k, y_m=2.0)])
             for k in range(100)]
    empty = [TrackFrame(stamp_s=1.4e9 + 0.1 * k, persons=[]) for k in range(100)]
    for name, frames, message in [
        ("slow", slow, "no prediction in the log to score: no person in its 40 frames was tracked for the map's time "
                       "step (1 s) without a gap longer than predict.max_gap_s (1.5 s)"),
        ("empty", empty, "no prediction in the log to score: no person in its 100 frames was tracked"),
        ("short", short, "no prediction in the log could be scored: no person was observed for the 20 s after a "
                         "prediction (the horizon)"),
    ]:
        write_track_log(frames, tmp_path / f"{name}.mcap")
        r = runner.invoke(app, ["replay", str(tmp_path / f"{name}.mcap")])
        assert r.exit_code == 2 and message in " ".join(r.output.split()), (name, r.output)


def test_a_log_too_short_to_score_still_refines_the_map_save_map_writes(tmp_path):
    # A corridor whose persons are all in view for less than the horizon: replay --learn
    # --save-map failed "no prediction could be scored" and threw the refined map away.
    from laced import mapfile
    from laced.messages import PersonObservation, TrackFrame
    from laced.resources import default_map

    frames = [TrackFrame(stamp_s=1.4e9 + 0.1 * k, persons=[PersonObservation(id=1, x_m=-20 + 0.13 * k, y_m=2.0)])
              for k in range(100)]
    write_track_log(frames, tmp_path / "short.mcap")
    out = tmp_path / "refined.lace"
    r = runner.invoke(app, ["replay", str(tmp_path / "short.mcap"), "--learn", "--save-map", str(out), "--json", str(tmp_path / "r.json")])
    text = " ".join(r.output.split())
    assert r.exit_code == 0, r.output
    assert f"no prediction in the log could be scored: no person was observed for the 20 s after a prediction (the horizon); {tmp_path / 'r.json'} not written" in text
    assert "100 frames replayed, 0 predictions scored; map version 1 -> 2 (learning on, the 9 observations still queued" in text
    assert not (tmp_path / "r.json").exists()
    refined, served = mapfile.load(out), mapfile.load(default_map())
    assert refined.version_ == served.version_ + 1 and refined.n_seen_ == served.n_seen_ + 9


def test_a_replay_log_given_alone_is_one_file():
    # ReplayLog.read("log.mcap") read one "file" per character of the path.
    log_ = ReplayLog.read(str(sample_log()))
    assert log_.paths == [sample_log()]
    assert len(log_.frames) == len(ReplayLog.read([sample_log()]).frames) > 0
