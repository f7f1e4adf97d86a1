from pathlib import Path

import numpy as np
import pytest

from laced import mapfile
from laced.cliff_map import CliffMap
from laced.errors import MapFileError
from laced.geometry import TWO_PI, Bounds, wrap_angle
from laced.import_cliff import import_cliff_csv
from laced.observations import Observations, observed_motion
from laced.predictors import OFF_MAP_LOG_PROB, CliffPredictor, CvmPredictor, History
from laced.evaluation import EvalConfig, evaluate, prepare_windows
from laced.tracks import resample
from laced.windows import cut_windows
from tests.synthetic import l_corridor_tracks

REFERENCE = Path(__file__).resolve().parents[2] / "shared" / "data" / "reference-maps"


def location_near(model, xy):
    return int(np.argmin(np.linalg.norm(model.locations_ - xy, axis=1)))


def test_corridor_map_flows_east_then_north(corridor_cliff_map):
    m = corridor_cliff_map
    top = m.dominant_component_
    east = location_near(m, (6.0, 0.0))
    north = location_near(m, (25.0, 20.0))
    assert abs(wrap_angle(m.means_[top[east], 0])) < 0.1
    assert abs(wrap_angle(m.means_[top[north], 0] - np.pi / 2)) < 0.1
    np.testing.assert_allclose(m.means_[top[[east, north]], 1], 1.2, atol=0.05)
    assert m.observation_ratio_.max() == 1.0 and np.all(m.motion_ratio_ == 1.0)
    np.testing.assert_allclose(np.bincount(m.component_location_, m.weights_), 1.0)
    # Every location sits on the 1 m grid from the lower corner and has data within 1 m.
    offset = (m.locations_ - [m.bounds_.xmin, m.bounds_.ymin]) / m.grid_spacing_m
    np.testing.assert_allclose(offset, np.round(offset), atol=1e-9)


def test_motion_and_observation_ratios(rng):
    n = 400
    moving = Observations(np.arange(n, dtype=float), rng.normal(0, 0.2, (n, 2)), np.full(n, 1.2),
                          rng.normal(0, 0.1, n) % TWO_PI)
    standing = Observations(np.arange(100, dtype=float), rng.normal(0, 0.2, (100, 2)), np.full(100, 0.02),
                            rng.uniform(0, TWO_PI, 100))
    far = Observations(np.arange(50, dtype=float), rng.normal(0, 0.2, (50, 2)) + 10, np.full(50, 1.0),
                       np.full(50, 2.0))
    m = CliffMap(bounds=(-3, 13, -3, 13)).fit(Observations.concatenate([moving, standing, far]))
    centre = location_near(m, (0, 0))
    assert m.motion_ratio_[centre] == pytest.approx(400 / 500, abs=0.02)
    assert m.observation_ratio_[centre] == 1.0
    assert m.observation_ratio_[location_near(m, (10, 10))] == pytest.approx(50 / 500, abs=0.03)
    # The standing observations' random directions do not make a component of their own.
    assert np.diff(m.component_ptr_)[centre] == 1


def test_archive_round_trip(corridor_cliff_map, tmp_path):
    path = mapfile.save(corridor_cliff_map, tmp_path / "c.cliff")
    back = mapfile.load(path)
    assert back.kind == "cliff" and back.n_locations_ == corridor_cliff_map.n_locations_
    for name in ("locations_", "means_", "covariances_", "weights_", "observation_ratio_", "component_location_"):
        np.testing.assert_array_equal(getattr(back, name), getattr(corridor_cliff_map, name))
    assert back.get_params() == corridor_cliff_map.get_params()


def test_invalid_parameters_are_named():
    obs = Observations(np.zeros(1), np.zeros((1, 2)), np.ones(1), np.zeros(1))
    with pytest.raises(ValueError, match="bandwidth_direction_deg must be at most 45"):
        CliffMap(bandwidth_direction_deg=60).fit(obs)
    with pytest.raises(ValueError, match="grid_spacing_m must be positive"):
        CliffMap(grid_spacing_m=0).fit(obs)
    with pytest.raises(ValueError, match="radius_m must be positive, got True"):
        CliffMap(radius_m=True).fit(obs)


