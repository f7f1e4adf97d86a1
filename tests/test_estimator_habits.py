"""The scikit-learn estimator habits of the maps and predictors, as a library user meets them."""

import numpy as np
import pytest

from laced.cliff_map import CliffMap
from laced.errors import NotFittedError
from laced.lace_map import LaceMap
from laced.predictors import CliffPredictor, CvmPredictor, History, LacePredictor
from tests.synthetic import random_observations

HISTORY = History(np.array([[[1.0, 1.0], [2.0, 1.2], [3.0, 1.4], [4.0, 1.6]]]), 1.0)


@pytest.mark.parametrize("name", ["laminar_", "kl_", "raw_", "n_obs_", "usable_", "n_clusters_"])
def test_learned_attributes_of_an_unfitted_lace_map_raise_not_fitted(name):
    with pytest.raises(NotFittedError, match="not fitted"):
        getattr(LaceMap(5), name)
    assert not hasattr(LaceMap(5), name)  # still an AttributeError, as scikit-learn's


@pytest.mark.parametrize("name", ["n_locations_", "component_ptr_", "dominant_component_"])
def test_learned_attributes_of_an_unfitted_cliff_map_raise_not_fitted(name):
    with pytest.raises(NotFittedError, match="not fitted"):
        getattr(CliffMap(), name)


@pytest.mark.parametrize("predictor", [LacePredictor(LaceMap(5)), CliffPredictor(CliffMap())], ids=["lace", "cliff"])
def test_predicting_from_an_unfitted_map_raises_not_fitted(predictor):
    with pytest.raises(NotFittedError, match="not fitted"):
        predictor.predict(HISTORY, 5, 2, np.random.default_rng(0))


@pytest.mark.parametrize("chunk_size", [0, -1, 2.5])
def test_a_chunk_size_below_one_is_refused_by_name(chunk_size):
    # -1 used to feed no observation through the filter (a uniform laminar, silently); 0 failed
    # in range().
    with pytest.raises(ValueError, match="chunk_size"):
        LaceMap(4, chunk_size=chunk_size).fit(random_observations(n=200))


def test_partial_fit_validates_the_parameters_too():
    m = LaceMap(4).fit(random_observations(n=200))
    m.half_life_s = -5.0  # a negative half-life grew the old sums instead of decaying them
    with pytest.raises(ValueError, match="half_life_s"):
        m.partial_fit(random_observations(n=50, seed=1))


@pytest.mark.parametrize(
    "model",
    [LaceMap(7, bounds=(0.0, 10.0, 0.0, 10.0), centers=np.ones((2, 2)), chunk_size=64, random_state=3),
     CliffMap(grid_spacing_m=2.0, bounds=(0.0, 10.0, 0.0, 10.0))],
    ids=["lace", "cliff"],
)
def test_get_params_set_params_and_clone_follow_scikit_learn(model):
    from sklearn.base import clone

    params = model.get_params(deep=False)
    assert params["bounds"] is model.bounds  # as given, not converted: clone checks identity
    copy = clone(model)
    assert copy is not model and type(copy) is type(model)
    assert {k: v for k, v in copy.get_params().items() if k != "centers"} == {
        k: v for k, v in params.items() if k != "centers"}
    assert copy.set_params(dt_s=0.5) is copy and copy.dt_s == 0.5 and model.dt_s == 1.0
    with pytest.raises(ValueError, match="Invalid parameter"):
        copy.set_params(no_such_parameter=1)


def test_a_clone_of_a_fitted_map_is_unfitted_and_refits_identically():
    from sklearn.base import clone

    X = random_observations(n=400)
    fitted = LaceMap(6, random_state=2).fit(X)
    fresh = clone(fitted)
    assert not hasattr(fresh, "cluster_centers_")
    np.testing.assert_array_equal(fresh.fit(X).laminar_, fitted.laminar_)


