"""The systemd notify client against a real unix datagram socket standing in for systemd."""

import logging
import os
import socket
import subprocess
import sys
import tempfile
import uuid
from pathlib import Path

import pytest

from laced.notify import Notifier, socket_address, watchdog_interval


@pytest.fixture
def notify_socket():
    """A bound datagram socket at a filesystem path (kept short: sun_path has 108 bytes)."""
    with tempfile.TemporaryDirectory(prefix="laced-n-") as d:
        path = os.path.join(d, "notify")
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        sock.bind(path)
        sock.settimeout(5)
        try:
            yield path, sock
        finally:
            sock.close()


@pytest.fixture
def abstract_socket():
    name = f"laced-test-{uuid.uuid4().hex}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(b"\0" + name.encode())
    sock.settimeout(5)
    try:
        yield "@" + name, sock
    finally:
        sock.close()


def receive(sock) -> dict[str, str]:
    lines = sock.recv(4096).decode().split("\n")
    return dict(line.split("=", 1) for line in lines)


def test_without_notify_socket_everything_is_a_no_op():
    n = Notifier.from_env({})
    assert not n.enabled and n.watchdog_interval_s is None
    assert not any([n.ready("x"), n.status("y"), n.stopping(), n.watchdog(), n.extend_timeout(5)])
    assert n.sent == 0 and n.errors == 0


def test_messages_arrive_on_a_path_socket(notify_socket):
    path, sock = notify_socket
    with Notifier.from_env({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "4000000"}, pid=os.getpid()) as n:
        assert n.enabled and n.watchdog_interval_s == 2.0
        assert n.ready("loaded map v3")
        assert receive(sock) == {"READY": "1", "STATUS": "loaded map v3"}
        assert n.status("frames in 10\nrejected 2")
        assert receive(sock) == {"STATUS": "frames in 10 rejected 2"}
        assert n.watchdog()
        assert receive(sock) == {"WATCHDOG": "1"}
        assert n.extend_timeout(1.5)
        assert receive(sock) == {"EXTEND_TIMEOUT_USEC": "1500000"}
        assert n.stopping()
        assert receive(sock) == {"STOPPING": "1"}
        assert n.sent == 5 and n.errors == 0


def test_messages_arrive_on_an_abstract_socket(abstract_socket):
    name, sock = abstract_socket
    assert socket_address(name) == b"\0" + name[1:].encode()
    n = Notifier.from_env({"NOTIFY_SOCKET": name})
    assert n.ready()
    assert receive(sock) == {"READY": "1"}
    assert n.watchdog_interval_s is None and not n.watchdog()
    n.close()


def test_a_child_process_notifies_through_the_environment(abstract_socket):
    # The way systemd runs it: a separate process that finds the socket in its environment.
    name, sock = abstract_socket
    code = "from laced.notify import Notifier; n = Notifier.from_env(); n.ready('up'); n.stopping()"
    env = {**os.environ, "NOTIFY_SOCKET": name}
    subprocess.run([sys.executable, "-c", code], env=env, check=True, timeout=60)
    assert receive(sock) == {"READY": "1", "STATUS": "up"}
    assert receive(sock) == {"STOPPING": "1"}


def test_watchdog_interval_follows_watchdog_pid():
    me = 4242
    assert watchdog_interval({"WATCHDOG_USEC": "30000000"}, me) == 15.0
    assert watchdog_interval({"WATCHDOG_USEC": "30000000", "WATCHDOG_PID": "4242"}, me) == 15.0
    # Inherited by another process: not ours to ping.
    assert watchdog_interval({"WATCHDOG_USEC": "30000000", "WATCHDOG_PID": "1"}, me) is None
    assert watchdog_interval({}, me) is None


@pytest.mark.parametrize("env", [{"WATCHDOG_USEC": "soon"}, {"WATCHDOG_USEC": "0"},
                                 {"WATCHDOG_USEC": "-5"}, {"WATCHDOG_USEC": "10", "WATCHDOG_PID": "me"}])
def test_bad_watchdog_values_disable_the_watchdog_with_a_warning(env, caplog):
    with caplog.at_level(logging.WARNING, logger="laced.notify"):
        assert watchdog_interval(env, 1) is None
    assert "ignoring watchdog" in caplog.text


def test_a_relative_notify_socket_disables_notifications(caplog):
    with caplog.at_level(logging.WARNING, logger="laced.notify"):
        n = Notifier.from_env({"NOTIFY_SOCKET": "relative/path"})
    assert not n.enabled and "absolute path or @abstract" in caplog.text


def test_send_errors_are_counted_and_logged_once_never_raised(notify_socket, caplog):
    path, sock = notify_socket
    n = Notifier.from_env({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "2000000"}, pid=os.getpid())
    assert n.ready()
    sock.close()
    Path(path).unlink()  # systemd went away: nobody listens any more
    with caplog.at_level(logging.DEBUG, logger="laced.notify"):
        results = [n.watchdog() for _ in range(5)]
    assert results == [False] * 5
    assert n.sent == 1 and n.errors == 5 and n.last_error
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "WATCHDOG" in warnings[0].getMessage()
    n.close()


def test_a_full_socket_queue_times_out_instead_of_blocking(abstract_socket, monkeypatch):
    # Nobody reads: the receive queue fills and sendto would block forever without the timeout.
    monkeypatch.setattr("laced.notify.SEND_TIMEOUT_S", 0.01)
    name, sock = abstract_socket
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1024)
    n = Notifier.from_env({"NOTIFY_SOCKET": name})
    for _ in range(2000):
        if not n.status("x" * 1000):
            break
    assert n.errors == 1 and n.sent > 0
    n.close()
