"""Lint the systemd units in deploy/: `systemd-analyze verify` must print nothing, and the
offline security exposure of every service must stay at or below a threshold.

    python tools/lint_units.py [UNIT_DIR] [--laced PATH] [--max-exposure 1.5]

verify returns 0 on warnings, so any output at all counts as a failure. The units name the
production binary /opt/laced/venv/bin/laced, and verify insists that ExecStart= points at an
executable, so the units are linted as temporary copies with that path mapped to a real laced
(by default the one installed beside this Python). Nothing else in them is changed.

The exposure threshold: what remains of both units' exposure (about 1 on systemd's 0-10 scale,
"OK") is the network access a Zenoh service exists for (AF_INET sockets, no PrivateNetwork=) and
a few 0.1-0.2 items; 1.5 leaves room for one such item and fails on any real loosening (dropping
the system call filter alone takes laced.service from 0.9 to 2.5). Exit code 0 when all is clean, 1 otherwise.
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

PRODUCTION_LACED = "/opt/laced/venv/bin/laced"
UNIT_SUFFIXES = (".service", ".socket", ".timer", ".path", ".target", ".mount")
_EXPOSURE = re.compile(r"Overall exposure level for \S+: ([0-9.]+) (\w+)")


def default_laced() -> str | None:
    beside = Path(sys.executable).parent / "laced"
    return str(beside) if beside.exists() else shutil.which("laced")


def mapped_copies(unit_dir: Path, laced: str, into: Path) -> list[Path]:
    copies = []
    for unit in sorted(p for p in unit_dir.iterdir() if p.suffix in UNIT_SUFFIXES):
        copy = into / unit.name
        copy.write_text(unit.read_text().replace(PRODUCTION_LACED, laced))
        copies.append(copy)
    return copies


def verify(analyze: str, units: list[Path]) -> str:
    """Everything verify prints (stdout and stderr); empty when the units are clean."""
    r = subprocess.run([analyze, "verify", "--man=no", *map(str, units)], capture_output=True, text=True, timeout=120)
    out = (r.stdout + r.stderr).strip()
    if r.returncode != 0 and not out:
        out = f"systemd-analyze verify exited with {r.returncode}"
    return out


def exposure(analyze: str, unit: Path) -> tuple[float, str, str]:
    """(exposure 0-10, systemd's word for it, the full report) of one service."""
    r = subprocess.run([analyze, "security", "--offline=true", "--no-pager", str(unit)],
                       capture_output=True, text=True, timeout=120)
    report = r.stdout + r.stderr
    match = _EXPOSURE.search(report)
    if match is None:
        raise RuntimeError(f"no exposure level in systemd-analyze security output for {unit.name}:\n{report}")
    return float(match.group(1)), match.group(2), report


def lint(unit_dir: Path, laced: str, max_exposure: float, analyze: str) -> bool:
    with tempfile.TemporaryDirectory(prefix="laced-units-") as tmp:
        units = mapped_copies(unit_dir, laced, Path(tmp))
        if not units:
            print(f"FAIL no unit files in {unit_dir}")
            return False
        ok = True
        out = verify(analyze, units)
        if out:
            print(f"FAIL systemd-analyze verify --man=no printed:\n{out}")
            ok = False
        else:
            print(f"ok   systemd-analyze verify --man=no: {', '.join(u.name for u in units)} clean")
        for unit in (u for u in units if u.suffix == ".service"):
            level, word, report = exposure(analyze, unit)
            if unit.name == "laced.service":
                print(report.rstrip())
            good = level <= max_exposure
            ok &= good
            print(f"{'ok  ' if good else 'FAIL'} {unit.name}: exposure {level} {word} (limit {max_exposure})")
        return ok


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("unit_dir", nargs="?", type=Path, default=Path(__file__).resolve().parent.parent / "deploy",
                        help="folder of the systemd units to lint (default: the repository's deploy/)")
    parser.add_argument("--laced", default=default_laced(), help=f"executable to put in place of {PRODUCTION_LACED}")
    parser.add_argument("--max-exposure", type=float, default=1.5, help="highest allowed exposure (0-10)")
    args = parser.parse_args(argv)
    if not args.unit_dir.is_dir():  # was a FileNotFoundError traceback
        parser.error(f"{args.unit_dir}: no such folder")
    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        print("systemd-analyze not found: install systemd (apt-get install -y systemd)", file=sys.stderr)
        return 1
    if not args.laced:
        print("no laced executable found: pass --laced PATH", file=sys.stderr)
        return 1
    return 0 if lint(args.unit_dir, args.laced, args.max_exposure, analyze) else 1


if __name__ == "__main__":
    sys.exit(main())
