import numpy as np
import pytest
from scipy.spatial import cKDTree

from laced.nearest import NearestCentre


@pytest.mark.parametrize("n_centres, radius", [(1, 1.0), (3, 0.5), (200, 1.0), (200, 3.0)])
def test_nearest_centre_matches_the_kd_tree(n_centres, radius):
    rng = np.random.default_rng(n_centres)
    centres = rng.uniform(0, 20, (n_centres, 2))
    # random points over and around the centres, plus points on grid-cell corners and centres
    xy = np.vstack([rng.uniform(-5, 25, (20_000, 2)), centres, centres + [radius, 0.0]])
    nearest, hit = NearestCentre(centres, radius).query(xy)
    dist, idx = cKDTree(centres).query(xy, k=1)
    np.testing.assert_array_equal(hit, dist <= radius)
    np.testing.assert_array_equal(nearest[hit], idx[hit])


def test_nearest_centre_without_centres_is_off_the_map():
    nearest, hit = NearestCentre(np.zeros((0, 2)), 1.0).query(np.zeros((4, 2)))
    assert not hit.any() and nearest.shape == (4,)
    with pytest.raises(ValueError, match="radius_m"):
        NearestCentre(np.zeros((1, 2)), 0.0)


@pytest.mark.parametrize("r", [1.0, 0.3, 2.0, 1e-3, 7.77])
def test_reach_is_decided_exactly_as_the_distance_would_be(r):
    """Points at, just inside and just outside the reach along awkward directions."""
    rng = np.random.default_rng(1)
    angle = rng.uniform(0, 2 * np.pi, 2000)
    d = r * np.array([1.0, np.nextafter(1.0, 0), np.nextafter(1.0, 2)])[rng.integers(0, 3, 2000)]
    xy = np.column_stack([d * np.cos(angle), d * np.sin(angle)])
    nearest, hit = NearestCentre(np.zeros((1, 2)), r).query(xy)
    np.testing.assert_array_equal(hit, np.sqrt(xy[:, 0] ** 2 + xy[:, 1] ** 2) <= r)


def test_an_infinite_reach_is_refused_by_name():
    # The grid over centres plus the reach was infinite: the build never ended.
    with pytest.raises(ValueError, match="radius_m must be positive and finite"):
        NearestCentre(np.zeros((3, 2)) + np.arange(3)[:, None], float("inf"))
