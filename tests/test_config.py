import json
import tomllib

import numpy as np
import pytest
from typer.testing import CliRunner

from laced.cli import app
from laced.config import Config, load_config, parse_assignment, to_toml, with_overrides
from laced.errors import LacedError
from laced.transport import zenoh_config

runner = CliRunner()


def test_defaults_file_and_overrides(tmp_path):
    f = tmp_path / "laced.toml"
    f.write_text('site = "mall"\n[limits]\nmax_persons = 300\n[learn]\nenabled = false\n')
    cfg = load_config(f, {"limits.max_persons": 400, "predict.horizon_s": None})
    assert cfg.site == "mall" and cfg.limits.max_persons == 400 and not cfg.learn.enabled
    assert cfg.predict.horizon_s == 20.0 and cfg.limits.track_timeout_s == 3.0
    assert with_overrides(cfg, {"predict.seed": 7}).predict.seed == 7


def test_printed_toml_reads_back_to_the_same_config():
    cfg = load_config(None, {"zenoh.connect": ["tcp/127.0.0.1:7000"], "learn.half_life_s": 3600.0})
    text = to_toml(cfg)
    assert "# observations farther than this from every centre are pooled (m)" in text
    from msgspec import convert

    assert convert(tomllib.loads(text), Config) == cfg


@pytest.mark.parametrize(
    "overrides, message",
    [
        ({"limits.max_persons": 0}, "$.limits.max_persons"),
        ({"limits.nonsense": 1}, "unknown field `nonsense`"),
        ({"site": "a/b"}, "one Zenoh key chunk"),
        ({"zenoh.mode": "satellite"}, "$.zenoh.mode"),
        # every frame would otherwise fail, allocating the roll-out
        ({"predict.horizon_s": 1e9}, "<= 600.0 - at `$.predict.horizon_s`"),
        ({"limits.restart_after_s": 0}, "$.limits.restart_after_s"),
        # an infinite reach never finished building the nearest-centre grid of the first frame
        ({"predict.radius_m": float("inf")}, "<= 1000.0 - at `$.predict.radius_m`"),
    ],
)
def test_bad_settings_name_the_field(overrides, message):
    with pytest.raises(LacedError) as info:
        load_config(None, overrides)
    assert message in str(info.value)


def test_serve_applies_the_file_then_its_named_flags_then_set(tmp_path):
    # The order the README gives: a --set comes last, so it wins over a named flag too.
    from laced.cli import _effective_config

    f = tmp_path / "laced.toml"
    f.write_text('site = "file"\n[predict]\nhorizon_s = 9.0\nsamples = 4\n')
    cfg = _effective_config(f, ["predict.horizon_s=7"], {"predict.horizon_s": 5.0, "site": "flag"})
    assert (cfg.site, cfg.predict.horizon_s, cfg.predict.samples) == ("flag", 7.0, 4)


def test_set_values_and_config_show(tmp_path):
    assert parse_assignment("learn.enabled=false") == ("learn.enabled", False)
    assert parse_assignment("predict.method=cvm") == ("predict.method", "cvm")
    r = runner.invoke(app, ["config", "show", "--set", "limits.max_persons=12"])
    assert r.exit_code == 0, r.output
    assert tomllib.loads(r.output)["limits"]["max_persons"] == 12
    bad = tmp_path / "bad.toml"
    bad.write_text("[limits\n")
    r = runner.invoke(app, ["config", "show", "--config", str(bad)])
    assert r.exit_code == 2 and "not valid TOML" in r.output


def test_zenoh_config_defaults_to_a_loopback_peer_without_multicast():
    def get(cfg, key):
        return json.loads(cfg.get_json(key))

    z = zenoh_config(Config().zenoh)
    assert get(z, "mode") == "peer"
    assert get(z, "listen/endpoints") == ["tcp/127.0.0.1:7447"]
    assert get(z, "scouting/multicast/enabled") is False
    c = zenoh_config(load_config(None, {"zenoh.mode": "client", "zenoh.connect": ["tcp/127.0.0.1:9"]}).zenoh)
    assert get(c, "mode") == "client" and get(c, "connect/endpoints") == ["tcp/127.0.0.1:9"]
    assert get(c, "listen/endpoints") == []


def test_deploy_example_config_lists_every_setting_at_its_default():
    from pathlib import Path

    example = Path(__file__).resolve().parents[1] / "deploy" / "laced.toml"
    assert load_config(example) == Config()
    body = example.read_text().split("\n\n", 1)[1]
    assert body == to_toml(Config()), "regenerate deploy/laced.toml with laced config show"


def test_a_file_the_zenoh_config_names_that_cannot_be_read_is_one_line(tmp_path):
    # A client whose CA file is missing gets only zenoh's "Unable to connect", as when its
    # router is down: laced waited a minute for the router, then said so.
    from laced.demo import free_port
    from laced.router import router_config

    ca = tmp_path / "tls" / "ca.pem"
    client = tmp_path / "client.json5"
    client.write_text(f'{{mode: "client", transport: {{link: {{tls: {{root_ca_certificate: "{ca}"}}}}}}}}')
    r = runner.invoke(app, ["serve", "--zenoh-config", str(client), "--connect", f"tls/127.0.0.1:{free_port()}"])
    assert r.exit_code == 2, r.output
    assert f"transport/link/tls/root_ca_certificate: cannot read {ca} (No such file or directory)" in r.output
    router = tmp_path / "router.json5"
    router.write_text(f'{{mode: "router", transport: {{auth: {{usrpwd: {{dictionary_file: "{tmp_path}"}}}}}}}}')
    with pytest.raises(LacedError, match=r"usrpwd/dictionary_file: cannot read .* \(Is a directory\)"):
        router_config(config_file=router)


