"""Semi-wrapped Gaussian mixtures over (direction, speed), found and fitted for many locations at once.

A location's velocity distribution is a mixture of bivariate Gaussians over (direction rad,
speed m/s) whose direction axis is wrapped: a component's density at (theta, rho) is the sum of
its Gaussian at (theta + 2 pi k, rho) for k in -1, 0, 1 (Kucner et al. 2017, CLiFF-map). With
means in [0, 2 pi) and directions in [0, 2 pi) those three windings cover every difference.

Everything works on G independent groups (the map's locations) in flat arrays, without a loop
over groups: a group's points are rows ``ptr[g]:ptr[g + 1]`` of theta and rho, and each
component carries the index of its group. No validation here: the CLiFF-map checks its inputs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import correlate1d
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from laced.geometry import TWO_PI, wrap_angle

WINDINGS = np.array([-TWO_PI, 0.0, TWO_PI])


@dataclass
class Mixture:
    """Components of many groups: group (C,) int64 sorted, means (C, 2) as (direction in
    [0, 2 pi), speed), covariances (C, 2, 2), weights (C,) summing to 1 within each group."""

    group: np.ndarray
    means: np.ndarray
    covariances: np.ndarray
    weights: np.ndarray

    def __len__(self) -> int:
        return len(self.group)

    def select(self, keep: np.ndarray) -> "Mixture":
        return Mixture(self.group[keep], self.means[keep], self.covariances[keep], self.weights[keep])


def precision_terms(cov: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Inverse covariance entries (a, b, d) of [[a, b], [b, d]] and the log normaliser of each
    2-D Gaussian, for covariances (..., 2, 2)."""
    s_tt, s_ts, s_ss = cov[..., 0, 0], cov[..., 0, 1], cov[..., 1, 1]
    det = s_tt * s_ss - s_ts**2
    return s_ss / det, -s_ts / det, s_tt / det, -np.log(TWO_PI) - 0.5 * np.log(det)


def component_log_pdf(d_theta, d_rho, a, b, d, log_norm):
    """Log of a 2-D Gaussian at offsets (d_theta, d_rho) from its mean, elementwise."""
    return log_norm - 0.5 * (a * d_theta**2 + 2.0 * b * d_theta * d_rho + d * d_rho**2)


def log_density(theta: np.ndarray, rho: np.ndarray, means, covariances, weights) -> np.ndarray:
    """Log-density of semi-wrapped mixtures at points (N,), one mixture per point.

    means (N, C, 2), covariances (N, C, 2, 2), weights (N, C): each point's own components,
    padded with weight 0 where a mixture has fewer than C. Directions in [0, 2 pi).
    """
    a, b, d, log_norm = precision_terms(covariances)
    with np.errstate(divide="ignore"):
        return log_density_terms(theta, rho, means, a, b, d, log_norm + np.log(weights))


def log_density_terms(theta, rho, means, a, b, d, base) -> np.ndarray:
    """`log_density` from precomputed precision entries (a, b, d) and base = log normaliser +
    log weight, each (N, C) (-inf for padding), for callers that reuse them."""
    d_theta = (theta[:, None] - means[..., 0])[..., None] + WINDINGS  # (N, C, 3)
    d_rho = (rho[:, None] - means[..., 1])[..., None]
    lp = component_log_pdf(d_theta, d_rho, a[..., None], b[..., None], d[..., None], base[..., None])
    lp = lp.reshape(len(theta), -1)
    top = lp.max(axis=1)
    safe = np.where(np.isfinite(top), top, 0.0)
    return safe + np.log(np.exp(lp - safe[:, None]).sum(axis=1))


