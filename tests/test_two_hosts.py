"""Two hosts: the daemon on one, a tracker bridge and `laced watch --json` on the other, joined
peer-to-peer or through `laced router`; tracks cross the link in, predictions cross it out, and
after the link is cut and restored the predictions resume by themselves, nothing restarted.

The hosts are two network namespaces joined by a veth pair (10.231.N.1/30 and .2, addresses
inside this test's own namespaces only), which needs root; without it those tests skip and say
why. The same scenario always runs on loopback, in client mode through a router, where cutting
the link means killing the router and starting it again.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import threading
import time
import uuid
from contextlib import ExitStack
from pathlib import Path

import numpy as np
import pytest

from tests.daemon_proc import Daemon
from tests.netutil import free_port, laced_command, router_process

BRIDGE = Path(__file__).resolve().parents[1] / "tools" / "examples" / "tracker_bridge.py"
CUT_S = 3.0
RESUME_LIMIT_S = 6.0
# A short lease: a link cut for CUT_S ends the Zenoh sessions, so recovery is a real reconnect
# rather than TCP retransmitting over a link that came back; retries at most 1 s apart
# (zenoh's default backs off to 4 s).
SHORT_LEASE = ("{transport: {link: {tx: {lease: 1000, keep_alive: 4}}},"
               " connect: {retry: {period_init_ms: 250, period_max_ms: 1000, period_increase_factor: 2}}}")


def circling_csv(path: Path, duration_s: int = 120, t0: float = 1.36e9) -> Path:
    """Four persons walking circles of 3-9 m radius around the middle of the default map at
    1.2 m/s, sampled at 1 Hz."""
    t = np.arange(duration_s, dtype=float)
    lines = []
    for i in range(4):
        r = 3.0 + 2.0 * i
        a = 1.2 * t / r + i
        for tk, x, y in zip(t0 + t, -12.5 + r * np.cos(a), 2.5 + r * np.sin(a)):
            lines.append((tk, i, x, y))
    lines.sort()
    path.write_text("".join(f"{tk:.3f},{i},{x:.3f},{y:.3f}\n" for tk, i, x, y in lines))
    return path


class Lines:
    """A subprocess's stdout lines as they arrive, with their arrival time (unix s)."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.proc = proc
        self.lines: list[tuple[float, dict]] = []
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append((time.time(), json.loads(line)))

    def wait_for(self, ok, timeout_s: float) -> tuple[float, dict] | None:
        """The first line (arrival, message) for which ``ok(arrival, message)``, waiting up to ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        seen = 0
        while True:
            for item in self.lines[seen:]:
                if ok(*item):
                    return item
            seen = len(self.lines)
            if time.monotonic() >= deadline or self.proc.poll() is not None:
                return None
            time.sleep(0.02)


def started(stack: ExitStack, cmd: list[str], **kw) -> subprocess.Popen:
    proc = subprocess.Popen(cmd, **kw)

    def stop() -> None:
        if proc.poll() is None:
            proc.kill()
        proc.wait(10)

    stack.callback(stop)
    return proc


def run_scenario(tmp: Path, host_a: tuple[str, ...], host_b: tuple[str, ...], daemon_zenoh: tuple[str, ...],
                 client_zenoh: tuple[str, ...], cut, restore, router_args: tuple[str, ...] | None = None,
                 probe: str | None = None) -> dict:
    """Daemon (and router) on host A, bridge and watch on host B; cut and restore the link.
    Returns the measured figures; asserts what must hold."""
    csv = circling_csv(tmp / "circling.csv")
    with ExitStack() as stack:
        if router_args is not None:
            stack.enter_context(router_process(*router_args, wrapper=host_a, notify_path=tmp / "notify-1.sock"))
        daemon = Daemon(tmp, "--no-learn", "--set", "predict.samples=2", zenoh_args=daemon_zenoh, probe=probe, wrapper=host_a)
        stack.callback(daemon.close)
        watch = started(stack, [*host_b, *laced_command("watch", "--json", *client_zenoh, "--wait", "30")],
                        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        out = Lines(watch)
        bridge = started(stack, [*host_b, sys.executable, str(BRIDGE), str(csv), *client_zenoh, "--source", "hostb",
                                 "--rate", "5", "--wait", "30"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        t_start = time.time()
        first = out.wait_for(lambda t, m: m["source"] == "hostb", 45)
        assert first is not None, (watch.poll(), bridge.poll(), daemon.log_text()[-2000:])
        # tracks from host B made predictions on host A that came back to host B
        assert {p["id"] for p in first[1]["persons"]} <= {"0", "1", "2", "3"}
        time.sleep(1.0)
        before = len(out.lines)
        t_cut = time.time()
        cut()
        time.sleep(CUT_S)
        during = [t for t, _ in out.lines if t > t_cut + 0.5]
        t_restore = time.time()
        restore()
        fresh = out.wait_for(lambda t, m: t > t_restore and m["stamp_s"] > t_restore, 30)
        assert fresh is not None, "predictions did not resume"
        resumed_s = fresh[0] - t_restore
        procs = {"daemon": daemon.proc, "watch": watch, "bridge": bridge}
        assert {k: p.poll() for k, p in procs.items()} == dict.fromkeys(procs), "something stopped"
        status = daemon.status() if probe is not None else None
    assert before > 0 and not during, f"{len(during)} predictions arrived while the link was cut"
    assert resumed_s < RESUME_LIMIT_S, resumed_s
    figures = {"first_prediction_s": round(first[0] - t_start, 2), "resumed_after_s": round(resumed_s, 2)}
    print(f"\n{tmp.name}: {figures}")
    return {**figures, "status": status}


# ------------------------------------------------------------------------- loopback (always)
def test_client_mode_through_a_router_on_loopback_recovers_after_the_router_restarts(tmp_path):
    router = f"tcp/127.0.0.1:{free_port()}"
    cfg = tmp_path / "lease.json5"
    cfg.write_text(SHORT_LEASE)
    zenoh = ("--zenoh-config", str(cfg), "--mode", "client", "--connect", router)
    restarted: list = []
    with ExitStack() as routers:
        first = routers.enter_context(router_process("--listen", router, "--config", str(cfg)))[0]

        def cut() -> None:
            first.kill()
            first.wait(10)

        def restore() -> None:
            restarted.append(routers.enter_context(router_process("--listen", router, "--config", str(cfg)))[0])

        figures = run_scenario(tmp_path, (), (), zenoh, zenoh, cut, restore, probe=router)
    status = figures["status"]
    assert restarted and status.frames_in > 0 and status.predictions_out > 0
    assert status.rejected.get("out_of_order", 0) == 0


# ------------------------------------------------------------------- network namespaces (root)
def _ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)


class TwoHosts:
    """Two network namespaces joined by a veth pair: host a at 10.231.N.1/30, host b at .2."""

    def __init__(self) -> None:
        tag = uuid.uuid4().hex[:6]
        self.a, self.b = f"laced-test-{tag}-a", f"laced-test-{tag}-b"
        self.veth_a, self.veth_b = f"lc{tag}a", f"lc{tag}b"
        n = int(tag[:2], 16)
        self.addr_a, self.addr_b = f"10.231.{n}.1", f"10.231.{n}.2"
        self.created: list[str] = []

    def setup(self) -> str | None:
        """None once the hosts are up, else why they cannot be made here."""
        if os.geteuid() != 0:
            return "network namespaces need root (this test runs as uid %d)" % os.geteuid()
        if shutil.which("ip") is None:
            return "no ip command (iproute2) on this machine"
        for ns in (self.a, self.b):
            r = _ip("netns", "add", ns)
            if r.returncode != 0:
                return f"ip netns add is not allowed here: {r.stderr.strip()}"
            self.created.append(ns)
        steps = [
            ("link", "add", self.veth_a, "type", "veth", "peer", "name", self.veth_b),
            ("link", "set", self.veth_a, "netns", self.a),
            ("link", "set", self.veth_b, "netns", self.b),
            ("-n", self.a, "addr", "add", f"{self.addr_a}/30", "dev", self.veth_a),
            ("-n", self.b, "addr", "add", f"{self.addr_b}/30", "dev", self.veth_b),
            ("-n", self.a, "link", "set", "lo", "up"), ("-n", self.b, "link", "set", "lo", "up"),
            ("-n", self.a, "link", "set", self.veth_a, "up"), ("-n", self.b, "link", "set", self.veth_b, "up"),
            ("netns", "exec", self.a, "true"),
        ]
        for step in steps:
            r = _ip(*step)
            if r.returncode != 0:
                return f"ip {' '.join(step)} failed: {r.stderr.strip()}"
        return None

    def on(self, ns: str) -> tuple[str, ...]:
        return ("ip", "netns", "exec", ns)

    def link(self, state: str) -> None:
        r = _ip("-n", self.a, "link", "set", self.veth_a, state)
        assert r.returncode == 0, r.stderr

    def teardown(self) -> None:
        for ns in self.created:
            pids = _ip("netns", "pids", ns).stdout.split()
            for pid in pids:  # only processes this test started run in its namespaces
                try:
                    os.kill(int(pid), 9)
                except ProcessLookupError:
                    pass
            _ip("netns", "del", ns)  # takes the veth end inside with it


@pytest.fixture
def hosts():
    h = TwoHosts()
    try:
        reason = h.setup()
        if reason is not None:
            pytest.skip(reason)
        yield h
    finally:
        h.teardown()
        assert not [ns for ns in h.created if ns in _ip("netns", "list").stdout]


@pytest.mark.parametrize("lease", ["short", "default"])
def test_peer_to_peer_across_a_link_that_is_cut_and_restored(hosts, tmp_path, lease):
    endpoint = f"tcp/{hosts.addr_a}:7447"
    extra = ()
    if lease == "short":
        cfg = tmp_path / "lease.json5"
        cfg.write_text(SHORT_LEASE)
        extra = ("--zenoh-config", str(cfg))
    run_scenario(tmp_path, hosts.on(hosts.a), hosts.on(hosts.b), ("--listen", endpoint, *extra),
                 ("--mode", "peer", "--connect", endpoint, *extra),
                 cut=lambda: hosts.link("down"), restore=lambda: hosts.link("up"))


def test_through_a_router_across_a_link_that_is_cut_and_restored(hosts, tmp_path):
    cfg = tmp_path / "lease.json5"
    cfg.write_text(SHORT_LEASE)
    across, local = f"tcp/{hosts.addr_a}:7447", "tcp/127.0.0.1:7448"
    run_scenario(tmp_path, hosts.on(hosts.a), hosts.on(hosts.b),
                 ("--zenoh-config", str(cfg), "--mode", "client", "--connect", local),
                 ("--zenoh-config", str(cfg), "--mode", "client", "--connect", across),
                 cut=lambda: hosts.link("down"), restore=lambda: hosts.link("up"),
                 router_args=("--listen", across, "--listen", local, "--config", str(cfg)))
