import numpy as np
import pytest
from scipy.stats import multivariate_normal

from laced import swgmm
from laced.geometry import TWO_PI, wrap_angle


def sample_mixture(rng, n, means, covs, weights):
    comp = rng.choice(len(weights), n, p=weights)
    xy = np.stack([rng.multivariate_normal(means[c], covs[c]) for c in comp])
    return xy[:, 0] % TWO_PI, xy[:, 1]


def test_log_density_is_the_sum_over_windings_and_components(rng):
    means = np.array([[0.1, 1.2], [3.0, 0.8]])
    covs = np.array([[[0.3, 0.02], [0.02, 0.05]], [[0.8, -0.1], [-0.1, 0.2]]])
    weights = np.array([0.7, 0.3])
    theta = rng.uniform(0, TWO_PI, 50)
    rho = rng.uniform(0, 2.5, 50)
    brute = sum(
        w * multivariate_normal(m, c).pdf(np.column_stack([theta + k, rho]))
        for m, c, w in zip(means, covs, weights) for k in swgmm.WINDINGS
    )
    got = swgmm.log_density(theta, rho, np.broadcast_to(means, (50, 2, 2)), np.broadcast_to(covs, (50, 2, 2, 2)),
                            np.broadcast_to(weights, (50, 2)))
    np.testing.assert_allclose(got, np.log(brute), rtol=1e-10)
    # A padded slot (weight 0) changes nothing.
    pad = swgmm.log_density(theta, rho, np.broadcast_to(np.vstack([means, [[1.0, 1.0]]]), (50, 3, 2)),
                            np.broadcast_to(np.concatenate([covs, np.eye(2)[None]]), (50, 3, 2, 2)),
                            np.broadcast_to([0.7, 0.3, 0.0], (50, 3)))
    np.testing.assert_allclose(pad, got)


def exact_mean_shift(theta, rho, seeds, h, iters=300):
    """Literal mean shift over every point (the binned version must agree with it)."""
    s = seeds.copy()
    for _ in range(iters):
        d_t = wrap_angle(theta[None, :] - s[:, :1])
        d_r = rho[None, :] - s[:, 1:]
        w = np.exp(-0.5 * ((d_t / h[0]) ** 2 + (d_r / h[1]) ** 2))
        s[:, 0] = (s[:, 0] + (w * d_t).sum(1) / w.sum(1)) % TWO_PI
        s[:, 1] += (w * d_r).sum(1) / w.sum(1)
    return s


def two_groups(rng):
    # Group 0: flows east across the 0 / 2 pi seam and west; group 1: one slow flow north.
    a = sample_mixture(rng, 1500, np.array([[0.05, 1.2], [np.pi, 1.0]]),
                       np.array([np.diag([0.04, 0.02]), np.diag([0.06, 0.03])]), np.array([0.6, 0.4]))
    b = sample_mixture(rng, 800, np.array([[np.pi / 2, 0.6]]), np.array([np.diag([0.03, 0.01])]), np.array([1.0]))
    theta = np.concatenate([a[0], b[0]])
    rho = np.concatenate([a[1], b[1]])
    return np.array([0, 1500, 2300]), theta, rho


def test_mean_shift_finds_the_modes_and_agrees_with_the_exact_one(rng):
    ptr, theta, rho = two_groups(rng)
    h = (np.deg2rad(20), 0.3)
    group, modes = swgmm.mean_shift_modes(ptr, theta, rho, h)
    label = swgmm.assign_to_modes(ptr, theta, rho, group, modes, h)
    support = np.bincount(label, minlength=len(group))
    strong = support >= 0.05 * np.diff(ptr)[group]
    assert list(group[strong]) == [0, 0, 1]
    found = modes[strong]
    truth = np.array([[0.05, 1.2], [np.pi, 1.0], [np.pi / 2, 0.6]])
    order = [int(np.argmin(np.abs(wrap_angle(found[:, 0] - t[0])))) for t in truth]
    np.testing.assert_allclose(wrap_angle(found[order, 0] - truth[:, 0]), 0, atol=0.06)
    np.testing.assert_allclose(found[order, 1], truth[:, 1], atol=0.06)
    exact = exact_mean_shift(theta[:1500], rho[:1500], found[group[strong] == 0], h)
    np.testing.assert_allclose(wrap_angle(exact[:, 0] - found[group[strong] == 0][:, 0]), 0, atol=h[0] / 8)
    np.testing.assert_allclose(exact[:, 1], found[group[strong] == 0][:, 1], atol=h[1] / 8)


