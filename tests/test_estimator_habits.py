"""The scikit-learn estimator habits of the maps and predictors, as a library user meets them."""

import numpy as np
import pytest

from laced.cliff_map import CliffMap
from laced.errors import NotFittedError
from laced.lace_map import LaceMap
from laced.predictors import CliffPredictor, History, LacePredictor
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
