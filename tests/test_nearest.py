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


def _assert_answers_as_the_tree(lookup, centres, xy, radius):
    nearest, hit = lookup.query(xy)
    dist, idx = cKDTree(centres).query(xy, k=1)
    np.testing.assert_array_equal(hit, dist <= radius)
    np.testing.assert_array_equal(nearest[hit], idx[hit])


@pytest.mark.parametrize("layout", ["one grid", "blocks"])
def test_an_extended_lookup_answers_for_the_new_centres_too(layout):
    """A map grown by a few clusters (between its centres, and in a gap of its own) extends
    its lookup: the new centres take the next indices, and the answers are the tree's over all
    centres, near the new ones, at their reach and far off the grid."""
    rng = np.random.default_rng(11)
    hall = rng.uniform(0, 25, (400, 2))
    hall = hall[np.hypot(hall[:, 0] - 12.0, hall[:, 1] - 12.0) > 2.0]  # a gap in the middle
    centres = hall if layout == "one grid" else np.vstack([hall, hall + [800.0, -300.0]])
    lookup = NearestCentre(centres, 1.0)
    assert (lookup._blocks is None) == (layout == "one grid")
    # Three clusters, and a bunch of ten so close that the tree answers in their cells.
    grown = np.vstack([[[12.0, 12.0], [13.5, 12.2], [3.3, 20.1]], [7.0, 19.0] + rng.uniform(0, 0.02, (10, 2))])
    extended = lookup.extended(grown)
    assert extended is not None and len(extended.centres) == len(centres) + len(grown)
    assert extended._any_fallback and not lookup._any_fallback
    everything = np.vstack([centres, grown])
    xy = np.vstack([
        rng.uniform(-5, 30, (20_000, 2)),
        grown[rng.integers(0, len(grown), 6000)] + rng.normal(0, 1.0, (6000, 2)),
        grown + [1.0, 0.0], grown - [0.0, 1.0], grown + [np.nextafter(1.0, 2), 0.0],
        rng.uniform(-2e3, 2e3, (2000, 2)),
    ])
    _assert_answers_as_the_tree(extended, everything, xy, 1.0)
    if layout == "one grid":
        # Its tables are those of a lookup built over all centres with the same cells (the
        # grown centres lie inside the old box).
        fresh = NearestCentre(everything, 1.0, cell_m=lookup._cell)
        assert fresh._shape == extended._shape and np.array_equal(fresh._lo, extended._lo)
        np.testing.assert_array_equal(extended._table, fresh._table)
        np.testing.assert_array_equal(extended._first, fresh._first)
        np.testing.assert_array_equal(extended._fallback, fresh._fallback)
    # Extended again, by one more: the sentinel has moved twice.
    again = extended.extended([[11.0, 13.0]])
    _assert_answers_as_the_tree(again, np.vstack([everything, [[11.0, 13.0]]]), xy, 1.0)
    # The old lookup still answers for the old centres alone.
    assert len(lookup.centres) == len(centres)
    _assert_answers_as_the_tree(lookup, centres, xy, 1.0)


def test_a_lookup_is_built_anew_where_an_extension_would_not_fit():
    rng = np.random.default_rng(12)
    hall = rng.uniform(0, 25, (400, 2))
    lookup = NearestCentre(hall, 1.0)
    assert lookup.extended([[12.0, 12.0]]) is not None
    assert lookup.extended([[25.5, 12.0]]) is None  # its reach would pass the grid's edge
    # A lookup with room around its centres takes one there, and answers as the tree.
    roomy = NearestCentre(hall, 1.0, margin_m=5.0)
    assert roomy._cell == lookup._cell
    xy = rng.uniform(-10, 35, (20_000, 2))
    _assert_answers_as_the_tree(roomy, hall, xy, 1.0)
    outside = roomy.extended([[25.5, 12.0], [28.0, -3.0]])
    assert outside is not None
    _assert_answers_as_the_tree(outside, np.vstack([hall, [[25.5, 12.0], [28.0, -3.0]]]), xy, 1.0)
    assert lookup.extended([[-40.0, 12.0]]) is None  # off the grid
    assert lookup.extended(rng.uniform(5, 20, (100, 2))) is not None
    assert lookup.extended(rng.uniform(5, 20, (101, 2))) is None  # > 25 % more centres: cells too coarse
    assert lookup.extended(np.zeros((0, 2))) is None
    # Fewer centres than candidates: a cell's search takes one more centre once there are more.
    assert NearestCentre(hall[:8], 1.0).extended([[12.0, 12.0]]) is None
    # Blocks: a new centre in a block without cells (far from every old centre).
    blocks = NearestCentre(np.vstack([hall, hall + [800.0, -300.0]]), 1.0)
    assert blocks._blocks is not None
    assert blocks.extended([[400.0, -150.0]]) is None
    assert blocks.extended([[812.0, -288.0]]) is not None
