"""The MCAP recorder of the daemon: its own thread and bounded queue, small chunks flushed often,
files rotated by size and age, the oldest deleted beyond ``keep_bytes``.

The worker hands over messages as Structs (or callables that build one); encoding and writing
happen on the recorder's thread. A full queue drops the message and counts it. Every
``flush_interval_s`` the open chunk is closed and written, so a killed daemon loses at most
that much; a file cut short that way is still read up to its last complete chunk.

Every file carries the maps served when it starts (attachments ``map.<kind>``, and the growth
pool: `laced.mcaplog`), so that each one replays on its own once ``keep_bytes`` has deleted the
older ones. The maps change as the worker refines them and only the worker may read them, so a
new file is the owner's move: the recorder raises ``file_wanted`` (the file is full or old, or a
failed one may be retried) and keeps writing until the owner calls ``new_file`` with the
attachments as they are at that point of the message stream.

Recording must never stop serving: a write error (disk full, folder read-only or gone) ends
the file where it is (readable up to its last complete chunk), is counted in ``errors`` and
logged (``error`` says it until a new file is open), and messages are dropped (counted) until
a new file can be opened, tried every ``retry_s``. A file that could not even get its header is removed.
"""

from __future__ import annotations

import calendar
import errno
import logging
import os
import queue
import re
import shutil
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

import msgspec

from laced.config import RecordSettings
from laced.mcaplog import METADATA_NAME, LogWriter

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class _Item:
    topic: str
    schema: str
    log_time_ns: int
    sequence: int
    payload: Any  # bytes, a Struct, or a callable returning a Struct
    metadata: dict[str, str] | None


@dataclass(frozen=True)
class _NewFile:
    attachments: dict[str, bytes]


_STOP = object()
RECORDING_PREFIX = "laced-"  # then the UTC time of the file's start, the instance and its index
_STAMP_FORMAT = "%Y%m%dT%H%M%SZ"
_RECORDING_STAMP = re.compile(rf"^{RECORDING_PREFIX}(\d{{8}}T\d{{6}}Z)-")


def recording_stamp(folder: Path, now_s: float | None = None) -> str:
    """The UTC time a new recording in ``folder`` is named by: this host's clock, or one second
    after the newest name already there when that is not earlier (the clock was stepped back,
    or the same second). The file begun last so sorts last by name, which is what keep_bytes
    deletes by (the oldest first), and what a reader takes for the newest."""
    now = int(time.time() if now_s is None else now_s)
    for path in folder.glob(f"{RECORDING_PREFIX}*.mcap"):
        m = _RECORDING_STAMP.match(path.name)
        try:
            named = calendar.timegm(time.strptime(m.group(1), _STAMP_FORMAT)) if m else None
        except ValueError:  # digits that are no date: not a name of ours
            named = None
        if named is not None and named >= now:
            now = named + 1
    return time.strftime(_STAMP_FORMAT, time.gmtime(now))


