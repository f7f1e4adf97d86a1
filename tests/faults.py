"""Real faults for the daemon tests: a frozen thread, a small or read-only filesystem, an
immutable folder. Each helper skips the test where this machine cannot produce the fault."""

from __future__ import annotations

import ctypes
import os
import shutil
import subprocess
from contextlib import contextmanager
from pathlib import Path

import pytest

PTRACE_DETACH, PTRACE_SEIZE, PTRACE_INTERRUPT = 17, 0x4206, 0x4207
WALL = 0x40000000  # waitpid's __WALL: wait for any thread, not only children


def thread_id(pid: int, name: str) -> int:
    """The id of the thread of process ``pid`` whose OS name is ``name``."""
    for task in Path(f"/proc/{pid}/task").iterdir():
        if (task / "comm").read_text().strip() == name:
            return int(task.name)
    raise AssertionError(f"process {pid} has no thread named {name!r}")


@contextmanager
def frozen_thread(tid: int):
    """Stop one thread of another process, as a debugger does (ptrace), while the others run."""
    libc = ctypes.CDLL(None, use_errno=True)
    libc.ptrace.restype = ctypes.c_long
    libc.ptrace.argtypes = [ctypes.c_long, ctypes.c_long, ctypes.c_void_p, ctypes.c_void_p]
    if libc.ptrace(PTRACE_SEIZE, tid, None, None) != 0:
        pytest.skip(f"cannot ptrace thread {tid}: {os.strerror(ctypes.get_errno())}")
    try:
        if libc.ptrace(PTRACE_INTERRUPT, tid, None, None) != 0:
            raise OSError(ctypes.get_errno(), "PTRACE_INTERRUPT failed")
        os.waitpid(tid, WALL)  # returns once the thread is stopped
        yield
    finally:
        libc.ptrace(PTRACE_DETACH, tid, None, None)


def require_root_tools(*tools: str) -> None:
    if os.geteuid() != 0:
        pytest.skip("needs root (mounts, chattr)")
    for t in tools:
        if shutil.which(t) is None:
            pytest.skip(f"{t} is not installed")


def in_private_mount(script: str) -> tuple[str, ...]:
    """A wrapper that runs ``script`` (sh, may mount) in a private mount namespace of the
    daemon's own and then execs the daemon there: its mounts vanish with it."""
    require_root_tools("unshare")
    probe = subprocess.run(["unshare", "--mount", "--propagation", "private", "true"], capture_output=True, text=True)
    if probe.returncode != 0:
        pytest.skip(f"cannot make a mount namespace here: {probe.stderr.strip()}")
    return ("unshare", "--mount", "--propagation", "private", "sh", "-c", f'{script} && exec "$@"', "sh")


def seen_by(pid: int, path: Path) -> Path:
    """``path`` as process ``pid`` sees it (inside its mount namespace)."""
    return Path(f"/proc/{pid}/root") / path.relative_to("/")


@contextmanager
def immutable(*paths: Path):
    """chattr +i: not even root may write the files or create entries in the folders."""
    require_root_tools("chattr")
    done = []
    try:
        for p in paths:
            r = subprocess.run(["chattr", "+i", str(p)], capture_output=True, text=True)
            if r.returncode != 0:
                pytest.skip(f"chattr +i does not work here: {r.stderr.strip()}")
            done.append(p)
        yield
    finally:
        for p in done:
            subprocess.run(["chattr", "-i", str(p)], check=True)