def test_a_loaded_map_has_the_saved_parameters_as_the_constructor_takes_them(tmp_path):
    from laced import mapfile

    model = LaceMap(4, bounds=(0.0, 10.0, 0.0, 10.0)).fit(random_observations(n=200))
    loaded = mapfile.load(mapfile.save(model, tmp_path / "m.lace"))
    assert loaded.bounds == (0.0, 10.0, 0.0, 10.0) and loaded.get_params() == model.get_params()


@pytest.fixture(scope="module")
def lace_predictor():
    return LacePredictor(LaceMap(6, random_state=0).fit(random_observations(n=600)))


def test_history_takes_lists_and_ints_as_float64(lace_predictor):
    xy = [[[1, 1], [2, 1], [3, 2], [4, 2]]]
    as_list = lace_predictor.predict(History(xy, 1.0), 5, 3, np.random.default_rng(0))
    as_float = lace_predictor.predict(History(np.array(xy, dtype=float), 1.0), 5, 3, np.random.default_rng(0))
    assert History(xy, 1.0).xy.dtype == np.float64
    np.testing.assert_array_equal(as_list.positions, as_float.positions)


@pytest.mark.parametrize("kind", ["lace", "cliff"])
def test_samplers_take_a_seed_as_well_as_a_generator(kind):
    X = random_observations(n=600)
    predictor = LacePredictor(LaceMap(6).fit(X)) if kind == "lace" else CliffPredictor(CliffMap().fit(X))
    h = History(np.array([[[1.0, 1.0], [2.0, 1.2], [3.0, 1.4], [4.0, 1.6]]] * 3) + np.arange(3)[:, None, None], 1.0)
    by_seed = predictor.predict(h, 6, 4, 11)
    by_generator = predictor.predict(h, 6, 4, np.random.default_rng(11))
    np.testing.assert_array_equal(by_seed.positions, by_generator.positions)
    assert predictor.predict(h, 6, 4, None).positions.shape == (3, 4, 6, 2)


@pytest.mark.parametrize("model", [LaceMap(4), CliffMap()], ids=["lace", "cliff"])
def test_fit_checks_the_observations_fields_by_name(model):
    from laced.observations import Observations

    X = random_observations(n=300)
    with pytest.raises(ValueError, match=r"t \(300,\).*speed \(10,\)"):
        model.fit(Observations(X.t, X.xy, X.speed[:10], X.direction))
    with pytest.raises(TypeError, match="direction must hold numbers"):
        model.fit(Observations(X.t, X.xy, X.speed, X.direction.astype(str)))
    as_lists = Observations(X.t.tolist(), X.xy.tolist(), X.speed.tolist(), X.direction.tolist())
    assert model.fit(as_lists).n_seen_ == model.fit(X).n_seen_ > 0


@pytest.mark.parametrize("horizon, samples", [(5.5, 2), (5, 2.0), ("5", 2)])
@pytest.mark.parametrize("kind", ["lace", "cvm"])
def test_non_integer_horizon_or_samples_are_refused_by_name(lace_predictor, kind, horizon, samples):
    # LaCE truncated 5.5 to 5 steps silently; CVM failed inside numpy.
    from laced.predictors import CvmPredictor

    predictor = lace_predictor if kind == "lace" else CvmPredictor()
    with pytest.raises(ValueError, match="horizon_steps" if horizon != 5 else "n_samples"):
        predictor.predict(HISTORY, horizon, samples, np.random.default_rng(0))


def test_eval_config_refuses_a_batch_size_below_one():
    from laced.evaluation import EvalConfig

    with pytest.raises(ValueError, match="batch_size"):
        EvalConfig(batch_size=0)  # failed in range() at evaluate before


