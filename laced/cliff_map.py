"""The CLiFF-map (Kucner et al. 2017): on a regular grid, each location's velocities within a
radius as a semi-wrapped Gaussian mixture over (direction, speed), with motion and observation
ratios. The map CLiFF-LHMP predicts with."""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
from sklearn.base import BaseEstimator

from laced import mapfile, swgmm
from laced.checks import is_number
from laced.errors import NotFittedError
from laced.geometry import Bounds
from laced.observations import Observations, check_observations

log = logging.getLogger(__name__)


class CliffMap(BaseEstimator):
    """CLiFF-map estimator (get_params, set_params and sklearn.base.clone as scikit-learn's).

    Parameters (hyperparameters only; nothing is computed here):
      grid_spacing_m: distance between grid locations; the grid starts at the bounds' lower corner.
      radius_m: a location uses the observations within this distance.
      dt_s: time step (s) of the observations the map is built from and predicts at.
      bounds: (xmin, xmax, ymin, ymax) in metres; default: the extent of the data.
      bandwidth_direction_deg, bandwidth_speed_m_s: mean-shift kernel widths.
      min_speed_m_s: slower observations count as "no motion" (their direction is tracking
        noise): they enter the motion ratio but not the mixture.
      min_observations: moving observations a location needs to get a mixture.
      min_mode_share: mean-shift modes holding a smaller share of a location's moving
        observations do not seed a component (the largest always does).
      max_components: at most this many components per location (the largest modes).
      max_iter, tol: EM limits (tol: change of the mean log-likelihood per observation, as
        scikit-learn's GaussianMixture).
      reg_direction_deg, reg_speed_m_s: added (squared) to covariance diagonals against collapse.

    Learned attributes: locations_ (L, 2) of the locations with a mixture, n_obs_ (L,)
    observations within reach, motion_ratio_ (L,) share of them moving, observation_ratio_ (L,)
    n_obs_ over the largest n_obs_ of the map; components, sorted by location:
    component_location_ (C,), means_ (C, 2) as (direction rad in [0, 2 pi), speed m/s),
    covariances_ (C, 2, 2), weights_ (C,) summing to 1 per location; bounds_, n_seen_ (the
    observations within reach of some grid location), t_min_, t_max_, sources_, version_,
    em_iterations_.
    """

    kind = "cliff"

    def __init__(
        self,
        *,
        grid_spacing_m: float = 1.0,
        radius_m: float = 1.0,
        dt_s: float = 1.0,
        bounds: tuple[float, float, float, float] | None = None,
        bandwidth_direction_deg: float = 20.0,
        bandwidth_speed_m_s: float = 0.3,
        min_speed_m_s: float = 0.1,
        min_observations: int = 5,
        min_mode_share: float = 0.05,
        max_components: int = 6,
        max_iter: int = 100,
        tol: float = 1e-3,
        reg_direction_deg: float = 1.0,
        reg_speed_m_s: float = 0.01,
    ) -> None:
        self.grid_spacing_m = grid_spacing_m
        self.radius_m = radius_m
        self.dt_s = dt_s
        self.bounds = bounds
        self.bandwidth_direction_deg = bandwidth_direction_deg
        self.bandwidth_speed_m_s = bandwidth_speed_m_s
        self.min_speed_m_s = min_speed_m_s
        self.min_observations = min_observations
        self.min_mode_share = min_mode_share
        self.max_components = max_components
        self.max_iter = max_iter
        self.tol = tol
        self.reg_direction_deg = reg_direction_deg
        self.reg_speed_m_s = reg_speed_m_s

    def file_params(self) -> dict[str, Any]:
        """The parameters as JSON values, as a map file keeps them."""
        return mapfile.json_params({
            "grid_spacing_m": self.grid_spacing_m,
            "radius_m": self.radius_m,
            "dt_s": self.dt_s,
            "bounds": None if self.bounds is None else list(map(float, self.bounds)),
            "bandwidth_direction_deg": self.bandwidth_direction_deg,
            "bandwidth_speed_m_s": self.bandwidth_speed_m_s,
            "min_speed_m_s": self.min_speed_m_s,
            "min_observations": self.min_observations,
            "min_mode_share": self.min_mode_share,
            "max_components": self.max_components,
            "max_iter": self.max_iter,
            "tol": self.tol,
            "reg_direction_deg": self.reg_direction_deg,
            "reg_speed_m_s": self.reg_speed_m_s,
        })

    def _validate_params(self) -> None:
        positive = ("grid_spacing_m", "radius_m", "dt_s", "bandwidth_direction_deg", "bandwidth_speed_m_s",
                    "reg_direction_deg", "reg_speed_m_s", "tol")
        for name in positive:
            value = getattr(self, name)
            if not (is_number(value) and not isinstance(value, bool) and value > 0):
                raise ValueError(f"{name} must be positive, got {value!r}")
        if self.bandwidth_direction_deg > 45:
            raise ValueError(f"bandwidth_direction_deg must be at most 45, got {self.bandwidth_direction_deg}")
        if self.min_speed_m_s < 0:
            raise ValueError(f"min_speed_m_s must be >= 0, got {self.min_speed_m_s}")
        if int(self.min_observations) < 3:
            raise ValueError(f"min_observations must be at least 3, got {self.min_observations}")
        if int(self.max_components) < 1 or int(self.max_iter) < 1:
            raise ValueError(f"max_components and max_iter must be >= 1, got {self.max_components}, {self.max_iter}")
        if not 0 <= self.min_mode_share < 1:
            raise ValueError(f"min_mode_share must be in [0, 1), got {self.min_mode_share}")

    # ------------------------------------------------------------------ fitting
    def fit(self, X: Observations, sources: str | Sequence[str] = ()) -> "CliffMap":
        """Build the map: grid, observations per location, mean shift, EM, ratios."""
        self._validate_params()
        X = check_observations(X)
        if self.bounds is not None:
            self.bounds_ = Bounds.from_values(self.bounds)
        elif len(X):
            self.bounds_ = Bounds.of_points(X.xy)
        else:
            raise ValueError("no observations to fit the map on")
        _check_grid_size(self.bounds_, self.grid_spacing_m, self.radius_m, len(X))
        nodes = grid_nodes(self.bounds_, self.grid_spacing_m)
        node, obs = _pairs_within(nodes, self.bounds_, self.grid_spacing_m, self.radius_m, X.xy)
        within = np.unique(obs)  # the observations within reach of the grid (the map's data)
        n_all = np.bincount(node, minlength=len(nodes))
        moving = X.speed[obs] >= self.min_speed_m_s
        n_moving = np.bincount(node[moving], minlength=len(nodes))
        keep_node = n_moving >= int(self.min_observations)
        sel = moving & keep_node[node]
        node, obs = node[sel], obs[sel]
        used = np.flatnonzero(keep_node)
        group = np.searchsorted(used, node)  # pairs are sorted by node, so by group
        ptr = np.searchsorted(group, np.arange(len(used) + 1))
        theta = X.direction[obs] % swgmm.TWO_PI
        rho = X.speed[obs]
        mixture, iterations = self._fit_mixtures(ptr, theta, rho)
        self.locations_ = nodes[used]
        self.n_obs_ = n_all[used].astype(float)
        self.motion_ratio_ = n_moving[used] / n_all[used]
        self.observation_ratio_ = n_all[used] / max(1, n_all.max())
        self.component_location_ = mixture.group
        self.means_ = mixture.means
        self.covariances_ = mixture.covariances
        self.weights_ = mixture.weights
        self.em_iterations_ = iterations
        self.n_seen_ = int(len(within))
        self.t_min_ = float(X.t[within].min()) if len(within) else float("nan")
        self.t_max_ = float(X.t[within].max()) if len(within) else float("nan")
        self.sources_ = mapfile.as_sources(sources)
        # A refit goes on counting: a predictor keeps its tables while the version stays.
        self.version_ = getattr(self, "version_", -1) + 1
        return self

    def _fit_mixtures(self, ptr, theta, rho) -> tuple[swgmm.Mixture, int]:
        h = (np.deg2rad(self.bandwidth_direction_deg), float(self.bandwidth_speed_m_s))
        reg = np.array([np.deg2rad(self.reg_direction_deg) ** 2, self.reg_speed_m_s**2])
        if len(ptr) == 1:
            empty = swgmm.Mixture(np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros((0, 2, 2)), np.zeros(0))
            return empty, 0
        t0 = time.perf_counter()
        mode_group, modes = swgmm.mean_shift_modes(ptr, theta, rho, h)
        label = swgmm.assign_to_modes(ptr, theta, rho, mode_group, modes, h)
        keep = self._strong_modes(ptr, mode_group, label)
        mode_group, modes = mode_group[keep], modes[keep]
        label = swgmm.assign_to_modes(ptr, theta, rho, mode_group, modes, h)
        init = swgmm.initial_mixture(ptr, theta, rho, mode_group, modes, label, reg)
        t1 = time.perf_counter()
        mixture, iterations = swgmm.fit_em(
            ptr, theta, rho, init, reg, max_iter=int(self.max_iter), tol=self.tol, min_points=3.0
        )
        log.info(
            "CLiFF-map: %d locations, %d modes, %d components; mean shift %.2f s, EM %d iterations %.2f s",
            len(ptr) - 1, len(keep), len(mixture), t1 - t0, iterations, time.perf_counter() - t1,
        )
        return mixture, iterations

    def _strong_modes(self, ptr, mode_group, label) -> np.ndarray:
        """Modes that seed a component: the largest ``max_components`` of each location holding
        at least ``min_mode_share`` of its points, and always its largest one."""
        support = np.bincount(label[label >= 0], minlength=len(mode_group))
        n_group = np.diff(ptr)[mode_group]
        order = np.lexsort((-support, mode_group))  # by location, largest first
        rank = np.empty(len(order), dtype=np.int64)
        first = np.searchsorted(mode_group[order], mode_group[order])
        rank[order] = np.arange(len(order)) - first
        return (rank == 0) | ((support >= self.min_mode_share * n_group) & (rank < int(self.max_components)))

    # ------------------------------------------------------------------ queries
    def _require_fitted(self) -> None:
        if not hasattr(self, "locations_"):
            raise NotFittedError("this CliffMap is not fitted yet; call fit first")

    @property
    def n_locations_(self) -> int:
        self._require_fitted()
        return len(self.locations_)

    @property
    def component_ptr_(self) -> np.ndarray:
        """Location l's components are rows component_ptr_[l]:component_ptr_[l + 1]."""
        self._require_fitted()
        return np.searchsorted(self.component_location_, np.arange(self.n_locations_ + 1))

    @property
    def dominant_component_(self) -> np.ndarray:
        """Index of each location's highest-weight component, (L,)."""
        ptr = self.component_ptr_
        order = np.lexsort((-self.weights_, self.component_location_))
        return order[ptr[:-1]]

    def padded(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Components per location padded to the largest count: means (L, C, 2), covariances
        (L, C, 2, 2) (identity in the padding) and weights (L, C) (0 in the padding)."""
        self._require_fitted()
        ptr = self.component_ptr_
        counts = np.diff(ptr)
        width = max(1, int(counts.max()) if len(counts) else 1)
        slot = np.arange(len(self.component_location_)) - ptr[self.component_location_]
        means = np.zeros((self.n_locations_, width, 2))
        cov = np.broadcast_to(np.eye(2), (self.n_locations_, width, 2, 2)).copy()
        weights = np.zeros((self.n_locations_, width))
        means[self.component_location_, slot] = self.means_
        cov[self.component_location_, slot] = self.covariances_
        weights[self.component_location_, slot] = self.weights_
        return means, cov, weights

    def log_density(self, location: np.ndarray, direction: np.ndarray, speed: np.ndarray) -> np.ndarray:
        """Log-density of velocities (direction rad, speed m/s) under the mixtures of the given
        locations (indices into locations_), each (N,)."""
        means, cov, weights = self.padded()
        location = np.asarray(location)
        return swgmm.log_density(np.asarray(direction) % swgmm.TWO_PI, np.asarray(speed, dtype=float),
                                 means[location], cov[location], weights[location])

    def summary(self) -> dict[str, Any]:
        self._require_fitted()
        counts = np.diff(self.component_ptr_)
        return {
            "kind": self.kind,
            "locations": self.n_locations_,
            "components": int(len(self.weights_)),
            "components_per_location": {"mean": float(counts.mean()) if len(counts) else 0.0,
                                        "max": int(counts.max()) if len(counts) else 0},
            "bounds_m": list(self.bounds_),
            "grid_spacing_m": float(self.grid_spacing_m),
            "observations": int(self.n_seen_),
            "time_span_s": [self.t_min_, self.t_max_],
            "has_running_sums": False,
            "version": int(self.version_),
            "sources": list(self.sources_),
            "params": self.file_params(),
        }

    # ------------------------------------------------------------------ persistence
    def to_archive(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        self._require_fitted()
        meta = {
            "params": self.file_params(),
            "bounds_m": list(self.bounds_),
            "provenance": mapfile.provenance(self),
            "map_version": int(self.version_),
            "arrays": {
                "locations": "grid locations with a mixture (L, 2), metres",
                "n_obs": "observations within radius_m of each location (NaN when imported)",
                "motion_ratio": "share of those observations moving (L,)",
                "observation_ratio": "n_obs over the largest n_obs of the map (L,)",
                "component_location": "location index of each component (C,), sorted",
                "means": "component means (C, 2): direction rad in [0, 2 pi), speed m/s",
                "covariances": "component covariances (C, 2, 2) over (direction, speed)",
                "weights": "component weights (C,)",
            },
        }
        arrays = {
            "locations": self.locations_,
            "n_obs": self.n_obs_,
            "motion_ratio": self.motion_ratio_,
            "observation_ratio": self.observation_ratio_,
            "component_location": self.component_location_,
            "means": self.means_,
            "covariances": self.covariances_,
            "weights": self.weights_,
        }
        return meta, arrays

    @classmethod
    def from_archive(cls, meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> "CliffMap":
        model = cls(**mapfile.read_params(meta))
        model._set_learned(
            locations=arrays["locations"],
            n_obs=arrays["n_obs"],
            motion_ratio=arrays["motion_ratio"],
            observation_ratio=arrays["observation_ratio"],
            component_location=arrays["component_location"],
            means=arrays["means"],
            covariances=arrays["covariances"],
            weights=arrays["weights"],
            bounds=Bounds.from_values(meta["bounds_m"]),
            **mapfile.read_provenance(meta),
            version=int(meta.get("map_version", 0)),
        )
        return model

    def _set_learned(self, *, locations, n_obs, motion_ratio, observation_ratio, component_location, means,
                     covariances, weights, bounds, n_seen, time_span, sources, version) -> None:
        locations = np.asarray(locations, dtype=float)
        n_loc = len(locations)
        comp = np.asarray(component_location, dtype=np.int64)
        n_comp = len(comp)
        per_location = [np.asarray(a, dtype=float) for a in (n_obs, motion_ratio, observation_ratio)]
        if locations.shape != (n_loc, 2) or any(a.shape != (n_loc,) for a in per_location):
            raise ValueError(f"location arrays do not match {n_loc} locations")
        means, covariances, weights = (np.asarray(a, dtype=float) for a in (means, covariances, weights))
        if means.shape != (n_comp, 2) or covariances.shape != (n_comp, 2, 2) or weights.shape != (n_comp,):
            raise ValueError(f"component arrays do not match {n_comp} components")
        if n_comp and (comp.min() < 0 or comp.max() >= n_loc or np.any(np.diff(comp) < 0)):
            raise ValueError("component_location must be sorted location indices")
        if n_loc and np.any(np.bincount(comp, minlength=n_loc) == 0):
            raise ValueError("every location needs at least one component")
        det = covariances[:, 0, 0] * covariances[:, 1, 1] - covariances[:, 0, 1] * covariances[:, 1, 0]
        if np.any(det <= 0) or np.any(covariances[:, 0, 0] <= 0):
            raise ValueError("covariances must be positive definite")
        self.locations_ = locations
        self.n_obs_, self.motion_ratio_, self.observation_ratio_ = per_location
        self.component_location_ = comp
        self.means_ = means
        self.covariances_ = covariances
        self.weights_ = weights
        self.bounds_ = bounds
        self.n_seen_ = n_seen
        self.t_min_, self.t_max_ = (float(v) if v is not None else float("nan") for v in time_span)
        self.sources_ = sources
        self.version_ = version
        self.em_iterations_ = 0


# Beyond these a fit would exhaust memory rather than finish: grid locations, and (observation,
# nearby node) candidates that _pairs_within lays out at once (several int64 arrays of them).
MAX_LOCATIONS = 10_000_000
MAX_CANDIDATES = 100_000_000


def _check_grid_size(bounds: Bounds, spacing_m: float, radius_m: float, n_obs: int) -> None:
    nx = np.floor((bounds.xmax - bounds.xmin) / spacing_m + 1e-9) + 1
    ny = np.floor((bounds.ymax - bounds.ymin) / spacing_m + 1e-9) + 1
    if nx * ny > MAX_LOCATIONS:
        raise ValueError(
            f"grid_spacing_m {spacing_m:g} makes {nx * ny:,.0f} grid locations over "
            f"{bounds.xmax - bounds.xmin:g} x {bounds.ymax - bounds.ymin:g} m (at most {MAX_LOCATIONS:,}); "
            "choose a larger spacing or smaller bounds"
        )
    side = 2 * int(np.floor(radius_m / spacing_m + 0.5)) + 1
    if n_obs * side**2 > MAX_CANDIDATES:
        raise ValueError(
            f"radius_m {radius_m:g} is {radius_m / spacing_m:g} grid spacings: {n_obs:,} observations would "
            f"each be compared with {side ** 2:,} grid locations (at most {MAX_CANDIDATES:,} in all); "
            "choose a smaller radius or a larger spacing"
        )


def grid_nodes(bounds: Bounds, spacing_m: float) -> np.ndarray:
    """Grid locations (L, 2) from the lower corner of the bounds, x-major."""
    nx = int(np.floor((bounds.xmax - bounds.xmin) / spacing_m + 1e-9)) + 1
    ny = int(np.floor((bounds.ymax - bounds.ymin) / spacing_m + 1e-9)) + 1
    gx, gy = np.meshgrid(bounds.xmin + spacing_m * np.arange(nx), bounds.ymin + spacing_m * np.arange(ny), indexing="ij")
    return np.column_stack([gx.ravel(), gy.ravel()])


def _pairs_within(nodes, bounds: Bounds, spacing_m: float, radius_m: float, xy: np.ndarray):
    """Every (grid node, observation) pair closer than ``radius_m``, sorted by node: node (M,),
    observation (M,). Candidates come from the lattice around each observation, no tree needed."""
    nx = int(np.floor((bounds.xmax - bounds.xmin) / spacing_m + 1e-9)) + 1
    ny = len(nodes) // nx
    u = (xy[:, 0] - bounds.xmin) / spacing_m
    v = (xy[:, 1] - bounds.ymin) / spacing_m
    # A node within r of u is at most r / s + 1/2 from the node nearest to u, per axis.
    reach = int(np.floor(radius_m / spacing_m + 0.5))
    offsets = np.arange(-reach, reach + 1)
    ix = np.rint(u).astype(np.int64)[:, None, None] + offsets[None, :, None]
    iy = np.rint(v).astype(np.int64)[:, None, None] + offsets[None, None, :]
    ix, iy = np.broadcast_arrays(ix, iy)
    obs = np.broadcast_to(np.arange(len(xy))[:, None, None], ix.shape)
    inside = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
    ix, iy, obs = ix[inside], iy[inside], obs[inside]
    node = ix * ny + iy
    near = np.hypot(nodes[node, 0] - xy[obs, 0], nodes[node, 1] - xy[obs, 1]) <= radius_m
    node, obs = node[near], obs[near]
    order = np.argsort(node, kind="stable")
    return node[order], obs[order]


mapfile.register_kind(CliffMap.kind, CliffMap.from_archive)
