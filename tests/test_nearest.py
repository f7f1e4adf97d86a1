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


@pytest.mark.parametrize("layout", ["outpost", "two halls", "outpost 10 km", "repeated"])
def test_centres_filling_part_of_their_box_keep_fine_cells_and_the_trees_answer(layout):
    # One grown cluster 1 km from the map coarsened the grid of the whole box to 5.7 m cells:
    # every query compared many candidates or asked the tree, five times slower.
    rng = np.random.default_rng(7)
    hall = rng.uniform(0, 25, (500, 2))
    centres = {
        "outpost": np.vstack([hall, [[1000.0, 1000.0]]]),
        "two halls": np.vstack([hall, hall + [800.0, -300.0]]),
        "outpost 10 km": np.vstack([hall, [[1e4, 5e3]]]),
        "repeated": np.vstack([hall, np.repeat(hall[:1], 600, axis=0), [[1000.0, 1000.0]]]),
    }[layout]
    lookup = NearestCentre(centres, 1.0)
    if layout != "repeated":  # the hall alone: 0.14 m cells
        assert lookup._blocks is not None and 1.0 / lookup._inv_cell < 0.3
    xy = np.vstack([
        rng.uniform(-5, 30, (20_000, 2)),
        centres[rng.integers(0, len(centres), 5000)] + rng.normal(0, 1.0, (5000, 2)),
        centres + [1.0, 0.0], centres + [0.0, -1.0],  # at the reach
        rng.uniform(-2e4, 2e4, (2000, 2)),  # far off, beyond the grid
    ])
    nearest, hit = lookup.query(xy)
    dist, idx = cKDTree(centres).query(xy, k=1)
    np.testing.assert_array_equal(hit, dist <= 1.0)
    if layout == "repeated":  # equidistant repeated centres may answer either of them
        np.testing.assert_allclose(np.hypot(*(centres[nearest[hit]] - xy[hit]).T), dist[hit], rtol=0, atol=1e-12)
    else:
        np.testing.assert_array_equal(nearest[hit], idx[hit])


def test_a_map_without_far_centres_keeps_one_grid_over_its_box():
    rng = np.random.default_rng(3)
    lookup = NearestCentre(rng.uniform(0, 25, (500, 2)), 1.0)
    assert lookup._blocks is None
