import numpy as np
import pytest

from laced.evaluation import EvalConfig, evaluate, prepare_windows
from laced.lace_map import LaceMap
from laced.observations import Observations
from laced.predictors import OFF_MAP_LOG_PROB, CvmPredictor, History, LacePredictor, Prediction
from laced.selection import select
from laced.tracks import resample
from laced.windows import cut_windows
from tests.synthetic import l_corridor_tracks, straight_tracks


def test_cvm_is_exact_for_a_straight_walker():
    seg = resample(straight_tracks())
    w = cut_windows(seg, 3, 20)
    pred = CvmPredictor().predict(History(w.history, 1.0), 20, 5, np.random.default_rng(0))
    assert pred.positions.shape == (len(w), 1, 20, 2)
    np.testing.assert_allclose(pred.positions[:, 0], w.future, atol=1e-9)


def test_lace_beats_cvm_at_20_s_in_a_corridor_with_a_turn(corridor_map):
    test_tracks = l_corridor_tracks(n_persons=30, seed=11, t0=2.0e9)
    seg = resample(test_tracks)
    cfg = EvalConfig(seeds=(0, 1))
    windows = prepare_windows(seg, cfg, None)
    assert len(windows) >= 30
    result = evaluate({"cvm": CvmPredictor(), "lace": LacePredictor(corridor_map)}, windows, cfg).to_json()
    cvm, lace = result["methods"]["cvm"], result["methods"]["lace"]
    assert lace["fde"][-1] < 0.5 * cvm["fde"][-1]
    assert lace["ade"][-1] < 0.7 * cvm["ade"][-1]
    assert lace["topk_ade"][-1] <= lace["ade"][-1]


def test_lace_is_seed_deterministic_and_shapes(corridor_map):
    seg = resample(l_corridor_tracks(n_persons=5, seed=3))
    w = cut_windows(seg, 3, 10)
    h = History(w.history, 1.0)
    p = LacePredictor(corridor_map)
    a = p.predict(h, 10, 7, np.random.default_rng(42))
    b = p.predict(h, 10, 7, np.random.default_rng(42))
    c = p.predict(h, 10, 7, np.random.default_rng(43))
    assert a.positions.shape == (len(w), 7, 10, 2) and a.step_log_prob.shape == (len(w), 7, 10)
    np.testing.assert_array_equal(a.positions, b.positions)
    assert not np.array_equal(a.positions, c.positions)


def test_off_map_steps_are_cvm_with_the_fixed_penalty(corridor_map):
    hist = np.array([[[100.0, 100.0], [101.0, 100.0], [102.0, 100.0], [103.0, 100.0]]])
    pred = LacePredictor(corridor_map).predict(History(hist, 1.0), 6, 3, np.random.default_rng(0))
    assert not pred.on_map.any()
    np.testing.assert_allclose(pred.step_log_prob, OFF_MAP_LOG_PROB)
    np.testing.assert_allclose(pred.positions[0, :, -1], [[109.0, 100.0]] * 3)


def test_speed_is_held_and_scores_are_log_laminar(corridor_map):
    hist = np.array([[[2.0, 0.0], [3.2, 0.0], [4.4, 0.0], [5.6, 0.0]]])
    pred = LacePredictor(corridor_map).predict(History(hist, 1.0), 15, 4, np.random.default_rng(1))
    steps = np.diff(np.concatenate([np.broadcast_to(hist[:, None, -1:], (1, 4, 1, 2)), pred.positions], axis=2), axis=2)
    np.testing.assert_allclose(np.linalg.norm(steps, axis=-1), 1.2, rtol=1e-9)
    assert pred.on_map[0, :, 0].all()
    assert (pred.step_log_prob[pred.on_map] <= 0).all()
    assert (pred.step_log_prob[pred.on_map] > OFF_MAP_LOG_PROB).any()