def test_cliff_beats_cvm_in_a_corridor_with_a_turn(corridor_cliff_map):
    seg = resample(l_corridor_tracks(n_persons=30, seed=11, t0=2.0e9))
    cfg = EvalConfig(seeds=(0, 1))
    windows = prepare_windows(seg, cfg, None)
    result = evaluate({"cvm": CvmPredictor(), "cliff": CliffPredictor(corridor_cliff_map)}, windows, cfg).to_json()
    cvm, cliff = result["methods"]["cvm"], result["methods"]["cliff"]
    assert cliff["fde"][-1] < 0.6 * cvm["fde"][-1]
    assert cliff["topk_fde"][-1] <= cliff["fde"][-1]


def test_seeded_shapes_speed_held_and_off_map_penalty(corridor_cliff_map):
    w = cut_windows(resample(l_corridor_tracks(n_persons=5, seed=3)), 3, 10)
    h = History(w.history, 1.0)
    p = CliffPredictor(corridor_cliff_map)
    a = p.predict(h, 10, 6, np.random.default_rng(7))
    b = p.predict(h, 10, 6, np.random.default_rng(7))
    assert a.positions.shape == (len(w), 6, 10, 2)
    np.testing.assert_array_equal(a.positions, b.positions)
    start = np.broadcast_to(w.history[:, None, -1:], (len(w), 6, 1, 2))
    steps = np.linalg.norm(np.diff(np.concatenate([start, a.positions], axis=2), axis=2), axis=-1)
    speed, _ = observed_motion(w.history, 1.0)
    np.testing.assert_allclose(steps, np.broadcast_to(speed[:, None, None], steps.shape), rtol=1e-9)
    assert a.on_map[:, :, 0].all() and np.all(a.step_log_prob[a.on_map] > OFF_MAP_LOG_PROB)
    far = np.array([[[100.0, 100.0], [101.0, 100.0], [102.0, 100.0], [103.0, 100.0]]])
    off = p.predict(History(far, 1.0), 6, 3, np.random.default_rng(0))
    assert not off.on_map.any()
    np.testing.assert_allclose(off.step_log_prob, OFF_MAP_LOG_PROB)
    np.testing.assert_allclose(off.positions[0, :, -1], [[109.0, 100.0]] * 3)


def two_location_map(ratio_north: float, ratio_south: float) -> CliffMap:
    """Two locations 0.5 m either side of the origin: one says north, one says south."""
    m = CliffMap()
    narrow = np.diag([1e-4, 1e-4])
    m._set_learned(
        locations=np.array([[0.0, 0.5], [0.0, -0.5]]), n_obs=np.array([10.0, 10.0]),
        motion_ratio=np.ones(2), observation_ratio=np.array([ratio_north, ratio_south]),
        component_location=np.array([0, 1]), means=np.array([[np.pi / 2, 1.0], [3 * np.pi / 2, 1.0]]),
        covariances=np.stack([narrow, narrow]), weights=np.ones(2), bounds=Bounds(-1, 1, -1, 1), n_seen=20,
        time_span=(0.0, 1.0), sources=(), version=0,
    )
    return m


@pytest.mark.parametrize("ratios, sign", [((0.9, 0.2), 1.0), ((0.2, 0.9), -1.0)])
def test_the_best_observed_location_within_reach_steers(ratios, sign):
    hist = np.array([[[-0.3, 0.0], [-0.2, 0.0], [-0.1, 0.0], [0.0, 0.0]]])
    pred = CliffPredictor(two_location_map(*ratios), radius_m=1.0).predict(History(hist, 1.0), 1, 20, np.random.default_rng(0))
    turn = np.arctan2(pred.positions[0, :, 0, 1], pred.positions[0, :, 0, 0])
    # beta = 1: a sampled direction pi / 2 away turns the heading by (pi / 2) exp(-(pi / 2)^2).
    np.testing.assert_allclose(turn, sign * np.pi / 2 * np.exp(-((np.pi / 2) ** 2)), atol=0.01)
    # The score is the mixture's log-density at the sampled velocity: the narrow peak, about log(1 / (2 pi 1e-4)).
    assert np.all(np.abs(pred.step_log_prob - np.log(1 / (TWO_PI * 1e-4))) < 3)


