import json
from datetime import datetime, timezone

import numpy as np
import pytest
from typer.testing import CliRunner

from laced import mapfile
from laced.cli import app
from laced.resources import default_map, sample_tracks
from tests.synthetic import l_corridor_tracks

runner = CliRunner()


def write_csv(path, tracks):
    rows = np.column_stack([tracks.t, tracks.person, tracks.xy])
    np.savetxt(path, rows, delimiter=",", fmt=["%.3f", "%d", "%.3f", "%.3f"])
    return path


@pytest.fixture(scope="module")
def corridor_csvs(tmp_path_factory):
    d = tmp_path_factory.mktemp("csv")
    train = write_csv(d / "train.csv", l_corridor_tracks(n_persons=60, seed=0))
    test = write_csv(d / "test.csv", l_corridor_tracks(n_persons=20, seed=1, t0=2e9))
    return train, test


def test_a_map_of_more_clusters_than_its_data_fills_is_said_at_build(corridor_csvs, tmp_path, caplog):
    # The paper's 500 clusters built silently from an hour of a small room (THOR-MAGNI: 18
    # observations a cluster, over 900 cells each).
    train, _ = corridor_csvs
    r = runner.invoke(app, ["build", str(train), "-o", str(tmp_path / "thin.lace"), "--clusters", "200"])
    assert r.exit_code == 0, r.output
    assert "200 clusters from 2,340 observations, about 11.7 each" in caplog.text and "--clusters 117 or fewer" in caplog.text
    caplog.clear()
    r = runner.invoke(app, ["build", str(train), "-o", str(tmp_path / "fine.lace"), "--clusters", "60"])
    assert r.exit_code == 0 and "observations, about" not in caplog.text, r.output


def test_build_info_eval_round_trip(corridor_csvs, tmp_path):
    train, test = corridor_csvs
    out = tmp_path / "c.lace"
    r = runner.invoke(app, ["build", str(train), "-o", str(out), "--clusters", "60"])
    assert r.exit_code == 0, r.output
    assert "60 clusters" in r.output
    r = runner.invoke(app, ["info", str(out), "--json"])
    assert r.exit_code == 0, r.output
    summary = json.loads(r.output)
    assert summary["clusters"] == 60
    # The text form is for reading: units, thousands separators, the time span in UTC.
    r = runner.invoke(app, ["info", str(out)])
    x0, x1, y0, y1 = summary["bounds_m"]
    assert f"bounds_m: x {x0:g}..{x1:g} m, y {y0:g}..{y1:g} m ({x1 - x0:g} x {y1 - y0:g} m)" in r.output
    assert f"observations: {summary['observations']:,}" in r.output and summary["observations"] >= 1000
    t0 = summary["time_span_s"][0]
    assert f"time_span_s: {datetime.fromtimestamp(t0, timezone.utc):%Y-%m-%d %H:%M:%S} .. " in r.output
    kl = summary["kl_nats"]
    assert f"kl_nats: min {kl['min']:.4g}, median {kl['median']:.4g}, max {kl['max']:.4g}" in r.output
    # The parameters as the constructor takes them, bounds as --bounds takes them (not a dict repr).
    assert "params: n_clusters=60, dt_s=1, bounds=unset, " in r.output and "half_life_s=unset" in r.output
    assert "{'" not in r.output
    js, png = tmp_path / "r.json", tmp_path / "r.png"
    r = runner.invoke(
        app, ["eval", str(test), "--map", str(out), "--seeds", "2", "--json", str(js), "--plot", str(png)]
    )
    assert r.exit_code == 0, r.output
    assert "LaCE-LHMP" in r.output and "CVM" in r.output
    result = json.loads(js.read_text())
    assert result["methods"]["lace"]["fde"][-1] < result["methods"]["cvm"]["fde"][-1]
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bad_csv_is_one_line_and_exit_code_2(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("1.0,1,2.0,3.0\n2.0,1,oops,3.0\n")
    r = runner.invoke(app, ["build", str(bad), "-o", str(tmp_path / "x.lace")])
    assert r.exit_code == 2
    lines = [line for line in r.output.splitlines() if line.strip()]
    assert len(lines) == 1 and "bad.csv:2: x_m is not a number" in lines[0]
    assert "Traceback" not in r.output


def test_corrupt_map_is_one_line_and_exit_code_2(tmp_path):
    bad = tmp_path / "bad.lace"
    bad.write_bytes(b"PK\x03\x04garbage")
    r = runner.invoke(app, ["info", str(bad)])
    assert r.exit_code == 2 and "not a laced map file" in r.output


def test_unknown_method_and_bad_bounds(tmp_path):
    r = runner.invoke(app, ["eval", "--methods", "cvm,magic"])
    assert r.exit_code == 2 and "unknown method 'magic'" in r.output
    r = runner.invoke(app, ["eval", "--bounds", "1,2,3"])
    assert r.exit_code == 2 and "XMIN,XMAX,YMIN,YMAX" in r.output


def test_bundled_sample_and_default_map_work_offline():
    model = mapfile.load(default_map())
    assert model.kind == "lace" and model.has_running_sums_ and model.n_clusters_ == 500
    assert sample_tracks("test").stat().st_size < 1_000_000
    r = runner.invoke(app, ["eval", "--seeds", "1", "--samples", "2", "--horizon", "10"])
    assert r.exit_code == 0, r.output
    assert "windows" in r.output


def test_import_mat_command(tmp_path):
    from tests.test_import_mat import write_reference

    mat, csv, *_ = write_reference(tmp_path)
    out = tmp_path / "imp.lace"
    r = runner.invoke(app, ["import-mat", str(mat), str(csv), "-o", str(out)])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["info", str(out)])
    assert r.exit_code == 0 and "cannot be refined" in r.output
    assert "time_span_s: unknown" in r.output  # the authors' files carry no times


