"""Every example Zenoh config in deploy/zenoh/ opens with the pinned zenoh and carries traffic.

The examples name production paths (/etc/laced/zenoh/...) and ports; the tests copy them with
those paths pointing into a temporary directory and the endpoints moved to free loopback ports,
and change nothing else.
"""

import json
from pathlib import Path

import pytest
import zenoh

from tests.netutil import exchange, free_port, opened, router_process, write_tls_files

DEPLOY = Path(__file__).resolve().parent.parent / "deploy" / "zenoh"
ETC = "/etc/laced/zenoh/"


def get(cfg, key):
    return json.loads(cfg.get_json(key))


def load(name: str, tmp_path: Path, **endpoints: list[str]) -> zenoh.Config:
    """The example with /etc/laced/zenoh/ moved under tmp_path and the given endpoints replaced."""
    text = (DEPLOY / name).read_text()
    local = tmp_path / name
    local.write_text(text.replace(ETC, f"{tmp_path}/"))
    cfg = zenoh.Config.from_file(str(local))
    for key, value in endpoints.items():
        cfg.insert_json5(f"{key}/endpoints", json.dumps(value))
    return cfg


def test_every_example_parses_and_keeps_multicast_off():
    names = sorted(p.name for p in DEPLOY.glob("*.json5"))
    assert names == ["client-tls-auth.json5", "client.json5", "peer-loopback.json5", "router-tls-auth.json5"]
    for name in names:
        cfg = zenoh.Config.from_file(str(DEPLOY / name))
        assert get(cfg, "scouting/multicast/enabled") is False, name


def test_peer_loopback_is_laceds_default_and_a_client_reaches_it(tmp_path):
    cfg = zenoh.Config.from_file(str(DEPLOY / "peer-loopback.json5"))
    assert get(cfg, "mode") == "peer" and get(cfg, "listen/endpoints") == ["tcp/127.0.0.1:7447"]
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    peer_cfg = load("peer-loopback.json5", tmp_path, listen=[endpoint])
    client_cfg = load("client.json5", tmp_path, connect=[endpoint])
    with opened(peer_cfg) as peer, opened(client_cfg) as client:
        assert exchange(client, peer, "laced/default/predictions/cam1")
        assert exchange(peer, client, "laced/default/tracks/cam1")


def test_client_example_talks_through_laced_router(tmp_path):
    cfg = zenoh.Config.from_file(str(DEPLOY / "client.json5"))
    assert get(cfg, "mode") == "client" and get(cfg, "connect/endpoints") == ["tcp/127.0.0.1:7447"]
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with router_process("--listen", endpoint):
        with opened(load("client.json5", tmp_path, connect=[endpoint])) as a, \
                opened(load("client.json5", tmp_path, connect=[endpoint])) as b:
            assert exchange(a, b, "laced/site1/predictions/cam1")


@pytest.fixture
def tls_files(tmp_path):
    """The example's certificate, key and password files under tmp_path; the router config file."""
    tls = write_tls_files(tmp_path / "tls")
    assert tls["ca"] == tmp_path / "tls" / "ca.pem"  # the example's file names
    # edge-router: the credentials router-tls-auth.json5 itself presents to an upstream router
    (tmp_path / "users.txt").write_text(
        "laced:right-password\nconsumer:another-one\nedge-router:change-me-router-password\n")
    router_file = tmp_path / "router.json5"
    router_file.write_text((DEPLOY / "router-tls-auth.json5").read_text().replace(ETC, f"{tmp_path}/"))
    return router_file


@pytest.fixture
def tls_router(tls_files):
    """laced router --config router-tls-auth.json5 on a loopback tls port, with real cert files."""
    endpoint = f"tls/127.0.0.1:{free_port()}"
    # --listen replaces the example's tls/0.0.0.0: the tests listen on loopback only.
    with router_process("--config", str(tls_files), "--listen", endpoint):
        yield endpoint


def tls_client(tmp_path, endpoint, password="right-password", user="laced", ca=True):
    cfg = load("client-tls-auth.json5", tmp_path, connect=[endpoint])
    cfg.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": password}))
    if not ca:
        cfg.insert_json5("transport/link/tls/root_ca_certificate", "null")
    return cfg


def test_tls_router_with_passwords_carries_traffic_between_authenticated_clients(tmp_path, tls_router):
    with opened(tls_client(tmp_path, tls_router)) as a, \
            opened(tls_client(tmp_path, tls_router, "another-one", "consumer")) as b:
        assert exchange(a, b, "laced/site1/predictions/cam1")


@pytest.mark.parametrize("change", [
    {"password": "wrong-password"},
    {"user": "mallory", "password": "right-password"},
    {"ca": False},  # the router's certificate is not trusted without the CA
])
def test_tls_router_refuses_bad_credentials_and_untrusted_certificates(tmp_path, tls_router, change):
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        zenoh.open(tls_client(tmp_path, tls_router, **change))


def test_tls_router_refuses_plain_tcp(tmp_path, tls_router):
    port = tls_router.rsplit(":", 1)[1]
    cfg = load("client.json5", tmp_path, connect=[f"tcp/127.0.0.1:{port}"])
    with pytest.raises(zenoh.ZError):
        zenoh.open(cfg)


def test_scale_out_an_edge_router_behind_an_upstream_router(tmp_path, tls_files, tls_router):
    # deploy/README.md's layout: the site's daemon publishes at its edge router, which connects
    # (TLS, its own user/password) to an upstream router where consumers subscribe to every site.
    edge = f"tls/127.0.0.1:{free_port()}"
    with router_process("--config", str(tls_files), "--listen", edge, "--connect", tls_router):
        with opened(tls_client(tmp_path, tls_router, "another-one", "consumer")) as consumer, \
                opened(tls_client(tmp_path, edge)) as daemon:
            assert exchange(consumer, daemon, "laced/hall-a/predictions/cam1",
                            subscribe_to="laced/*/predictions/**") == "hello laced/hall-a/predictions/cam1"
