"""The scikit-learn estimator habits of the maps and predictors, as a library user meets them."""

import numpy as np
import pytest

from laced.cliff_map import CliffMap
from laced.errors import NotFittedError
from laced.lace_map import LaceMap
from laced.predictors import CliffPredictor, History, LacePredictor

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