def test_tracks_take_lists():
    from laced.tracks import Tracks, resample

    seg = resample(Tracks([0.0, 1.0, 2.0], [7, 7, 7], [[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]))
    np.testing.assert_array_equal(seg.xy, [[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])


def test_a_history_at_another_time_step_than_the_map_is_refused(lace_predictor):
    # It was predicted silently, each step pulled by a map learned at 1 s steps.
    with pytest.raises(ValueError, match=r"history dt_s=0.4 differs from the map's dt_s=1"):
        lace_predictor.predict(History(HISTORY.xy, 0.4), 5, 2, np.random.default_rng(0))


@pytest.mark.parametrize(
    "kind, params, name",
    [
        ("lace", {"sigma_obs_steps": 0.0}, "sigma_obs_steps"),  # everyone predicted standing
        ("lace", {"sigma_obs_steps": float("nan")}, "sigma_obs_steps"),  # NaN positions
        ("lace", {"beta_base": -10.0}, "beta_base"),  # NaN positions
        ("lace", {"off_map_log_prob": -np.inf}, "off_map_log_prob"),  # non-finite scores
        ("cvm", {"sigma_obs_steps": 0.0}, "sigma_obs_steps"),
        ("cliff", {"sigma_obs_steps": 0.0}, "sigma_obs_steps"),
        ("cliff", {"beta": -1.0}, "beta"),
        ("lace", {"radius_m": float("inf")}, "radius_m"),  # never finished building its lookup grid
        ("cliff", {"radius_m": float("inf")}, "radius_m"),  # failed inside numpy's reshape
        # Not numbers: each failed in a comparison with a TypeError naming no parameter.
        ("lace", {"stand_speed_m_s": None}, "stand_speed_m_s"),  # None is "off" for speed_relax_s
        ("lace", {"radius_m": "1"}, "radius_m"),
        ("lace", {"sigma_obs_steps": None}, "sigma_obs_steps"),
        ("lace", {"turn_half_life_s": "0.6"}, "turn_half_life_s"),
        ("cliff", {"beta": None}, "beta"),
        ("cvm", {"sigma_obs_steps": "1.5"}, "sigma_obs_steps"),
    ],
)
def test_predictor_parameters_that_gave_silent_nonsense_are_refused_by_name(kind, params, name):
    from laced.predictors import CvmPredictor

    X = random_observations(n=300)
    if kind == "lace":
        predictor = LacePredictor(LaceMap(4).fit(X), **params)
    elif kind == "cliff":
        predictor = CliffPredictor(CliffMap().fit(X), **params)
    else:
        predictor = CvmPredictor(**params)
    with pytest.raises(ValueError, match=name):
        predictor.predict(HISTORY, 3, 2, np.random.default_rng(0))


@pytest.mark.parametrize("make", [lambda: LaceMap(4), lambda: CliffMap(grid_spacing_m=2.0)], ids=["lace", "cliff"])
def test_one_source_given_as_a_string_is_one_source(make, tmp_path):
    # tuple("a.csv") recorded five one-letter sources, shown so by laced info.
    obs = random_observations(n=400)
    assert make().fit(obs, sources="a.csv").sources_ == ("a.csv",)
    assert make().fit(obs, sources=tmp_path / "b.csv").sources_ == (str(tmp_path / "b.csv"),)
    assert make().fit(obs, sources=["a.csv", "b.csv"]).sources_ == ("a.csv", "b.csv")

def test_partial_fit_adds_one_source_given_as_a_string():
    m = LaceMap(4).fit(random_observations(n=400), sources="a.csv")
    assert m.partial_fit(random_observations(n=50, seed=1), sources="b.csv").sources_ == ("a.csv", "b.csv")


@pytest.mark.parametrize(
    "model",
    [LaceMap(np.int64(4), dt_s=np.float64(1.0), sigma_speed_m_s=np.float32(0.3), random_state=np.int64(2)),
     CliffMap(grid_spacing_m=np.float32(2.0), min_observations=np.int64(5))],
    ids=["lace", "cliff"],
)
def test_a_map_fitted_with_numpy_scalar_parameters_saves_and_loads(model, tmp_path):
    # Parameters out of np.arange or np.linspace fitted but failed to save: "Object of type
    # int64 is not JSON serializable", after the whole fit.
    import json

    from laced import mapfile

    model.fit(random_observations(n=400))
    loaded = mapfile.load(mapfile.save(model, tmp_path / "m.map"))
    assert loaded.file_params() == model.file_params()
    json.dumps(model.summary())


@pytest.mark.parametrize("seed", [np.random.default_rng(0), np.random.RandomState(0), 1.5, "0"])
def test_a_lace_map_seed_that_is_no_integer_is_refused_by_name(seed):
    # A Generator failed inside scikit-learn; a RandomState fitted, then could not be saved.
    with pytest.raises(ValueError, match="random_state"):
        LaceMap(4, random_state=seed).fit(random_observations(n=200))


@pytest.mark.parametrize(
    "field, value",
    [("horizon_steps", 2.5), ("obs_steps", 2.0), ("n_samples", 2.5), ("batch_size", 10.5), ("select_samples", 2.5),
     ("seeds", 3), ("seeds", (0.5,)), ("seeds", None)],
)
def test_eval_config_refuses_what_is_not_an_integer_by_name(field, value):
    # Each failed deep inside cut_windows or evaluate (an IndexError, "object of type 'int' has
    # no len()") or was truncated (select_samples 2.5 drew 2).
    from laced.evaluation import EvalConfig

    with pytest.raises(ValueError, match=field):
        EvalConfig(**{field: value})


def test_eval_config_takes_numpy_integers_and_seed_lists_as_plain_ints():
    import json
    from dataclasses import asdict

    from laced.evaluation import EvalConfig

    cfg = EvalConfig(horizon_steps=np.int64(5), seeds=np.arange(2))
    assert cfg.seeds == (0, 1) and type(cfg.horizon_steps) is int
    json.dumps(asdict(cfg))  # the --json file holds the config


def test_lace_map_positions_of_another_shape_or_not_finite_are_refused_by_name():
    m = LaceMap(4, random_state=0).fit(random_observations(n=300))
    # An (N, 3) array was read as pairs of the wrong numbers; NaN failed inside the k-d tree.
    with pytest.raises(ValueError, match=r"positions must be \(N, 2\).*\(2, 3\)"):
        m.assign(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="positions must be finite"):
        m.assign([[np.nan, 1.0]])
    with pytest.raises(ValueError, match="centers must be finite"):
        LaceMap(centers=[[np.nan, 1.0], [2.0, 2.0]]).fit(random_observations(n=300))
    labels, dist = m.assign([1.0, 2.0])  # one point
    assert labels.shape == dist.shape == (1,)


@pytest.mark.parametrize("dt", [None, "1", 0.0, float("nan")])
def test_a_history_time_step_that_is_no_positive_number_is_refused_by_name(dt):
    # None and "1" failed in the comparison with a TypeError naming no field.
    with pytest.raises(ValueError, match="dt_s must be a positive number of seconds"):
        History(HISTORY.xy, dt)


def test_a_history_of_what_is_not_numbers_is_refused_by_name():
    with pytest.raises(ValueError, match="history xy must hold numbers"):
        History([[["a", "b"], [1, 2]]], 1.0)


@pytest.mark.parametrize("model", [LaceMap(4), CliffMap()], ids=["lace", "cliff"])
def test_fit_refuses_negative_speeds(model):
    # A velocity component given as the speed: the LaCE histograms took every negative speed
    # for standing still, without a word.
    from laced.observations import Observations

    X = random_observations(n=300)
    with pytest.raises(ValueError, match="negative speed"):
        model.fit(Observations(X.t, X.xy, X.speed - 1.0, X.direction))


@pytest.mark.parametrize("kind", ["lace", "cliff"])
@pytest.mark.parametrize("given", ["site.lace", None, "other kind"])
def test_a_predictor_given_something_else_than_its_map_says_so(kind, given):
    # A path, None or the other kind of map failed on a missing attribute deep inside
    # ("'str' object has no attribute '_require_fitted'", "'CliffMap' object has no attribute 'usable_'").
    if given == "other kind":
        given = CliffMap() if kind == "lace" else LaceMap(4)
    predictor = LacePredictor(given) if kind == "lace" else CliffPredictor(given)
    with pytest.raises(TypeError, match=f"{kind}_map must be a {'LaceMap' if kind == 'lace' else 'CliffMap'}"):
        predictor.predict(HISTORY, 3, 2, np.random.default_rng(0))


@pytest.mark.parametrize("kind", ["lace", "cliff"])
def test_a_predictor_follows_its_map_when_the_map_is_fitted_again(kind):
    # fit restarted the map's version, so a predictor made before a refit kept the tables of the
    # first fit: it went on predicting the old map's flow (as a notebook cell run again does).
    from laced.observations import Observations

    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 10, (3000, 2))
    east = Observations(np.arange(3000.0), xy, np.ones(3000), np.zeros(3000))
    north = Observations(np.arange(3000.0), xy, np.ones(3000), np.full(3000, np.pi / 2))
    model = LaceMap(20) if kind == "lace" else CliffMap()
    make = LacePredictor if kind == "lace" else CliffPredictor
    h = History([[[2.0, 5.0], [2.5, 5.5], [3.0, 6.0], [3.5, 6.5]]], 1.0)
    predictor = make(model.fit(east))
    predictor.predict(h, 10, 5, 0)
    model.fit(north)
    np.testing.assert_array_equal(predictor.predict(h, 10, 5, 0).positions, make(model).predict(h, 10, 5, 0).positions)


@pytest.mark.parametrize(
    "params, message",
    [
        ({"dt_s": "1"}, "dt_s must be a number"),
        ({"sigma_speed_m_s": None}, "sigma_speed_m_s must be a number"),
        ({"half_life_s": "5"}, "half_life_s must be a number"),
        ({"n_speed_bins": 25.0}, "n_speed_bins must be an integer"),
        # Python takes a bool for an int: True clusters, bins or chunk rows were one, silently.
        ({"n_clusters": True}, "n_clusters must be a positive integer, got True"),
        ({"n_direction_bins": True}, "n_direction_bins must be an integer"),
        ({"chunk_size": True}, "chunk_size must be a positive integer"),
        ({"random_state": False}, "random_state must be an integer seed"),
        ({"bounds": (0.0, 10.0, 0.0)}, r"bounds need four numbers XMIN, XMAX, YMIN, YMAX \(m\), got 3"),
    ],
)
def test_lace_map_parameters_of_the_wrong_type_are_refused_by_name(params, message):
    # Each failed with a TypeError naming no parameter ("'>' not supported ...", "'float' object
    # cannot be interpreted as an integer", "Bounds.__new__() missing 1 required positional argument").
    with pytest.raises(ValueError, match=message):
        LaceMap(**{"n_clusters": 4, **params}).fit(random_observations(n=300))


@pytest.mark.parametrize("make", [CvmPredictor, lambda: LacePredictor(LaceMap(4).fit(random_observations(n=300)))])
def test_a_bool_is_no_step_count_nor_sample_count(make):
    predictor = make()
    for steps, samples, name in ((True, 2, "horizon_steps"), (3, True, "n_samples")):
        with pytest.raises(ValueError, match=f"{name} must be an integer >= 1, got True"):
            predictor.predict(HISTORY, steps, samples, np.random.default_rng(0))


def test_lace_parameters_changed_after_a_prediction_are_checked_again():
    # The checks run once per set of parameter objects (they are on every frame's clock).
    import inspect

    assert LacePredictor._PARAMS == tuple(inspect.signature(LacePredictor.__init__).parameters)[1:]
    predictor = LacePredictor(LaceMap(4).fit(random_observations(n=300)))
    predictor.predict(HISTORY, 3, 2, np.random.default_rng(0))
    for name, bad in [("radius_m", float("inf")), ("beta_scale", -1.0), ("stand_speed_m_s", None),
                      ("turn_half_life_s", "0.6"), ("lace_map", LaceMap(4))]:
        good = getattr(predictor, name)
        setattr(predictor, name, bad)
        with pytest.raises((ValueError, NotFittedError), match=name if name != "lace_map" else "not fitted"):
            predictor.predict(HISTORY, 3, 2, np.random.default_rng(0))
        setattr(predictor, name, good)
        predictor.predict(HISTORY, 3, 2, np.random.default_rng(0))