def test_high_kl_makes_lace_behave_like_cvm(corridor_map):
    seg = resample(l_corridor_tracks(n_persons=4, seed=5))
    w = cut_windows(seg, 3, 20)
    h = History(w.history, 1.0)
    cvm = CvmPredictor().predict(h, 20, 1, np.random.default_rng(0)).positions
    # beta about 1000: the kernel all but ignores sampled directions, as at a very turbulent spot
    stiff = LacePredictor(corridor_map, beta_scale=1000.0 / 10 ** corridor_map.kl_.min()).predict(h, 20, 3, np.random.default_rng(0)).positions
    normal = LacePredictor(corridor_map).predict(h, 20, 3, np.random.default_rng(0)).positions
    assert np.linalg.norm(stiff - cvm, axis=-1).mean() < 0.2 * np.linalg.norm(normal - cvm, axis=-1).mean()


def test_selection_modes():
    from laced.predictors import Prediction

    pos = np.zeros((1, 3, 2, 2))
    pos[0, :, :, 0] = [[1, 2], [3, 4], [5, 6]]
    lp = np.array([[[-1.0, -9.0], [-2.0, -1.0], [-5.0, -5.0]]])
    pred = Prediction(pos, lp, np.ones_like(lp, dtype=bool))
    ml, _ = select(pred, "most-likely")
    np.testing.assert_allclose(ml[0, :, 0], [3, 4])  # sample 1 scores -3 in total
    ph, _ = select(pred, "per-horizon")
    np.testing.assert_allclose(ph[0, :, 0], [1, 4])  # best up to h=1: sample 0; up to h=2: sample 1
    mean, _ = select(pred, "mean")
    np.testing.assert_allclose(mean[0, :, 0], [3, 4])
    with pytest.raises(ValueError, match="unknown selection"):
        select(pred, "best")


def test_history_validation():
    with pytest.raises(ValueError):
        History(np.zeros((2, 1, 2)), 1.0)
    with pytest.raises(ValueError, match="finite"):
        History(np.full((1, 3, 2), np.nan), 1.0)


def test_map_without_usable_clusters_predicts_off_map():
    model = LaceMap(centers=np.array([[0.0, 0.0]]), bounds=(-1, 1, -1, 1)).fit(
        Observations(np.array([0.0]), np.array([[50.0, 50.0]]), np.ones(1), np.zeros(1))
    )
    assert not model.usable_.any()
    hist = np.array([[[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0]]])
    pred = LacePredictor(model).predict(History(hist, 1.0), 3, 2, np.random.default_rng(0))
    assert not pred.on_map.any()
    np.testing.assert_array_equal(pred.start_cluster, [-1])
    # and the daemon publishes that person off the map, whichever method predicts
    from laced.config import load_config
    from laced.pipeline import Pipeline

    for method in ("lace", "cvm"):
        pipe = Pipeline({"lace": model}, load_config(None, {"predict.method": method}), learn=False)
        p = pipe.predictor.predict(History(hist, 1.0), 3, 2, np.random.default_rng(0))
        on, kl = pipe._dominance(hist[:, -1], p)
        assert not on.any() and np.isnan(kl).all()


