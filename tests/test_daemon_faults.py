"""Faults the daemon must live through, each provoked for real on the real `laced serve`:
kill -9 while learning and recording, corrupt and cut snapshots, the tracker and the Zenoh
router restarting, the recording folder full or unwritable, the state folder unwritable."""

import os
import queue
import re
import signal
import socket
import subprocess
import sys
import threading
import time

import msgspec
import numpy as np
import pytest
import zenoh
from typer.testing import CliRunner

from laced import mapfile
from laced.cli import app
from laced.client import track_frame
from laced.messages import PredictionFrame, TrackFrame
from laced.replay import ReplayLog, config_for, replay
from tests.daemon_proc import Daemon, seed_snapshots, wait_until
from tests.faults import immutable, in_private_mount, seen_by
from tests.netutil import free_port, laced_command, router_process
from tests.walkers import walker_frames

SETTINGS = ("--set", "predict.horizon_s=4", "--set", "predict.samples=2")
LEARN = ("--learn", "--set", "learn.batch_observations=20")
runner = CliRunner()


class Feeder:
    """Publishes frames on one source from a thread, at a steady pace, remembering when each went."""

    def __init__(self, d: Daemon, frames: list[TrackFrame], source: str = "cam", pause_s: float = 0.01):
        self.pub = d.session.declare_publisher(d.keys.tracks(source))
        assert wait_until(lambda: self.pub.matching_status.matching)
        self.frames, self.pause_s = frames, pause_s
        self.sent: list[tuple[float, float]] = []  # (monotonic time, stamp)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        for f in self.frames:
            if self._stop.is_set():
                return
            self.pub.put(msgspec.json.encode(f), encoding="application/json")
            self.sent.append((time.monotonic(), f.stamp_s))
            time.sleep(self.pause_s)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(10)


def later(frames: list[TrackFrame], after_s: float) -> list[TrackFrame]:
    """The same walks, stamped from ``after_s`` on."""
    shift = after_s - frames[0].stamp_s + 1.0
    return [TrackFrame(f.stamp_s + shift, f.persons) for f in frames]


