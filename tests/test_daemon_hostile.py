"""Hostile input into the real daemon, between good frames: every bad frame is rejected, counted by
reason and logged once per reason with its key and field; the good frames are predicted exactly as
if the bad ones had never been sent, and the map learns from the good frames only."""

import json
import math
import re
import signal
import time
from collections import Counter

import msgspec
import numpy as np
import pytest

from laced import mapfile
from laced.config import load_config
from laced.messages import PersonObservation, TrackFrame
from laced.pipeline import Pipeline
from laced.resources import default_map
from tests.daemon_proc import Daemon, settled, wait_until
from tests.walkers import walker_frames

LIMITS = ["--set", "limits.max_payload_bytes=65536", "--set", "limits.max_persons_per_frame=50"]
SETTINGS = ["--learn", "--set", "learn.batch_observations=50", "--set", "predict.horizon_s=5",
            "--set", "predict.samples=2", *LIMITS]
OVERRIDES = {"learn.enabled": True, "learn.batch_observations": 50, "predict.horizon_s": 5.0, "predict.samples": 2,
             "limits.max_payload_bytes": 65536, "limits.max_persons_per_frame": 50, "limits.max_frames_per_s": 1000.0}
JSON, MSGPACK = "application/json", "application/msgpack"


def person(x=-12.0, y=2.0, pid=1, **extra):
    return {"id": pid, "x_m": x, "y_m": y, **extra}


def hostile(stamp: float, base: str):
    """(key, payload, encoding, reason, field) of each kind of bad frame; ``stamp`` lies between
    the good frames around it, so only the defect itself can be the reason."""
    j = lambda obj: json.dumps(obj).encode()  # noqa: E731  (json.dumps writes NaN and Infinity as Python does)
    m = msgspec.msgpack.encode
    ok = {"stamp_s": stamp, "persons": [person()]}
    return [
        (f"{base}/cam", b"\x00\xff{not json", JSON, "malformed", "payload"),
        (f"{base}/cam", j({"stamp_s": stamp, "persons": [person(x="left")]}), JSON, "wrong_type", "$.persons[0].x_m"),
        (f"{base}/cam", j({"stamp_s": "now", "persons": []}), JSON, "wrong_type", "$.stamp_s"),
        (f"{base}/cam", j({"persons": [person()]}), JSON, "missing_field", "$.stamp_s"),
        (f"{base}/cam", j({"stamp_s": stamp, "persons": [{"id": 1, "x_m": 0.0}]}), JSON, "missing_field", "$.persons[0].y_m"),
        (f"{base}/cam", j({**ok, "confidence": 0.9}), JSON, "unknown_field", "$.confidence"),
        (f"{base}/cam", j({"stamp_s": stamp, "persons": [person(z_m=1.7)]}), JSON, "unknown_field", "$.persons[0].z_m"),
        (f"{base}/cam", j({"stamp_s": stamp, "persons": [person(x=math.nan)]}), JSON, "non_finite", "$.persons[0].x_m"),
        (f"{base}/cam", j({"stamp_s": stamp, "persons": [person(y=math.inf)]}), JSON, "non_finite", "$.persons[0].y_m"),
        (f"{base}/cam", b'{"stamp_s": %r, "persons": [{"id": 1, "x_m": 1e999, "y_m": 0}]}' % stamp, JSON,
         "non_finite", "$.persons[0].x_m"),
        (f"{base}/cam", m({"stamp_s": stamp, "persons": [person(x=math.nan)]}), MSGPACK, "non_finite", "$.persons[0].x_m"),
        (f"{base}/cam", m({"stamp_s": stamp, "persons": [person(y=-math.inf)]}), MSGPACK, "non_finite", "$.persons[0].y_m"),
        (f"{base}/cam", m({"stamp_s": math.inf, "persons": [person()]}), MSGPACK, "non_finite", "$.stamp_s"),
        (f"{base}/cam", j({"stamp_s": stamp, "persons": [person(x=1e12)]}), JSON, "out_of_range", "$.persons[0].x_m"),
        (f"{base}/cam", j({"stamp_s": stamp, "persons": [person(pid="x" * 500)]}), JSON, "out_of_range", "$.persons[0].id"),
        # an integer id becomes its decimal string, bounded as a string id is (else the recording
        # holds a frame that does not decode again)
        (f"{base}/cam", j({"stamp_s": stamp, "persons": [person(pid=10 ** 130)]}), JSON, "out_of_range", "$.persons[0].id"),
        (f"{base}/cam", j({"stamp_s": stamp, "persons": [person(pid=i) for i in range(2000)]}), JSON,
         "payload_too_large", "payload"),
        (f"{base}/cam", j({"stamp_s": stamp, "persons": [person(pid=i) for i in range(60)]}), JSON,
         "too_many_persons", "$.persons"),
        # positions in a tracker's odom frame, taken as map positions, would be learned from
        (f"{base}/cam", j({"stamp_s": stamp, "frame_id": "odom", "persons": [person()]}), JSON, "wrong_frame", "$.frame_id"),
        (f"{base}/cam", j({"stamp_s": stamp - 5.0, "persons": [person()]}), JSON, "out_of_order", "$.stamp_s"),
        (f"{base}/cam", j({"stamp_s": time.time() + 1e6, "persons": [person()]}), JSON, "stamp_in_future", "$.stamp_s"),
        (f"{base}/cam", j({"stamp_s": 1000.0, "persons": [person()]}), JSON, "stamp_too_old", "$.stamp_s"),
        (f"{base}/cam", j(ok), "image/png", "unknown_encoding", "encoding"),
        (f"{base}/cam", j(ok), "application/cbor", "unknown_encoding", "encoding"),
        (f"{base}/cam/left", j(ok), JSON, "bad_key", "key"),
        (f"{base}/bad cam", j(ok), JSON, "bad_key", "key"),
        (base, j(ok), JSON, "bad_key", "key"),
    ]


