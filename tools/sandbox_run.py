"""Run a command under the seccomp part of a unit's sandbox, without systemd.

    python tools/sandbox_run.py deploy/laced.service -- laced eval ...

For machines where systemd is not PID 1 (containers, CI), so the units' system call sandbox can
still be tried on the real program: this reads SystemCallFilter=, SystemCallErrorNumber=,
SystemCallArchitectures=native, RestrictAddressFamilies= and MemoryDenyWriteExecute= from the
unit, builds the same kind of seccomp filter systemd would (system call groups expanded by
`systemd-analyze syscall-filter`), installs it with no_new_privs and execs the command, which
inherits it with all its children. It does not reproduce the mount, user, device or cgroup
settings. x86_64 only; needs systemd-analyze and the kernel headers' asm/unistd_64.h.
"""

from __future__ import annotations

import ctypes
import errno
import os
import platform
import re
import shutil
import subprocess
import sys
from pathlib import Path

HEADERS = ("/usr/include/x86_64-linux-gnu/asm/unistd_64.h", "/usr/include/asm/unistd_64.h")

# linux/filter.h, linux/seccomp.h, linux/audit.h
LD_W_ABS, JEQ_K, JGE_K, RET_K, AND_K = 0x20, 0x15, 0x35, 0x06, 0x54
RET_ALLOW, RET_ERRNO, RET_KILL_PROCESS = 0x7FFF0000, 0x00050000, 0x80000000
AUDIT_ARCH_X86_64 = 0xC000003E
X32_SYSCALL_BIT = 0x40000000
OFF_NR, OFF_ARCH = 0, 4
PROT_WRITE, PROT_EXEC, SHM_EXEC = 0x2, 0x4, 0o100000
PR_SET_NO_NEW_PRIVS, PR_SET_SECCOMP, SECCOMP_MODE_FILTER = 38, 22, 2
ALWAYS_ALLOWED = {"execve", "exit", "exit_group", "getrlimit", "rt_sigreturn"}
FAMILIES = {"AF_UNIX": 1, "AF_LOCAL": 1, "AF_INET": 2, "AF_INET6": 10, "AF_NETLINK": 16, "AF_PACKET": 17}


class SockFilter(ctypes.Structure):
    _fields_ = [("code", ctypes.c_uint16), ("jt", ctypes.c_uint8), ("jf", ctypes.c_uint8), ("k", ctypes.c_uint32)]


class SockFprog(ctypes.Structure):
    _fields_ = [("len", ctypes.c_ushort), ("filter", ctypes.POINTER(SockFilter))]


def unit_values(unit: Path, key: str) -> list[str]:
    return [line.split("=", 1)[1].strip() for line in unit.read_text().splitlines() if line.startswith(f"{key}=")]


def syscall_numbers() -> dict[str, int]:
    for header in HEADERS:
        if os.path.exists(header):
            text = Path(header).read_text()
            return {m[1]: int(m[2]) for m in re.finditer(r"#define __NR_(\w+)\s+(\d+)", text)}
    raise SystemExit(f"no syscall table: none of {', '.join(HEADERS)} (install linux-libc-dev)")


def expand(name: str, seen: set[str] | None = None) -> set[str]:
    """The system calls of a name or @group, groups inside groups included."""
    if not name.startswith("@"):
        return {name}
    seen = set() if seen is None else seen
    seen.add(name)
    out = subprocess.run(["systemd-analyze", "syscall-filter", "--no-pager", name],
                         capture_output=True, text=True, check=True).stdout.splitlines()
    calls: set[str] = set()
    for line in out[1:]:
        if line and not line.startswith(" "):
            break  # the next group's heading
        item = line.strip()
        if not item or item.startswith("#"):
            continue
        if item.startswith("@"):
            if item not in seen:
                calls |= expand(item, seen)
        else:
            calls.add(item)
    return calls


def allowed_syscalls(unit: Path) -> set[str] | None:
    """systemd's reading of the SystemCallFilter= lines: the first one sets allow-list mode,
    later ``~`` lines take calls out of it, later plain lines add to it."""
    allowed: set[str] | None = None
    for value in unit_values(unit, "SystemCallFilter"):
        deny = value.startswith("~")
        names = set().union(*(expand(n) for n in value.lstrip("~").split()))
        if allowed is None and deny:
            raise SystemExit("a deny-list-first SystemCallFilter= is not supported")
        allowed = (allowed or set()) - names if deny else (allowed or set()) | names
    # systemd.exec(5): these are allowed whatever the filter says
    return None if allowed is None else allowed | ALWAYS_ALLOWED


def errno_of(unit: Path) -> int | None:
    values = unit_values(unit, "SystemCallErrorNumber")
    return getattr(errno, values[-1]) if values else None