# ---------------------------------------------------------------------------- mean shift
def mean_shift_modes(
    ptr: np.ndarray,
    theta: np.ndarray,
    rho: np.ndarray,
    bandwidth: tuple[float, float],
    max_iter: int = 200,
    tol: float = 1e-3,
    merge: float = 0.5,
) -> tuple[np.ndarray, np.ndarray]:
    """Modes of each group's kernel density, by mean shift with a Gaussian kernel of
    ``bandwidth`` (direction rad, speed m/s) on the wrapped direction difference.

    Seeds are the points' mean in each occupied bandwidth-sized bin of a group (bin seeding).
    Each seed moves by the mean-shift vector (the kernel-weighted mean offset of the group's
    points) until it moves less than ``tol`` bandwidths; converged seeds closer than ``merge``
    bandwidths are one mode. Returns mode group (Q,) sorted and modes (Q, 2) as (direction in
    [0, 2 pi), speed).

    The points enter binned on a lattice of a quarter bandwidth: the kernel sums (density and
    the two offset sums) are separable convolutions of each group's histogram, evaluated at a
    seed by bilinear interpolation. That makes a step cost O(1) per seed instead of O(points);
    binning moves a point by at most an eighth of a bandwidth. The wrapped difference stands in
    for the sum over windings: with bandwidths below pi / 4 the others weigh less than exp(-32).
    """
    h = np.asarray(bandwidth, dtype=float)
    n_groups = len(ptr) - 1
    point_group = np.repeat(np.arange(n_groups), np.diff(ptr))
    seed_group, s_theta, s_rho, count = _bin_seeds(point_group, theta, rho, h)
    lattice = _Lattice.for_points(rho, h)
    seed_ptr = np.searchsorted(seed_group, np.arange(n_groups + 1))
    per_chunk = max(1, CELL_CHUNK // lattice.n_cells)
    for g0 in range(0, n_groups, per_chunk):
        g1 = min(n_groups, g0 + per_chunk)
        fields = lattice.fields(point_group[ptr[g0] : ptr[g1]] - g0, theta[ptr[g0] : ptr[g1]], rho[ptr[g0] : ptr[g1]], g1 - g0)
        seeds = np.arange(seed_ptr[g0], seed_ptr[g1])
        local = seed_group[seeds] - g0
        for _ in range(max_iter):
            if seeds.size == 0:
                break
            dens, n_theta, n_rho = lattice.interpolate(fields, local, s_theta[seeds], s_rho[seeds])
            dens = np.where(dens > 0, dens, np.inf)
            step_theta, step_rho = n_theta / dens, n_rho / dens
            s_theta[seeds] = (s_theta[seeds] + step_theta) % TWO_PI
            s_rho[seeds] += step_rho
            moved = (np.abs(step_theta) >= tol * h[0]) | (np.abs(step_rho) >= tol * h[1])
            seeds, local = seeds[moved], local[moved]
    return _merge_seeds(seed_group, s_theta, s_rho, count, h, merge, n_groups)


# Lattice cells (groups x direction bins x speed bins) convolved at once; about 100 MB of fields.
CELL_CHUNK = 2_000_000


def _bin_seeds(point_group, theta, rho, h):
    """One seed per occupied (group, bandwidth-sized bin): its points' mean and count."""
    n_theta_bins = int(np.ceil(TWO_PI / h[0])) + 1
    rho_bin = np.maximum(np.floor(rho / h[1]).astype(np.int64), 0)
    n_rho_bins = int(rho_bin.max()) + 1 if len(rho) else 1
    key = (point_group * n_theta_bins + np.floor(theta / h[0]).astype(np.int64)) * n_rho_bins + rho_bin
    keys, seed_of_point, count = np.unique(key, return_inverse=True, return_counts=True)
    n_seeds = len(keys)
    seed_group = keys // (n_theta_bins * n_rho_bins)
    s_theta = np.arctan2(
        np.bincount(seed_of_point, np.sin(theta), n_seeds), np.bincount(seed_of_point, np.cos(theta), n_seeds)
    ) % TWO_PI
    s_rho = np.bincount(seed_of_point, rho, n_seeds) / count
    return seed_group, s_theta, s_rho, count


@dataclass(frozen=True)
class _Lattice:
    """Bins of a quarter bandwidth: direction over [0, 2 pi) (circular), speed from three
    bandwidths below 0 to three above the fastest point, so kernel tails stay on the lattice."""

    h: np.ndarray
    n_theta: int
    n_rho: int
    d_theta: float
    d_rho: float
    rho0: float

    @classmethod
    def for_points(cls, rho: np.ndarray, h: np.ndarray) -> "_Lattice":
        n_theta = int(np.ceil(TWO_PI / (h[0] / 4)))
        d_rho = h[1] / 4
        pad = 12 * d_rho
        top = float(rho.max()) if len(rho) else 0.0
        n_rho = int(np.ceil((top + 2 * pad) / d_rho)) + 1
        return cls(h, n_theta, n_rho, TWO_PI / n_theta, d_rho, -pad)

    @property
    def n_cells(self) -> int:
        return self.n_theta * self.n_rho

    def fields(self, group, theta, rho, n_groups) -> np.ndarray:
        """Density and direction / speed offset sums at every bin centre, (3, G, n_theta, n_rho)."""
        i = np.minimum((theta / self.d_theta).astype(np.int64), self.n_theta - 1)
        j = np.clip(((rho - self.rho0) / self.d_rho).astype(np.int64), 0, self.n_rho - 1)
        hist = np.bincount((group * self.n_theta + i) * self.n_rho + j, minlength=n_groups * self.n_cells)
        hist = hist.reshape(n_groups, self.n_theta, self.n_rho).astype(float)
        u_t = np.arange(-12, 13) * self.d_theta
        u_r = np.arange(-12, 13) * self.d_rho
        k_t = np.exp(-0.5 * (u_t / self.h[0]) ** 2)
        k_r = np.exp(-0.5 * (u_r / self.h[1]) ** 2)
        # correlate1d: out[c] = sum_u w(u) hist[c + u], the kernel sum over points at offset u.
        smooth_t = correlate1d(hist, k_t, axis=1, mode="wrap")
        offset_t = correlate1d(hist, u_t * k_t, axis=1, mode="wrap")
        return np.stack([
            correlate1d(smooth_t, k_r, axis=2, mode="constant"),
            correlate1d(offset_t, k_r, axis=2, mode="constant"),
            correlate1d(smooth_t, u_r * k_r, axis=2, mode="constant"),
        ])

    def interpolate(self, fields, group, theta, rho) -> np.ndarray:
        """Bilinear interpolation of the fields at points (group, theta, rho), (3, N)."""
        ft = theta / self.d_theta - 0.5
        fr = (rho - self.rho0) / self.d_rho - 0.5
        i0 = np.floor(ft).astype(np.int64)
        a = ft - i0
        j0 = np.clip(np.floor(fr).astype(np.int64), 0, self.n_rho - 2)
        b = np.clip(fr - j0, 0.0, 1.0)
        i0 %= self.n_theta
        i1 = (i0 + 1) % self.n_theta
        f = fields
        return (
            f[:, group, i0, j0] * ((1 - a) * (1 - b)) + f[:, group, i1, j0] * (a * (1 - b))
            + f[:, group, i0, j0 + 1] * ((1 - a) * b) + f[:, group, i1, j0 + 1] * (a * b)
        )


def _group_pairs(ptr: np.ndarray, groups: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every (item, point of that item's group) pair for items of ``groups``: item index and
    point row, item-major."""
    sizes = ptr[groups + 1] - ptr[groups]
    item = np.repeat(np.arange(len(groups)), sizes)
    first = np.cumsum(sizes) - sizes
    point = np.arange(sizes.sum()) - np.repeat(first - ptr[groups], sizes)
    return item, point


def _merge_seeds(group, s_theta, s_rho, count, h, merge, n_groups):
    """One mode per connected set of converged seeds within ``merge`` bandwidths of each other
    (seeds are sorted by group, so only pairs within a group are compared)."""
    seed_ptr = np.searchsorted(group, np.arange(n_groups + 1))
    i, j = _group_pairs(seed_ptr, group)  # the items are the seeds themselves
    close = (np.abs(wrap_angle(s_theta[i] - s_theta[j])) < merge * h[0]) & (np.abs(s_rho[i] - s_rho[j]) < merge * h[1])
    graph = coo_matrix((np.ones(int(close.sum())), (i[close], j[close])), shape=(len(group), len(group)))
    n_modes, label = connected_components(graph, directed=False)
    w = count.astype(float)
    mode_theta = np.arctan2(np.bincount(label, w * np.sin(s_theta), n_modes), np.bincount(label, w * np.cos(s_theta), n_modes))
    mode_rho = np.bincount(label, w * s_rho, n_modes) / np.bincount(label, w, n_modes)
    mode_group = np.zeros(n_modes, dtype=np.int64)
    mode_group[label] = group
    order = np.argsort(mode_group, kind="stable")
    return mode_group[order], np.column_stack([mode_theta % TWO_PI, mode_rho])[order]


def assign_to_modes(ptr, theta, rho, mode_group, modes, bandwidth) -> np.ndarray:
    """Index of the nearest mode (in bandwidth units) of its own group for every point; -1 for
    points of groups without modes."""
    h = np.asarray(bandwidth, dtype=float)
    n_groups = len(ptr) - 1
    mode_ptr = np.searchsorted(mode_group, np.arange(n_groups + 1))
    point_group = np.repeat(np.arange(n_groups), np.diff(ptr))
    point, mode = _group_pairs(mode_ptr, point_group)
    d = (wrap_angle(theta[point] - modes[mode, 0]) / h[0]) ** 2 + ((rho[point] - modes[mode, 1]) / h[1]) ** 2
    label = np.full(len(theta), -1, dtype=np.int64)
    if len(d):
        # Pairs are point-major, so each point's distances are one contiguous run.
        starts = np.flatnonzero(np.r_[True, point[1:] != point[:-1]])
        nearest = np.minimum.reduceat(d, starts)
        first = np.repeat(nearest, np.diff(np.r_[starts, len(d)]))
        hit = d == first
        label[point[hit]] = mode[hit]  # on a tie the later mode wins; either is nearest
    return label


def initial_mixture(ptr, theta, rho, mode_group, modes, label, reg: np.ndarray) -> Mixture:
    """Components at the modes with the covariance and share of the points assigned to each."""
    n_modes = len(mode_group)
    ok = label >= 0
    lab = label[ok]
    d_theta = wrap_angle(theta[ok] - modes[lab, 0])
    d_rho = rho[ok] - modes[lab, 1]
    n = np.bincount(lab, minlength=n_modes).astype(float)
    safe = np.where(n > 0, n, 1.0)
    m_t = np.bincount(lab, d_theta, n_modes) / safe
    m_r = np.bincount(lab, d_rho, n_modes) / safe
    cov = np.zeros((n_modes, 2, 2))
    cov[:, 0, 0] = np.bincount(lab, d_theta**2, n_modes) / safe - m_t**2 + reg[0]
    cov[:, 1, 1] = np.bincount(lab, d_rho**2, n_modes) / safe - m_r**2 + reg[1]
    cov[:, 0, 1] = cov[:, 1, 0] = np.bincount(lab, d_theta * d_rho, n_modes) / safe - m_t * m_r
    group_n = np.diff(ptr).astype(float)[mode_group]
    return Mixture(mode_group, modes.copy(), cov, n / group_n)


# ---------------------------------------------------------------------------- EM
def fit_em(
    ptr: np.ndarray,
    theta: np.ndarray,
    rho: np.ndarray,
    init: Mixture,
    reg: np.ndarray,
    max_iter: int = 100,
    tol: float = 1e-4,
    min_points: float = 3.0,
) -> tuple[Mixture, int]:
    """EM of the semi-wrapped mixtures of all groups at once, from ``init``.

    E-step: responsibilities of every (point, component of its group, winding). M-step: weights,
    means (unwrapped by the winding, then wrapped into [0, 2 pi)) and covariances, plus ``reg``
    (rad^2, (m/s)^2) on the diagonal against collapse. A component whose responsibility sum drops
    below ``min_points`` is removed. Stops when no group's mean log-likelihood per point changes
    by more than ``tol``. Returns the mixture (weights renormalised per group) and the number of
    iterations.
    """
    n_groups = len(ptr) - 1
    mix = Mixture(init.group.copy(), init.means.copy(), init.covariances.copy(), init.weights.copy())
    alive = mix.weights > 0
    n_point = np.diff(ptr).astype(float)
    comp_ptr = np.searchsorted(mix.group, np.arange(n_groups + 1))
    active = np.flatnonzero(np.diff(comp_ptr) > 0)
    rows = np.diff(ptr) * np.diff(comp_ptr)
    old = np.full(n_groups, -np.inf)
    tri = None
    iterations = 0
    for iterations in range(1, max_iter + 1):
        # Converged groups drop out of the triples once they hold a good share of the rows.
        if tri is None or rows[active].sum() < 0.7 * len(tri.comp):
            tri = _Triples.build(ptr, comp_ptr, active, theta, rho)
        loglik, stats = _em_step(tri, mix, alive)
        n_c, step_t, step_r, s_tt, s_tr, s_rr = stats
        # The largest component of a group always stays, so every point keeps a component.
        group_best = np.zeros(n_groups)
        np.maximum.at(group_best, mix.group, n_c)
        in_tri = tri.has_comp(len(mix))
        alive &= ~in_tri | (n_c >= min_points) | (n_c >= group_best[mix.group])
        upd = alive & in_tri
        mix.means[upd, 0] = (mix.means[upd, 0] + step_t[upd]) % TWO_PI
        mix.means[upd, 1] += step_r[upd]
        mix.covariances[upd, 0, 0] = s_tt[upd] - step_t[upd] ** 2 + reg[0]
        mix.covariances[upd, 1, 1] = s_rr[upd] - step_r[upd] ** 2 + reg[1]
        cross = s_tr[upd] - step_t[upd] * step_r[upd]
        mix.covariances[upd, 0, 1] = mix.covariances[upd, 1, 0] = cross
        mix.weights = np.where(in_tri, np.where(alive, n_c, 0.0) / n_point[mix.group], mix.weights)
        change = np.abs(loglik - old[tri.groups]) / np.maximum(n_point[tri.groups], 1.0)
        old[tri.groups] = loglik
        active = tri.groups[change > tol]
        if active.size == 0:
            break
    out = mix.select(alive)
    out.weights = out.weights / np.bincount(out.group, out.weights, n_groups)[out.group]
    return out, iterations


@dataclass(frozen=True)
class _Triples:
    """Rows (point, component of its group) for a set of groups, point-major so each point's
    rows are contiguous (``starts``); ``item`` is the local group index of each point."""

    groups: np.ndarray
    point: np.ndarray
    item: np.ndarray
    comp: np.ndarray
    row_point: np.ndarray
    starts: np.ndarray
    theta: np.ndarray
    rho: np.ndarray

    @classmethod
    def build(cls, ptr, comp_ptr, groups, theta, rho) -> "_Triples":
        item, point = _group_pairs(ptr, groups)
        item_comp, comp = _group_pairs(comp_ptr, groups)  # components of each group, in order
        n_comp = np.diff(comp_ptr)[groups]
        first_comp = np.cumsum(n_comp) - n_comp
        sizes = n_comp[item]
        row_point = np.repeat(np.arange(len(point)), sizes)
        starts = np.cumsum(sizes) - sizes
        within = np.arange(sizes.sum()) - starts[row_point]
        row_comp = comp[first_comp[item][row_point] + within]
        del item_comp
        return cls(groups, point, item, row_comp, row_point, starts, theta[point][row_point], rho[point][row_point])

    def has_comp(self, n_components: int) -> np.ndarray:
        """Whether each component belongs to one of these groups, (n_components,) bool."""
        out = np.zeros(n_components, dtype=bool)
        out[self.comp] = True
        return out


def _em_step(tri: _Triples, mix: Mixture, alive: np.ndarray):
    """One E-step and the M-step sums: per-group log-likelihood (len(tri.groups),) and, per
    component, the responsibility sum, mean offsets and second moments of the offsets."""
    a, b, d, log_norm = precision_terms(mix.covariances)
    with np.errstate(divide="ignore"):
        log_w = np.where(alive, np.log(np.where(alive, mix.weights, 1.0)), -np.inf)
    c = tri.comp
    d0 = tri.theta - mix.means[c, 0]
    d_rho = tri.rho - mix.means[c, 1]
    a_c, b_c, d_c = a[c], b[c], d[c]
    base = log_norm[c] + log_w[c]
    # Windings on the leading axis: per-row sums over them are then cheap elementwise adds.
    lp = np.stack([component_log_pdf(d0 + k, d_rho, a_c, b_c, d_c, base) for k in WINDINGS])
    top = np.maximum.reduceat(np.maximum(np.maximum(lp[0], lp[1]), lp[2]), tri.starts)
    lp -= top[tri.row_point]
    r = np.exp(lp, out=lp)
    total = np.add.reduceat(r[0] + r[1] + r[2], tri.starts)
    r /= total[tri.row_point]
    loglik = np.bincount(tri.item, top + np.log(total), len(tri.groups))
    # With d_k = d0 + 2 pi k: sum_k r_k d_k = d0 R + 2 pi (r_+ - r_-), and likewise the squares.
    big_r = r[0] + r[1] + r[2]
    diff = TWO_PI * (r[2] - r[0])
    sum_d = d0 * big_r + diff
    sum_d2 = d0 * (d0 * big_r + 2.0 * diff) + TWO_PI**2 * (r[0] + r[2])
    n = len(mix)
    n_c = np.bincount(c, big_r, n)
    safe = np.where(n_c > 0, n_c, 1.0)

    def moment(x):
        return np.bincount(c, x, n) / safe

    return loglik, (n_c, moment(sum_d), moment(d_rho * big_r), moment(sum_d2), moment(d_rho * sum_d),
                    moment(d_rho**2 * big_r))
