"""`laced serve` as systemd runs it: the notify protocol against a fake NOTIFY_SOCKET, with the
real daemon in a subprocess. READY once it serves, STATUS with live counters, WATCHDOG from the
worker loop (a frozen worker thread stops them while the rest of the process lives on),
STOPPING at SIGTERM."""

import signal

from laced.demo import wait_for_status
from laced.transport import client_settings, open_session
from tests.daemon_proc import Daemon, drive, settled, wait_until
from tests.faults import frozen_thread, thread_id
from tests.netutil import NotifyListener
from tests.walkers import walker_frames

SETTINGS = ("--no-learn", "--set", "predict.horizon_s=4", "--set", "predict.samples=2")
WATCHDOG_USEC = 1_000_000  # pings every 0.5 s


def pings(messages) -> int:
    return sum("WATCHDOG" in m for m in messages)


def test_ready_status_watchdog_and_stopping_from_the_real_daemon(tmp_path):
    notify = NotifyListener()
    d = Daemon(tmp_path, *SETTINGS, env={"NOTIFY_SOCKET": notify.name, "WATCHDOG_USEC": str(WATCHDOG_USEC)},
               probe=None)
    try:
        before = []
        while not any("READY" in m for m in before):
            got = notify.collect(1.0)
            assert got or d.proc.poll() is None, d.log_text()
            before += got
        ready = next(m for m in before if "READY" in m)
        # the map was loaded before READY (systemd was asked for time while it loaded)...
        assert "map v1 (500 clusters)" in ready["STATUS"]
        assert any(m.get("STATUS") == "loading the map" for m in before[: before.index(ready)])
        assert "EXTEND_TIMEOUT_USEC" in before[0]
        # ...and the queryables answer at once: the first status query after READY is answered
        with open_session(client_settings(d.endpoint)) as s:
            replies = [r for r in s.get(d.keys.status, timeout=5.0) if r.ok is not None]
        assert len(replies) == 1

        d.connect(d.endpoint)
        frames = walker_frames(seed=4, n_persons=8, duration_s=10)
        got, sub, _ = drive(d, {"cam": (frames, "application/json")})
        assert wait_until(lambda: settled(d, len(frames), got["cam"])) and got["cam"]
        sub.undeclare()
        messages = notify.collect(2.6)
        assert pings(messages) >= 4  # every 0.5 s
        live = [m["STATUS"] for m in messages if "STATUS" in m]
        assert live and f"{len(got['cam'])} predictions out" in live[-1] and "frames in" in live[-1]

        # A stuck worker: its thread frozen (ptrace), the rest of the process running on.
        worker = thread_id(d.proc.pid, "laced-worker")
        with frozen_thread(worker):
            notify.drain()  # pings sent before the freeze
            frozen = notify.collect(2.0)
            # the Zenoh runtime still answers for the process: only the watchdog can tell
            alive = [r for r in d.session.liveliness().get(d.keys.alive_all, timeout=2.0) if r.ok is not None]
            assert d.proc.poll() is None and len(alive) == 1
        assert pings(frozen) == 0, frozen
        assert pings(notify.collect(1.2)) >= 1  # thawed: the pings resume
        wait_for_status(d.session, d.keys, 5.0, d.proc)

        d.proc.send_signal(signal.SIGTERM)
        stopping = notify.wait_for("STOPPING", 5.0)
        assert stopping["STATUS"].startswith("stopping")
        assert d.proc.wait(10) == 0, d.log_text()
    finally:
        d.close()
        notify.close()



def test_log_lines_carry_their_priority_for_the_journal(tmp_path):
    # journald files every line of a service's stderr at priority info unless it begins with
    # "<N>": 'journalctl -u laced -p warning' (deploy/README) found no warning or error at all.
    # With stderr a stream of the journal (JOURNAL_STREAM names it) the lines get the prefix and
    # lose the timestamp the journal adds itself. Here: a corrupt snapshot, then a port in use.
    import os
    import socket
    import subprocess
    import sys

    from laced.demo import free_port

    state = tmp_path / "state"
    state.mkdir()
    (state / "snapshot-000000000000001-v000000001.lace").write_bytes(b"cut")
    err = tmp_path / "stderr"
    with socket.socket() as busy, err.open("wb") as fh:
        busy.bind(("127.0.0.1", free_port()))
        busy.listen()
        st = os.fstat(fh.fileno())
        env = {**os.environ, "JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}"}
        endpoint = f"tcp/127.0.0.1:{busy.getsockname()[1]}"
        cmd = [sys.executable, "-m", "laced", "serve", "--listen", endpoint, "--state-dir", str(state)]
        code = subprocess.run(cmd, stderr=fh, env=env, timeout=60).returncode
    lines = err.read_text().splitlines()
    assert code == 2, lines
    assert any(line.startswith("<4>laced.service: skipping snapshot: ") for line in lines), lines
    assert any(line.startswith("<6>laced.service: loaded bundled default map") for line in lines), lines
    assert lines[-1].startswith("<3>laced: error: cannot open the zenoh session"), lines
