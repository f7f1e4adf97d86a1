"""The systemd units in deploy/: linted by systemd-analyze, and holding what the issue asks."""

import subprocess
import sys
from pathlib import Path

import pytest

from tests.netutil import require_tool

ROOT = Path(__file__).resolve().parent.parent
DEPLOY = ROOT / "deploy"
LINT = ROOT / "tools" / "lint_units.py"


def unit_settings(path: Path) -> dict[str, list[str]]:
    """``Section.Key`` -> every value it is given, in order (units may repeat a key)."""
    settings: dict[str, list[str]] = {}
    section = ""
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            section = line.strip("[]")
            continue
        key, value = line.split("=", 1)
        settings.setdefault(f"{section}.{key}", []).append(value)
    return settings


def run_lint(*args):
    require_tool("systemd-analyze")
    return subprocess.run([sys.executable, str(LINT), *args], capture_output=True, text=True, timeout=300)


def test_units_verify_cleanly_and_laced_service_has_low_exposure():
    r = run_lint()
    print(r.stdout)  # the exposure report, shown with pytest -s or on failure
    assert r.returncode == 0, r.stdout + r.stderr
    assert "ok   systemd-analyze verify --man=no: laced-router.service, laced.service clean" in r.stdout
    assert "Overall exposure level for laced.service" in r.stdout
    assert "ok   laced.service: exposure" in r.stdout and "ok   laced-router.service: exposure" in r.stdout


def test_the_linter_fails_on_any_verify_output(tmp_path):
    # verify exits 0 on an unknown setting; the linter must not.
    text = (DEPLOY / "laced.service").read_text().replace("[Service]\n", "[Service]\nFrobnicate=yes\n", 1)
    (tmp_path / "laced.service").write_text(text)
    r = run_lint(str(tmp_path))
    assert r.returncode == 1
    assert "FAIL systemd-analyze verify" in r.stdout and "Frobnicate" in r.stdout


def test_the_linter_fails_on_high_exposure(tmp_path):
    (tmp_path / "bare.service").write_text(
        "[Unit]\nDescription=no sandbox\n\n[Service]\nType=notify\nExecStart=/opt/laced/venv/bin/laced router\n")
    r = run_lint(str(tmp_path))
    assert r.returncode == 1
    assert "FAIL bare.service: exposure" in r.stdout


def test_laced_service_is_a_sandboxed_notify_service_with_state_and_logs():
    s = unit_settings(DEPLOY / "laced.service")
    one = {key: values[-1] for key, values in s.items()}
    assert one["Service.Type"] == "notify" and one["Service.NotifyAccess"] == "main"
    assert one["Service.Restart"] == "on-failure"
    assert one["Service.WatchdogSec"] == "30s"
    exec_start = one["Service.ExecStart"].split()
    assert exec_start[:4] == ["/opt/laced/venv/bin/laced", "serve", "--config", "/etc/laced/laced.toml"]
    # The flags point into the directories systemd creates for the unit.
    assert one["Service.StateDirectory"] == "laced" and "--state-dir /var/lib/laced" in one["Service.ExecStart"]
    assert one["Service.LogsDirectory"] == "laced" and "--record /var/log/laced" in one["Service.ExecStart"]
    for key, value in {
        "ProtectSystem": "strict", "ProtectHome": "yes", "PrivateTmp": "yes", "NoNewPrivileges": "yes",
        "LockPersonality": "yes", "ProtectKernelTunables": "yes", "ProtectKernelModules": "yes",
        "ProtectKernelLogs": "yes", "CapabilityBoundingSet": "", "MemoryMax": "1G",
        "RestrictAddressFamilies": "AF_UNIX AF_INET AF_INET6", "SystemCallErrorNumber": "EPERM",
        "User": "laced",
    }.items():
        assert one[f"Service.{key}"] == value, key
    assert s["Service.SystemCallFilter"] == ["@system-service", "~@privileged @resources"]


def test_router_unit_and_system_users():
    s = {key: values[-1] for key, values in unit_settings(DEPLOY / "laced-router.service").items()}
    assert s["Service.Type"] == "notify"
    assert s["Service.ExecStart"] == "/opt/laced/venv/bin/laced router --config /etc/laced/zenoh/router.json5"
    assert s["Unit.Before"] == "laced.service"
    users = [line.split()[1] for line in (DEPLOY / "sysusers.d" / "laced.conf").read_text().splitlines()
             if line.startswith("u ")]
    daemon = {key: values[-1] for key, values in unit_settings(DEPLOY / "laced.service").items()}
    assert users == [daemon["Service.User"], s["Service.User"]] == ["laced", "laced-router"]


@pytest.mark.parametrize("unit", ["laced.service", "laced-router.service"])
def test_units_run_the_production_venv(unit):
    # lint_units.py maps exactly this path; a unit naming another would be linted unmapped.
    assert "/opt/laced/venv/bin/laced " in (DEPLOY / unit).read_text()