def test_eval_presets_and_overrides(corridor_csvs, tmp_path):
    train, test = corridor_csvs
    out = tmp_path / "c.lace"
    assert runner.invoke(app, ["build", str(train), "-o", str(out), "--clusters", "60"]).exit_code == 0
    js = tmp_path / "paper.json"
    r = runner.invoke(app, ["eval", str(test), "--map", str(out), "--seeds", "1", "--preset", "paper", "--json", str(js)])
    assert r.exit_code == 0, r.output
    cfg = json.loads(js.read_text())["config"]
    assert cfg["preset"] == "paper" and cfg["select"] == "most-likely" and cfg["select_samples"] is None
    assert cfg["method_options"]["beta_scale"] == 1.0 and cfg["method_options"]["stand_speed_m_s"] == 0.0
    js = tmp_path / "default.json"
    r = runner.invoke(
        app, ["eval", str(test), "--map", str(out), "--seeds", "1", "--turn-half-life", "0", "--beta-scale", "0.5",
              "--select-samples", "8", "--json", str(js)],
    )
    assert r.exit_code == 0, r.output
    cfg = json.loads(js.read_text())["config"]
    assert cfg["select"] == "weighted" and cfg["select_samples"] == 8
    assert cfg["method_options"]["turn_half_life_s"] is None and cfg["method_options"]["beta_scale"] == 0.5
    r = runner.invoke(app, ["eval", str(test), "--map", str(out), "--preset", "fast"])
    assert r.exit_code == 2 and "unknown preset" in r.output


def test_help_paragraphs_wrap_to_the_terminal_not_the_source():
    # serve's docstring is wrapped at 100 columns in the source; on a wide terminal each of its
    # paragraphs must come out as one line, not broken where the source broke it.
    result = runner.invoke(app, ["serve", "--help"], env={"COLUMNS": "400", "TERMINAL_WIDTH": "400"})
    assert result.exit_code == 0
    lines = [line.strip() for line in result.output.splitlines()]
    assert any(line.startswith("Keys: {prefix}") and line.endswith("Stop with SIGTERM or Ctrl-C.") for line in lines)


def test_version_is_the_package_version():
    from laced import __version__

    r = runner.invoke(app, ["--version"])
    assert r.exit_code == 0 and r.output.strip() == f"laced {__version__}"
    # The option sits on the group: commands and the bare group behave as before.
    assert runner.invoke(app, ["info", "--help"]).exit_code == 0
