"""Every `laced plot` figure rendered from small data: a valid, non-empty PNG."""

import json

import matplotlib.image
import numpy as np
import pytest
from typer.testing import CliRunner

from laced import mapfile
from laced.cli import app
from laced.evaluation import EvalConfig, evaluate, prepare_windows
from laced.predictors import CliffPredictor, CvmPredictor, LacePredictor
from laced.tracks import resample
from tests.synthetic import l_corridor_tracks
from tests.test_cli import write_csv

runner = CliRunner()


@pytest.fixture(scope="module")
def files(tmp_path_factory, corridor_tracks, corridor_map, corridor_cliff_map):
    d = tmp_path_factory.mktemp("fig")
    test_tracks = l_corridor_tracks(n_persons=20, seed=1, t0=2e9)
    cfg = EvalConfig(seeds=(0, 1), protocol="full")
    windows = prepare_windows(resample(test_tracks), cfg, None)
    predictors = {"cvm": CvmPredictor(), "cliff": CliffPredictor(corridor_cliff_map), "lace": LacePredictor(corridor_map)}
    result = evaluate(predictors, windows, cfg).to_json(per_window=True)
    result["config"]["bounds"] = list(corridor_map.bounds_)
    (d / "r.json").write_text(json.dumps(result))
    return {
        "dir": d,
        "lace": mapfile.save(corridor_map, d / "c.lace"),
        "cliff": mapfile.save(corridor_cliff_map, d / "c.cliff"),
        "train": write_csv(d / "train.csv", corridor_tracks),
        "test": write_csv(d / "test.csv", test_tracks),
        "result": d / "r.json",
    }


def check_png(path, min_side=300):
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    image = matplotlib.image.imread(path)
    assert min(image.shape[:2]) >= min_side
    assert image[..., :3].std() > 0.01  # something is drawn, not a blank canvas


def run(*args):
    r = runner.invoke(app, ["plot", *map(str, args)])
    assert r.exit_code == 0, r.output
    assert "wrote" in r.output


def test_map_figure_for_both_kinds(files):
    out = files["dir"] / "map.png"
    run("map", files["lace"], files["cliff"], "-o", out)
    check_png(out)
    image = matplotlib.image.imread(out)
    assert image.shape[1] > 1.8 * image.shape[0]  # two panels side by side


def test_map_figure_defaults_to_the_bundled_maps(tmp_path):
    # README, "Figures": every figure has defaults (the bundled maps), as `plot kl` does.
    out = tmp_path / "map.png"
    run("map", "-o", out)
    check_png(out)
    assert matplotlib.image.imread(out).shape[1] > 1.8 * matplotlib.image.imread(out).shape[0]  # LaCE and CLiFF


def test_cluster_figure(files):
    out = files["dir"] / "cluster.png"
    run("cluster", "7", files["train"], "--map", files["lace"], "-o", out)
    check_png(out)
    r = runner.invoke(app, ["plot", "cluster", "999", str(files["train"]), "--map", str(files["lace"])])
    assert r.exit_code == 2 and "does not exist" in r.output
    r = runner.invoke(app, ["plot", "cluster", "1", "--map", str(files["cliff"])])
    assert r.exit_code == 2 and "needs a LaCE map" in r.output


def test_kl_figure(files):
    out = files["dir"] / "kl.png"
    run("kl", files["lace"], "-o", out)
    check_png(out)


def test_fde_figure(files):
    out = files["dir"] / "fde.png"
    run("fde", files["result"], "--method", "cliff", "--horizon", "20", "--bin", "2", "--min-windows", "1", "-o", out)
    check_png(out)
    r = runner.invoke(app, ["plot", "fde", str(files["result"]), "--horizon", "33"])
    assert r.exit_code == 2 and "horizon 33 s is not in this result" in r.output
    # A bin size and threshold that leave every bin blank are an error, not an empty figure.
    r = runner.invoke(app, ["plot", "fde", str(files["result"]), "--min-windows", "100000", "-o", str(files["dir"] / "none.png")])
    assert r.exit_code == 2 and "no 1 m bin holds 100000 windows (the busiest holds" in r.output
    assert not (files["dir"] / "none.png").exists()


def test_curves_figure(files):
    out = files["dir"] / "curves.png"
    run("curves", files["result"], "-o", out)
    check_png(out)


def test_examples_figure(files):
    out = files["dir"] / "examples.png"
    run("examples", files["test"], "--map", files["lace"], "--map", files["cliff"], "--methods", "cvm,cliff,lace",
        "--count", "2", "--horizon", "10", "--samples", "4", "-o", out)
    check_png(out)
    image = matplotlib.image.imread(out)
    assert image.shape[1] > image.shape[0]  # three methods across, two windows down
    picked = files["dir"] / "picked.png"
    run("examples", files["test"], "--map", files["lace"], "--methods", "lace", "--window", "0", "-o", picked)
    check_png(picked)


def test_examples_default_to_the_methods_of_the_maps_given(files):
    # A site with a LaCE map only: the default methods were cvm,cliff,lace whatever the maps, so
    # the figure failed with "method 'cliff' needs a CLiFF map" for a method nobody asked for.
    out = files["dir"] / "lace-only.png"
    run("examples", files["test"], "--map", files["lace"], "--count", "1", "--horizon", "10", "-o", out)
    check_png(out)


def test_fde_needs_per_window_errors(files, tmp_path):
    result = json.loads(files["result"].read_text())
    del result["per_window"]
    path = tmp_path / "bare.json"
    path.write_text(json.dumps(result))
    r = runner.invoke(app, ["plot", "fde", str(path)])
    assert r.exit_code == 2 and "no per-window errors" in r.output
    assert np.isfinite(result["methods"]["lace"]["fde"][-1])
