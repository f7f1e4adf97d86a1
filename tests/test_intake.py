"""The admission checks of track frames, in-process (the daemon tests send the same through Zenoh)."""

import logging

import msgspec
import pytest

from laced.config import Limits
from laced.intake import PERSON_REASONS, REASONS, Intake, Rejection, RejectionLog
from laced.keys import Keys

KEY = "laced/default/tracks/cam"
NOW = 1.7e9


def frame(stamp: float, n: int = 1) -> bytes:
    return msgspec.json.encode({"stamp_s": stamp, "persons": [{"id": i, "x_m": 1.0, "y_m": 2.0} for i in range(n)]})


def admit(intake, payload, key=KEY, t=0.0, encoding="application/json", now=NOW):
    return intake.admit(key, payload, len(payload), encoding, now, t)


def test_rate_limit_is_a_token_bucket_per_source():
    intake = Intake(Keys(), Limits(max_frames_per_s=10))
    results = [admit(intake, frame(NOW + i * 0.001), t=i * 0.001) for i in range(15)]
    # a burst of one second's worth passes, then one frame per 0.1 s
    assert [isinstance(r, Rejection) for r in results] == [False] * 10 + [True] * 5
    assert results[-1].reason == "rate_limit"
    assert not isinstance(admit(intake, frame(NOW + 1), t=0.3), Rejection)
    # another source has its own bucket
    assert not isinstance(admit(intake, frame(NOW), key=KEY + "2", t=0.3), Rejection)


def test_sources_are_bounded_and_silent_ones_forgotten():
    intake = Intake(Keys(), Limits(max_sources=2, source_idle_s=5))
    for i, src in enumerate(["a", "b"]):
        assert not isinstance(admit(intake, frame(NOW), key=f"laced/default/tracks/{src}", t=i), Rejection)
    r = admit(intake, frame(NOW), key="laced/default/tracks/c", t=2)
    assert r.reason == "too_many_sources"
    assert intake.forget_idle(5.5) == ["a"] and intake.sources == ["b"]
    assert not isinstance(admit(intake, frame(NOW), key="laced/default/tracks/c", t=6), Rejection)


def test_keys_are_checked_once_and_remembered_within_a_bound():
    from laced.intake import KEYS_REMEMBERED_PER_SOURCE

    intake = Intake(Keys(), Limits(max_sources=2, max_frames_per_s=1e6, source_idle_s=1e-9))
    bad = admit(intake, frame(NOW), key="laced/default/tracks/a*b")
    assert bad.reason == "bad_key" and admit(intake, frame(NOW), key="laced/default/tracks/a*b").reason == "bad_key"
    assert admit(intake, frame(NOW), key="laced/other/tracks/cam").reason == "bad_key"
    for i in range(50):  # a flood of new valid keys, each source forgotten before the next
        intake.forget_idle(i + 0.5)
        r = admit(intake, frame(NOW + i), key=f"laced/default/tracks/s{i}", t=i + 1.0)
        assert r.source == f"s{i}", r
        assert len(intake._key_sources) <= KEYS_REMEMBERED_PER_SOURCE * 2
    assert admit(intake, frame(NOW + 60), key="laced/default/tracks/s49", t=51.0).source == "s49"


def test_stamp_window_around_the_host_clock():
    intake = Intake(Keys(), Limits(max_stamp_age_s=60, max_stamp_ahead_s=10))
    assert admit(intake, frame(NOW - 61)).reason == "stamp_too_old"
    assert admit(intake, frame(NOW + 11)).reason == "stamp_in_future"
    # stamps in a finer unit than seconds say so (ROS 2 and C++ clocks count nanoseconds)
    for scale, unit in [(1e3, "milliseconds"), (1e6, "microseconds"), (1e9, "nanoseconds")]:
        r = admit(intake, frame(NOW * scale))
        assert r.reason == "stamp_in_future" and r.message.endswith(f"(limits.max_stamp_ahead_s 10): {unit} rather than seconds?")
    assert admit(intake, frame(NOW + 11)).message.endswith("(limits.max_stamp_ahead_s 10)")
    assert admit(intake, frame(5e8)).reason == "stamp_too_old"  # before limits.min_stamp_s
    source, f, restarted = admit(intake, frame(NOW - 59))
    assert source == "cam" and f.stamp_s == NOW - 59 and not restarted
    assert admit(intake, frame(NOW - 59)).reason == "out_of_order"
    # the default: no age limit, so recorded logs replay
    assert not isinstance(admit(Intake(Keys(), Limits()), frame(1.35e9)), Rejection)


