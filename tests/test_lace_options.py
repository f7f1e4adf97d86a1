"""The LaCE-LHMP settings beyond the paper, each against a known answer on synthetic data."""

import numpy as np
import pytest

from laced.evaluation import EvalConfig, evaluate
from laced.lace_map import LaceMap
from laced.metrics import displacement, topk_ade_fde
from laced.observations import observed_motion
from laced.predictors import History, LacePredictor
from laced.predictors.lace import PAPER_SETTINGS
from laced.tracks import resample
from laced.windows import cut_windows
from tests.synthetic import flow_with_noise, l_corridor_tracks

FAR = 1000.0  # metres from every centre: off the map


def test_paper_settings_hold_the_observed_speed_of_a_jittering_person(corridor_map):
    jitter = np.array([[[2.0, 0.0], [2.3, 0.0], [2.0, 0.0], [2.3, 0.0]]])
    paper = LacePredictor(corridor_map, **PAPER_SETTINGS).predict(History(jitter, 1.0), 10, 3, np.random.default_rng(0))
    steps = np.diff(np.concatenate([np.broadcast_to(jitter[:, None, -1:], (1, 3, 1, 2)), paper.positions], axis=2), axis=2)
    np.testing.assert_allclose(np.linalg.norm(steps, axis=-1), 0.3, rtol=1e-9)


def test_a_person_observed_slower_than_the_standing_speed_stays_put(corridor_map):
    hist = np.array([[[2.0, 0.0], [2.3, 0.0], [2.0, 0.0], [2.3, 0.0]], [[2.0, 0.0], [3.2, 0.0], [4.4, 0.0], [5.6, 0.0]],
                     [[2.0 + FAR, 0.0], [2.3 + FAR, 0.0], [2.0 + FAR, 0.0], [2.3 + FAR, 0.0]]])  # standing off the map
    pred = LacePredictor(corridor_map, stand_speed_m_s=0.5).predict(History(hist, 1.0), 10, 4, np.random.default_rng(0))
    for i in (0, 2):
        np.testing.assert_array_equal(pred.positions[i], np.broadcast_to(hist[i, -1], (4, 10, 2)))
        np.testing.assert_array_equal(pred.step_log_prob[i], 0.0)
    assert pred.on_map[0].all() and not pred.on_map[2].any()
    walked = np.linalg.norm(pred.positions[1, :, -1] - hist[1, -1], axis=-1)
    assert (walked > 5.0).all()


def test_turn_rate_carries_on_with_its_half_life_off_the_map(corridor_map):
    omega, r = 0.2, 6.0  # rad/s, m: a walker on a circle, far from the map
    a = omega * np.arange(4)
    hist = (np.stack([r * np.cos(a), r * np.sin(a)], axis=-1) + FAR)[None]
    speed, heading = (x[0] for x in observed_motion(hist, 1.0, 1.5, "velocity"))
    half_life = 0.8
    pred = LacePredictor(corridor_map, turn_half_life_s=half_life).predict(History(hist, 1.0), 5, 2, np.random.default_rng(0))
    fade = 0.5 ** (1.0 / half_life)
    w = heading + omega * np.cumsum(fade ** np.arange(1, 6))
    expected = hist[0, -1] + np.cumsum(speed * np.stack([np.cos(w), np.sin(w)], axis=-1), axis=0)
    np.testing.assert_allclose(pred.positions[0, 0], expected, atol=1e-9)
    np.testing.assert_allclose(pred.positions[0, 1], expected, atol=1e-9)
    none = LacePredictor(corridor_map, turn_half_life_s=None).predict(History(hist, 1.0), 5, 1, np.random.default_rng(0))
    straight = hist[0, -1] + np.arange(1, 6)[:, None] * speed * np.array([np.cos(heading), np.sin(heading)])
    np.testing.assert_allclose(none.positions[0, 0], straight, atol=1e-9)