def build_filter(unit: Path) -> list[tuple[int, int, int, int]]:
    numbers = syscall_numbers()
    fail = errno_of(unit)
    deny = RET_ERRNO | fail if fail is not None else RET_KILL_PROCESS
    native = "native" in unit_values(unit, "SystemCallArchitectures")
    prog: list[tuple[int, int, int, int]] = [(LD_W_ABS, 0, 0, OFF_ARCH)]
    if native:
        prog += [(JEQ_K, 1, 0, AUDIT_ARCH_X86_64), (RET_K, 0, 0, RET_KILL_PROCESS)]

    def on_arg(nr: int, arg: int, tests: list[tuple[int, int, int, int]], verdict: int) -> None:
        # if nr matches: load the argument, run ``tests`` (which jump past the verdict to pass)
        prog.append((LD_W_ABS, 0, 0, OFF_NR))
        prog.append((JEQ_K, 0, len(tests) + 2, nr))
        prog.append((LD_W_ABS, 0, 0, 16 + 8 * arg))
        prog.extend(tests)
        prog.append((RET_K, 0, 0, verdict))

    families = unit_values(unit, "RestrictAddressFamilies")
    if families:
        if families[-1].startswith("~"):
            raise SystemExit("a deny-list RestrictAddressFamilies= is not supported")
        allowed_families = [FAMILIES[f] for f in families[-1].split()]
        n = len(allowed_families)
        # any allowed family jumps over the EAFNOSUPPORT verdict to the rest of the filter
        tests = [(JEQ_K, n - i, 0, fam) for i, fam in enumerate(allowed_families)]
        on_arg(numbers["socket"], 0, tests, RET_ERRNO | errno.EAFNOSUPPORT)
    if unit_values(unit, "MemoryDenyWriteExecute")[-1:] == ["yes"]:
        # as systemd: no mmap() that is both writable and executable, no mprotect() that makes
        # memory executable, no executable shared memory
        wx = PROT_WRITE | PROT_EXEC
        on_arg(numbers["mmap"], 2, [(AND_K, 0, 0, wx), (JEQ_K, 0, 1, wx)], RET_ERRNO | errno.EPERM)
        for name in ("mprotect", "pkey_mprotect"):
            on_arg(numbers[name], 2, [(AND_K, 0, 0, PROT_EXEC), (JEQ_K, 0, 1, PROT_EXEC)], RET_ERRNO | errno.EPERM)
        on_arg(numbers["shmat"], 2, [(AND_K, 0, 0, SHM_EXEC), (JEQ_K, 0, 1, SHM_EXEC)], RET_ERRNO | errno.EPERM)
    prog.append((LD_W_ABS, 0, 0, OFF_NR))
    if native:
        prog += [(JGE_K, 0, 1, X32_SYSCALL_BIT), (RET_K, 0, 0, deny)]  # the x32 ABI is not native
    allowed = allowed_syscalls(unit)
    if allowed is None:
        prog.append((RET_K, 0, 0, RET_ALLOW))
        return prog
    for nr in sorted(numbers[name] for name in allowed if name in numbers):
        prog += [(JEQ_K, 0, 1, nr), (RET_K, 0, 0, RET_ALLOW)]
    prog.append((RET_K, 0, 0, deny))
    return prog


def install(prog: list[tuple[int, int, int, int]]) -> None:
    array = (SockFilter * len(prog))(*(SockFilter(*ins) for ins in prog))
    fprog = SockFprog(len(prog), array)
    libc = ctypes.CDLL(None, use_errno=True)
    for args in ((PR_SET_NO_NEW_PRIVS, 1, 0, 0, 0),
                 (PR_SET_SECCOMP, SECCOMP_MODE_FILTER, ctypes.addressof(fprog), 0, 0)):
        if libc.prctl(*(ctypes.c_ulong(a) for a in args)) != 0:
            raise OSError(ctypes.get_errno(), f"prctl{args[:2]} failed")


USAGE = "usage: sandbox_run.py UNIT -- COMMAND [ARGS...]"


def main(argv: list[str]) -> int:
    if argv[:1] in (["-h"], ["--help"]):
        print(f"{USAGE}\n\n{__doc__.strip()}")
        return 0
    if "--" not in argv or argv.index("--") != 1 or len(argv) < 3:
        print(USAGE, file=sys.stderr)
        return 2
    if platform.machine() != "x86_64":
        print(f"sandbox_run.py supports x86_64 only, not {platform.machine()}", file=sys.stderr)
        return 2
    if shutil.which("systemd-analyze") is None:
        print("systemd-analyze not found: install systemd", file=sys.stderr)
        return 2
    command = argv[2:]
    unit = Path(argv[0])
    # Both were tracebacks: a unit path mistyped, a command not on PATH (found only after the
    # filter is in, so looked up before).
    if not unit.is_file():
        print(f"sandbox_run.py: error: {unit}: no such unit file", file=sys.stderr)
        return 2
    if shutil.which(command[0]) is None:
        print(f"sandbox_run.py: error: {command[0]}: command not found", file=sys.stderr)
        return 127
    install(build_filter(unit))
    os.execvp(command[0], command)
    return 127


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