def test_a_source_that_stays_behind_its_past_starts_over():
    intake = Intake(Keys(), Limits(restart_after_s=2.0))
    assert admit(intake, frame(NOW), t=0.0).restarted is False
    # One frame out of order among good ones is dropped and changes nothing.
    assert admit(intake, frame(NOW - 5), t=0.1).reason == "out_of_order"
    assert admit(intake, frame(NOW + 0.2), t=0.2).restarted is False
    assert admit(intake, frame(NOW - 5), t=3.0).reason == "out_of_order"  # 2.8 s later: a new episode
    # A tracker restarted (or a log replayed again): refused for restart_after_s, then accepted.
    late = [admit(intake, frame(NOW - 100 + k * 0.125), t=3.0 + k * 0.125) for k in range(1, 21)]
    refused = [isinstance(r, Rejection) for r in late]
    assert refused == [True] * 15 + [False] * 5  # 2 s from t = 3.0, the first frame behind
    assert [r.restarted for r in late[15:]] == [True] + [False] * 4
    assert late[-1].frame.stamp_s == NOW - 100 + 2.5

def test_a_source_repeating_its_last_stamp_is_not_taken_as_restarted():
    # A stalled tracker republishing its last frame (the same stamp) for restart_after_s was
    # taken as gone back in time: every 2 s its persons were forgotten and the repeat admitted.
    intake = Intake(Keys(), Limits(restart_after_s=2.0))
    assert admit(intake, frame(NOW), t=0.0).restarted is False
    repeats = [admit(intake, frame(NOW), t=0.1 * k) for k in range(1, 60)]
    assert {r.reason for r in repeats} == {"out_of_order"}
    assert admit(intake, frame(NOW + 6.0), t=6.0).restarted is False


def test_oversized_payloads_are_rejected_without_being_read():
    intake = Intake(Keys(), Limits(max_payload_bytes=1000))
    r = intake.admit(KEY, None, 5000, "application/json", NOW, 0.0)
    assert r == Rejection("payload_too_large", "payload", "5000 bytes > limits.max_payload_bytes 1000")


def test_msgpack_and_the_default_zenoh_encodings_are_read():
    intake = Intake(Keys(), Limits())
    body = {"stamp_s": NOW, "persons": [{"id": 1, "x_m": 0.0, "y_m": 0.0}]}
    assert admit(intake, msgspec.msgpack.encode(body), encoding="application/msgpack")[1].persons[0].id == "1"
    body["stamp_s"] += 1
    assert admit(intake, msgspec.json.encode(body), encoding="zenoh/bytes")[1].stamp_s == NOW + 1
    body["stamp_s"] += 1
    assert admit(intake, msgspec.json.encode(body), encoding="application/msgpack").reason == "malformed"


def test_every_reason_is_documented():
    assert set(REASONS) >= {"bad_key", "malformed", "non_finite", "out_of_order", "internal_error"}
    assert all(r.startswith("person_") for r in PERSON_REASONS)


def test_rejection_log_once_per_reason_per_interval(caplog):
    t = [0.0]
    rl = RejectionLog(60.0, clock=lambda: t[0])
    with caplog.at_level(logging.WARNING, logger="laced.intake"):
        assert rl.add("malformed", "k: payload: junk")
        assert not rl.add("malformed", "k: payload: junk again")
        assert rl.add("wrong_type", "k: $.x: str")
        t[0] = 61.0
        assert rl.add("malformed", "k: payload: later", 3)
    lines = [r.getMessage() for r in caplog.records]
    assert lines == ["rejected (malformed) k: payload: junk", "rejected (wrong_type) k: $.x: str",
                     "rejected (malformed) k: payload: later (1 more since the last report)"]
    assert rl.counts == {"malformed": 5, "wrong_type": 1} and rl.last == "malformed: k: payload: later"


