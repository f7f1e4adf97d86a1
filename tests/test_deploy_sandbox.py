"""laced under the system call sandbox of its units (tools/sandbox_run.py), where systemd is not
PID 1: the filters, address families and W^X rules of deploy/*.service must not break Zenoh,
numpy/OpenBLAS or the notify socket."""

import os
import platform
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from tests.netutil import client_config, exchange, free_port, laced_command, opened, require_tool, router_process

ROOT = Path(__file__).resolve().parent.parent
SANDBOX = ROOT / "tools" / "sandbox_run.py"

pytestmark = [
    pytest.mark.skipif(platform.machine() != "x86_64", reason="tools/sandbox_run.py knows x86_64 only"),
    pytest.mark.skipif(not any(os.path.exists(h) for h in ("/usr/include/x86_64-linux-gnu/asm/unistd_64.h",
                                                           "/usr/include/asm/unistd_64.h")),
                       reason="no kernel headers with the syscall table (linux-libc-dev)"),
]


def sandboxed(unit: str) -> tuple[str, ...]:
    require_tool("systemd-analyze")
    return (sys.executable, str(SANDBOX), str(ROOT / "deploy" / unit), "--")


def test_the_sandbox_is_really_in_force():
    code = """
import mmap, os, socket
try:
    socket.socket(socket.AF_NETLINK, socket.SOCK_RAW)
except OSError as e:
    print("netlink", e.errno)
try:
    mmap.mmap(-1, 4096, prot=mmap.PROT_READ | mmap.PROT_WRITE | mmap.PROT_EXEC)
except OSError as e:
    print("wx", e.errno)
try:
    os.sched_setaffinity(0, {0})
except OSError as e:
    print("affinity", e.errno)
socket.socket(socket.AF_INET6).close()
print("ok")
"""
    r = subprocess.run([*sandboxed("laced.service"), sys.executable, "-c", code],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    # netlink: EAFNOSUPPORT; W+X memory and @resources calls: EPERM (SystemCallErrorNumber)
    assert r.stdout.split() == ["netlink", "97", "wx", "1", "affinity", "1", "ok"]


def test_the_router_routes_under_its_units_sandbox():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with router_process("--listen", endpoint, wrapper=sandboxed("laced-router.service")) as (proc, notify):
        with opened(client_config(endpoint)) as a, opened(client_config(endpoint)) as b:
            assert exchange(a, b, "laced/test/sandboxed")
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=5)
        assert proc.returncode == 0, err


def test_prediction_runs_under_the_daemons_sandbox():
    # numpy, OpenBLAS, scikit-learn and the bundled map, as the daemon will load them
    r = subprocess.run([*sandboxed("laced.service"), *laced_command("eval", "--seeds", "1", "--samples", "2",
                                                                    "--horizon", "5")],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "LaCE-LHMP" in r.stdout


def test_prediction_and_process_figures_work_with_procfs_reduced_to_processes():
    # ProtectProc=invisible + ProcSubset=pid: /proc shows this process only, no meminfo, stat or
    # cpuinfo. Emulated with a private mount and pid namespace (created here, gone at exit).
    unshare = require_tool("unshare")
    script = ('mount -t proc -o subset=pid,hidepid=invisible proc /proc || exit 99; '
              'test ! -e /proc/meminfo || exit 98; "$@" && exec "$PY" -c "$CHECK"')
    check = "import psutil; p = psutil.Process(); print('rss', p.memory_info().rss > 0, p.cpu_times().user >= 0)"
    env = {**os.environ, "PY": sys.executable, "CHECK": check}
    r = subprocess.run([unshare, "--mount", "--pid", "--fork", "sh", "-c", script, "sh",
                        *laced_command("eval", "--seeds", "1", "--samples", "2", "--horizon", "5")],
                       capture_output=True, text=True, timeout=300, env=env)
    if (r.returncode == 1 and "unshare" in r.stderr) or r.returncode == 99:
        pytest.skip(f"cannot make a mount and pid namespace here: {r.stderr.strip()}")
    assert r.returncode == 0, r.stderr
    assert "LaCE-LHMP" in r.stdout and "rss True True" in r.stdout


def test_the_daemon_serves_learns_and_records_under_its_units_sandbox(tmp_path):
    # laced serve as laced.service runs it (system calls, address families, W^X), with a fake
    # NOTIFY_SOCKET and a watchdog: Zenoh, the worker, the recorder, snapshots and the notify
    # socket all work under the filter, and SIGTERM still ends it cleanly.
    from laced.mcaplog import LogContents, read_log
    from tests.daemon_proc import Daemon, drive, settled, wait_until
    from tests.netutil import NotifyListener
    from tests.walkers import walker_frames

    notify = NotifyListener()
    d = Daemon(tmp_path, "--learn", "--set", "learn.batch_observations=20", "--set", "predict.horizon_s=4",
               wrapper=sandboxed("laced.service"), env={"NOTIFY_SOCKET": notify.name, "WATCHDOG_USEC": "2000000"})
    try:
        notify.wait_for("READY", 10)
        frames = walker_frames(seed=6, n_persons=10, duration_s=12)
        got, sub, _ = drive(d, {"cam": (frames, "application/json")})
        assert wait_until(lambda: settled(d, len(frames), got["cam"])) and got["cam"]
        status = d.status()
        assert status.refinement_batches > 0 and not status.rejected and status.recorder_errors == 0
        notify.wait_for("WATCHDOG", 3)
        d.proc.send_signal(signal.SIGTERM)
        notify.wait_for("STOPPING", 5)
        assert d.proc.wait(10) == 0, d.log_text()
        assert "worker error" not in d.log_text() and "Traceback" not in d.log_text()
        (snap,) = d.state_dir.glob("snapshot-*.lace")
        contents = LogContents({}, {})
        (rec,) = d.recordings()
        assert sum(1 for m in read_log(rec, contents) if m.schema == "laced.TrackFrame") > 0
        assert not contents.truncated
    finally:
        d.close()
        notify.close()