@pytest.fixture(scope="module")
def hostile_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("hostile")
    d = Daemon(tmp, *SETTINGS)
    try:
        base = d.keys.base + "/tracks"
        good = walker_frames(seed=7, n_persons=10, duration_s=22)  # a bad frame every 4th: each kind twice
        # one accepted frame carries a person twice (a ghost 30 m away): that person is dropped
        k = 60
        p0 = good[k].persons[0]
        good[k] = TrackFrame(good[k].stamp_s, [*good[k].persons, PersonObservation(p0.id, p0.x_m + 30, p0.y_m)])
        received = []
        sub = d.session.declare_subscriber(d.keys.predictions_all, lambda s: received.append(s.payload.to_bytes()))
        pub = d.session.declare_publisher(d.keys.tracks("cam"))
        assert wait_until(lambda: pub.matching_status.matching)
        time.sleep(0.5)
        sent = Counter()
        expected_fields = {}
        for i, frame in enumerate(good):
            pub.put(msgspec.json.encode(frame), encoding=JSON)
            if i % 4 == 3 and i + 1 < len(good):
                # each kind twice over the run, between two good frames
                bad = hostile((frame.stamp_s + good[i + 1].stamp_s) / 2, base)
                key, payload, enc, reason, field = bad[(i // 4) % len(bad)]
                d.session.put(key, payload, encoding=enc)
                sent[reason] += 1
                expected_fields.setdefault(reason, set()).add(field)
            time.sleep(0.004)
        assert wait_until(lambda: d.status().frames_in == len(good) + sum(sent.values()), 15)
        assert wait_until(lambda: settled(d, len(good), received), 15)
        status = d.status()
        map_bytes = [r.ok.payload.to_bytes() for r in d.session.get(d.keys.map + "?format=lace", timeout=10) if r.ok]
        sub.undeclare()
        code, _ = d.terminate(signal.SIGTERM)
        yield dict(d=d, good=good, sent=sent, fields=expected_fields, received=received, status=status,
                   served_map=mapfile.from_bytes(map_bytes[0]), code=code, twice=p0.id)
    finally:
        d.close()


def test_every_kind_of_bad_frame_was_sent_twice(hostile_run):
    kinds = {reason for *_, reason, _ in hostile(1.4e9, "b")}
    assert set(hostile_run["sent"]) == kinds
    assert all(n >= 2 for n in hostile_run["sent"].values()), hostile_run["sent"]


def test_each_rejection_is_counted_by_reason(hostile_run):
    s = hostile_run["status"]
    expected = dict(hostile_run["sent"])
    expected["person_duplicate_person"] = 2
    assert s.rejected == expected
    assert s.frames_dropped == 0 and hostile_run["code"] == 0


def test_each_reason_is_logged_once_per_interval_with_key_and_field(hostile_run):
    text = hostile_run["d"].log_text()
    lines = re.findall(r"rejected \((\w+)\) (\S+(?: cam)?): (\S+): (.*)", text)
    by_reason = Counter(reason for reason, *_ in lines)
    assert by_reason == Counter({r: 1 for r in [*hostile_run["sent"], "person_duplicate_person"]}), lines
    for reason, key, field, message in lines:
        assert key.startswith("laced/default/tracks"), (reason, key)
        if reason in hostile_run["fields"]:
            assert field in hostile_run["fields"][reason], (reason, field, message)
    # a person refused inside an accepted frame is named by its entry and id (it said
    # "$.persons: 2 in the frame at ...", leaving the tracker's engineer to guess whom)
    (line,) = [(field, message) for reason, _, field, message in lines if reason == "person_duplicate_person"]
    assert line[0] == "$.persons[0].id" and line[1].startswith(f"{hostile_run['twice']!r} (the first of 2 in the frame at ")
    assert "listed more than once" in line[1]
    assert "Traceback" not in text and "worker error" not in text


def test_good_frames_are_predicted_as_if_the_bad_ones_were_never_sent(hostile_run):
    # The same good frames through the daemon's own pipeline, in this process: identical
    # predictions, byte for byte (frame numbers count accepted frames only).
    cfg = load_config(None, OVERRIDES)
    pipeline = Pipeline({"lace": mapfile.load(default_map())}, cfg)
    published = []
    for i, frame in enumerate(hostile_run["good"]):
        out = pipeline.process("cam", frame, i)
        if out.outgoing is not None:
            published.append(out.outgoing.json)
        pipeline.learn(out.observations)
    assert hostile_run["received"] == published and len(published) > 100
    # ...and the map learned exactly what the good frames hold: nothing else reached it
    served, reference = hostile_run["served_map"], pipeline.lace_map
    assert served.version_ == reference.version_ == hostile_run["status"].map_version > 1
    assert served.n_seen_ == reference.n_seen_ and served.n_clusters_ == reference.n_clusters_
    # (the map file re-derives the laminar components: equal to rounding)
    np.testing.assert_allclose(served.laminar_, reference.laminar_, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(served.n_obs_, reference.n_obs_, rtol=1e-12)
    assert (served.t_min_, served.t_max_) == (reference.t_min_, reference.t_max_)
    assert np.abs(served.cluster_centers_).max() < 1e3


def test_the_recording_holds_the_accepted_frames_only(hostile_run):
    from laced.replay import ReplayLog

    (rec,) = hostile_run["d"].recordings()
    assert [lf.frame for lf in ReplayLog.read([rec]).frames] == hostile_run["good"]
