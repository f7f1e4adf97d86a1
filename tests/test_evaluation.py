import numpy as np
from rich.console import Console
from scipy.spatial import cKDTree

from laced.evaluation import EvalConfig, evaluate, prepare_windows
from laced.predictors import CvmPredictor, LacePredictor
from laced.report import eval_table
from laced.tracks import resample
from tests.synthetic import l_corridor_tracks


def test_json_shape_and_deterministic_methods(corridor_map):
    seg = resample(l_corridor_tracks(n_persons=12, seed=4, t0=3e9))
    cfg = EvalConfig(horizon_steps=10, seeds=(0, 1, 2))
    w = prepare_windows(seg, cfg, None)
    out = evaluate({"cvm": CvmPredictor(), "lace": LacePredictor(corridor_map)}, w, cfg).to_json()
    assert set(out) == {"windows", "persons", "horizons_s", "methods", "config"}
    assert out["windows"] == len(w) and out["persons"] == 12
    assert out["horizons_s"] == [float(h) for h in range(1, 11)]
    for name in ("cvm", "lace"):
        assert set(out["methods"][name]) == {"ade", "fde", "ade_std", "fde_std", "topk_ade", "topk_fde", "on_map_start"}
        assert len(out["methods"][name]["ade"]) == 10
    assert out["methods"]["cvm"]["topk_ade"] is None
    assert out["methods"]["cvm"]["ade_std"] == [0.0] * 10
    assert out["methods"]["lace"]["ade_std"][-1] > 0
    assert out["config"]["seeds"] == [0, 1, 2]


def test_the_share_of_windows_starting_on_the_map_is_reported(corridor_map):
    seg = resample(l_corridor_tracks(n_persons=12, seed=4, t0=3e9))
    cfg = EvalConfig(horizon_steps=10, seeds=(0, 1))
    w = prepare_windows(seg, cfg, None)
    # Every third window moved 500 m away, off the map: a map of another place for those.
    away = np.zeros(len(w), dtype=bool)
    away[::3] = True
    w.history[away] += 500.0
    w.future[away] += 500.0
    m = corridor_map
    near = cKDTree(m.cluster_centers_[m.usable_]).query(w.current)[0] <= 1.0
    assert 0.4 < near.mean() < 0.67  # the moved ones are off, most of the others on
    out = evaluate({"cvm": CvmPredictor(), "lace": LacePredictor(m, radius_m=1.0)}, w, cfg).to_json()
    assert out["methods"]["lace"]["on_map_start"] == round(float(near.mean()), 4)
    assert out["methods"]["cvm"]["on_map_start"] is None  # no map to be on
    console = Console(width=200, record=True)
    console.print(eval_table(out))
    assert f"windows starting on the map (within reach; off it a method steps as CVM): LaCE-LHMP {100 * near.mean():.0f} %" in console.export_text()


def test_same_seeds_same_numbers_and_every_method_on_identical_windows(corridor_map):
    seg = resample(l_corridor_tracks(n_persons=8, seed=6, t0=3e9))
    cfg = EvalConfig(horizon_steps=8, seeds=(5,), batch_size=3)
    w = prepare_windows(seg, cfg, None)
    a = evaluate({"lace": LacePredictor(corridor_map)}, w, cfg)
    b = evaluate({"lace": LacePredictor(corridor_map)}, w, cfg)
    np.testing.assert_array_equal(a.methods["lace"].errors, b.methods["lace"].errors)
    assert a.methods["lace"].errors.shape == (1, len(w), 8)


def test_paper_protocol_stops_trajectories_off_the_map(corridor_map):
    seg = resample(l_corridor_tracks(n_persons=12, seed=7, t0=3e9))
    cfg = EvalConfig(horizon_steps=30, seeds=(0,), protocol="paper")
    w = prepare_windows(seg, cfg, None)
    out = evaluate({"cvm": CvmPredictor(), "lace": LacePredictor(corridor_map)}, w, cfg).to_json()
    scored = out["methods"]["lace"]["scored_windows"]
    assert scored == sorted(scored, reverse=True)
    assert out["methods"]["cvm"]["scored_windows"] == [len(w)] * 30


