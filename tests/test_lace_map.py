import copy

import numpy as np
import pytest

from laced.errors import NotFittedError
from laced.geometry import TWO_PI, wrap_angle
from laced.histogram import VelocityGrid
from laced.lace_map import LaceMap
from laced.observations import Observations
from tests.synthetic import flow_with_noise, random_observations


def reference_laminar(speed, direction, grid: VelocityGrid, sigma_w_deg=15.0, sigma_v=0.3):
    """Algorithm 1 written out literally, one observation at a time (the test oracle)."""
    ns = grid.n_states
    sv = grid.speed_centres.repeat(grid.n_direction)
    sw = np.tile(grid.direction_centres, grid.n_speed)
    c = np.full(ns, 1.0 / ns)
    gamma = np.zeros(ns)
    for v, w in zip(speed, direction):
        vv = min(v, grid.max_speed_m_s)
        m = np.exp(-(wrap_angle(w - sw) ** 2 / (2 * np.deg2rad(sigma_w_deg) ** 2) + (vv - sv) ** 2 / (2 * sigma_v**2)))
        c = c + m  # transition model, Eq. 3
        p = c * m / np.sum(c * m)  # prediction p_bar = C, then the measurement update
        gamma = gamma + p
    return gamma / gamma.sum()


def test_vectorised_filter_matches_algorithm_1_literally():
    obs = random_observations(n=400, seed=3, extent=4.0)
    model = LaceMap(3, random_state=0, chunk_size=64).fit(obs)
    labels, _ = model.assign(obs.xy)
    for k in range(3):
        mine = labels == k
        order = np.argsort(obs.t[mine], kind="stable")
        ref = reference_laminar(obs.speed[mine][order], obs.direction[mine][order], model.grid)
        np.testing.assert_allclose(model.laminar_[k].ravel(), ref, rtol=1e-9, atol=1e-15)


