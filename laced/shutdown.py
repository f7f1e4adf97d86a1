"""Turning SIGTERM/SIGINT into an orderly stop, for the long-running commands."""

from __future__ import annotations

import logging
import os
import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager

log = logging.getLogger(__name__)


@contextmanager
def stop_on_signals(signals: tuple[int, ...] = (signal.SIGTERM, signal.SIGINT)) -> Iterator[threading.Event]:
    """An Event set by the first of ``signals``; a second one ends the process at once.

    The first signal only sets the Event, so the caller's loop finishes its work and closes what
    it opened. If that hangs, a second Ctrl-C or SIGTERM exits with 128 + the signal number, the
    shell's convention, without running cleanup that might hang again. Main thread only (signal
    handlers can only be installed there); the previous handlers come back on exit.
    """
    stop = threading.Event()

    def handler(signum: int, _frame: object) -> None:
        if stop.is_set():
            os._exit(128 + signum)
        log.info("%s received: stopping (send it again to exit at once)", signal.Signals(signum).name)
        stop.set()

    previous = {sig: signal.signal(sig, handler) for sig in signals}
    try:
        yield stop
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)