def write_cliff_csv(path, rows):
    np.savetxt(path, np.asarray(rows, dtype=float), delimiter=",", fmt="%.6g")
    return path


def test_import_groups_rows_into_locations(tmp_path):
    rows = [
        [0, 0, 0.1, 1.2, 0.05, 0.0, 0.0, 0.02, 0.7, 1, 0.5],
        [0, 0, 3.2, 1.0, 0.05, 0.01, 0.01, 0.02, 0.3, 1, 0.5],
        [1, 0, -0.5, 1.1, 1e-4, -2e-3, -2e-3, 1e-2, 1.0, 1, 0.2],  # indefinite, as in the published maps
    ]
    model, lifted = import_cliff_csv(write_cliff_csv(tmp_path / "c.csv", rows))
    assert model.n_locations_ == 2 and lifted == 1 and model.grid_spacing_m == 1.0
    np.testing.assert_allclose(model.weights_, [0.7, 0.3, 1.0])
    np.testing.assert_allclose(model.observation_ratio_, [0.5, 0.2])
    assert model.means_[2, 0] == pytest.approx(TWO_PI - 0.5)
    assert np.all(np.linalg.eigvalsh(model.covariances_) > 0)
    back = mapfile.from_bytes(mapfile.to_bytes(model))
    np.testing.assert_allclose(back.covariances_, model.covariances_)


def test_import_errors_name_the_line_and_field(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("# a comment\n0,0,0.1,1.2,0.05,0,0,0.02,0.7,1,0.5\n0,1,0.1,1.2,0.05,0,0,0.02,-0.7,1,0.5\n")
    with pytest.raises(MapFileError, match=r"bad.csv:3: weight must be positive"):
        import_cliff_csv(bad)
    short = write_cliff_csv(tmp_path / "short.csv", [[0, 0, 1, 1, 1]])
    with pytest.raises(MapFileError, match="expected 11 columns"):
        import_cliff_csv(short)
    with pytest.raises(MapFileError, match="no such file"):
        import_cliff_csv(tmp_path / "missing.csv")


@pytest.mark.skipif(not (REFERENCE / "cliff_middle_area_1024.csv").exists(), reason="reference maps not present")
def test_import_the_authors_middle_area_map():
    model, lifted = import_cliff_csv(REFERENCE / "cliff_middle_area_1024.csv")
    assert model.n_locations_ == 794 and len(model.weights_) == 1389 and 0 < lifted < 50
    hist = np.array([[[-12.0, 4.0], [-13.0, 4.0], [-14.0, 4.0], [-15.0, 4.0]]])
    pred = CliffPredictor(model).predict(History(hist, 1.0), 10, 5, np.random.default_rng(0))
    assert pred.on_map[0, :, 0].all() and np.isfinite(pred.step_log_prob).all()


def test_reach_lookup_matches_brute_force(rng):
    from laced.predictors.cliff import _Reach

    locations = rng.uniform(0, 10, (300, 2))
    priority = rng.integers(0, 5, 300) / 5.0  # many ties, broken by distance
    reach = _Reach.build(locations, priority, 1.0)
    pos = rng.uniform(-2, 12, (4000, 2))
    loc, hit = reach.best(pos)
    d = np.linalg.norm(pos[:, None] - locations[None], axis=2)
    key = np.where(d <= 1.0, priority[None] * 1e3 - d, -np.inf)
    want = np.argmax(key, axis=1)
    want_hit = np.isfinite(key.max(axis=1))
    np.testing.assert_array_equal(hit, want_hit)
    np.testing.assert_array_equal(loc[hit], want[want_hit])