def test_weighted_median_and_mode_selection_known_answers():
    from laced.predictors import Prediction

    # two samples, scores differing by T ln 3: weights 3 : 1
    pos = np.zeros((1, 2, 1, 2))
    pos[0, 1, 0, 0] = 4.0
    t = 30.0
    lp = np.array([[[0.0], [-t * np.log(3.0)]]])
    pred = Prediction(pos, lp, np.ones_like(lp, dtype=bool))
    np.testing.assert_allclose(select(pred, "weighted", temperature=t)[0][0, 0], [1.0, 0.0])
    np.testing.assert_allclose(select(pred, "weighted", temperature=1e-3)[0], select(pred, "most-likely")[0])
    np.testing.assert_allclose(select(pred, "weighted", temperature=1e9)[0], select(pred, "mean")[0])
    with pytest.raises(ValueError, match="temperature"):
        select(pred, "weighted", temperature=0.0)
    # geometric median of five points on a line: the middle one, whatever the outlier
    pos = np.zeros((1, 5, 1, 2))
    pos[0, :, 0, 0] = [0.0, 1.0, 2.0, 3.0, 100.0]
    pred = Prediction(pos, np.zeros((1, 5, 1)), np.ones((1, 5, 1), dtype=bool))
    np.testing.assert_allclose(select(pred, "median")[0][0, 0], [2.0, 0.0], atol=1e-2)
    # end-point mode: the sample in the middle of the tight group
    pos = np.zeros((1, 4, 1, 2))
    pos[0, :, 0] = [[0.1, 0.0], [0.0, 0.0], [0.0, 0.1], [10.0, 10.0]]
    pred = Prediction(pos, np.zeros((1, 4, 1)), np.ones((1, 4, 1), dtype=bool))
    np.testing.assert_allclose(select(pred, "mode")[0][0, 0], [0.0, 0.0])
    with pytest.raises(ValueError, match="full protocol"):
        select(pred, "mode", valid=np.zeros((1, 4, 1), dtype=bool))


