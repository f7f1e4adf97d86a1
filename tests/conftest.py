import numpy as np
import pytest

from laced.lace_map import LaceMap
from laced.observations import Observations
from laced.tracks import resample
from tests.synthetic import l_corridor_tracks


@pytest.fixture(scope="session")
def corridor_tracks():
    return l_corridor_tracks()


@pytest.fixture(scope="session")
def corridor_map(corridor_tracks):
    obs = Observations.from_segments(resample(corridor_tracks))
    return LaceMap(60, random_state=0).fit(obs)


@pytest.fixture
def rng():
    return np.random.default_rng(0)


@pytest.fixture(scope="session")
def corridor_cliff_map(corridor_tracks):
    from laced.cliff_map import CliffMap

    return CliffMap().fit(Observations.from_segments(resample(corridor_tracks)))
