"""Running `laced serve` as a real subprocess on a free loopback port, for the daemon tests."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import msgspec

from laced.demo import free_port, wait_for_status
from laced.keys import Keys
from laced.transport import client_settings, open_session


class Daemon:
    """``laced serve ARGS``, by default a peer listening on a free loopback port, and a client
    session of this process to it, open once the daemon answers its status query.

    ``zenoh_args`` replace the default ``--listen`` (e.g. a client of a router), ``probe`` is the
    endpoint this process reaches the daemon through (None: none yet, for a daemon this process
    cannot reach, such as one in another network namespace, or one to `connect` to later),
    ``wrapper`` a command line the daemon runs under and must exec it in place (``ip netns exec
    NS``, the unit's sandbox, a private mount namespace) and ``env`` is added to its environment.
    """

    def __init__(self, tmp: Path, *args: str, zenoh_args: tuple[str, ...] | None = None,
                 probe: str | None | bool = True, wrapper: tuple[str, ...] = (),
                 env: dict[str, str] | None = None) -> None:
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.tmp = tmp
        self.record_dir = tmp / "rec"
        self.state_dir = tmp / "state"
        self.log_path = tmp / "serve.log"
        cmd = [
            *wrapper, sys.executable, "-m", "laced", "serve", *(("--listen", self.endpoint) if zenoh_args is None else zenoh_args),
            "--record", str(self.record_dir), "--state-dir", str(self.state_dir), "--set", "limits.max_frames_per_s=1000", *args,
        ]
        self._log = open(self.log_path, "ab")
        self.proc = subprocess.Popen(cmd, stdout=self._log, stderr=subprocess.STDOUT, env={**os.environ, **(env or {})})
        self.keys = Keys()
        self.session = self.first_status = None
        if probe is True:
            probe = self.endpoint
        if probe is not None:
            self.connect(probe)

    def connect(self, endpoint: str, timeout_s: float = 30.0):
        """Open this process's session to ``endpoint`` and wait for the daemon's first status."""
        try:
            self.session = open_session(client_settings(endpoint), retry_s=timeout_s, alive=lambda: self.proc.poll() is None)
            self.first_status = wait_for_status(self.session, self.keys, timeout_s, self.proc)
        except BaseException:
            self.close()
            raise
        return self.first_status

    def status(self):
        return wait_for_status(self.session, self.keys, 5.0, self.proc)

    def log_text(self) -> str:
        self._log.flush()
        return self.log_path.read_text(errors="replace")

    def terminate(self, signal_no: int) -> tuple[int, float]:
        """Send a signal; return the exit code and the seconds the daemon took to exit."""
        t0 = time.monotonic()
        self.proc.send_signal(signal_no)
        code = self.proc.wait(10)
        return code, time.monotonic() - t0

    def recordings(self) -> list[Path]:
        return sorted(self.record_dir.glob("*.mcap"))

    def close(self) -> None:
        if self.session is not None:
            self.session.close()
            self.session = None
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)
        self._log.close()


def drive(d: Daemon, feeds: dict[str, tuple[list, str]], pause_s: float = 0.004):
    """Publish each source's frames (interleaved) and collect the predictions that come back."""
    got = defaultdict(list)
    sub = d.session.declare_subscriber(
        d.keys.predictions_all, lambda s: got[str(s.key_expr).rsplit("/", 1)[1]].append((str(s.encoding), s.payload.to_bytes()))
    )
    pubs = {src: d.session.declare_publisher(d.keys.tracks(src)) for src in feeds}
    deadline = time.monotonic() + 10
    while not all(p.matching_status.matching for p in pubs.values()) and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.5)  # let the daemon learn about our subscriber before its first prediction
    longest = max(len(frames) for frames, _ in feeds.values())
    for k in range(longest):
        for src, (frames, encoding) in feeds.items():
            if k < len(frames):
                enc = msgspec.msgpack.encode if encoding == "application/msgpack" else msgspec.json.encode
                pubs[src].put(enc(frames[k]), encoding=encoding)
        time.sleep(pause_s)
    return got, sub, pubs


def settled(d: Daemon, frames: int, received: list) -> bool:
    """Whether the daemon has handled the ``frames`` sent (none rejected) and every prediction it
    published has arrived. Queries are answered between frames, so frames_accepted counts only
    frames whose predictions are out; predictions_out alone can equal what arrived while the
    last frames still wait in the daemon's inbox."""
    s = d.status()
    return s.frames_accepted == frames and s.predictions_out == len(received)


def wait_until(fn, timeout_s=10.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if fn():
            return True
        time.sleep(0.1)
    return False


def seed_snapshots(state: Path, valid: tuple[str, int], corrupt: dict[str, bytes]) -> Path:
    """A state folder holding the bundled map as snapshot ``valid[0]`` at version ``valid[1]``,
    and files named as snapshots but holding ``corrupt`` bytes; the valid snapshot's path."""
    from laced import mapfile
    from laced.resources import default_map

    state.mkdir(parents=True, exist_ok=True)
    model = mapfile.load(default_map())
    model.version_ = valid[1]
    mapfile.save(model, state / valid[0])
    for name, data in corrupt.items():
        (state / name).write_bytes(data)
    return state / valid[0]
