import copy

import numpy as np

from laced.lace_map import LaceMap
from laced.observations import Observations
from laced.refine import OnlineRefiner, RefineSettings
from laced.tracks import resample
from tests.synthetic import flow_with_noise, l_corridor_tracks


def test_batches_without_growth_equal_one_partial_fit(corridor_map, corridor_tracks):
    more = Observations.from_segments(resample(l_corridor_tracks(n_persons=30, seed=5, t0=2e9)))
    online, batch = copy.deepcopy(corridor_map), copy.deepcopy(corridor_map)
    refiner = OnlineRefiner(online, RefineSettings(batch_observations=97, growth=False))
    events = []
    for lo in range(0, len(more), 41):
        events += refiner.add(more[lo : lo + 41])
    events += refiner.flush()
    batch.partial_fit(more)
    np.testing.assert_allclose(online.laminar_, batch.laminar_, atol=1e-12)
    np.testing.assert_allclose(online.kl_, batch.kl_, atol=1e-9)
    assert refiner.learned == len(more[corridor_map.bounds_.contains(more.xy)])
    assert [e.map_version for e in events] == list(range(corridor_map.version_ + 1, online.version_ + 1))
    assert online.version_ - corridor_map.version_ == refiner.batches == len(events)


def test_growth_adds_clusters_where_the_map_has_never_been(corridor_map):
    model = copy.deepcopy(corridor_map)
    k0 = model.n_clusters_
    far = flow_with_noise(400, noise_share=0.0, seed=3, centre=(60.0, -40.0))
    far = Observations(far.t + 3e9, far.xy, far.speed, far.direction)
    refiner = OnlineRefiner(model, RefineSettings(batch_observations=50, growth_radius_m=2.0, growth_min_observations=50))
    events = [e for lo in range(0, len(far), 40) for e in refiner.add(far[lo : lo + 40])] + refiner.flush()
    grown = [e for e in events if type(e).__name__ == "GrowEvent"]
    assert grown and model.n_clusters_ > k0 == len(corridor_map.cluster_centers_)
    new = model.cluster_centers_[k0:]
    assert np.all(np.linalg.norm(new - [60.0, -40.0], axis=1) < 3.0)
    assert model.bounds_.contains(np.array([60.0, -40.0]))
    # the new clusters learned the flow there (east, 1.2 m/s) and predictions can use them
    labels, dist = model.assign(np.array([[60.0, -40.0]]))
    assert dist[0] < 2.0 and model.n_obs_[labels[0]] > 0
    lam = model.laminar_[labels[0]]
    speed_bin, direction_bin = np.unravel_index(np.argmax(lam), lam.shape)
    assert direction_bin in (0, 35) and 5 <= speed_bin <= 6
    assert refiner.learned + refiner.pooled == len(far)


def hall_walked(n: int = 40_000) -> Observations:
    """People all over a 40 x 40 m hall far beyond the corridor map, 10 observations a second."""
    rng = np.random.default_rng(4)
    xy = rng.uniform(0, 40, (n, 2)) + [200.0, 200.0]
    return Observations(3e9 + np.arange(n) / 10.0, xy, np.full(n, 1.2), rng.uniform(0, 2 * np.pi, n))


def test_a_large_new_area_walked_for_long_grows_though_the_pool_holds_a_few_per_cell(corridor_map):
    # People all over a 40 x 40 m hall beyond the map: 400 growth cells, a pool of 500. Dropping
    # the oldest kept about one observation per cell, and no cell ever reached 20.
    model = copy.deepcopy(corridor_map)
    k0 = model.n_clusters_
    walked = hall_walked()
    n = len(walked)
    refiner = OnlineRefiner(model, RefineSettings(growth_min_observations=20, max_pooled=500))
    for lo in range(0, n, 50):
        refiner.add(walked[lo : lo + 50])
    refiner.flush()
    assert refiner.clusters_added >= 100 and refiner.pooled <= 500
    new = model.cluster_centers_[k0:]
    assert np.all((new >= 200.0) & (new <= 240.0))  # only where people walked
    assert refiner.learned + refiner.pooled + refiner.pool_dropped == n


def test_growth_stops_at_max_clusters_with_the_fullest_cells_and_pools_no_more(corridor_map, caplog):
    model = copy.deepcopy(corridor_map)
    k0 = model.n_clusters_
    walked = hall_walked()
    n = len(walked)
    refiner = OnlineRefiner(model, RefineSettings(growth_min_observations=20, max_pooled=500, max_clusters=k0 + 30))
    for lo in range(0, n, 50):
        refiner.add(walked[lo : lo + 50])
    assert model.n_clusters_ == k0 + 30 == refiner.clusters_added + k0 and refiner.pooled == 0
    assert "reached learn.max_clusters" in caplog.text
    assert refiner.learned + refiner._n_pending + refiner.pool_dropped + refiner.outside == n


