"""Log lines for systemd's journal, when stderr is one of its streams.

journald files every line a service writes to stderr at priority info, unless the line begins
with a priority prefix ``<N>`` (sd-daemon(3); SyslogLevelPrefix= is on by default): without it
``journalctl -p warning`` shows none of laced's warnings and errors. systemd names the stream in
``JOURNAL_STREAM`` (device:inode), so a process can tell whether its stderr still goes there
(and not, say, into a file it was redirected to). The journal stamps each line itself.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping
from typing import IO

ERROR = 3  # the prefixes' syslog priorities
_PRIORITY = {logging.CRITICAL: 2, logging.ERROR: ERROR, logging.WARNING: 4, logging.INFO: 6, logging.DEBUG: 7}


def is_journal(stream: IO, environ: Mapping[str, str] | None = None) -> bool:
    """Whether ``stream`` is the journal stream systemd named in ``JOURNAL_STREAM``."""
    named = (os.environ if environ is None else environ).get("JOURNAL_STREAM", "")
    try:
        st = os.fstat(stream.fileno())
    except (OSError, ValueError, AttributeError):  # no file descriptor (a test's capture)
        return False
    return named == f"{st.st_dev}:{st.st_ino}"


def prefix(level: int) -> str:
    """The ``<N>`` a line of this logging level begins with in the journal."""
    return f"<{_PRIORITY.get(level, 7 if level < logging.INFO else 6)}>"


class JournalFormatter(logging.Formatter):
    """``<N>name: message``; each further line of a message (a traceback) gets the prefix too."""

    def format(self, record: logging.LogRecord) -> str:
        p = prefix(record.levelno)
        return "\n".join(p + line for line in super().format(record).splitlines())


def handler(stream: IO, fmt: str, journal_fmt: str = "%(name)s: %(message)s") -> logging.Handler:
    """A stderr handler: ``fmt`` on a terminal or in a file, prefixed lines in the journal."""
    h = logging.StreamHandler(stream)
    h.setFormatter(JournalFormatter(journal_fmt) if is_journal(stream) else logging.Formatter(fmt))
    return h
