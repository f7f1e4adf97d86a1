"""The vectorised filter (laced.laminar) against Algorithm 1 written out literally, over the
run shapes that fit and a stream of partial_fit batches produce."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from laced import laminar
from laced.geometry import TWO_PI, wrap_angle
from laced.lace_map import LaceMap
from laced.observations import Observations
from tests.test_lace_map import reference_laminar

CENTRES = np.array([[x, y] for x in range(4) for y in range(4)], dtype=float) * 10.0


def grid_observations(n_steps: int, seed: int = 0) -> Observations:
    """One observation per cluster of CENTRES and time step, in time order."""
    rng = np.random.default_rng(seed)
    k = len(CENTRES)
    t = np.repeat(np.arange(n_steps, dtype=float), k)
    xy = np.tile(CENTRES, (n_steps, 1)) + rng.normal(0.0, 0.5, (n_steps * k, 2))
    return Observations(t, xy, np.abs(rng.normal(1.0, 0.6, n_steps * k)), rng.uniform(0, TWO_PI, n_steps * k))


def assert_matches_algorithm_1(model: LaceMap, obs: Observations) -> None:
    labels, _ = model.assign(obs.xy)
    for k in range(model.n_clusters_):
        mine = np.flatnonzero(labels == k)
        mine = mine[np.argsort(obs.t[mine], kind="stable")]
        ref = reference_laminar(obs.speed[mine], obs.direction[mine], model.grid)
        np.testing.assert_allclose(model.laminar_[k].ravel(), ref, rtol=1e-9, atol=1e-15)


@pytest.mark.parametrize("chunk_size", [1, 5, 16, 256])
def test_stream_of_singleton_runs_matches_algorithm_1(chunk_size):
    """Every batch holds one observation per cluster: all runs have length 1."""
    obs = grid_observations(40)
    k = len(CENTRES)
    model = LaceMap(centers=CENTRES, bounds=(-5, 35, -5, 35), chunk_size=chunk_size).fit(obs[:k])
    for lo in range(k, len(obs), k):
        model.partial_fit(obs[lo : lo + k])
    assert_matches_algorithm_1(model, obs)


@pytest.mark.parametrize("batch", [3 * 16, 7 * 16])
def test_stream_of_short_runs_matches_algorithm_1(batch):
    obs = grid_observations(60, seed=1)
    model = LaceMap(centers=CENTRES, bounds=(-5, 35, -5, 35), chunk_size=37).fit(obs[:batch])
    for lo in range(batch, len(obs), batch):
        model.partial_fit(obs[lo : lo + batch])
    assert_matches_algorithm_1(model, obs)


@pytest.mark.parametrize("chunk_size", [1, 2, 3, 10, 99, 256, 2000])
def test_long_runs_across_chunks_match_algorithm_1(chunk_size):
    """Two clusters of about 700 observations each: runs span many chunks (or none)."""
    rng = np.random.default_rng(2)
    n = 1400
    xy = np.where(rng.random((n, 1)) < 0.5, [0.0, 0.0], [10.0, 0.0]) + rng.normal(0.0, 1.0, (n, 2))
    # A dominant flow makes C grow large in a few states and stay near the prior elsewhere.
    direction = np.where(rng.random(n) < 0.7, rng.normal(0.5, 0.2, n), rng.uniform(0, TWO_PI, n)) % TWO_PI
    obs = Observations(np.sort(rng.uniform(0, 1e4, n)), xy, np.abs(rng.normal(1.2, 0.3, n)), direction)
    model = LaceMap(centers=[[0.0, 0.0], [10.0, 0.0]], bounds=(-10, 20, -10, 10), chunk_size=chunk_size).fit(obs)
    assert_matches_algorithm_1(model, obs)


def test_public_sparse_product_gives_the_same_map(monkeypatch):
    """The fallback used if scipy ever moves its CSR kernel computes the same sums (it adds
    each run's sum at once instead of row by row, so only the last bits may differ)."""
    obs = grid_observations(30, seed=3)
    fast = LaceMap(centers=CENTRES, bounds=(-5, 35, -5, 35), chunk_size=50).fit(obs)
    monkeypatch.setattr(laminar, "_csr_matvecs", None)
    slow = LaceMap(centers=CENTRES, bounds=(-5, 35, -5, 35), chunk_size=50).fit(obs)
    np.testing.assert_allclose(fast._post, slow._post, rtol=1e-11, atol=1e-15)
    np.testing.assert_allclose(fast._cum, slow._cum, rtol=1e-11, atol=1e-15)


@pytest.mark.parametrize("n", list(range(1, 30)) + [255, 256, 257, 1000])
def test_slot_cumulative_sum_equals_cumsum(n):
    rng = np.random.default_rng(n)
    x = rng.random((n, 7))
    b, nb = laminar.block_shape(n)
    assert b * nb >= n and b * (nb - 1) < n
    slots = np.zeros((b * nb, 7))
    rows = np.arange(n)
    slots[(rows % b) * nb + rows // b] = x
    out = np.empty_like(slots)
    laminar._cumsum_slots(slots.reshape(b, nb, 7), out.reshape(b, nb, 7), np.empty((nb, 7)))
    np.testing.assert_allclose(out[(rows % b) * nb + rows // b], np.cumsum(x, axis=0), rtol=1e-13)


def test_measurement_factors_follow_the_formula():
    model = LaceMap(1)
    grid = model.grid
    speed = np.array([0.0, 0.1, 1.3, 4.99, 5.0, 9.0])
    direction = np.array([0.0, np.pi, TWO_PI - 1e-12, np.pi + 1e-9, 0.05, 3.0 * np.pi / 2])
    sv, sw = 0.3, np.deg2rad(15.0)
    v = np.minimum(speed, grid.max_speed_m_s)
    dv = v[:, None] - grid.speed_centres
    dw = wrap_angle(direction[:, None] - grid.direction_centres)
    expected = np.exp(-((dv**2)[:, :, None] / (2 * sv**2) + (dw**2)[:, None, :] / (2 * sw**2)))
    # A speed of 0 has no direction (arctan2(0, 0) = 0 is a convention): only its speed term.
    expected[speed == 0] = np.exp(-(dv[speed == 0] ** 2) / (2 * sv**2))[:, :, None]
    got = grid.measurement(speed, direction, sw, sv)
    np.testing.assert_allclose(got, expected.reshape(len(speed), -1), rtol=1e-12, atol=1e-300)


def test_assign_agrees_with_the_kd_tree_everywhere():
    rng = np.random.default_rng(4)
    centres = rng.uniform(0, 20, (60, 2))
    model = LaceMap(centers=centres, bounds=(0, 20, 0, 20)).fit(random_observations_in(rng, 200))
    # Points inside, at the edge and far outside the lookup grid's reach.
    xy = np.vstack([rng.uniform(-5, 25, (5000, 2)), rng.uniform(-500, 500, (200, 2)), centres])
    labels, dist = model.assign(xy)
    ref_dist, ref = cKDTree(centres).query(xy, k=1)
    np.testing.assert_array_equal(labels, ref)
    np.testing.assert_allclose(dist, ref_dist, rtol=1e-12, atol=1e-12)


def random_observations_in(rng, n: int) -> Observations:
    return Observations(np.arange(n, dtype=float), rng.uniform(0, 20, (n, 2)), np.ones(n), np.zeros(n))