def test_a_bad_endpoint_names_the_setting_without_zenohs_wrapping():
    r = runner.invoke(app, ["serve", "--listen", "bogus"])
    assert r.exit_code == 2
    assert "zenoh settings rejected: zenoh.listen ['bogus']: Endpoints must be of the form" in r.output
    assert "Json5Err" not in r.output and "line 1" not in r.output, r.output


def test_zenoh_config_file_with_flags_on_top():
    from pathlib import Path

    peer = Path(__file__).resolve().parents[1] / "deploy" / "zenoh" / "peer-loopback.json5"
    cfg = load_config(None, {"zenoh.config_file": str(peer), "zenoh.listen": ["tcp/127.0.0.1:7999"]})
    z = zenoh_config(cfg.zenoh)
    assert json.loads(z.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7999"]
    assert json.loads(z.get_json("scouting/multicast/enabled")) is False
    with pytest.raises(LacedError, match="not a usable zenoh config"):
        zenoh_config(load_config(None, {"zenoh.config_file": str(peer.parent / "missing.json5")}).zenoh)
    # zenoh.multicast_scouting is applied on top of the file like the other settings, also when on
    # (it was ignored then: the file's 'enabled: false' stayed)
    on = load_config(None, {"zenoh.config_file": str(peer), "zenoh.multicast_scouting": True})
    assert json.loads(zenoh_config(on.zenoh).get_json("scouting/multicast/enabled")) is True


def test_a_zenoh_config_file_without_listen_endpoints_listens_on_loopback_only(tmp_path):
    # Zenoh's own default would be every interface (tcp/[::]:0); laced keeps to loopback
    f = tmp_path / "peer.json5"
    f.write_text('{ mode: "peer" }')
    z = zenoh_config(load_config(None, {"zenoh.config_file": str(f)}).zenoh)
    assert json.loads(z.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    f.write_text('{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:7000"] } }')
    z = zenoh_config(load_config(None, {"zenoh.config_file": str(f)}).zenoh)
    assert json.loads(z.get_json("listen/endpoints")) == []
    f.write_text('{ mode: "peer", listen: { endpoints: ["tcp/0.0.0.0:7448"] } }')  # configured: kept
    z = zenoh_config(load_config(None, {"zenoh.config_file": str(f)}).zenoh)
    assert json.loads(z.get_json("listen/endpoints")) == ["tcp/0.0.0.0:7448"]


def test_a_config_path_that_cannot_be_read_is_one_line_and_exit_2(tmp_path):
    import subprocess

    from tests.netutil import laced_command

    folder = tmp_path / "laced.toml"
    folder.mkdir()  # e.g. a volume mounted where the file was meant to be
    for args in (("config", "show"), ("serve",)):
        r = subprocess.run(laced_command(*args, "--config", str(folder)), capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
        assert r.stderr.strip() == f"laced: error: {folder}: cannot read the config file (Is a directory)"


def test_a_broken_zenoh_config_file_is_named_on_one_line_with_where(tmp_path):
    # zenoh's JSON5 parser draws its error over several lines; the CLI prints one
    f = tmp_path / "zenoh.json5"
    for text, where in (('{\n  mode: "peer",\n  listen: {\n', "line 4, column 1: expected"),
                        ('{ mode: "peer", scoutng: {} }', "unknown field `scoutng`")):
        f.write_text(text)
        with pytest.raises(LacedError) as info:
            zenoh_config(load_config(None, {"zenoh.config_file": str(f)}).zenoh)
        message = str(info.value)
        assert message.startswith(f"{f}: not a usable zenoh config (") and where in message, message
        assert "\n" not in message and "Message {" not in message, message


def test_a_track_timeout_shorter_than_the_track_gap_is_refused_naming_both():
    # The buffers forget a person after the timeout, so with a shorter timeout than max_gap_s
    # the online learning grid split tracks that `laced build` (laced.tracks.resample) continues.
    from laced.buffers import TrackBuffers

    buf = TrackBuffers(1.0, 3, max_gap_s=1.5, timeout_s=1.0, max_persons=4)
    for t in (100.0, 100.5, 101.7, 102.2):  # a 1.2 s gap: within max_gap_s, past the timeout
        n = len(buf.update(0, t, ["a"], np.array([[t, 0.0]])).observations)
    assert n == 0  # the piece restarted at 101.7; offline, 102 is a grid point of one piece
    with pytest.raises(LacedError, match=r"limits.track_timeout_s 1 is shorter than predict.max_gap_s 1.5"):
        load_config(None, {"limits.track_timeout_s": 1.0})
    assert load_config(None, {"limits.track_timeout_s": 1.0, "predict.max_gap_s": 1.0}).limits.track_timeout_s == 1.0


def test_a_pool_smaller_than_a_growth_cell_needs_fails_at_start():
    with pytest.raises(LacedError, match=r"learn.max_pooled 40 is below learn.growth_min_observations 50"):
        load_config(None, {"learn.max_pooled": 40})
    assert load_config(None, {"learn.max_pooled": 40, "learn.growth": False}).learn.max_pooled == 40
