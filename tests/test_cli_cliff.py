import json

import numpy as np
import pytest
from typer.testing import CliRunner

from laced import mapfile
from laced.cli import app
from laced.resources import default_cliff_map
from tests.test_cli import corridor_csvs  # noqa: F401 - the shared fixture

runner = CliRunner()


@pytest.fixture(scope="module")
def corridor_maps(corridor_csvs, tmp_path_factory):  # noqa: F811
    train, _ = corridor_csvs
    d = tmp_path_factory.mktemp("maps")
    lace, cliff = d / "c.lace", d / "c.cliff"
    r = runner.invoke(app, ["build", str(train), "-o", str(lace), "--clusters", "60"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["build", str(train), "-o", str(cliff), "--kind", "cliff", "--grid", "1", "--radius", "1"])
    assert r.exit_code == 0, r.output
    assert "CLiFF-map of" in r.output
    return lace, cliff


def test_build_cliff_and_info(corridor_maps):
    _, cliff = corridor_maps
    r = runner.invoke(app, ["info", str(cliff), "--json"])
    assert r.exit_code == 0, r.output
    info = json.loads(r.output)
    assert info["kind"] == "cliff" and info["locations"] > 50 and info["grid_spacing_m"] == 1.0


def test_eval_all_methods_both_protocols(corridor_csvs, corridor_maps, tmp_path):  # noqa: F811
    _, test = corridor_csvs
    lace, cliff = corridor_maps
    js = tmp_path / "r.json"
    args = ["eval", str(test), "--map", str(lace), "--cliff-map", str(cliff), "--methods", "cvm,cliff,lace",
            "--seeds", "2", "--protocol", "both", "--json", str(js), "--per-window", "--plot", str(tmp_path / "c.png")]
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    assert "Table I" in r.output and "CLiFF-LHMP" in r.output and "paper" in r.output
    runs = json.loads(js.read_text())["protocols"]
    assert set(runs) == {"full", "paper"}
    full = runs["full"]
    assert full["methods"]["cliff"]["fde"][-1] < full["methods"]["cvm"]["fde"][-1]
    assert len(full["per_window"]["xy"]) == full["windows"]
    assert len(full["per_window"]["errors"]["cliff"][0]) == len(full["horizons_s"])
    assert (tmp_path / "c-full.png").exists() and (tmp_path / "c-paper.png").exists()
    # --map takes a CLiFF map as well: the file says which kind it is.
    r = runner.invoke(app, ["eval", str(test), "--map", str(lace), "--map", str(cliff), "--methods", "cliff", "--seeds", "1"])
    assert r.exit_code == 0, r.output


def test_cliff_needs_a_cliff_map(corridor_csvs, corridor_maps):  # noqa: F811
    _, test = corridor_csvs
    lace, _ = corridor_maps
    r = runner.invoke(app, ["eval", str(test), "--map", str(lace), "--methods", "cvm,cliff"])
    assert r.exit_code == 2 and "needs a CLiFF map" in r.output
    r = runner.invoke(app, ["eval", str(test), "--cliff-map", str(lace), "--methods", "cliff"])
    assert r.exit_code == 2 and "not a CLiFF map" in r.output


def test_bundled_default_cliff_map():
    model = mapfile.load(default_cliff_map())
    assert model.kind == "cliff" and model.n_locations_ > 400
    assert default_cliff_map().stat().st_size < 200_000
    r = runner.invoke(app, ["eval", "--methods", "cvm,cliff", "--seeds", "1", "--samples", "2", "--horizon", "8"])
    assert r.exit_code == 0, r.output
    assert "CLiFF-LHMP" in r.output


def test_import_cliff_command(tmp_path):
    csv = tmp_path / "c.csv"
    rows = np.array([[0, 0, 0.1, 1.2, 0.05, 0, 0, 0.02, 1.0, 1, 1.0], [1, 0, 1.6, 1.0, 0.05, 0, 0, 0.02, 1.0, 1, 0.4]])
    np.savetxt(csv, rows, delimiter=",")
    out = tmp_path / "imp.cliff"
    r = runner.invoke(app, ["import-cliff", str(csv), "-o", str(out)])
    assert r.exit_code == 0, r.output
    assert "2 locations, 2 components" in r.output
    assert mapfile.load(out).kind == "cliff"
    bad = tmp_path / "bad.csv"
    bad.write_text("0,0,0.1\n")
    r = runner.invoke(app, ["import-cliff", str(bad), "-o", str(out)])
    assert r.exit_code == 2 and "expected 11 columns" in r.output


def test_build_cliff_without_usable_locations_is_one_line(corridor_csvs, tmp_path):  # noqa: F811
    # One person walking 8 s at 1 m/s: observations 1 m apart, never 5 within 1 m of a location.
    few = tmp_path / "few.csv"
    np.savetxt(few, [[1e9 + t, 1, float(t), 0.1 * t] for t in range(9)], delimiter=",", fmt=["%.3f", "%d", "%.3f", "%.3f"])
    r = runner.invoke(app, ["build", str(few), "--kind", "cliff", "-o", str(tmp_path / "x.cliff")])
    assert r.exit_code == 2 and "no grid location has 5 moving observations" in r.output, r.output
    train, _ = corridor_csvs
    r = runner.invoke(app, ["build", str(train), "--kind", "magic"])
    assert r.exit_code == 2 and "unknown map kind 'magic'" in r.output