def test_a_huge_value_is_quoted_in_a_bounded_log_line_and_status(caplog):
    # a tracker's 900 kB frame_id (or unknown field name, or key) must not become a 900 kB log
    # line, nor make every status reply that long
    payload = msgspec.json.encode({"stamp_s": NOW, "frame_id": "f" * 900_000, "persons": []})
    r = admit(Intake(Keys(), Limits()), payload)
    assert (r.reason, r.field) == ("out_of_range", "$.frame_id")
    rl = RejectionLog(60.0)
    with caplog.at_level(logging.WARNING, logger="laced.intake"):
        rl.add(r.reason, r.detail(KEY))
    (line,) = [rec.getMessage() for rec in caplog.records]
    assert line.startswith(f"rejected (out_of_range) {KEY}: $.frame_id: 'fff") and line.endswith(" characters)")
    assert len(line) < 500 and len(rl.last) < 500


@pytest.mark.parametrize("payload, reason, field", [
    (b'{"stamp_s": 1.7e9, "persons": [{"id": 1, "x_m": NaN, "y_m": 0}]}', "non_finite", "$.persons[0].x_m"),
    (b'{"stamp_s": 1.7e9, "persons": [{"id": 1, "x_m": 0, "y_m": -Infinity}]}', "non_finite", "$.persons[0].y_m"),
    (b'{"stamp_s": 1.7e9, "persons": [{"id": true, "x_m": 0, "y_m": 0}]}', "wrong_type", "$.persons[0].id"),
    (b'{"stamp_s": 1.7e9, "persons": {}}', "wrong_type", "$.persons"),
    (b'{"stamp_s": -1, "persons": []}', "out_of_range", "$.stamp_s"),
    (b'{"stamp_s": 1.7e9, "persons": [{"id": "", "x_m": 0, "y_m": 0}]}', "out_of_range", "$.persons[0].id"),
    (b'{"stamp_s": 1.7e9, "persons": [{"id": 1%s, "x_m": 0, "y_m": 0}]}' % (b"0" * 128), "out_of_range", "$.persons[0].id"),
    (b'{"stamp_s": 1.7e9, "persons": [{"id": 1%s, "x_m": 0, "y_m": 0}]}' % (b"0" * 5000), "out_of_range", "$.persons[0].id"),
    (msgspec.msgpack.encode({"stamp_s": float("inf"), "persons": []}), "non_finite", "$.stamp_s"),
    (b'[1, 2', "malformed", "payload"),
    (b'', "malformed", "payload"),
])
def test_decode_errors_get_a_reason_and_the_field(payload, reason, field):
    encoding = "application/json" if payload[:1] in (b"{", b"[", b"") else "application/msgpack"
    r = admit(Intake(Keys(), Limits()), payload, encoding=encoding)
    assert (r.reason, r.field) == (reason, field), r


def test_an_integer_id_is_bounded_as_its_string_is():
    ok = admit(Intake(Keys(), Limits()), b'{"stamp_s": 1.7e9, "persons": [{"id": 1%s, "x_m": 0, "y_m": 0}]}' % (b"0" * 127))
    source, f, _ = ok
    # what the recorder writes decodes again as a TrackFrame
    assert msgspec.json.decode(msgspec.json.encode(f), type=type(f)) == f and len(f.persons[0].id) == 128


def test_every_reason_is_in_the_deploy_readme():
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "deploy" / "README.md").read_text()
    missing = [r for r in [*REASONS, *PERSON_REASONS] if f"| `{r}` |" not in text]
    assert not missing, f"deploy/README.md lacks rows for {missing}"


def test_frames_in_another_coordinate_frame_than_the_maps_are_rejected():
    # Positions in a tracker's odom frame would be predicted, and learned from, as map positions.
    def in_frame(frame_id: str, stamp: float) -> bytes:
        return msgspec.json.encode({"stamp_s": stamp, "frame_id": frame_id, "persons": [{"id": 1, "x_m": 1.0, "y_m": 2.0}]})

    intake = Intake(Keys(), Limits())
    r = admit(intake, in_frame("odom", NOW))
    assert (r.reason, r.field) == ("wrong_frame", "$.frame_id") and "'odom', not the maps' frame 'map'" in r.message
    assert admit(intake, in_frame("map", NOW + 1)).frame.frame_id == "map"
    assert admit(intake, in_frame("/map", NOW + 2)).frame.frame_id == "/map"  # ROS 1 style, as tf2 reads it
    world = Intake(Keys(), Limits(), frame_id="world")
    assert admit(world, frame(NOW)).reason == "wrong_frame"  # a frame without frame_id is in "map"
    assert not isinstance(admit(world, in_frame("world", NOW + 1)), Rejection)