def test_a_growth_pool_kept_in_a_file_goes_on_growing_after_a_restart(corridor_map, tmp_path):
    """30 observations pooled, then a restart with the pool restored from its file: 25 more
    grow a cluster there, as 55 did without a restart, while 25 alone grow nothing."""
    from laced import poolfile

    rng = np.random.default_rng(8)
    xy = [60.5, -41.5] + rng.uniform(0, 1, (55, 2))  # one 2-m growth cell, far from the corridor
    far = Observations(3e9 + np.arange(55.0), xy, np.full(55, 1.0), rng.uniform(0, 2 * np.pi, 55))
    settings = RefineSettings(growth_min_observations=50)
    before = OnlineRefiner(copy.deepcopy(corridor_map), settings)
    assert before.add(far[:30]) == [] and before.pooled == 30 and before.pool_changes == 1
    path = tmp_path / "snapshot-000000000000001-v000000001.lace.pool"
    path.write_bytes(poolfile.to_bytes(before.pool))
    assert poolfile.pool_path(tmp_path / "snapshot-000000000000001-v000000001.lace") == path
    assert poolfile.snapshot_of(path) == tmp_path / "snapshot-000000000000001-v000000001.lace"

    def grows(restored: bool) -> int:
        model = copy.deepcopy(corridor_map)
        refiner = OnlineRefiner(model, settings)
        if restored:
            assert refiner.restore_pool(poolfile.load(path)) == 30
        refiner.add(far[30:])
        return model.n_clusters_ - corridor_map.n_clusters_

    straight = copy.deepcopy(corridor_map)
    OnlineRefiner(straight, settings).add(far)
    assert grows(True) == straight.n_clusters_ - corridor_map.n_clusters_ == 1
    assert grows(False) == 0
    # Growth off (a restart with learn.growth = false): nothing to pool.
    assert OnlineRefiner(copy.deepcopy(corridor_map), RefineSettings(growth=False)).restore_pool(poolfile.load(path)) == 0


def test_a_map_written_with_its_growth_pool_keeps_it_until_the_map_is_written_over(corridor_map, tmp_path):
    """`save_with_map` (replay --save-map) writes the pool beside the map, naming that map file:
    the pool is read back with it, refused once another map is written over the file, and an
    empty pool removes the one before. A pool that names no map (an older laced's snapshot
    pool) is read as it is."""
    import pytest

    from laced import mapfile, poolfile
    from laced.errors import LacedError

    rng = np.random.default_rng(3)
    pool = Observations(3e9 + np.arange(20.0), [60.5, -41.5] + rng.uniform(0, 1, (20, 2)), np.full(20, 1.0),
                        rng.uniform(0, 2 * np.pi, 20))
    site = tmp_path / "site.lace"
    assert poolfile.load_beside(site) is None  # no map, no pool: nothing to read
    assert poolfile.save_with_map(corridor_map, pool, site) == poolfile.pool_path(site) == tmp_path / "site.lace.pool"
    assert mapfile.load(site).n_clusters_ == corridor_map.n_clusters_
    back = poolfile.load_beside(site)
    for name in ("t", "xy", "speed", "direction"):
        np.testing.assert_array_equal(getattr(back, name), getattr(pool, name))
    other = copy.deepcopy(corridor_map)
    OnlineRefiner(other, RefineSettings(batch_observations=1)).add(
        Observations(np.array([1.0]), corridor_map.cluster_centers_[:1], np.ones(1), np.zeros(1)))
    mapfile.save(other, site)  # another command writes another map there: the pool is not its
    with pytest.raises(LacedError, match="site.lace.pool: written with another map than .*site.lace"):
        poolfile.load_beside(site)
    assert poolfile.save_with_map(other, Observations.empty(), site) is None
    assert not poolfile.pool_path(site).exists() and poolfile.load_beside(site) is None
    snapshot = tmp_path / "snapshot-000000000000001-v000000001.lace"
    mapfile.save(other, snapshot)
    poolfile.pool_path(snapshot).write_bytes(poolfile.to_bytes(pool))
    assert len(poolfile.load_beside(snapshot)) == 20
    # What a client fetched (the map and its pool as the answer's attachment) is checked alike.
    data = mapfile.to_bytes(other)
    assert len(poolfile.check_names(poolfile.to_bytes(pool, data), data, "answer")) == 20
    with pytest.raises(LacedError, match="answer: a growth pool written with another map than the one it came with"):
        poolfile.check_names(poolfile.to_bytes(pool, mapfile.to_bytes(corridor_map)), data, "answer")
    with pytest.raises(LacedError, match="answer: a growth pool that names no map"):
        poolfile.check_names(poolfile.to_bytes(pool), data, "answer")


def test_a_damaged_growth_pool_file_is_refused_by_name(tmp_path):
    import pytest

    from laced import poolfile
    from laced.errors import LacedError

    bad = tmp_path / "cut.lace.pool"
    bad.write_bytes(poolfile.to_bytes(Observations.empty())[:20])
    with pytest.raises(LacedError, match="cut.lace.pool: not a growth pool"):
        poolfile.load(bad)
    nan = tmp_path / "nan.lace.pool"
    nan.write_bytes(poolfile.to_bytes(Observations(np.array([1.0]), np.array([[np.nan, 0.0]]), np.ones(1), np.zeros(1))))
    with pytest.raises(LacedError, match="NaN"):
        poolfile.load(nan)
