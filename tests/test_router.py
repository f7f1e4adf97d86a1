"""`laced router`: a real router subprocess on loopback, real client sessions through it."""

import json
import signal
import subprocess

import pytest
import zenoh

from laced.errors import LacedError
from laced.router import DEFAULT_LISTEN, router_config
from tests.netutil import client_config, exchange, free_port, laced_command, opened, router_process


def get(cfg, key):
    return json.loads(cfg.get_json(key))


def test_defaults_are_a_loopback_router_without_multicast():
    cfg = router_config()
    assert get(cfg, "mode") == "router"
    assert get(cfg, "listen/endpoints") == [DEFAULT_LISTEN] == ["tcp/127.0.0.1:7447"]
    assert get(cfg, "connect/endpoints") == []
    assert get(cfg, "scouting/multicast/enabled") is False


def test_arguments_replace_the_files_endpoints_and_keep_its_other_settings(tmp_path):
    f, users = tmp_path / "r.json5", tmp_path / "users.txt"
    users.write_text("a:b\n")
    f.write_text('{ // a comment\n listen: {endpoints: ["tcp/127.0.0.1:9"]}, scouting: {multicast: {enabled: true}},'
                 f' transport: {{auth: {{usrpwd: {{dictionary_file: "{users}"}}}}}} }}')
    cfg = router_config(config_file=f)
    assert get(cfg, "listen/endpoints") == ["tcp/127.0.0.1:9"]
    assert get(cfg, "scouting/multicast/enabled") is True
    cfg = router_config(["tcp/127.0.0.1:10"], ["tcp/127.0.0.1:11"], f, multicast_scouting=False)
    assert get(cfg, "listen/endpoints") == ["tcp/127.0.0.1:10"]
    assert get(cfg, "connect/endpoints") == ["tcp/127.0.0.1:11"]
    assert get(cfg, "scouting/multicast/enabled") is False
    assert get(cfg, "transport/auth/usrpwd/dictionary_file") == str(users)


@pytest.mark.parametrize("text, message", [
    ('{mode: "client"}', "mode is 'client'"),
    ('{mode: "router", bogus: 1}', "unknown field `bogus`"),
    ('{mode: "router", ', "expected identifier"),
])
def test_bad_config_files_are_one_clear_error(tmp_path, text, message):
    f = tmp_path / "bad.json5"
    f.write_text(text)
    with pytest.raises(LacedError, match=message) as info:
        router_config(config_file=f)
    assert str(f) in str(info.value) and ".rs:" not in str(info.value)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_two_clients_exchange_through_the_router_and_it_stops_on_a_signal(sig):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with router_process("--listen", endpoint) as (proc, notify):
        with opened(client_config(endpoint)) as a, opened(client_config(endpoint)) as b:
            assert exchange(a, b, "laced/test/router") == "hello laced/test/router"
            assert a.info.routers_zid() == b.info.routers_zid() and len(a.info.routers_zid()) == 1
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=5)
        assert proc.returncode == 0, err
        assert notify.wait_for("STOPPING", 1)["STOPPING"] == "1"
        assert "router closed" in err and "Traceback" not in err


def test_the_router_reports_its_connections_and_pings_the_watchdog():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    # WATCHDOG_USEC=0.2 s: a ping (and a status line) every 0.1 s
    with router_process("--listen", endpoint, env={"WATCHDOG_USEC": "200000"}) as (proc, notify):
        with opened(client_config(endpoint)), opened(client_config(endpoint)):
            notify.wait_for("WATCHDOG", 5)
            status = notify.wait_for("STATUS", 5)["STATUS"]
            while "2 clients" not in status:  # the second client may still be joining
                status = notify.wait_for("STATUS", 5)["STATUS"]
            assert status == "routing: 2 clients, 0 peers, 0 routers"
        proc.send_signal(signal.SIGTERM)
        proc.communicate(timeout=5)
        assert proc.returncode == 0


def test_an_endpoint_in_use_is_a_one_line_error_and_exit_2():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with router_process("--listen", endpoint):
        r = subprocess.run(laced_command("router", "--listen", endpoint), capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "cannot start the router" in r.stderr and "Address already in use" in r.stderr
    assert "Traceback" not in r.stderr and ".rs:" not in r.stderr


def test_a_client_cannot_open_without_a_router():
    # The negative control of the exchange test: client mode needs the router to be there.
    with pytest.raises(zenoh.ZError):
        zenoh.open(client_config(f"tcp/127.0.0.1:{free_port()}"))
