"""Running `laced serve` as a real subprocess on a free loopback port, for the daemon tests."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

from laced.demo import free_port, wait_for_status
from laced.keys import Keys
from laced.transport import client_settings, open_session


class Daemon:
    """``laced serve ARGS``, by default a peer listening on a free loopback port, and a client
    session of this process to it, open once the daemon answers its status query.

    ``zenoh_args`` replace the default ``--listen`` (e.g. a client of a router), ``probe`` is the
    endpoint this process reaches the daemon through (None: none, for a daemon this process
    cannot reach, such as one in another network namespace) and ``wrapper`` a command line the
    daemon runs under (``ip netns exec NS``).
    """

    def __init__(self, tmp: Path, *args: str, zenoh_args: tuple[str, ...] | None = None,
                 probe: str | None | bool = True, wrapper: tuple[str, ...] = ()) -> None:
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
        self._log = open(self.log_path, "wb")
        self.proc = subprocess.Popen(cmd, stdout=self._log, stderr=subprocess.STDOUT)
        self.keys = Keys()
        self.session = self.first_status = None
        if probe is True:
            probe = self.endpoint
        if probe is None:
            return
        try:
            self.session = open_session(client_settings(probe), retry_s=30.0, alive=lambda: self.proc.poll() is None)
            self.first_status = wait_for_status(self.session, self.keys, 30.0, self.proc)
        except BaseException:
            self.close()
            raise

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
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)
        self._log.close()
