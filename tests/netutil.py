"""Real Zenoh sessions and subprocesses on loopback for the tests (free ports, no multicast)."""

from __future__ import annotations

import json
import os
import queue
import shutil
import socket
import subprocess
import sys
import time
import uuid
from contextlib import contextmanager
from pathlib import Path

import pytest
import zenoh


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def client_config(*endpoints: str, base: zenoh.Config | None = None) -> zenoh.Config:
    """A client-mode config connecting to ``endpoints`` (on top of ``base`` if given)."""
    cfg = base if base is not None else zenoh.Config()
    cfg.insert_json5("mode", '"client"')
    cfg.insert_json5("connect/endpoints", json.dumps(list(endpoints)))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    return cfg


@contextmanager
def opened(cfg: zenoh.Config):
    session = zenoh.open(cfg)
    try:
        yield session
    finally:
        session.close()


def exchange(subscriber: zenoh.Session, publisher: zenoh.Session, key: str, timeout_s: float = 10.0,
             subscribe_to: str | None = None) -> str | None:
    """Put on ``key`` from one session until the other's subscriber (to ``subscribe_to``, default
    ``key``) gets it; its payload, or None.

    Puts repeat because the subscription needs a moment to reach the publisher's side.
    """
    got: queue.Queue[str] = queue.Queue()
    sub = subscriber.declare_subscriber(subscribe_to or key, lambda sample: got.put(sample.payload.to_string()))
    try:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            publisher.put(key, f"hello {key}")
            try:
                return got.get(timeout=0.05)
            except queue.Empty:
                continue
        return None
    finally:
        sub.undeclare()


def require_tool(name: str) -> str:
    """The tool's path; CI must have it (.ci/run installs it), elsewhere the test skips."""
    path = shutil.which(name)
    if path is None:
        if os.environ.get("CI"):
            pytest.fail(f"{name} is not installed; .ci/run should have installed it")
        pytest.skip(f"{name} is not installed")
    return path


def laced_command(*args: str) -> list[str]:
    return [sys.executable, "-m", "laced.cli", *args]


class NotifyListener:
    """A fake systemd NOTIFY_SOCKET (abstract) that a child process reports to."""

    def __init__(self, path: Path | None = None) -> None:
        """An abstract socket, or one at ``path`` (abstract names do not cross network namespaces)."""
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        if path is None:
            self.name = f"@laced-test-{uuid.uuid4().hex}"
            self.sock.bind(b"\0" + self.name[1:].encode())
        else:
            self.name = str(path)
            self.sock.bind(self.name)

    def messages(self, timeout_s: float):
        """The messages as they arrive, until ``timeout_s`` has passed (0: those already queued)."""
        deadline = time.monotonic() + timeout_s
        while True:
            self.sock.settimeout(max(0.0, deadline - time.monotonic()))  # 0: non-blocking
            try:
                data = self.sock.recv(4096)
            except (TimeoutError, BlockingIOError):
                return
            yield dict(line.split("=", 1) for line in data.decode().split("\n"))

    def wait_for(self, key: str, timeout_s: float) -> dict[str, str]:
        """The first message holding ``key`` within the timeout (earlier ones are skipped)."""
        for message in self.messages(timeout_s):
            if key in message:
                return message
        raise AssertionError(f"no {key} notification within {timeout_s} s")

    def collect(self, seconds: float) -> list[dict[str, str]]:
        """Every message that arrives within ``seconds`` (those already queued first)."""
        return list(self.messages(seconds))

    def drain(self) -> list[dict[str, str]]:
        """The messages already queued, without waiting."""
        return list(self.messages(0.0))

    def close(self) -> None:
        self.sock.close()
        if not self.name.startswith("@"):
            Path(self.name).unlink(missing_ok=True)


@contextmanager
def router_process(*args: str, ready_timeout_s: float = 30.0, wrapper: tuple[str, ...] = (),
                   env: dict[str, str] | None = None, notify_path: Path | None = None):
    """`laced router ARGS` as a subprocess and its notify socket, once it has sent READY=1.

    ``wrapper`` is a command line the router runs under (it must exec the router in place);
    ``env`` adds to its environment; ``notify_path`` puts the notify socket at that path.
    """
    notify = NotifyListener(notify_path)
    env = {**os.environ, **(env or {}), "NOTIFY_SOCKET": notify.name}
    proc = subprocess.Popen([*wrapper, *laced_command("router", *args)], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        try:
            notify.wait_for("READY", ready_timeout_s)
        except AssertionError:
            proc.kill()
            out, err = proc.communicate()
            raise AssertionError(f"router did not get ready (exit {proc.returncode}): {err}") from None
        yield proc, notify
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        notify.close()


def write_tls_files(directory: Path, names: tuple[str, ...] = ("localhost",), ips: tuple[str, ...] = ("127.0.0.1",)) -> dict[str, Path]:
    """A throwaway CA and a router certificate/key signed by it (openssl), in ``directory``."""
    openssl = require_tool("openssl")
    directory.mkdir(parents=True, exist_ok=True)
    ca_key, ca, key, csr, cert = (directory / n for n in ("ca.key", "ca.pem", "router.key", "router.csr", "router.pem"))
    ext = directory / "ext.cnf"
    alt = ",".join([f"DNS:{n}" for n in names] + [f"IP:{i}" for i in ips])
    ext.write_text(f"subjectAltName={alt}\nbasicConstraints=CA:FALSE\nextendedKeyUsage=serverAuth,clientAuth\n")
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]

    def run(*a: str) -> None:
        subprocess.run([openssl, *a], check=True, capture_output=True, timeout=60)

    run("req", "-x509", *ec, "-keyout", str(ca_key), "-out", str(ca), "-days", "2", "-subj", "/CN=laced test CA")
    run("req", *ec, "-keyout", str(key), "-out", str(csr), "-subj", f"/CN={names[0]}")
    run("x509", "-req", "-in", str(csr), "-CA", str(ca), "-CAkey", str(ca_key), "-CAcreateserial",
        "-out", str(cert), "-days", "2", "-extfile", str(ext))
    return {"ca": ca, "cert": cert, "key": key}
