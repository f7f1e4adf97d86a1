"""Wrong usage of the scripts in tools/: one line naming what is wrong, no traceback, before any
long work (the benchmarks and tables take minutes; a figure lost at the end costs them all)."""

import platform
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from laced.resources import sample_tracks

TOOLS = Path(__file__).resolve().parents[1] / "tools"


def run_tool(script: str, *args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(TOOLS / script), *args], capture_output=True, text=True, timeout=60, cwd=cwd)


def assert_one_line_error(r: subprocess.CompletedProcess, *fragments: str, code: int = 2) -> None:
    assert r.returncode == code, (r.returncode, r.stdout, r.stderr)
    assert "Traceback" not in r.stderr, r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert "error:" in last, r.stderr
    for f in fragments:
        assert f in last, (f, last)


@pytest.mark.parametrize("script, args, fragments", [
    # missing data folders: tracebacks (ValueError, DataError) or a bare exit 1
    ("make_sample.py", ["--atc", "{tmp}/none", "--out", "{tmp}/out"], ["none", "hours 10-13"]),
    ("make_sample.py", ["--cliff-only", "--out", "{tmp}"], ["--cliff-only", "no atc-sample_train.csv.gz"]),
    ("online_refinement.py", ["--atc", "{tmp}/none"], ["none", "hours 9, 10"]),
    ("ablation.py", ["validation", "--atc", "{tmp}/none"], ["none", "hours 9, 10"]),
    ("ablation.py", ["thor", "--thor", "{tmp}/none"], ["none", "magni-A.csv"]),
    # checks that failed only after the work, or the JSON lost after it
    ("ablation.py", ["thor", "--thor", "{tmp}", "--seeds", "0"], ["--seeds", "got 0"]),
    ("bench.py", ["--repeat", "0", "--no-daemon"], ["--repeat", "got 0"]),
    ("bench.py", ["--daemon-seconds", "1"], ["--daemon-seconds", "at least 3"]),
    ("bench.py", ["--json", "{tmp}/no/dir/out.json", "--no-daemon"], ["--json", "no folder"]),
    ("daemon_bench.py", ["1"], ["seconds must be at least 3", "got 1"]),
    ("soak.py", ["--rate", "0"], ["--rate", "got 0"]),
    ("soak.py", ["--minutes", "0"], ["--minutes", "got 0"]),
    ("soak.py", ["--json", "{tmp}/no/dir/soak.json"], ["--json", "no folder"]),
    ("lint_units.py", ["{tmp}/none"], ["none", "no such folder"]),
    ("examples/tracker_bridge.py", [str(sample_tracks("test")), "--rate", "0"], ["--rate", "got 0 Hz"]),
    ("examples/tracker_bridge.py", [str(sample_tracks("test")), "--max-gap", "0"], ["--max-gap", "got 0 s"]),
    # not checked: ended at once without a word, or said no prediction had come (port 9: nothing listens)
    *(("examples/proximity_alert.py", ["--robot=0,0", "--radius", "2", "--connect", "tcp/127.0.0.1:9", *bad], [bad[0], "must be"])
      for bad in (["--count", "0"], ["--duration", "-1"], ["--timeout", "0"], ["--resolution", "-1"])),
])
def test_a_bad_argument_or_missing_input_is_one_line(script, args, fragments, tmp_path):
    r = run_tool(script, *(a.format(tmp=tmp_path) for a in args), cwd=tmp_path)
    assert_one_line_error(r, *fragments)


def test_online_refinement_checks_its_json_folder_before_the_work(tmp_path):
    # With the data present, a --json into a missing folder was a traceback after about 8 min.
    atc = tmp_path / "atc"
    atc.mkdir()
    for h in range(9, 21):
        (atc / f"atc-1024-{h}_train.csv").write_text("")
    r = run_tool("online_refinement.py", "--atc", str(atc), "--json", str(tmp_path / "no" / "t.json"), cwd=tmp_path)
    assert_one_line_error(r, "--json", "no folder")


@pytest.mark.skipif(platform.machine() != "x86_64" or shutil.which("systemd-analyze") is None,
                    reason="tools/sandbox_run.py needs x86_64 and systemd-analyze")
def test_sandbox_run_explains_itself_and_names_a_missing_unit_or_command(tmp_path):
    r = run_tool("sandbox_run.py", "--help", cwd=tmp_path)
    assert r.returncode == 0 and "SystemCallFilter=" in r.stdout and "UNIT -- COMMAND" in r.stdout, (r.stdout, r.stderr)
    r = run_tool("sandbox_run.py", str(tmp_path / "none.service"), "--", "true", cwd=tmp_path)
    assert_one_line_error(r, "none.service", "no such unit file")
    unit = tmp_path / "a.service"
    unit.write_text("[Service]\nExecStart=/bin/true\n")
    r = run_tool("sandbox_run.py", str(unit), "--", "no-such-command-laced", cwd=tmp_path)
    assert_one_line_error(r, "no-such-command-laced", "command not found", code=127)