def fit(ptr, theta, rho, h=(np.deg2rad(20), 0.3)):
    reg = np.array([np.deg2rad(1) ** 2, 1e-4])
    group, modes = swgmm.mean_shift_modes(ptr, theta, rho, h)
    label = swgmm.assign_to_modes(ptr, theta, rho, group, modes, h)
    keep = np.bincount(label, minlength=len(group)) >= 0.05 * np.diff(ptr)[group]
    group, modes = group[keep], modes[keep]
    label = swgmm.assign_to_modes(ptr, theta, rho, group, modes, h)
    init = swgmm.initial_mixture(ptr, theta, rho, group, modes, label, reg)
    return swgmm.fit_em(ptr, theta, rho, init, reg, max_iter=200, tol=1e-7)


def test_em_recovers_wrapped_mixtures_of_several_groups_at_once(rng):
    ptr, theta, rho = two_groups(rng)
    mix, iterations = fit(ptr, theta, rho)
    assert 1 < iterations < 200
    assert list(mix.group) == [0, 0, 1]
    east = int(np.argmin(np.abs(wrap_angle(mix.means[:2, 0] - 0.05))))
    west = 1 - east
    assert abs(wrap_angle(mix.means[east, 0] - 0.05)) < 0.03 and abs(mix.means[east, 1] - 1.2) < 0.02
    assert abs(mix.means[west, 0] - np.pi) < 0.03
    np.testing.assert_allclose(mix.weights[[east, west, 2]], [0.6, 0.4, 1.0], atol=0.03)
    np.testing.assert_allclose(np.diagonal(mix.covariances[east]), [0.04, 0.02], rtol=0.15)
    np.testing.assert_allclose(np.diagonal(mix.covariances[2]), [0.03, 0.01], rtol=0.15)
    # Fitting group 1 on its own gives the same mixture: the groups do not leak into each other.
    alone, _ = fit(np.array([0, 800]), theta[1500:], rho[1500:])
    np.testing.assert_allclose(alone.means, mix.means[2:], atol=1e-6)
    np.testing.assert_allclose(alone.covariances, mix.covariances[2:], atol=1e-6)


def test_em_never_decreases_the_likelihood(rng):
    ptr, theta, rho = two_groups(rng)
    h = (np.deg2rad(20), 0.3)
    reg = np.array([np.deg2rad(1) ** 2, 1e-4])
    group, modes = swgmm.mean_shift_modes(ptr, theta, rho, h)
    init = swgmm.initial_mixture(ptr, theta, rho, group, modes, swgmm.assign_to_modes(ptr, theta, rho, group, modes, h), reg)

    def loglik(mix):
        per_point_group = np.repeat(np.arange(2), np.diff(ptr))
        m = [mix.means[mix.group == g] for g in range(2)]
        c = [mix.covariances[mix.group == g] for g in range(2)]
        w = [mix.weights[mix.group == g] for g in range(2)]
        width = max(len(x) for x in w)

        def pad(a, fill):
            return np.stack([np.concatenate([x, np.broadcast_to(fill, (width - len(x),) + fill.shape)]) for x in a])

        means, covs, weights = pad(m, np.zeros(2)), pad(c, np.eye(2)), pad(w, np.zeros(()))
        g = per_point_group
        return swgmm.log_density(theta, rho, means[g], covs[g], weights[g]).sum()

    values = [loglik(swgmm.fit_em(ptr, theta, rho, init, reg, max_iter=n, tol=0.0)[0]) for n in (1, 2, 4, 8, 16)]
    assert all(b >= a - 1e-6 for a, b in zip(values, values[1:]))


@pytest.mark.parametrize("bandwidth", [(np.deg2rad(10), 0.15), (np.deg2rad(45), 0.5)])
def test_mean_shift_handles_bandwidths_at_the_limits(rng, bandwidth):
    ptr, theta, rho = two_groups(rng)
    group, modes = swgmm.mean_shift_modes(ptr, theta, rho, bandwidth)
    assert set(group) == {0, 1} and np.all((modes[:, 0] >= 0) & (modes[:, 0] < TWO_PI))
