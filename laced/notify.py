"""The systemd notify protocol (sd_notify(3)), without libsystemd.

systemd passes ``NOTIFY_SOCKET`` (a unix datagram socket path, or ``@name`` for an abstract one)
to a ``Type=notify`` service, and ``WATCHDOG_USEC`` (plus ``WATCHDOG_PID``) when ``WatchdogSec=``
is set. Each message is one datagram of ``KEY=value`` lines. Outside systemd there is no
``NOTIFY_SOCKET`` and every call is a no-op, so the daemon runs the same way from a shell.

Sending never raises into the caller: a failure (systemd gone, socket queue full) is counted in
``errors`` and logged, and the service keeps serving. A notification is advisory; losing one must
not take the service down, and a lost watchdog ping is what the watchdog exists to notice.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
from collections.abc import Mapping

log = logging.getLogger(__name__)

# Bounded so that a stalled systemd can never stall the worker loop that sends WATCHDOG=1.
SEND_TIMEOUT_S = 0.5


def socket_address(value: str) -> str | bytes:
    """The address to send to for a ``NOTIFY_SOCKET`` value: a path, or an abstract name.

    ``@name`` is Linux's abstract namespace: the name with a leading NUL byte, no file behind it.
    """
    if value.startswith("@"):
        return b"\0" + value[1:].encode()
    if value.startswith("/"):
        return value
    raise ValueError(f"NOTIFY_SOCKET must be an absolute path or @abstract name, got {value!r}")


def watchdog_interval(environ: Mapping[str, str], pid: int) -> float | None:
    """Seconds between WATCHDOG=1 pings for this process, or None when no watchdog is asked for.

    Half of ``WATCHDOG_USEC``, as sd_watchdog_enabled(3) advises, so that one late ping does not
    trip it. ``WATCHDOG_PID`` names the process the watchdog is meant for; any other process
    (a child that inherited the environment) has none.
    """
    usec = environ.get("WATCHDOG_USEC")
    if not usec:
        return None
    target = environ.get("WATCHDOG_PID")
    if target:
        try:
            if int(target) != pid:
                return None
        except ValueError:
            log.warning("ignoring watchdog: WATCHDOG_PID is not a process id: %r", target)
            return None
    try:
        value = int(usec)
    except ValueError:
        value = 0
    if value <= 0:
        log.warning("ignoring watchdog: WATCHDOG_USEC is not a positive integer: %r", usec)
        return None
    return value / 2e6


class Notifier:
    """Sends READY/STATUS/STOPPING/WATCHDOG notifications to systemd, or nothing outside it.

    Thread-safe: the worker may ping the watchdog while another thread updates the status.
    ``sent`` and ``errors`` count datagrams; ``last_error`` is the newest failure's text.
    """

    def __init__(self, address: str | bytes | None = None, watchdog_interval_s: float | None = None):
        self.address = address
        self.watchdog_interval_s = watchdog_interval_s if address is not None else None
        self.sent = 0
        self.errors = 0
        self.last_error: str | None = None
        self._lock = threading.Lock()
        self._sock: socket.socket | None = None

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None, *, pid: int | None = None) -> Notifier:
        """A notifier for ``NOTIFY_SOCKET`` / ``WATCHDOG_USEC`` (default: ``os.environ``)."""
        env = os.environ if environ is None else environ
        raw = env.get("NOTIFY_SOCKET")
        if not raw:
            return cls()
        try:
            address = socket_address(raw)
        except ValueError as exc:
            log.warning("systemd notifications disabled: %s", exc)
            return cls()
        return cls(address, watchdog_interval(env, os.getpid() if pid is None else pid))

    @property
    def enabled(self) -> bool:
        return self.address is not None

    def notify(self, **fields: object) -> bool:
        """Send one datagram of ``KEY=value`` lines; True if it was sent (False when disabled).

        Newlines in values would start a new key, so they are folded into spaces.
        """
        if self.address is None:
            return False
        text = "\n".join(f"{key}={' '.join(str(value).splitlines())}" for key, value in fields.items())
        with self._lock:
            try:
                if self._sock is None:
                    self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
                    self._sock.settimeout(SEND_TIMEOUT_S)
                self._sock.sendto(text.encode(), self.address)
            except OSError as exc:
                self.errors += 1
                first = self.errors == 1 or str(exc) != self.last_error
                self.last_error = str(exc)
                # Once per distinct failure at warning level; a dead socket would otherwise log
                # at every watchdog ping.
                log.log(logging.WARNING if first else logging.DEBUG,
                        "systemd notification %s failed (%d so far): %s", text.split("=", 1)[0], self.errors, exc)
                return False
            self.sent += 1
            return True

    def ready(self, status: str | None = None) -> bool:
        """READY=1: startup is complete (for laced: map loaded, subscriptions declared)."""
        return self.notify(READY=1, **({"STATUS": status} if status is not None else {}))

    def status(self, text: str) -> bool:
        """STATUS=...: one line shown by ``systemctl status``."""
        return self.notify(STATUS=text)

    def stopping(self, status: str | None = None) -> bool:
        """STOPPING=1: shutdown has begun."""
        return self.notify(STOPPING=1, **({"STATUS": status} if status is not None else {}))

    def watchdog(self) -> bool:
        """WATCHDOG=1, only when a watchdog is configured for this process."""
        if self.watchdog_interval_s is None:
            return False
        return self.notify(WATCHDOG=1)

    def extend_timeout(self, seconds: float) -> bool:
        """EXTEND_TIMEOUT_USEC=...: ask for more time before the start/stop timeout fires."""
        return self.notify(EXTEND_TIMEOUT_USEC=max(1, int(seconds * 1e6)))

    def close(self) -> None:
        with self._lock:
            if self._sock is not None:
                self._sock.close()
                self._sock = None

    def __enter__(self) -> Notifier:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