def test_kill_9_while_learning_and_recording_then_restart_from_the_newest_valid_snapshot(tmp_path):
    args = (*LEARN, *SETTINGS, "--set", "snapshot.interval_s=0.3", "--set", "record.flush_interval_s=0.2")
    d = Daemon(tmp_path, *args)
    try:
        frames = walker_frames(seed=11, n_persons=15, duration_s=60)
        first_feed = Feeder(d, frames)
        assert wait_until(lambda: d.status().snapshots_written >= 3, 20)
        time.sleep(0.3)
        d.proc.send_signal(signal.SIGKILL)  # mid-stream: frames, learning, snapshots all in flight
        t_kill = time.monotonic()
        assert d.proc.wait(5) == -signal.SIGKILL
        first_feed.stop()
    finally:
        d.close()

    snapshots = sorted(d.state_dir.glob("snapshot-*.lace"))
    newest = snapshots[-1]
    newest_version = mapfile.load(newest).version_
    assert newest_version > 1
    # disk trouble on top: a newer snapshot cut in half and an empty one must be skipped
    cut = d.state_dir / "snapshot-999999999999998-v000999998.lace"
    cut.write_bytes(newest.read_bytes()[: newest.stat().st_size // 2])
    (d.state_dir / "snapshot-999999999999999-v000999999.lace").write_bytes(b"")
    half_written = d.state_dir / f".{newest.name}.x1y2.tmp"  # what a kill during a save leaves
    half_written.write_bytes(b"PK")

    d2 = Daemon(tmp_path, *args)
    try:
        first = d2.first_status
        assert first.map_source == f"snapshot {newest}" and first.map_version == newest_version
        log = d2.log_text()
        assert log.count("skipping snapshot") == 2 and "v000999998" in log and "v000999999" in log
        assert not half_written.exists()
        # learning goes on from there
        feeder = Feeder(d2, later(frames[:150], frames[-1].stamp_s))
        assert wait_until(lambda: d2.status().map_version > newest_version and d2.status().frames_accepted == 150, 20)
        feeder.stop()
        assert d2.terminate(signal.SIGTERM)[0] == 0
    finally:
        d2.close()

    killed, clean = d2.recordings()
    # the killed file holds every frame that was sent a second before the kill, and replays
    killed_log = ReplayLog.read([killed])
    assert killed_log.contents.truncated  # no summary: it ends where the kill cut it
    stamps = {lf.frame.stamp_s for lf in killed_log.frames}
    assert {s for t, s in first_feed.sent if t < t_kill - 1.0} <= stamps
    for path in (killed, clean):
        r = runner.invoke(app, ["replay", str(path)])
        assert r.exit_code == 0, r.output
        assert "LaCE-LHMP" in r.output



class Predictions:
    """The predictions of one source as they arrive: (arrival monotonic time, frame stamp)."""

    def __init__(self, session, key: str):
        self.got: queue.Queue = queue.Queue()
        self.raw: list[bytes] = []  # every payload, in order
        decoder = msgspec.json.Decoder(PredictionFrame)

        def on_sample(s) -> None:
            self.raw.append(s.payload.to_bytes())
            self.got.put((time.monotonic(), decoder.decode(self.raw[-1]).stamp_s))

        self.sub = session.declare_subscriber(key, on_sample)

    def first_after(self, stamp_s: float, timeout_s: float) -> float | None:
        """Seconds until a prediction of a frame stamped after ``stamp_s`` arrives, or None."""
        t0 = deadline = time.monotonic()
        deadline += timeout_s
        while (left := deadline - time.monotonic()) > 0:
            try:
                t, stamp = self.got.get(timeout=left)
            except queue.Empty:
                return None
            if stamp > stamp_s:
                return t - t0
        return None


def tracker(endpoint: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "tests.tracker", endpoint, "cam"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def test_snapshots_named_later_than_the_clock_never_make_the_daemon_delete_its_newest(tmp_path):
    # Snapshots bearing later names than this host's clock: written while the clock ran ahead
    # (then stepped back by NTP), two of them corrupt. The snapshot the daemon writes now must
    # outrank them all: kept by the rotation and loaded at the next start.
    state = tmp_path / "state"
    seed_snapshots(state, ("snapshot-999999999999990-v000000005.lace", 5),
                   {"snapshot-999999999999991-v000000006.lace": b"PK\x03\x04 cut short",
                    "snapshot-999999999999992-v000000007.lace": b""})
    d = Daemon(tmp_path, *LEARN, *SETTINGS)
    try:
        assert d.first_status.map_version == 5 and d.first_status.map_source.endswith("v000000005.lace")
        serving_on(d, walker_frames(seed=21, n_persons=8, duration_s=15))
        learned = d.status().map_version
        assert learned > 5
        assert d.terminate(signal.SIGTERM)[0] == 0
    finally:
        d.close()
    names = sorted(p.name for p in state.glob("snapshot-*.lace"))
    assert len(names) == 3 and names[-1].startswith("snapshot-999999999999993-")  # snapshot.keep
    assert mapfile.load(state / names[-1]).version_ >= learned
    d2 = Daemon(tmp_path, *LEARN, *SETTINGS)
    try:
        assert d2.first_status.map_source == f"snapshot {state / names[-1]}" and d2.first_status.map_version >= learned
    finally:
        d2.close()


def test_a_copy_kept_in_the_state_folder_under_another_name_is_left_alone(tmp_path):
    # An operator's copy (named after what it is) sorted after every stamped name: loaded at
    # every start over the newest snapshot, and the rotation kept it and deleted real ones.
    state = tmp_path / "state"
    newest = seed_snapshots(state, ("snapshot-001700000000000-v000000005.lace", 5), {})
    copy = state / "snapshot-before-upgrade.lace"
    copy.write_bytes(newest.read_bytes())
    model = mapfile.load(copy)
    model.version_ = 3
    mapfile.save(model, copy)
    d = Daemon(tmp_path, *LEARN, *SETTINGS, "--set", "snapshot.keep=1")
    try:
        assert d.first_status.map_source == f"snapshot {newest}" and d.first_status.map_version == 5
        assert f"ignoring {copy}: not a name laced gives its snapshots" in d.log_text()
        serving_on(d, walker_frames(seed=22, n_persons=8, duration_s=15))
        assert d.terminate(signal.SIGTERM)[0] == 0
    finally:
        d.close()
    (written,) = [p for p in state.glob("snapshot-*.lace") if p != copy]  # snapshot.keep
    assert written.name > newest.name and mapfile.load(copy).version_ == 3


def test_tracker_and_router_restarts_are_ridden_out_without_a_restart_of_the_daemon(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    trackers: list[subprocess.Popen] = []
    d = None
    try:
        with router_process("--listen", endpoint):
            d = Daemon(tmp_path, "--no-learn", *SETTINGS, zenoh_args=("--mode", "client", "--connect", endpoint),
                       probe=endpoint)
            preds = Predictions(d.session, d.keys.predictions("cam"))
            trackers.append(tracker(endpoint))
            assert preds.first_after(0, 30) is not None, d.log_text()
            # the tracker dies and comes back: a new process, a new Zenoh session
            trackers[0].kill()
            trackers[0].wait(5)
            time.sleep(1.0)
            trackers.append(tracker(endpoint))
            took = preds.first_after(time.time(), 30)
            assert took is not None and took < 5.0, (took, d.log_text())
        # the router was killed with its context: predictions stop, the daemon lives on
        time.sleep(1.0)
        assert d.proc.poll() is None
        with router_process("--listen", endpoint):
            took = preds.first_after(time.time(), 30)
            assert took is not None and took < 8.0, (took, d.log_text())
            status = d.status()
            assert status.instance == d.first_status.instance and status.uptime_s > d.first_status.uptime_s + 3
            assert status.frames_dropped == 0 and not status.rejected, status
            assert d.terminate(signal.SIGTERM)[0] == 0, d.log_text()
    finally:
        for t in trackers:
            if t.poll() is None:
                t.kill()
                t.wait(5)
        if d is not None:
            d.close()


def test_a_tracker_that_goes_back_in_time_is_taken_as_restarted_after_restart_after_s(tmp_path):
    # The same log published twice (or a tracker restarted with its clock behind): the second
    # pass is behind the first's last stamp, refused for limits.restart_after_s, then served.
    d = Daemon(tmp_path, "--no-learn", *SETTINGS, "--set", "limits.restart_after_s=1.0")
    try:
        frames = walker_frames(seed=5, n_persons=8, duration_s=12)
        preds = Predictions(d.session, d.keys.predictions("cam"))
        first = Feeder(d, frames, pause_s=0.005)
        assert wait_until(lambda: len(first.sent) == len(frames))
        assert wait_until(lambda: d.status().frames_accepted == len(frames)), d.log_text()
        while not preds.got.empty():
            preds.got.get()
        again = Feeder(d, frames, pause_s=0.02)
        t0 = time.monotonic()
        got = preds.got.get(timeout=10)
        assert wait_until(lambda: len(again.sent) == len(frames))
        # The first prediction after the jump back: of a frame behind the first pass's end, once
        # the second pass has been behind for the 1 s.
        assert got[1] < frames[-1].stamp_s and 0.8 < got[0] - t0 < 5.0, (got, t0)
        done = lambda: (st := d.status()).frames_accepted + st.rejected.get("out_of_order", 0) == 2 * len(frames)
        assert wait_until(done), d.status()
        status = d.status()
        assert 5 <= status.rejected["out_of_order"] <= 90 and set(status.rejected) == {"out_of_order"}, status
        assert status.persons_tracked <= 8
        assert "source cam went back in time (frames stamped before its previous one for 1 s): taken as restarted, its" in d.log_text()
        # Replay forgets the source where the daemon did: the same predictions (replay took the
        # second pass's persons for stale samples of the first and predicted none of them).
        assert wait_until(lambda: len(preds.raw) == status.predictions_out)
        assert d.terminate(signal.SIGTERM)[0] == 0
        log_ = ReplayLog.read(d.recordings())
        out = replay(log_, log_.start_maps(), config_for(log_), learn=False, keep_predictions=True)
        assert [p.json for p in out.predictions] == preds.raw
        # The scene channel draws the second pass too: it waited for the data time of the first
        # pass's next scene, which the second pass's stamps never reached.
        from laced.mcaplog import read_log, source_restarts

        (restart,) = [f.log_time_ns for f, r in zip(log_.frames, source_restarts(log_.frames)) if r]
        scenes = [m.log_time_ns for f in d.recordings() for m in read_log(f) if m.schema == "foxglove.SceneUpdate"]
        before = sum(t < restart for t in scenes)
        assert before >= 10 and len(scenes) - before >= before // 2, (before, len(scenes))
    finally:
        d.close()

def rec_settings(retry_s: float = 0.3, learn: bool = False) -> tuple[str, ...]:
    return (*(LEARN if learn else ("--no-learn",)), *SETTINGS, "--set", f"record.retry_s={retry_s}", "--set", "record.flush_interval_s=0.1",
            "--set", "record.chunk_bytes=4096")


def serving_on(d: Daemon, frames: list[TrackFrame]) -> None:
    """Frames in, every one predicted: serving goes on whatever the recorder suffers."""
    before = d.status()
    feed = Feeder(d, frames, pause_s=0.005)
    assert wait_until(lambda: d.status().frames_accepted == before.frames_accepted + len(frames), 15)
    feed.stop()
    after = d.status()
    assert after.predictions_out > before.predictions_out and after.frames_dropped == 0 and not after.rejected


def test_recording_folder_full_stops_recording_with_a_counted_error_and_serving_goes_on(tmp_path):
    from laced.resources import default_map

    rec = tmp_path / "rec"
    # a small filesystem of the daemon's own at its recording folder: room for the map attached
    # to the first file and 128 KiB of messages
    size_k = len(mapfile.to_bytes(mapfile.load(default_map()))) // 1024 + 128
    wrap = in_private_mount(f"mkdir -p {rec} && mount -t tmpfs -o size={size_k}k tmpfs {rec}")
    d = Daemon(tmp_path, *rec_settings(), wrapper=wrap)
    try:
        frames = walker_frames(seed=12, n_persons=20, duration_s=40)
        feed = Feeder(d, frames[:200], pause_s=0.005)
        assert wait_until(lambda: d.status().recorder_errors > 0, 20), d.log_text()
        feed.stop()
        status = d.status()
        assert "No space left on device" in status.recorder_error and status.recorder_file is None
        serving_on(d, later(frames[200:300], frames[199].stamp_s))
        retried = d.status()
        assert retried.recorder_errors > status.recorder_errors  # it keeps trying, and counting
        # without writing the maps first (megabytes, on a disk the snapshots may share)
        assert "MiB free, a new file needs" in retried.recorder_error, retried.recorder_error
        # what was recorded before the disk filled is readable (seen inside the daemon's namespace)
        # (a retry's file is there while it is tried, and removed when even its map did not fit)
        files = []

        def one_file() -> bool:
            files[:] = sorted(seen_by(d.proc.pid, rec).glob("*.mcap"))
            return len(files) == 1

        assert wait_until(one_file, 5) and ReplayLog.read(files).frames
        assert "recording stopped: OSError: [Errno 28] No space left on device" in d.log_text()
        assert d.terminate(signal.SIGTERM)[0] == 0
        assert "Traceback" not in d.log_text()
    finally:
        d.close()


def test_a_state_folder_with_room_for_fewer_than_keep_snapshots_keeps_the_newest(tmp_path):
    # Room for two snapshots and snapshot.keep 3: the two old ones stayed, every later snapshot
    # (the final one too) failed for want of space, and the restart lost all learned since.
    from laced.resources import default_map

    state = tmp_path / "state"
    size_k = 2 * len(mapfile.to_bytes(mapfile.load(default_map()))) // 1024 + 512
    wrap = in_private_mount(f"mkdir -p {state} && mount -t tmpfs -o size={size_k}k tmpfs {state}")
    d = Daemon(tmp_path, *LEARN, *SETTINGS, "--set", "snapshot.interval_s=0.3", wrapper=wrap)
    try:
        serving_on(d, walker_frames(seed=14, n_persons=15, duration_s=40))
        assert wait_until(lambda: d.status().snapshots_written >= 3, 10)
        status = d.status()
        assert status.snapshot_errors == 0 and status.last_snapshot.endswith(f"-v{status.map_version:09d}.lace")
        assert d.terminate(signal.SIGTERM)[0] == 0
        log = d.log_text()
    finally:
        d.close()
    assert "state folder full: deleting the oldest snapshot" in log and "snapshot failed" not in log
    final = re.findall(r"snapshot (\S+-v(\d+)\.lace)$", log, re.MULTILINE)[-1]
    assert int(final[1]) >= status.map_version  # the final snapshot was written too


def test_recording_folder_read_only_from_the_start_leaves_serving_alone(tmp_path):
    rec = tmp_path / "rec"
    wrap = in_private_mount(f"mkdir -p {rec} && mount --bind {rec} {rec} && mount -o remount,bind,ro {rec}")
    d = Daemon(tmp_path, *rec_settings(), wrapper=wrap)
    try:
        status = d.first_status
        assert status.recorder_errors >= 1 and "Read-only file system" in status.recorder_error
        serving_on(d, walker_frames(seed=13, n_persons=6, duration_s=10))
        assert d.terminate(signal.SIGTERM)[0] == 0
        assert not d.recordings() and "Traceback" not in d.log_text()
    finally:
        d.close()


def test_recording_and_state_folders_made_unwritable_mid_run_then_writable_again(tmp_path):
    # chattr +i: even root cannot write the open file or create the next one (or a snapshot;
    # learning, so that every interval has a new map to write)
    d = Daemon(tmp_path, *rec_settings(learn=True), "--snapshot-interval", "0.3")
    try:
        frames = walker_frames(seed=14, n_persons=8, duration_s=40)
        serving_on(d, frames[:100])
        (first,) = d.recordings()
        with immutable(first, d.record_dir, d.state_dir):
            serving_on(d, later(frames[100:200], frames[99].stamp_s))
            assert wait_until(lambda: d.status().snapshot_errors > 0, 5)
            status = d.status()
            assert status.recorder_errors >= 1 and "Operation not permitted" in status.recorder_error
            assert status.recorder_file is None and status.recorder_dropped > 0
            assert "Operation not permitted" in status.snapshot_error
        # writable again: within record.retry_s a new file is opened and recording goes on,
        # and the next snapshot is written
        resumed = lambda: (st := d.status()).recorder_file is not None and st.recorder_error is None and st.snapshot_error is None
        assert wait_until(resumed, 5)
        serving_on(d, later(frames[200:260], frames[199].stamp_s + 100))
        assert "recording resumed" in d.log_text() and "snapshot failed" in d.log_text()
        assert d.terminate(signal.SIGTERM)[0] == 0
        old, new = d.recordings()
        assert old == first and ReplayLog.read([old]).frames and len(ReplayLog.read([new]).frames) == 60
    finally:
        d.close()


@pytest.mark.parametrize("make", ["immutable", "a file"])
def test_state_folder_unwritable_at_start_is_one_clear_error_and_exit_2(tmp_path, make):
    state = tmp_path / "state"
    if make == "a file":
        state.write_text("not a folder")
        target = state / "snapshots"
        expected = "Not a directory"
    else:
        state.mkdir()
        target = state
        expected = "Operation not permitted"

    def run():
        return subprocess.run([*laced_command("serve", "--state-dir", str(target), "--listen",
                                              f"tcp/127.0.0.1:{free_port()}")],
                              capture_output=True, text=True, timeout=60)

    if make == "immutable":
        with immutable(state):
            r = run()
    else:
        r = run()
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert lines[-1] == f"laced: error: state directory {target} is not writable ({expected}): the learned map could not be kept"
    assert "Traceback" not in r.stderr


def test_a_second_daemon_on_the_same_endpoint_fails_with_one_line_and_leaves_no_recording(tmp_path):
    d = Daemon(tmp_path, "--no-learn")
    try:
        rec = tmp_path / "second-rec"
        r = subprocess.run(laced_command("serve", "--listen", d.endpoint, "--record", str(rec)),
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 2, r.stderr
        last = r.stderr.strip().splitlines()[-1]
        assert last.startswith("laced: error: cannot open the zenoh session") and "Address already in use" in last
        assert "Traceback" not in r.stderr
        # a service manager restarting it again and again must not fill the disk with recordings
        assert not list(rec.glob("*.mcap"))
        assert d.status().instance == d.first_status.instance  # the first one serves on
    finally:
        d.close()


def test_a_second_daemon_on_the_same_state_folder_fails_with_one_line_and_a_killed_one_leaves_it_free(tmp_path):
    # Both would rotate (delete) each other's snapshots and each restart from the other's map.
    d = Daemon(tmp_path, *LEARN, *SETTINGS, "--set", "snapshot.interval_s=0.2")
    try:
        serving_on(d, walker_frames(seed=5, n_persons=8, duration_s=15))
        assert wait_until(lambda: d.status().snapshots_written >= 1)
        r = subprocess.run(laced_command("serve", "--state-dir", str(d.state_dir), "--listen", f"tcp/127.0.0.1:{free_port()}"),
                           capture_output=True, text=True, timeout=30)
        assert r.returncode == 2, r.stderr
        assert r.stderr.strip().splitlines()[-1] == (
            f"laced: error: state directory {d.state_dir} is in use by another laced serve (pid {d.proc.pid} on "
            f"{socket.gethostname()}); give each daemon a state directory of its own")
        assert "Traceback" not in r.stderr
        written = d.status().snapshots_written
        serving_on(d, later(walker_frames(seed=6, n_persons=8, duration_s=15), 1.4e9))
        assert wait_until(lambda: d.status().snapshots_written > written)  # the first one learns and snapshots on
        d.proc.send_signal(signal.SIGKILL)
        d.proc.wait(5)
    finally:
        d.close()
    newest = sorted(d.state_dir.glob("snapshot-*.lace"))[-1]
    d2 = Daemon(tmp_path, *LEARN, *SETTINGS)  # the kernel let go of the killed daemon's lock
    try:
        assert d2.first_status.map_source == f"snapshot {newest}"
    finally:
        d2.close()


def test_a_snapshot_goes_with_its_growth_pool_and_a_pool_left_alone_is_removed_at_start(tmp_path):
    # A pool goes to disk before its snapshot: one whose snapshot then failed is left alone.
    from laced import poolfile
    from laced.service import prepare_state_dir, remove_snapshot

    kept, gone, failed = (tmp_path / f"snapshot-00000000000000{i}-v00000000{i}.lace" for i in (1, 2, 3))
    for snap in (kept, gone):
        snap.write_bytes(b"map")
        poolfile.pool_path(snap).write_bytes(b"pool")
    poolfile.pool_path(failed).write_bytes(b"pool")
    remove_snapshot(gone)  # the rotation, and a full folder making room
    assert not gone.exists() and not poolfile.pool_path(gone).exists()
    os.close(prepare_state_dir(tmp_path))
    assert not poolfile.pool_path(failed).exists() and poolfile.pool_path(kept).read_bytes() == b"pool"


def test_a_lock_file_this_daemon_may_not_write_still_locks_the_state_folder(tmp_path):
    # Left by another user's daemon (root trying the folder by hand); immutable: EPERM for root too.
    from laced.errors import LacedError
    from laced.service import STATE_LOCK, prepare_state_dir

    (tmp_path / STATE_LOCK).write_text("pid 1 on elsewhere\n")
    with immutable(tmp_path / STATE_LOCK):
        fd = prepare_state_dir(tmp_path)
        try:
            with pytest.raises(LacedError, match=r"in use by another laced serve \(pid 1 on elsewhere\)"):
                prepare_state_dir(tmp_path)
        finally:
            os.close(fd)


@pytest.mark.parametrize("signal_no", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_while_a_client_waits_for_its_router_exits_0_at_once(tmp_path, signal_no):
    # `systemctl stop` (or Ctrl-C) while the router is down: the wait ends, exit 0, no recording
    # begun, instead of dying by the signal (or waiting out the 60 s)
    log_path = tmp_path / "serve.log"
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(laced_command("serve", "--mode", "client", "--connect", f"tcp/127.0.0.1:{free_port()}",
                                              "--record", str(tmp_path / "rec")), stdout=log, stderr=subprocess.STDOUT)
        try:
            assert wait_until(lambda: "waiting up to 60 s for the router" in log_path.read_text(), 30)
            t0 = time.monotonic()
            proc.send_signal(signal_no)
            assert proc.wait(10) == 0
            assert time.monotonic() - t0 < 2.0
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    text = log_path.read_text()
    assert "stopped while starting" in text and "Traceback" not in text, text
    assert not list((tmp_path / "rec").glob("*.mcap"))


def put_crowd(d: Daemon, n_frames: int) -> None:
    """Frames of 1000 persons at 10 Hz of data time, put at once: faster than the worker predicts
    them, so they queue up (persons predictable from the 11th frame on, 1 s of track). BLOCK:
    Zenoh's default drops puts that find its queue full, and this fills it."""
    pub = d.session.declare_publisher(d.keys.tracks("crowd"), congestion_control=zenoh.CongestionControl.BLOCK)
    assert wait_until(lambda: pub.matching_status.matching)
    rng, t0 = np.random.default_rng(0), time.time()
    for k in range(n_frames):
        xy = np.c_[-12.5 + rng.standard_normal(1000), 2.5 + 5 * rng.standard_normal(1000)] + 0.1 * k
        pub.put(msgspec.json.encode(track_frame(np.arange(1000), xy, t0 + 0.1 * k)), encoding="application/json")


def test_sigterm_with_a_backlog_of_frames_still_writes_the_final_snapshot_in_time(tmp_path):
    # SIGTERM with a backlog must not wait for it: the queued frames are left (and said so), the
    # learned map is snapshot, exit 0 within 2 s, and no traceback from a worker still publishing.
    d = Daemon(tmp_path, "--learn")
    try:
        put_crowd(d, 30)
        time.sleep(0.2)
        code, took = d.terminate(signal.SIGTERM)
    finally:
        d.close()
    text = d.log_path.read_text()
    assert code == 0 and took < 2.0, (code, took)
    assert "queued frames left unprocessed at shutdown" in text
    assert "worker still busy" not in text and "Traceback" not in text, text
    (snap,) = d.state_dir.glob("snapshot-*.lace")
    assert mapfile.load(snap).version_ > 1


def test_status_is_answered_ahead_of_a_backlog_of_frames(tmp_path):
    # Under overload is when an operator asks: the query must not wait behind queued frames.
    d = Daemon(tmp_path, "--no-learn")
    try:
        n = 80
        put_crowd(d, n)
        # (a query can overtake the last frames on their way: asked until all are in)
        seen = []
        assert wait_until(lambda: seen.append(d.status()) or seen[-1].frames_in == n, 5), seen[-1:]
        during = seen[-1]
        assert during.frames_dropped == 0 and during.frames_accepted < n / 2, during  # most still queued
        assert wait_until(lambda: d.status().frames_accepted == n, 60)
    finally:
        d.close()


def test_replay_publish_drives_a_live_daemon_and_says_when_nothing_listens(tmp_path):
    from laced.framing import write_track_log

    frames = walker_frames(seed=23, n_persons=6, duration_s=10)
    log_file = tmp_path / "tracks.mcap"
    write_track_log(frames, log_file)
    elsewhere = tmp_path / "elsewhere.toml"
    elsewhere.write_text('site = "elsewhere"\n')
    d = Daemon(tmp_path, "--no-learn", *SETTINGS)
    try:
        def publish(*extra: str) -> subprocess.CompletedProcess:
            return subprocess.run(laced_command("replay", str(log_file), "--publish", "--speed", "20", "--connect",
                                                d.endpoint, *extra), capture_output=True, text=True, timeout=60)

        r = publish()
        assert r.returncode == 0 and f"published {len(frames)} frames to {d.endpoint}" in r.stdout, r.stderr
        assert wait_until(lambda: d.status().frames_accepted == len(frames))
        assert d.status().predictions_out > len(frames) // 2 and "nothing subscribes" not in r.stderr
        r = publish("--config", str(elsewhere))  # no daemon serves that site: say so
        assert r.returncode == 0 and "nothing subscribes to laced/elsewhere/tracks/**" in r.stderr, r.stderr
        assert d.status().frames_in == len(frames)
    finally:
        d.close()


def _publish_to_no_daemon(log_file, speed: str) -> subprocess.CompletedProcess:
    """``laced replay LOG --publish --speed SPEED`` to a Zenoh peer with no daemon (it succeeds)."""
    port = free_port()
    listen = zenoh.Config()
    listen.insert_json5("listen/endpoints", f'["tcp/127.0.0.1:{port}"]')
    listen.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(listen):  # something to connect to; nothing subscribes
        r = subprocess.run(laced_command("replay", str(log_file), "--publish", "--speed", speed, "--connect",
                                         f"tcp/127.0.0.1:{port}"), capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    return r


def test_replay_publish_warns_of_a_pace_the_daemons_rate_limit_rejects(tmp_path):
    # A 2.5 Hz site log (THOR-MAGNI) at --speed 60 is 150 frames/s: a daemon at the default
    # limits.max_frames_per_s (50) rejected two thirds of it as rate_limit while the command said
    # only "published N frames". The count it warns of is the daemon's own token bucket's.
    from laced.config import Limits
    from laced.framing import write_track_log
    from laced.intake import Intake, Rejection
    from laced.keys import Keys
    from laced.replay import over_rate_limit

    from laced.messages import PersonObservation

    frames = [TrackFrame(stamp_s=1.0e9 + 0.4 * k, persons=[PersonObservation(id="1", x_m=0.01 * k, y_m=0.0)])
              for k in range(300)]
    log_file = tmp_path / "site.mcap"
    write_track_log(frames, log_file)
    logged = ReplayLog.read([log_file]).frames
    intake = Intake(Keys(), Limits())
    t0 = logged[0].log_time_ns
    verdicts = [intake.admit("laced/default/tracks/tracker", b"{}", 2, "application/json", 0.0,
                             (f.log_time_ns - t0) / 1e9 / 60) for f in logged]
    rejected = sum(isinstance(v, Rejection) and v.reason == "rate_limit" for v in verdicts)
    assert rejected > len(logged) / 2 and over_rate_limit(logged, 60, 50.0) == {"tracker": rejected}
    assert over_rate_limit(logged, 20, 50.0) == {}  # 50 frames/s: all pass
    r = _publish_to_no_daemon(log_file, "60")
    assert f"at --speed 60, {rejected} of the {len(logged)} frames (tracker: {rejected}) come faster than " \
           "limits.max_frames_per_s = 50" in r.stderr, r.stderr


def test_replay_publish_warns_of_the_frames_a_daemon_rejects_after_a_tracker_restart_in_the_log(tmp_path):
    # The log holds a tracker's frames after its restart (stamps going back), not the ones the
    # recording daemon rejected before it took the source as restarted. Published again, the
    # daemon rejected restart_after_s of them once more, speed times as much log time (at
    # --speed 4, 8 s of an 8 Hz tracker), while the command said only "published N frames".
    from laced.config import Limits
    from laced.framing import write_track_log
    from laced.intake import Intake, Rejection
    from laced.keys import Keys
    from laced.client import forward_elapsed
    from laced.messages import PersonObservation
    from laced.replay import behind_after_restarts

    stamps = [1.0e9 + 0.125 * k for k in range(100)] * 2  # restarted after 12.5 s, its clock back to the start
    frames = [TrackFrame(stamp_s=t, persons=[PersonObservation(id="1", x_m=0.01 * k, y_m=0.0)])
              for k, t in enumerate(stamps)]
    log_file = tmp_path / "restarted.mcap"
    write_track_log(frames, log_file)
    logged = ReplayLog.read([log_file]).frames
    intake = Intake(Keys(), Limits())
    elapsed = forward_elapsed(np.array([f.log_time_ns for f in logged], dtype=np.int64)) / 1e9 / 4
    verdicts = [intake.admit("laced/default/tracks/tracker", msgspec.json.encode(f.frame), 1, "application/json",
                             f.frame.stamp_s, now) for f, now in zip(logged, elapsed.tolist())]
    rejected = sum(isinstance(v, Rejection) and v.reason == "out_of_order" for v in verdicts)
    assert rejected == 64 and behind_after_restarts(logged, 4, 2.0) == {"tracker": rejected}
    assert behind_after_restarts(logged[:100], 4, 2.0) == {}
    r = _publish_to_no_daemon(log_file, "4")
    assert "64 of the 200 frames (tracker: 64) come after a tracker restarted in the log (stamps going back): a " \
           "daemon rejects them (out_of_order) until the source has stayed behind its last stamp for " \
           "limits.restart_after_s = 2 s (8 s of the log at --speed 4)" in " ".join(r.stderr.split()), r.stderr


def test_a_source_whose_frames_are_all_rejected_lets_go_of_its_persons_after_source_idle_s(tmp_path):
    # A tracker reconfigured to another frame_id keeps sending, every frame rejected: its persons
    # stayed tracked for ever (persons_tracked, and their places among limits.max_persons), while
    # replay, which sees only accepted frames, forgot the source after limits.source_idle_s.
    d = Daemon(tmp_path, "--no-learn", *SETTINGS, "--set", "limits.source_idle_s=1.0")
    try:
        frames = walker_frames(seed=3, n_persons=6, duration_s=12)
        feed = Feeder(d, frames[:40])
        assert wait_until(lambda: d.status().frames_accepted == 40)
        feed.stop()
        assert d.status().persons_tracked > 0
        odom = [TrackFrame(f.stamp_s, f.persons, frame_id="odom") for f in frames[40:]]
        feed = Feeder(d, odom, pause_s=0.05)
        assert wait_until(lambda: d.status().rejected.get("wrong_frame", 0) >= 50, 15)
        status = d.status()
        feed.stop()
        assert status.persons_tracked == 0 and status.sources == 1, status
        assert "source cam: no frame accepted for 1 s: its " in d.log_text()
        assert d.terminate(signal.SIGTERM)[0] == 0
    finally:
        d.close()