class Recorder:
    """Writes MCAP files ``laced-<UTC time>-<instance>-<n>.mcap`` into ``settings.dir`` (named
    after every recording already there, whatever the clock says: `recording_stamp`).

    header: metadata written into every file (``laced`` record: config, instance, ...);
    start_attachments: bytes by attachment name (``map.lace``, ...), attached to the first file;
    later files get the ones given to `new_file`.
    """

    def __init__(self, settings: RecordSettings, instance: str, header: dict[str, str],
                 start_attachments: dict[str, bytes] | None = None) -> None:
        if settings.dir is None:
            raise ValueError("recording needs record.dir")
        self.settings = settings
        self.dir = Path(settings.dir)
        self.instance = instance
        self.header = header
        self._start_attachments = start_attachments or {}
        self._queue: queue.Queue = queue.Queue(maxsize=settings.queue_messages)
        self._thread = threading.Thread(target=self._run, name="laced-recorder", daemon=True)
        self._encoder = msgspec.json.Encoder()
        self.dropped = 0
        self.written = 0
        self.errors = 0
        self.files: list[Path] = []
        self.error: str | None = None
        self._fh: BinaryIO | None = None
        self._writer: LogWriter | None = None
        self._opened_at = 0.0
        self._maps_bytes = 0
        self._retry_at = 0.0
        self._failing = False
        self._closing = False
        # Set by this thread, cleared by new_file; both marks change under the lock, so that
        # one request gets one new file and a file is asked for again once it is open.
        self.file_wanted = False
        self._new_file_pending = False
        self._want_lock = threading.Lock()

    @property
    def current_file(self) -> str | None:
        """The file being written; None while recording is stopped by an error."""
        return str(self.files[-1]) if self.files and self._writer is not None else None

    @property
    def recording(self) -> bool:
        return self._writer is not None

    def start(self) -> "Recorder":
        # The first file is opened here, so it exists once start returns; a folder that cannot
        # be written is counted and retried like any later failure, and serving goes on.
        self._try_open(self._start_attachments)
        self._start_attachments = {}
        self._thread.start()
        return self

    def new_file(self, attachments: dict[str, bytes]) -> None:
        """Answer ``file_wanted``: the messages put from now on go into a new file, which
        carries ``attachments`` (bytes by name). Never blocks; with the queue full the request
        stands and is answered at a later call."""
        with self._want_lock:
            # Pending before the request is in the queue: the thread may take it (and clear
            # the mark) before put_nowait returns here.
            self.file_wanted, self._new_file_pending = False, True
            try:
                self._queue.put_nowait(_NewFile(attachments))
            except queue.Full:
                self.file_wanted, self._new_file_pending = True, False

    def _want_file(self) -> None:
        with self._want_lock:
            if not self._new_file_pending:
                self.file_wanted = True

    def put(self, topic: str, schema: str, payload: Any, log_time_ns: int | None = None, sequence: int = 0,
            metadata: dict[str, str] | None = None) -> None:
        """Queue one message; never blocks (a full queue drops it and counts the drop)."""
        item = _Item(topic, schema, time.time_ns() if log_time_ns is None else log_time_ns, sequence, payload, metadata)
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            self.dropped += 1

    def close(self, timeout_s: float = 1.0) -> None:
        """Write what is queued (within ``timeout_s``), finish the file and stop the thread."""
        if not self._thread.is_alive():
            try:
                self._finish_file()
            except Exception as exc:
                self._fail(exc)
            return
        deadline = time.monotonic() + timeout_s
        self._closing = True  # a new file asked for just before is not begun: the rest ends this one
        while True:
            try:
                self._queue.put(_STOP, timeout=max(0.0, deadline - time.monotonic()))
                break
            except queue.Full:
                if time.monotonic() >= deadline:
                    # Cannot even queue the stop: drop what is waiting so the thread sees it.
                    self._drain_dropping()
        self._thread.join(max(0.05, deadline - time.monotonic()))
        if self._thread.is_alive():
            log.warning("recorder did not finish in time; the last file may end without its summary")

    # ------------------------------------------------------------------ thread
    def _drain_dropping(self) -> None:
        while True:
            try:
                self._queue.get_nowait()
                self.dropped += 1
            except queue.Empty:
                return

    def _run(self) -> None:
        s = self.settings
        next_flush = time.monotonic() + s.flush_interval_s
        try:
            while True:
                if self._writer is not None:
                    timeout = max(0.0, next_flush - time.monotonic())
                elif self.file_wanted or self._new_file_pending:
                    timeout = None  # nothing to do until the owner answers
                else:
                    timeout = max(0.0, self._retry_at - time.monotonic())
                try:
                    item = self._queue.get(timeout=timeout)
                except queue.Empty:
                    item = None
                if item is _STOP:
                    break
                now = time.monotonic()
                if isinstance(item, _NewFile):
                    with self._want_lock:
                        self._new_file_pending = False
                    if self._closing:
                        continue
                    try:
                        self._finish_file()
                    except Exception as exc:
                        self._fail(exc)
                    if now >= self._retry_at and self._try_open(item.attachments):
                        next_flush = now + s.flush_interval_s
                    continue
                if self._writer is None:
                    if item is not None:
                        self.dropped += 1
                    if now >= self._retry_at:
                        self._want_file()
                    continue
                try:
                    if item is not None:
                        self._write(item)
                    if now >= next_flush:
                        self._writer.flush()
                        next_flush = now + s.flush_interval_s
                        full = self._fh.tell() - self._maps_bytes >= s.rotate_bytes
                        # A file with no message yet is not renewed by age: an idle daemon
                        # would write a copy of the maps every rotate_s, and keep_bytes would
                        # delete real recordings for them.
                        old = self._writer.messages and now - self._opened_at >= s.rotate_s
                        if full or old:
                            self._want_file()
                except Exception as exc:  # the recorder must never take the daemon down
                    self._fail(exc)
        finally:
            try:
                self._finish_file()
            except Exception as exc:
                self._fail(exc)

    def _write(self, item: _Item) -> None:
        payload = item.payload
        if callable(payload):
            payload = payload()
        data = payload if isinstance(payload, (bytes, bytearray)) else self._encoder.encode(payload)
        self._writer.write(item.topic, item.schema, bytes(data), item.log_time_ns, item.sequence, metadata=item.metadata)
        self.written += 1

    def _try_open(self, attachments: dict[str, bytes]) -> bool:
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
            path = self.dir / f"{RECORDING_PREFIX}{recording_stamp(self.dir)}-{self.instance}-{len(self.files):03d}.mcap"
            self._prune()
            self._check_room(attachments)
            self._fh = open(path, "xb")
            self._writer = LogWriter(self._fh, self.settings.chunk_bytes)
            self._writer.metadata(METADATA_NAME, {**self.header, "file_index": str(len(self.files))})
            for name, data in attachments.items():
                self._writer.attach(name, data, time.time_ns())
            self._writer.flush()
        except Exception as exc:
            opened = self._fh is not None
            self._fail(exc)
            if opened:
                path.unlink(missing_ok=True)  # not even its header and maps: nothing to keep
            return False
        # Age on the monotonic clock: a wall clock stepped (NTP, by hand) would renew the file
        # at once or keep it for as long as the step.
        self._opened_at = time.monotonic()
        self._maps_bytes = self._fh.tell()  # the header and maps: not counted for rotate_bytes
        self.files.append(path)
        self.error = None  # the status says what stops recording now, not what stopped it once
        if self._failing:
            log.warning("recording resumed: %s (after %d write errors)", path, self.errors)
        else:
            log.info("recording to %s", path)
        self._failing = False
        return True

    def _check_room(self, attachments: dict[str, bytes]) -> None:
        """Refuse to begin a file on a disk without room for its maps (attachments) and two
        chunks: each retry would fill the disk (where the snapshots may live too) with megabytes
        of maps, then remove them again."""
        need = sum(len(data) for data in attachments.values()) + 2 * self.settings.chunk_bytes
        free = shutil.disk_usage(self.dir).free
        if free < need:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC),
                          f"{self.dir}: {free / 2**20:.1f} MiB free, a new file needs {need / 2**20:.1f} MiB for its maps")

    def _prune(self) -> None:
        """Delete the oldest recordings in the folder (by name: the UTC time comes first) until
        the rest fit ``keep_bytes``. Recording for months must not fill the disk, which under
        the unit is /var/log's. Called before a new file, so also when a full disk is retried."""
        limit = self.settings.keep_bytes
        if not limit:
            return
        sizes = {}
        for path in sorted(self.dir.glob(f"{RECORDING_PREFIX}*.mcap")):
            try:
                sizes[path] = path.stat().st_size
            except FileNotFoundError:
                pass
        total = sum(sizes.values())
        for path, size in sizes.items():
            if total <= limit:
                break
            try:
                path.unlink()
            except FileNotFoundError:
                pass
            except OSError as exc:
                log.warning("cannot remove old recording %s: %s", path, exc.strerror or exc)
                continue
            total -= size
            log.info("removed old recording %s (%.1f MB; record.keep_bytes %d)", path, size / 1e6, limit)

    def _fail(self, exc: BaseException) -> None:
        """Abandon the open file after a write error and retry later with a new one."""
        self.errors += 1
        self.error = f"{type(exc).__name__}: {exc}"
        if self._fh is not None:
            try:
                self._fh.close()  # flushing what is buffered may fail again: the file ends here
            except OSError:
                pass
        self._fh = None
        self._writer = None
        self._retry_at = time.monotonic() + self.settings.retry_s
        # Loud when recording stops; quiet for each failed retry while it stays stopped.
        level = logging.DEBUG if self._failing else logging.ERROR
        self._failing = True
        log.log(level, "recording stopped: %s (serving goes on; a new file is tried every %g s)",
                self.error, self.settings.retry_s)

    def _finish_file(self) -> None:
        if self._writer is None:
            return
        self._writer.finish()
        self._fh.flush()
        os.fsync(self._fh.fileno())
        self._fh.close()
        self._writer = None
        self._fh = None