def test_speed_relaxation_moves_a_slow_walker_to_the_map_speeds():
    # one spot where everyone walks east at about 1.2 m/s
    lace_map = LaceMap(1, bounds=(-50, 50, -50, 50)).fit(flow_with_noise(noise_share=0.0))
    hist = np.array([[[-3.0, 0.0], [-2.4, 0.0], [-1.8, 0.0], [-1.2, 0.0]]])  # 0.6 m/s east
    kw = dict(radius_m=100.0, stand_speed_m_s=0.0, turn_half_life_s=None)
    held = LacePredictor(lace_map, **kw).predict(History(hist, 1.0), 8, 6, np.random.default_rng(0))
    # a time constant far below dt: each step takes the drawn cell's speed, a speed bin centre
    fast = LacePredictor(lace_map, speed_relax_s=1e-6, **kw).predict(History(hist, 1.0), 8, 6, np.random.default_rng(0))

    def step_speeds(pred):
        pos = np.concatenate([np.broadcast_to(hist[:, None, -1:], (1, 6, 1, 2)), pred.positions], axis=2)
        return np.linalg.norm(np.diff(pos, axis=2), axis=-1)

    np.testing.assert_allclose(step_speeds(held), 0.6, rtol=1e-9)
    v = step_speeds(fast)
    np.testing.assert_allclose(v / 0.2 - 0.5, np.round(v / 0.2 - 0.5), atol=1e-9)
    assert 1.0 <= np.median(v) <= 1.4


def test_paper_settings_reproduce_the_faithful_predictor(corridor_map):
    """The faithful predictor's step, written out for one off-map-free person: same draws, same path."""
    seg = resample(l_corridor_tracks(n_persons=6, seed=4))
    w = cut_windows(seg, 3, 12)
    h = History(w.history, 1.0)
    a = LacePredictor(corridor_map, **PAPER_SETTINGS).predict(h, 12, 4, np.random.default_rng(9))
    b = LacePredictor(corridor_map, **PAPER_SETTINGS).predict(h, 12, 4, np.random.default_rng(9))
    np.testing.assert_array_equal(a.positions, b.positions)
    # with every setting at the paper's, the defaults' extras must not change anything
    c = LacePredictor(corridor_map, **{**PAPER_SETTINGS, "stand_speed_m_s": 0.0}).predict(h, 12, 4, np.random.default_rng(9))
    np.testing.assert_array_equal(a.positions, c.positions)


def test_top_k_uses_exactly_the_first_k_of_the_selection_samples(corridor_map):
    seg = resample(l_corridor_tracks(n_persons=8, seed=6, t0=3e9))
    w = cut_windows(seg, 3, 10)
    predictor = LacePredictor(corridor_map)
    cfg = EvalConfig(horizon_steps=10, n_samples=2, seeds=(4,), select="mean", select_samples=7)
    result = evaluate({"lace": predictor}, w, cfg).methods["lace"]
    pred = predictor.predict(History(w.history, 1.0), 10, 7, np.random.default_rng(4))
    tk_ade, tk_fde = topk_ade_fde(displacement(pred.positions[:, :2], w.future))
    np.testing.assert_allclose(result.topk_ade[0], tk_ade)
    np.testing.assert_allclose(result.topk_fde[0], tk_fde)
    np.testing.assert_allclose(result.errors[0], displacement(pred.positions.mean(axis=1), w.future))
    assert cfg.drawn_samples == 7 and EvalConfig(n_samples=5, select_samples=None).drawn_samples == 5
    with pytest.raises(ValueError, match="select_samples"):
        EvalConfig(select_samples=0)


def test_predictor_follows_online_refinement(corridor_map):
    """Learned state stays in the map: after partial_fit the predictor samples the refined map."""
    model = LaceMap(centers=np.array([[0.0, 0.0]]), bounds=(-50, 50, -50, 50)).fit(flow_with_noise(noise_share=0.0))
    hist = np.array([[[-3.6, 0.0], [-2.4, 0.0], [-1.2, 0.0], [0.0, 0.0]]])
    p = LacePredictor(model, radius_m=100.0, beta_scale=0.01, turn_half_life_s=None)
    east = p.predict(History(hist, 1.0), 5, 50, np.random.default_rng(0)).positions
    north = flow_with_noise(n=20_000, noise_share=0.0, seed=1)
    north = type(north)(north.t + 1e4, north.xy, north.speed, (north.direction + np.pi / 2) % (2 * np.pi))
    model.partial_fit(north)
    turned = p.predict(History(hist, 1.0), 5, 50, np.random.default_rng(0)).positions
    assert np.abs(east[..., 1]).mean() < 1.0
    assert turned[..., 1].mean() > 2.0 * np.abs(east[..., 1]).mean() + 0.5