def test_fit_equals_fit_then_partial_fit_with_same_centres():
    obs = random_observations(n=5000, seed=1)
    a, b = obs[:2000], obs[2000:]
    full = LaceMap(40, random_state=0).fit(obs)
    centres = full.cluster_centers_
    one = LaceMap(centers=centres, bounds=tuple(full.bounds_)).fit(obs)
    two = LaceMap(centers=centres, bounds=tuple(full.bounds_)).fit(a).partial_fit(b[:1000]).partial_fit(b[1000:])
    np.testing.assert_allclose(two.laminar_, one.laminar_, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(two.raw_, one.raw_)
    np.testing.assert_allclose(two.kl_, one.kl_, rtol=1e-9)
    np.testing.assert_array_equal(two.n_obs_, one.n_obs_)
    assert two.n_seen_ == one.n_seen_ == len(obs)
    assert two.version_ == 3


def test_dominant_flow_gives_sharper_laminar_than_raw_and_positive_kl():
    """The filter concentrates a cluster's mass on its dominant flow.

    A hard-binned raw histogram of a narrow flow is spikier than any estimate smoothed by the
    measurement model, so the fair reference is the raw data smoothed by the same kernel
    (the filter without its transition prior C): the laminar component has a higher mode at the
    same place and keeps less mass on the scattered noise.
    """
    obs = flow_with_noise(n=800, noise_share=0.3, direction_sd=0.25, speed_sd=0.2)
    model = LaceMap(1).fit(obs)
    grid = model.grid
    raw, lam = model.raw_[0], model.laminar_[0]
    m = grid.measurement(obs.speed, obs.direction, np.deg2rad(15.0), 0.3)
    smoothed = (m / m.sum(axis=1, keepdims=True)).sum(axis=0).reshape(lam.shape) / len(obs)
    assert lam.max() > 1.1 * smoothed.max()
    mode = np.unravel_index(lam.argmax(), lam.shape)
    raw_mode = np.unravel_index(raw.argmax(), raw.shape)
    assert abs(mode[0] - raw_mode[0]) <= 1
    assert min((mode[1] - raw_mode[1]) % 36, (raw_mode[1] - mode[1]) % 36) <= 1
    east = np.abs(wrap_angle(grid.direction_centres)) < np.deg2rad(30)
    assert lam[:, ~east].sum() < smoothed[:, ~east].sum()
    assert model.kl_[0] > 0.1


def test_more_noise_means_larger_kl():
    kls = [LaceMap(1).fit(flow_with_noise(noise_share=s, direction_sd=0.25, speed_sd=0.2)).kl_[0] for s in (0.0, 0.1, 0.3)]
    assert kls[0] < kls[1] < kls[2]


def test_kmeans_is_seeded_and_validates_k():
    obs = random_observations(n=1500)
    c1 = LaceMap(20, random_state=7).fit(obs).cluster_centers_
    c2 = LaceMap(20, random_state=7).fit(obs).cluster_centers_
    np.testing.assert_array_equal(c1, c2)
    with pytest.raises(ValueError, match="k=2000 needs at least 2000 observations"):
        LaceMap(2000).fit(obs)


def test_bounds_exclude_outside_observations():
    obs = random_observations(n=2000, extent=10.0)
    model = LaceMap(10, bounds=(0, 5, 0, 5)).fit(obs)
    inside = (obs.xy <= 5).all(axis=1)
    assert model.n_seen_ == int(inside.sum())
    assert model.n_obs_.sum() == inside.sum()


def test_forgetting_half_life_discounts_old_data():
    east = flow_with_noise(n=300, noise_share=0.0)
    north = Observations(east.t + 10_000.0, east.xy, east.speed, (east.direction + np.pi / 2) % TWO_PI)
    keep = LaceMap(1).fit(east).partial_fit(north)
    forget = LaceMap(1, half_life_s=600.0).fit(east).partial_fit(north)
    dirs = keep.grid.direction_centres

    def mass_near(model, angle):
        near = np.abs(wrap_angle(dirs - angle)) < np.deg2rad(30)
        return model.laminar_[0][:, near].sum()

    assert mass_near(keep, 0.0) > 0.3 and mass_near(keep, np.pi / 2) > 0.3
    assert mass_near(forget, np.pi / 2) > 0.9
    assert forget.n_obs_[0] < 301


def test_add_clusters_grows_the_map_and_new_clusters_learn():
    obs = random_observations(n=1000, extent=5.0)
    model = LaceMap(5).fit(obs)
    model.kl_  # derived before growth: the new rows are added to what is derived
    model.add_clusters([[20.0, 20.0]], margin_m=1.0)
    assert model.n_clusters_ == 6 and not model.usable_[5]
    everything = copy.deepcopy(model)
    everything._derive()  # all rows derived again
    for name in ("n_obs_", "raw_", "laminar_", "kl_"):
        np.testing.assert_array_equal(getattr(model, name), getattr(everything, name), err_msg=name)
    far = Observations(np.array([2000.0, 2001.0]), np.array([[20.1, 20.0], [19.9, 20.0]]), np.ones(2), np.zeros(2))
    model.partial_fit(far)
    assert model.n_obs_[5] == 2 and model.usable_[5]


def test_growth_in_small_steps_appends_rows_into_room_kept_after_them(monkeypatch):
    """Growth writes the new clusters' rows into room after the per-cluster arrays, copying
    them only when the room is used up, with the same sums and derived tables as copying them
    at every growth event (each grown cluster learns in between, so stale rows would show)."""
    import laced.lace_map as lm

    monkeypatch.setattr(lm, "GROWTH_ROWS_ROOM", 3)

    def grow(model):
        buffers = []
        for i in range(6):
            model.add_clusters([[20.0 + 3 * i, 20.0]], margin_m=1.0)
            buffers.append({"cum": model._cum, "raw": model._derived["raw"]})
            t = 2000.0 + 10 * i + np.arange(2)
            model.partial_fit(Observations(t, np.array([[20.1 + 3 * i, 20.0], [19.9 + 3 * i, 20.0]]), np.ones(2), np.zeros(2)))
            model.kl_  # derived again: the next growth extends the derived tables too
        return buffers

    models = [LaceMap(5).fit(random_observations(n=1000, extent=5.0)) for _ in range(2)]
    for m in models:
        m.kl_
    kept = grow(models[0])
    with monkeypatch.context() as copying:  # what growth did before: copy every array
        copying.setattr(lm, "_with_zero_rows", lambda a, n: np.concatenate([a, np.zeros((n,) + a.shape[1:])]))
        copied = grow(models[1])
    for name in ("cum", "raw"):
        # Room for 3 more rows: the 1st growth copies, the next 3 fill its room, the 5th copies.
        shared = [np.shares_memory(kept[i][name], kept[i + 1][name]) for i in range(5)]
        assert shared == [True, True, True, False, True], name
        assert not any(np.shares_memory(copied[i][name], copied[i + 1][name]) for i in range(5))
    for name in ("_cum", "_post", "_counts", "n_obs_", "raw_", "laminar_", "kl_", "cluster_centers_"):
        np.testing.assert_array_equal(getattr(models[0], name), getattr(models[1], name), err_msg=name)
    assert models[0].n_clusters_ == 11 and models[0].usable_.all()


@pytest.mark.parametrize("unindexed", [0, 256])  # the lookup built again at once, or kept
def test_assign_after_growth_is_the_nearest_centre(monkeypatch, unindexed):
    """Grown clusters the assignment lookup does not cover yet still win the points they are
    nearest to, next to an old centre (inside the lookup's reach) as far from all of them."""
    import laced.lace_map as lm

    monkeypatch.setattr(lm, "GROWN_UNINDEXED", unindexed)
    model = LaceMap(20).fit(random_observations(n=2000, extent=10.0))
    rng = np.random.default_rng(1)
    xy = np.vstack([rng.uniform(-2.0, 12.0, (3000, 2)), rng.uniform(28.0, 32.0, (500, 2))])
    model.assign(xy)  # the lookup is built before growth
    near_old = model.cluster_centers_[3] + [0.05, 0.0]
    model.add_clusters([near_old, [30.0, 30.0]], margin_m=2.0)
    model.add_clusters([[31.0, 29.0]], margin_m=2.0)
    labels, dist = model.assign(xy)
    all_d = np.linalg.norm(xy[:, None, :] - model.cluster_centers_[None], axis=-1)
    np.testing.assert_array_equal(labels, all_d.argmin(axis=1))
    np.testing.assert_allclose(dist, all_d.min(axis=1), rtol=0, atol=1e-12)
    assert {20, 21, 22} <= set(labels.tolist())
    # Fitted again and grown as much: the grown centres are the new ones, not those of before.
    model.fit(random_observations(n=2000, extent=10.0, seed=7))
    model.assign(xy)
    model.add_clusters([[30.5, 30.5], model.cluster_centers_[5] + [0.05, 0.0]], margin_m=2.0)
    model.add_clusters([[29.0, 31.0]], margin_m=2.0)
    all_d = np.linalg.norm(xy[:, None, :] - model.cluster_centers_[None], axis=-1)
    np.testing.assert_array_equal(model.assign(xy)[0], all_d.argmin(axis=1))


def test_partial_fit_first_call_fits_and_unfitted_errors():
    obs = random_observations(n=500)
    model = LaceMap(5).partial_fit(obs)
    assert model.n_seen_ == 500
    with pytest.raises(NotFittedError):
        LaceMap(5).assign(np.zeros((1, 2)))


def test_rejects_non_finite_observations():
    obs = random_observations(n=100)
    obs.speed[3] = np.nan
    with pytest.raises(ValueError, match="NaN or infinite"):
        LaceMap(5).fit(obs)


def test_a_step_of_zero_length_has_no_direction():
    # A person standing exactly still moves by (0, 0), whose arctan2 is 0: counted as is, the
    # observation said "0.1 m/s towards +x" and a cluster of standing people pulled every walker
    # drawing from it east. With no direction it weighs every direction of its speed alike.
    n = 200
    xy = np.zeros((n, 2))
    still = Observations(np.arange(n, dtype=float), xy, np.zeros(n), np.zeros(n))
    m = LaceMap(1, bounds=(-1, 1, -1, 1)).fit(still)
    for table in (m.raw_, m.laminar_):
        slow = table[0, 0]  # the slowest speed bin, every direction
        np.testing.assert_allclose(slow, slow.mean(), rtol=1e-9)
        assert slow.sum() > 0.5
    # Refining with the same observations as a second batch gives the same as one fit.
    half = LaceMap(1, bounds=(-1, 1, -1, 1), centers=m.cluster_centers_).fit(still[: n // 2]).partial_fit(still[n // 2 :])
    np.testing.assert_allclose(half.laminar_, m.laminar_, rtol=1e-12)
    np.testing.assert_allclose(half.raw_, m.raw_, rtol=1e-12)