def _straight_off_the_map(horizon: int):
    """A LaCE walker heading east at 1 m/s from x = 0 along map centres at x = 0..5 (r_s = 1 m):
    beta so large that no drawn direction turns it, so its points are exactly x = 1, 2, ...;
    x = 6 is the last point within reach of a centre, x = 7 the first one off the map."""
    from laced.lace_map import LaceMap
    from laced.observations import Observations
    from laced.predictors.lace import PAPER_SETTINGS
    from laced.windows import Windows

    centres = np.column_stack([np.arange(6.0), np.zeros(6)])
    xy = np.repeat(centres, 20, axis=0)
    obs = Observations(np.arange(len(xy), dtype=float), xy, np.full(len(xy), 1.0), np.zeros(len(xy)))
    m = LaceMap(6, centers=centres, bounds=(-1, 6, -1, 1)).fit(obs)
    predictor = LacePredictor(m, radius_m=1.0, **{**PAPER_SETTINGS, "beta_scale": 1e6})
    history = np.column_stack([np.arange(-3.0, 1.0), np.zeros(4)])[None]
    future = np.column_stack([np.arange(1.0, horizon + 1), np.zeros(horizon)])[None]
    w = Windows(history, future, np.zeros(1, np.int64), np.zeros(1), np.zeros(1, np.int64), 1.0)
    return predictor, w


def test_paper_protocol_scores_a_trajectory_only_at_points_on_the_map():
    # The authors' code stops a trajectory before its first point with no centre within r_s:
    # x = 7 is never predicted, so horizons 1..6 are scored and 7..10 are not (the step that
    # landed on x = 7 started on the map, which is no reason to score where it landed).
    predictor, w = _straight_off_the_map(10)
    for select in ("most-likely", "per-horizon"):
        cfg = EvalConfig(horizon_steps=10, seeds=(0,), protocol="paper", select=select, select_samples=None)
        out = evaluate({"lace": predictor}, w, cfg)
        assert out.to_json()["methods"]["lace"]["scored_windows"] == [1] * 6 + [0] * 4
        np.testing.assert_allclose(out.methods["lace"].errors[0, 0, :6], 0.0, atol=1e-12)
        assert np.isnan(out.methods["lace"].errors[0, 0, 6:]).all()
    # The full protocol keeps every step, off the map as CVM.
    full = evaluate({"lace": predictor}, w, EvalConfig(horizon_steps=10, seeds=(0,), select="most-likely"))
    np.testing.assert_allclose(full.methods["lace"].errors[0, 0], 0.0, atol=1e-12)


def test_horizons_are_the_times_of_the_steps_at_any_time_step():
    # A 2.5 Hz site resampled at its own 0.4 s: the JSON said 1.2000000000000002 s for step 3
    # (19.200000000000003 for step 48), so a horizon looked up as 1.2 was not found.
    seg = resample(l_corridor_tracks(n_persons=10, seed=2), dt_s=0.4)
    cfg = EvalConfig(obs_steps=3, horizon_steps=50, seeds=(0,), protocol="full")
    result = evaluate({"cvm": CvmPredictor()}, prepare_windows(seg, cfg, None), cfg).to_json()
    assert result["horizons_s"][2] == 1.2 and result["horizons_s"][47] == 19.2 and result["horizons_s"][-1] == 20.0
    assert result["horizons_s"] == [float(f"{0.4 * h:.6f}") for h in range(1, 51)]


def test_the_map_reach_is_said_of_what_each_kind_of_map_has(corridor_map, corridor_cliff_map):
    # CLiFF-LHMP alone was said to start "within 1 m of a centre": a CLiFF-map has grid locations.
    from laced.predictors import CliffPredictor
    from laced.report import coverage_line

    cfg = EvalConfig(seeds=(0,), protocol="full")
    windows = prepare_windows(resample(l_corridor_tracks(n_persons=8, seed=3, t0=2e9)), cfg, None)
    for predictors, said in (({"cliff": CliffPredictor(corridor_cliff_map)}, "within 1 m of a CLiFF location;"),
                             ({"lace": LacePredictor(corridor_map)}, "within 1 m of a centre;"),
                             ({"cliff": CliffPredictor(corridor_cliff_map), "lace": LacePredictor(corridor_map)},
                              "within 1 m of a centre or a CLiFF location;")):
        result = evaluate(predictors, windows, cfg).to_json()
        result["config"]["radius_m"] = 1.0
        (line,) = coverage_line(result)
        assert said in line.plain, line.plain