def test_tables_follow_partial_fit_row_by_row(corridor_tracks):
    """After refinement the predictor updates only the changed clusters' tables; it must sample
    exactly as a predictor built from scratch on the refined map."""
    obs = Observations.from_segments(resample(corridor_tracks))
    model = LaceMap(40, random_state=0).fit(obs[: len(obs) // 2])
    seg = resample(l_corridor_tracks(n_persons=6, seed=9, t0=3e9))
    h = History(cut_windows(seg, 3, 10).history, 1.0)
    kept = LacePredictor(model)
    kept.predict(h, 10, 4, np.random.default_rng(0))  # tables built
    later = obs[len(obs) // 2 :]
    model.partial_fit(later[:50])  # a few clusters change
    assert 0 < len(model.changed_clusters(model.version_ - 1)) < model.n_clusters_
    a = kept.predict(h, 10, 4, np.random.default_rng(1))
    b = LacePredictor(model).predict(h, 10, 4, np.random.default_rng(1))
    np.testing.assert_array_equal(a.positions, b.positions)
    np.testing.assert_array_equal(a.step_log_prob, b.step_log_prob)


TABLES = ("_flat_cdf", "_flat_cell", "_guide", "_neg_beta", "_block_last", "_usable", "_usable_pos")


def test_tables_follow_map_growth_by_adding_rows(corridor_tracks, monkeypatch):
    """Growth appends clusters without data: the predictor keeps its tables and the usable
    lookup; once the new clusters learn they take the next rows. A cluster that learns before a
    usable one above it forces a full rebuild. Every time, the tables and the samples are exactly
    a fresh predictor's."""
    model = LaceMap(40, random_state=0).fit(Observations.from_segments(resample(corridor_tracks)))
    kept = LacePredictor(model)
    updated = []
    update_rows = kept._update_rows
    monkeypatch.setattr(kept, "_update_rows", lambda rows: (updated.append(int(np.count_nonzero(rows >= 0))),
                                                            update_rows(rows)))
    # Persons walking through the corridor and through each cluster about to grow.
    far = np.array([[60.0, 60.0], [70.0, 60.0]])
    xy = np.concatenate([cut_windows(resample(l_corridor_tracks(n_persons=4, seed=9, t0=3e9)), 3, 10).history[:6],
                         far[:, None, :] + np.array([[-3.0, 0.0], [-2.0, 0.0], [-1.0, 0.0], [0.0, 0.0]])[None]])
    h = History(xy, 1.0)

    def same_as_fresh():
        a = kept.predict(h, 10, 4, np.random.default_rng(5))
        fresh = LacePredictor(model)
        b = fresh.predict(h, 10, 4, np.random.default_rng(5))
        for name in TABLES:
            np.testing.assert_array_equal(getattr(kept, name), getattr(fresh, name), err_msg=name)
        np.testing.assert_array_equal(a.positions, b.positions)
        np.testing.assert_array_equal(a.step_log_prob, b.step_log_prob)
        np.testing.assert_array_equal(a.on_map, b.on_map)
        return a

    same_as_fresh()
    updated.clear()
    lookup = model.usable_lookup(kept.radius_m)[0]
    model.add_clusters(far, margin_m=2.0)
    assert model.changed_clusters(model.version_ - 1).tolist() == [40, 41]
    assert not same_as_fresh().on_map[-2:, :, 0].any()  # the new clusters have no data yet
    assert model.usable_lookup(kept.radius_m)[0] is lookup and updated == [0]

    def learn_at(i):
        t = model.t_max_ + 1.0 + np.arange(3)
        model.partial_fit(Observations(t, np.repeat(far[i : i + 1], 3, axis=0), np.ones(3), np.zeros(3)))

    learn_at(1)  # the upper one first: appended after the 40
    updated.clear()
    assert same_as_fresh().on_map[-1, :, 0].all()
    assert updated == [1]
    learn_at(0)  # now one below a usable cluster: all rows again
    updated.clear()
    assert same_as_fresh().on_map[-2, :, 0].all()
    assert updated == [42]


@pytest.fixture(scope="module")
def bundled_map():
    from laced import mapfile
    from laced.resources import default_map

    return mapfile.load(default_map())


def test_grown_clusters_extend_the_usable_lookup_and_predict_as_with_a_new_one(bundled_map):
    """Clusters grown between the map's centres, once they learn, join the usable-centre lookup
    by extension (only the cells near them are filled again; a build takes tens of ms). The
    predictions, for persons walking through them, are those with a lookup built anew. One
    grown beyond the lookup's grid builds it anew, with room for the next one beside it."""
    import copy

    model = copy.deepcopy(bundled_map)
    radius = LacePredictor(model).radius_m
    before = model.usable_lookup(radius)[0]
    c = model.cluster_centers_
    grown = (c[:2] + c[[np.argsort(np.hypot(*(c - c[i]).T))[1] for i in range(2)]]) / 2  # between neighbours
    model.add_clusters(grown)
    t = model.t_max_ + 1.0 + np.arange(6)
    model.partial_fit(Observations(t, np.repeat(grown, 3, axis=0), np.ones(6), np.zeros(6)))
    lookup = model.usable_lookup(radius)[0]
    assert lookup is not before and lookup._built_for == len(before.centres) == len(c)
    assert len(lookup.centres) == len(c) + 2
    rebuilt = copy.deepcopy(model)
    rebuilt._usable_lookup = None
    xy = np.concatenate([grown[:, None, :] + np.array([[-2.0, 0.0], [-1.0, 0.0], [0.0, 0.0]])[None],
                         c[5:25, None, :] + np.array([[0.0, -2.0], [0.0, -1.0], [0.0, 0.0]])[None]])
    h = History(xy, model.dt_s)
    a = LacePredictor(model).predict(h, 20, 5, np.random.default_rng(4))
    b = LacePredictor(rebuilt).predict(h, 20, 5, np.random.default_rng(4))
    assert rebuilt.usable_lookup(radius)[0]._built_for == len(c) + 2
    np.testing.assert_array_equal(a.positions, b.positions)
    np.testing.assert_array_equal(a.step_log_prob, b.step_log_prob)
    np.testing.assert_array_equal(a.on_map, b.on_map)
    np.testing.assert_array_equal(a.start_cluster, b.start_cluster)
    assert (a.start_cluster[:2] == [len(c), len(c) + 1]).all()
    # A cluster beyond the lookup's grid builds it anew, with room for the next ones there.
    east = model.bounds_.xmax + np.array([[3.0, 0.0], [6.0, 0.0]]) + [0.0, model.bounds_.ymin + 5.0]
    for i, k in ((0, len(c) + 3), (1, len(c) + 3)):  # built for: the build, then kept and extended
        model.add_clusters(east[i : i + 1])
        model.partial_fit(Observations(model.t_max_ + 1.0 + np.arange(3), np.repeat(east[i : i + 1], 3, axis=0), np.ones(3), np.zeros(3)))
        lookup = model.usable_lookup(radius)[0]
        assert lookup._built_for == k and len(lookup.centres) == len(c) + 3 + i


@pytest.mark.parametrize("which", ["corridor", "bundled"])  # the bundled one has heavy first cells
@pytest.mark.parametrize("n", [300, 20_000])  # the daemon's batches and the sorted large ones
def test_guide_table_draws_exactly_what_the_binary_search_draws(corridor_map, bundled_map, which, n):
    """The guide table is a shortcut, not an approximation: every draw, including u within
    rounding of 1 and cells of zero mass, is the cell the search over the flat CDF gives."""
    p = LacePredictor(corridor_map if which == "corridor" else bundled_map)
    p.predict(History(np.array([[[0.0, 0.0], [1.0, 0.0]]]), 1.0), 1, 1, np.random.default_rng(0))
    t = p._tables()
    rng = np.random.default_rng(3)
    c = rng.integers(0, len(t._usable), n)
    u = rng.random(n)
    u[:5] = [0.0, 1.0 - 2.0**-53, 1.0 - 2.0**-40, 0.5, 2.0**-30]
    u[5:10] = u[:5]
    c[5:10] = len(t._usable) - 1  # c + u rounded up to c + 1 past the last cluster
    u[10:100] = 1.0 - 2.0**-53  # rounded up to c + 1, the first edge of the next cluster
    assert (c[:10] + u[:10] == c[:10] + 1).any()
    expected = np.minimum(np.searchsorted(t._flat_cdf, c + u, side="right"), t._block_last[c])
    np.testing.assert_array_equal(t._draw_cells(c, u), expected)


def test_weighted_selection_without_a_mask_is_the_masked_one_with_all_valid():
    rng = np.random.default_rng(0)
    pred = Prediction(positions=rng.normal(size=(30, 7, 20, 2)), step_log_prob=rng.normal(size=(30, 7, 20)) * 3,
                      on_map=np.ones((30, 7, 20), dtype=bool))
    fast = select(pred, "weighted", None, 30.0)
    masked = select(pred, "weighted", np.ones((30, 7, 20), dtype=bool), 30.0)
    np.testing.assert_array_equal(fast[0], masked[0])
    np.testing.assert_array_equal(fast[1], masked[1])


def test_guide_table_is_the_search_at_every_bucket_edge(corridor_map):
    """Built by counting, not searching: every bucket the search at its two edges decides holds
    that answer, every other bucket is marked open."""
    from laced.predictors.lace import GUIDE_BUCKETS

    p = LacePredictor(corridor_map)
    p.predict(History(np.array([[[0.0, 0.0], [1.0, 0.0]]]), 1.0), 1, 1, np.random.default_rng(0))
    t = p._tables()
    k = len(t._usable)
    edges = np.arange(k)[:, None] + np.arange(GUIDE_BUCKETS + 1)[None, :] / GUIDE_BUCKETS
    found = np.searchsorted(t._flat_cdf, edges.ravel(), side="right").reshape(edges.shape)
    decided = found[:, 1:] == found[:, :-1]
    decided[:, 0] = False  # the first bucket is open by design (u within rounding of 1)
    guide = t._guide[:k]
    assert (t._guide[k:] < 0).all()
    np.testing.assert_array_equal(guide >= 0, decided)
    np.testing.assert_array_equal(guide[decided], found[:, :-1][decided])
