"""The LaCE map of dynamics (Section III-C): K-means clusters of positions, each with a raw
(speed, direction) histogram, its laminar component and their KL divergence."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy.spatial import cKDTree
from sklearn.base import BaseEstimator
from sklearn.cluster import KMeans, kmeans_plusplus

from laced import laminar, mapfile
from laced.checks import is_integer, is_number
from laced.errors import NotFittedError
from laced.geometry import Bounds
from laced.histogram import VelocityGrid
from laced.nearest import NearestCentre, centre_spacing
from laced.observations import Observations, check_observations

# Added to Gamma_L in KL(Gamma_R || Gamma_L); Gamma_L is positive everywhere in exact arithmetic,
# this only guards against underflow in imported or heavily forgotten maps.
KL_EPSILON = 1e-12
# Grown clusters that assign compares one by one (a k-d tree of their own) before its lookup is
# built again over all centres.
GROWN_UNINDEXED = 256
# The usable-centre lookup of a map that grew past it is built with this much room on every
# side, so that the clusters growth adds next at its edge extend it (a few milliseconds) rather
# than build it again (tens of ms, hundreds at 3,000 clusters): with 100 walkers growing a
# 3,000-cluster map, 9 builds during its growth became 1 (bundled map 10 -> 2), for a grid with
# more cells (+57 % on the bundled map with a cluster 40 m east of it, +28 % at 3,000 clusters).
GROWTH_ROOM_M = 5.0
# Rows of room kept after the per-cluster arrays of a map that grew, so that the next growth
# events do not copy them (at the default bins a cluster's rows take 36 kB: 2.3 MB of room).
GROWTH_ROWS_ROOM = 64


class LaceMap(BaseEstimator):
    """LaCE map estimator (get_params, set_params and sklearn.base.clone as scikit-learn's).

    Parameters (hyperparameters only; nothing is computed here):
      n_clusters: K of the spatial K-means.
      dt_s: time step (s) of the observations the map is built from and predicts at.
      bounds: (xmin, xmax, ymin, ymax) in metres; observations outside are ignored. Default:
        the extent of the data given to the first fit.
      centers: fixed cluster centres (K, 2); when given, fit skips K-means.
      speed_bin_m_s, n_speed_bins, n_direction_bins: the (speed, direction) grid.
      sigma_direction_deg, sigma_speed_m_s: widths of the measurement model.
      half_life_s: optional forgetting, in seconds of data time: before each partial_fit the old
        sums are scaled by 0.5 ** (elapsed / half_life_s). None keeps everything.
      random_state: seed of K-means, an integer (None: a different clustering each fit).
      chunk_size: observations per vectorised filter step (memory: chunk_size * states * 8 B * ~6,
        kept between calls).

    Learned attributes: cluster_centers_ (K, 2), bounds_, raw_ and laminar_ (K, n_speed,
    n_direction), kl_ (K,), n_obs_ (K,), n_seen_, t_min_, t_max_, sources_, version_.
    """

    kind = "lace"

    def __init__(
        self,
        n_clusters: int = 500,
        *,
        dt_s: float = 1.0,
        bounds: tuple[float, float, float, float] | None = None,
        centers: np.ndarray | None = None,
        speed_bin_m_s: float = 0.2,
        n_speed_bins: int = 25,
        n_direction_bins: int = 36,
        sigma_direction_deg: float = 15.0,
        sigma_speed_m_s: float = 0.3,
        half_life_s: float | None = None,
        random_state: int = 0,
        chunk_size: int = 256,
    ) -> None:
        self.n_clusters = n_clusters
        self.dt_s = dt_s
        self.bounds = bounds
        self.centers = centers
        self.speed_bin_m_s = speed_bin_m_s
        self.n_speed_bins = n_speed_bins
        self.n_direction_bins = n_direction_bins
        self.sigma_direction_deg = sigma_direction_deg
        self.sigma_speed_m_s = sigma_speed_m_s
        self.half_life_s = half_life_s
        self.random_state = random_state
        self.chunk_size = chunk_size

    # ------------------------------------------------------------------ parameters
    def file_params(self) -> dict[str, Any]:
        """The parameters a map file keeps, as JSON values: all but ``centers`` (the learned
        centres are stored) and ``chunk_size`` (memory, not the model)."""
        return mapfile.json_params({
            "n_clusters": self.n_clusters,
            "dt_s": self.dt_s,
            "bounds": None if self.bounds is None else list(map(float, self.bounds)),
            "speed_bin_m_s": self.speed_bin_m_s,
            "n_speed_bins": self.n_speed_bins,
            "n_direction_bins": self.n_direction_bins,
            "sigma_direction_deg": self.sigma_direction_deg,
            "sigma_speed_m_s": self.sigma_speed_m_s,
            "half_life_s": self.half_life_s,
            "random_state": self.random_state,
        })

    @property
    def grid(self) -> VelocityGrid:
        return VelocityGrid(self.speed_bin_m_s, self.n_speed_bins, self.n_direction_bins)

    def _validate_params(self) -> None:
        if self.centers is None and (not is_integer(self.n_clusters) or self.n_clusters < 1):
            raise ValueError(f"n_clusters must be a positive integer, got {self.n_clusters!r}")
        # None or a string failed in the checks below with a TypeError naming no parameter.
        for name in ("dt_s", "sigma_direction_deg", "sigma_speed_m_s", "speed_bin_m_s", "half_life_s"):
            value = getattr(self, name)
            if not is_number(value) and not (name == "half_life_s" and value is None):
                raise ValueError(f"{name} must be a number, got {value!r}")
        for name in ("n_speed_bins", "n_direction_bins"):
            if not is_integer(getattr(self, name)):
                raise ValueError(f"{name} must be an integer, got {getattr(self, name)!r}")
        if not self.sigma_direction_deg > 0 or not self.sigma_speed_m_s > 0:
            raise ValueError(
                f"sigmas must be positive, got sigma_direction_deg={self.sigma_direction_deg}, "
                f"sigma_speed_m_s={self.sigma_speed_m_s}"
            )
        if not self.dt_s > 0:
            raise ValueError(f"dt_s must be positive, got {self.dt_s}")
        if self.half_life_s is not None and not self.half_life_s > 0:
            raise ValueError(f"half_life_s must be positive or None, got {self.half_life_s}")
        # A chunk size below 1 fed no observation through the filter: a uniform map, silently.
        if not is_integer(self.chunk_size) or self.chunk_size < 1:
            raise ValueError(f"chunk_size must be a positive integer, got {self.chunk_size!r}")
        # An integer or None, as a map file records it (a Generator failed inside scikit-learn,
        # a RandomState fitted and then could not be saved).
        if self.random_state is not None and not is_integer(self.random_state):
            raise ValueError(f"random_state must be an integer seed or None, got {self.random_state!r}")
        self.grid  # noqa: B018 - validates the grid

    # ------------------------------------------------------------------ fitting
    def fit(self, X: Observations, sources: str | Sequence[str] = ()) -> "LaceMap":
        """Build the map from scratch: clustering, histograms, laminar components, KL."""
        self._validate_params()
        X = check_observations(X)
        self.bounds_ = Bounds.from_values(self.bounds) if self.bounds is not None else _extent(X)
        X = X[self.bounds_.contains(X.xy)]
        if self.centers is not None:
            centers = _points(self.centers, "centers")
            if len(centers) < 1:
                raise ValueError("centers must be (K, 2) with K >= 1, got none")
        else:
            if len(X) < self.n_clusters:
                raise ValueError(
                    f"k={self.n_clusters} needs at least {self.n_clusters} observations inside "
                    f"the bounds {self.bounds_}, got {len(X)}"
                )
            centers = _kmeans(X.xy, self.n_clusters, self.random_state)
        self._init_state(centers)
        self.sources_ = mapfile.as_sources(sources)
        # A refit goes on counting: a predictor keeps its tables while the version stays, and
        # a refit that restarted at 0 came back to the same version with another map.
        self.version_ = getattr(self, "version_", 0)
        self._accumulate(X)
        return self

    def partial_fit(self, X: Observations, sources: str | Sequence[str] = ()) -> "LaceMap":
        """Continue the filter exactly where it stopped, with the same centres."""
        if not hasattr(self, "cluster_centers_"):
            return self.fit(X, sources)
        if not self.has_running_sums_:
            raise NotFittedError(
                "this map was imported without running sums (the authors' .mat holds only the "
                "laminar histograms), so it cannot be refined; rebuild it from tracks with "
                "'laced build'"
            )
        self._validate_params()  # set_params may have changed them since fit
        X = check_observations(X)
        X = X[self.bounds_.contains(X.xy)]
        self.sources_ = tuple(dict.fromkeys(self.sources_ + mapfile.as_sources(sources)))
        decayed = False
        if len(X) and self.half_life_s is not None and self.n_seen_ > 0:
            elapsed = float(X.t.max()) - self.t_max_
            if elapsed > 0:
                factor = 0.5 ** (elapsed / self.half_life_s)
                self._cum *= factor
                self._post *= factor
                self._counts *= factor
                decayed = True
        self._accumulate(X, decayed)
        return self

    def add_clusters(self, centers: np.ndarray, margin_m: float = 0.0) -> "LaceMap":
        """Append new, empty clusters (map growth into unseen areas); they learn on later data.

        The bounds grow to cover the new centres plus ``margin_m`` so that later observations
        around them are accepted.
        """
        self._require_fitted()
        if not self.has_running_sums_:
            raise NotFittedError("an imported map without running sums cannot grow")
        centers = _points(centers, "centers")
        n_new = len(centers)
        if n_new == 0:
            return self
        self.cluster_centers_ = np.vstack([self.cluster_centers_, centers])
        self._cum, self._post, self._counts = (_with_zero_rows(a, n_new) for a in (self._cum, self._post, self._counts))
        lo = np.minimum([self.bounds_.xmin, self.bounds_.ymin], centers.min(axis=0) - margin_m)
        hi = np.maximum([self.bounds_.xmax, self.bounds_.ymax], centers.max(axis=0) + margin_m)
        self.bounds_ = Bounds(float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1]))
        self._tree = None
        # The assignment lookup is kept, and assign compares its answers with the grown centres,
        # until these are many: building it again takes tens of milliseconds (hundreds at 3,000
        # clusters) on the daemon worker's clock at every growth event.
        lookup = getattr(self, "_lookup", None)
        if lookup is not None and len(self.cluster_centers_) - len(lookup.centres) > GROWN_UNINDEXED:
            self._lookup = None
        # The usable lookup stays: the new clusters hold no data, so the usable centres are the
        # same until they learn (it is kept while they are). Only the new rows are derived.
        self._derive(appended=n_new)
        self.version_ += 1
        return self

    def _init_state(self, centers: np.ndarray) -> None:
        ns = self.grid.n_states
        k = len(centers)
        self.cluster_centers_ = np.ascontiguousarray(centers, dtype=float)
        self._cum = np.zeros((k, ns))
        self._post = np.zeros((k, ns))
        self._counts = np.zeros((k, ns))
        self.has_running_sums_ = True
        self._stale = None
        self._derived = None
        self._row_version = np.zeros(k, dtype=np.int64)
        self._full_change = 0
        self.n_seen_ = 0
        self.t_min_ = float("nan")
        self.t_max_ = float("nan")
        self._tree = None
        self._lookup = None
        self._usable_lookup = None

    def _accumulate(self, X: Observations, decayed: bool = True) -> None:
        """Feed observations through the filter; re-derive only the clusters that changed
        unless every sum was rescaled (``decayed``)."""
        if len(X):
            labels, _ = self.assign(X.xy)
            order = np.lexsort((X.t, labels))
            labels = labels[order]
            speed = X.speed[order]
            direction = X.direction[order]
            grid = self.grid
            cells = grid.cell(speed, direction)
            still = grid.directionless(speed)
            if still.any():
                # No direction: a share of the observation in every direction bin of its speed.
                ring = cells[still, None] - cells[still, None] % grid.n_direction + np.arange(grid.n_direction)
                np.add.at(self._counts, (labels[still, None], ring), 1.0 / grid.n_direction)
                np.add.at(self._counts, (labels[~still], cells[~still]), 1.0)
            else:
                np.add.at(self._counts, (labels, cells), 1.0)
            sigma_w = np.deg2rad(self.sigma_direction_deg)
            prior = 1.0 / grid.n_states
            work = self._workspace(min(self.chunk_size, len(labels)))
            for lo in range(0, len(labels), self.chunk_size):
                hi = lo + self.chunk_size
                mv, mw = grid.measurement_factors(speed[lo:hi], direction[lo:hi], sigma_w, self.sigma_speed_m_s)
                laminar.accumulate(labels[lo:hi], mv, mw, work, self._cum, self._post, prior)
            touched = np.unique(labels)
            self.n_seen_ += len(X)
            tmin, tmax = float(X.t.min()), float(X.t.max())
            self.t_min_ = tmin if np.isnan(self.t_min_) else min(self.t_min_, tmin)
            self.t_max_ = tmax if np.isnan(self.t_max_) else max(self.t_max_, tmax)
        else:
            touched = np.zeros(0, dtype=np.int64)
        self._derive(None if decayed else touched)
        self.version_ += 1

    def _workspace(self, rows: int) -> laminar.Workspace:
        """Scratch arrays of the filter, kept between calls so that a stream of partial_fit
        batches does not pay page faults for fresh ones every time."""
        shape = (self.n_speed_bins, self.n_direction_bins)
        work = getattr(self, "_work", None)
        if work is None or not work.fits(rows, *shape):
            work = self._work = laminar.Workspace(max(rows, getattr(work, "rows", 0)), *shape)
        return work

    def _derive(self, rows: np.ndarray | None = None, appended: int = 0) -> None:
        """Mark derived tables (histograms, laminar components, KL) stale, for all clusters or
        only ``rows``, or only the last ``appended`` clusters (new ones); they are recomputed from
        the running sums when next read, so a stream of partial_fit batches pays for them once."""
        k = len(self.cluster_centers_)
        # Every caller bumps version_ right after: the changed rows carry that version, so
        # consumers of the tables (the predictor) can update just those (changed_clusters).
        stamp = getattr(self, "version_", 0) + 1
        if appended and getattr(self, "_stale", None) is not None and len(self._stale) == k - appended:
            # Growth: the old rows keep their derived values and versions (a predictor then only
            # extends its tables); the new rows are derived on the next read.
            self._stale = np.append(self._stale, np.ones(appended, dtype=bool))
            self._row_version = np.append(self._row_version, np.full(appended, stamp, dtype=np.int64))
            if self._derived is not None:
                self._derived = {name: _with_zero_rows(a, appended) for name, a in self._derived.items()}
            return
        if rows is None or getattr(self, "_stale", None) is None or len(self._stale) != k:
            self._stale = np.ones(k, dtype=bool)
            self._derived = None
            self._full_change = stamp
            self._row_version = np.full(k, stamp, dtype=np.int64)
        else:
            self._stale[rows] = True
            self._row_version[rows] = stamp

    def changed_clusters(self, since_version: int) -> np.ndarray | None:
        """Clusters whose laminar component or KL changed after map version ``since_version``;
        None when all of them may have (fit, forgetting, growth, loading)."""
        self._require_fitted()
        if since_version < getattr(self, "_full_change", 0):
            return None
        return np.flatnonzero(self._row_version > since_version)

    def _fresh(self, name: str) -> np.ndarray:
        self._require_fitted()
        if self._stale is not None and self._stale.any():
            shape = (len(self.cluster_centers_), self.n_speed_bins, self.n_direction_bins)
            if self._derived is None:
                self._derived = {
                    "n_obs": np.zeros(shape[0]),
                    "raw": np.zeros(shape),
                    "laminar": np.zeros(shape),
                    "kl": np.zeros(shape[0]),
                }
            d = self._derived
            rows = np.flatnonzero(self._stale)
            d["n_obs"][rows] = self._counts[rows].sum(axis=1)
            d["raw"][rows] = _normalise(self._counts[rows]).reshape((len(rows),) + shape[1:])
            d["laminar"][rows] = _normalise(self._post[rows]).reshape((len(rows),) + shape[1:])
            d["kl"][rows] = kl_divergence(d["raw"][rows], d["laminar"][rows])
            self._stale[:] = False
        return self._derived[name]

    @property
    def n_obs_(self) -> np.ndarray:
        """Observations per cluster (decayed when forgetting), (K,)."""
        return self._fresh("n_obs")

    @property
    def raw_(self) -> np.ndarray | None:
        """Raw histogram Gamma_R (K, n_speed, n_direction); None for imported maps."""
        return self._fresh("raw")

    @property
    def laminar_(self) -> np.ndarray:
        """Laminar component Gamma_L (K, n_speed, n_direction), each cluster sums to 1."""
        return self._fresh("laminar")

    @property
    def kl_(self) -> np.ndarray:
        """KL(Gamma_R || Gamma_L) per cluster in nats, (K,)."""
        return self._fresh("kl")

    # ------------------------------------------------------------------ queries
    def _require_fitted(self) -> None:
        if not hasattr(self, "cluster_centers_"):
            raise NotFittedError("this LaceMap is not fitted yet; call fit first")

    @property
    def tree(self) -> cKDTree:
        """k-d tree over the centres of clusters that have seen data (cached)."""
        if getattr(self, "_tree", None) is None:
            self._tree = cKDTree(self.cluster_centers_)
        return self._tree

    def assign(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest cluster of each position (N, 2): labels int64 (N,), distances (N,) in metres."""
        self._require_fitted()
        xy = _points(xy, "positions")
        # A grid lookup answers most points several times faster than the tree (the same
        # answer up to ties between equidistant centres); points beyond its reach ask the tree.
        if getattr(self, "_lookup", None) is None:
            b = self.bounds_
            # The lookup's reach: the centres' spacing (farther points ask the tree), robust to a
            # few centres far from the rest, whose box would make it tens of metres.
            spacing = centre_spacing(self.cluster_centers_, (b.xmax - b.xmin) * (b.ymax - b.ymin), self.tree)
            self._lookup = NearestCentre(self.cluster_centers_, spacing)
            self._grown_tree = None  # it served the lookup before (a refit's centres may differ)
        labels, hit = self._lookup.query(xy)
        miss = np.flatnonzero(~hit)
        if miss.size:
            labels[miss] = self.tree.query(xy[miss], k=1)[1]  # the tree holds every centre
        d = self.cluster_centers_[labels] - xy
        dist = np.sqrt(d[:, 0] ** 2 + d[:, 1] ** 2)
        covered = len(self._lookup.centres)
        if covered < len(self.cluster_centers_) and len(xy):
            # Clusters grown since the lookup was built: nearer to some of its answers?
            grown = self.cluster_centers_[covered:]
            cached = getattr(self, "_grown_tree", None)
            if cached is None or cached[0] != (covered, len(self.cluster_centers_)):
                cached = self._grown_tree = ((covered, len(self.cluster_centers_)), cKDTree(grown))
            _, j = cached[1].query(xy, k=1)
            d = grown[j] - xy
            d_grown = np.sqrt(d[:, 0] ** 2 + d[:, 1] ** 2)
            nearer = np.flatnonzero(d_grown < dist)
            labels[nearer] = covered + j[nearer]
            dist[nearer] = d_grown[nearer]
        return labels, dist

    def usable_lookup(self, radius_m: float) -> tuple[NearestCentre, np.ndarray]:
        """The nearest usable cluster within ``radius_m`` of a point, the question both the
        predictor (every step) and the published laminar dominance ask: a lookup over the usable
        centres, whose answers index the second array, those clusters' labels (U,). Kept while
        the centres and the usable set stay (building one costs tens of milliseconds)."""
        self._require_fitted()
        labels = np.flatnonzero(self.usable_)
        # Keyed by the usable labels, not the mask: clusters grown without data leave them, and
        # so the lookup, as they were.
        key = (float(radius_m), labels.tobytes())
        cached = getattr(self, "_usable_lookup", None)
        if cached is None or cached[0] != key:
            lookup, margin = None, 0.0
            if cached is not None and cached[0][0] == key[0]:
                # Grown clusters that learned join the usable ones after all the old ones: the
                # lookup takes their centres in the cells near them (NearestCentre.extended).
                old = cached[2]
                if len(labels) > len(old) and np.array_equal(labels[: len(old)], old):
                    lookup = cached[1].extended(self.cluster_centers_[labels[len(old) :]])
                    if lookup is None:
                        margin = GROWTH_ROOM_M  # built anew for a growing map: room for its next clusters
            if lookup is None:
                lookup = NearestCentre(self.cluster_centers_[labels], radius_m, margin_m=margin)
            cached = self._usable_lookup = (key, lookup, labels)
        return cached[1], cached[2]

    def nearest_usable(self, xy: np.ndarray, radius_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For points xy (N, 2): the nearest usable cluster within ``radius_m`` as an index into
        `usable_lookup`'s labels (N,), whether there is one (N,) bool, and its label (N,), -1
        where there is none."""
        lookup, labels = self.usable_lookup(radius_m)
        near, within = lookup.query(xy)
        if not len(labels):
            return near, within, np.full(len(near), -1)
        return near, within, np.where(within, labels.take(near, mode="clip"), -1)

    @property
    def usable_(self) -> np.ndarray:
        """Clusters with data behind their laminar component (bool (K,))."""
        return self.n_obs_ > 0

    @property
    def n_clusters_(self) -> int:
        self._require_fitted()
        return len(self.cluster_centers_)

    def summary(self) -> dict[str, Any]:
        self._require_fitted()
        return {
            "kind": self.kind,
            "clusters": self.n_clusters_,
            "bounds_m": list(self.bounds_),
            "observations": int(self.n_seen_),
            "time_span_s": [self.t_min_, self.t_max_],
            "kl_nats": {
                "min": float(np.min(self.kl_)),
                "median": float(np.median(self.kl_)),
                "max": float(np.max(self.kl_)),
            },
            "has_running_sums": bool(self.has_running_sums_),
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
            "kl_epsilon": KL_EPSILON,
            "map_version": int(self.version_),
            "has_running_sums": bool(self.has_running_sums_),
            "arrays": {
                "centers": "cluster centres (K, 2), metres",
                "laminar": "laminar component Gamma_L (K, n_speed, n_direction), each sums to 1",
                "kl": "KL(Gamma_R || Gamma_L) per cluster, nats",
                "n_obs": "observations per cluster (decayed if forgetting)",
                "raw_counts": "raw histogram counts (K, states); normalised per cluster: Gamma_R",
                "cum_likelihood": "running sum of the measurement model per cluster (K, states)",
                "posterior_total": "sum of filter posteriors per cluster (K,); times laminar: the running posterior sum",
            },
        }
        arrays = {
            "centers": self.cluster_centers_,
            "laminar": self.laminar_,
            "kl": self.kl_,
            "n_obs": self.n_obs_,
        }
        if self.has_running_sums_:
            # sum_posterior is laminar * posterior_total and Gamma_R is raw_counts normalised,
            # so neither is stored twice.
            arrays.update(
                raw_counts=self._counts,
                cum_likelihood=self._cum,
                posterior_total=self._post.sum(axis=1),
            )
        return meta, arrays

    @classmethod
    def from_archive(cls, meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> "LaceMap":
        model = cls(**mapfile.read_params(meta))
        model._set_learned(
            centers=arrays["centers"],
            bounds=Bounds.from_values(meta["bounds_m"]),
            laminar=arrays["laminar"],
            kl=arrays["kl"],
            n_obs=arrays["n_obs"],
            sums=(
                arrays["cum_likelihood"],
                arrays["laminar"].reshape(len(arrays["centers"]), -1) * arrays["posterior_total"][:, None],
                arrays["raw_counts"],
            )
            if meta.get("has_running_sums")
            else None,
            **mapfile.read_provenance(meta),
            version=int(meta.get("map_version", 0)),
        )
        return model

    def _set_learned(self, *, centers, bounds, laminar, kl, n_obs, sums, n_seen, time_span, sources, version) -> None:
        k = len(centers)
        shape = (k, self.n_speed_bins, self.n_direction_bins)
        laminar = np.asarray(laminar, dtype=float)
        if np.asarray(centers).shape != (k, 2) or laminar.shape != shape or np.asarray(kl).shape != (k,):
            raise ValueError(f"array shapes do not match {k} clusters of {shape[1]}x{shape[2]} states")
        self._init_state(np.asarray(centers, dtype=float))
        self.bounds_ = bounds
        if sums is not None:
            self._cum, self._post, self._counts = (np.asarray(a, dtype=float).reshape(k, -1) for a in sums)
            self._derive()
        else:
            self.has_running_sums_ = False
            self._stale = None
            self._derived = {
                "laminar": laminar,
                "kl": np.asarray(kl, dtype=float),
                "n_obs": np.asarray(n_obs, dtype=float),
                "raw": None,
            }
        self.n_seen_ = n_seen
        self.t_min_, self.t_max_ = (float(v) if v is not None else float("nan") for v in time_span)
        self.sources_ = sources
        self.version_ = version


def _with_zero_rows(a: np.ndarray, n: int) -> np.ndarray:
    """``a`` (K, ...) with ``n`` zero rows after its own: a view of a buffer with room for
    GROWTH_ROWS_ROOM more rows. Growth adds a few clusters at a time, and copying every
    per-cluster array at each growth event took about 25 ms of the worker's clock at 3,000
    clusters (110 MB); the rows are now copied once per GROWTH_ROWS_ROOM clusters."""
    k, base = len(a), a.base
    if (isinstance(base, np.ndarray) and base.dtype == a.dtype and base.shape[1:] == a.shape[1:]
            and len(base) >= k + n and a.ctypes.data == base.ctypes.data and a.flags.c_contiguous):
        out = base[: k + n]  # a is base[:k]: the rows after it are the room
    else:
        out = np.empty((k + n + GROWTH_ROWS_ROOM,) + a.shape[1:], dtype=a.dtype)[: k + n]
        out[:k] = a
    out[k:] = 0
    return out


def kl_divergence(raw: np.ndarray, lam: np.ndarray, epsilon: float = KL_EPSILON) -> np.ndarray:
    """KL(raw || lam) in nats per cluster over the states where raw > 0; arrays (K, ...)."""
    r = raw.reshape(len(raw), -1)
    q = lam.reshape(len(lam), -1)
    # Raw histograms are sparse: take logs of their non-zero states only.
    idx = np.flatnonzero(r)
    p = r.ravel()[idx]
    terms = p * np.log(p / (q.ravel()[idx] + epsilon))
    return np.bincount(idx // r.shape[1], weights=terms, minlength=len(r))


def _points(xy, what: str) -> np.ndarray:
    """Points (N, 2) in metres as float64, one point (2,) as (1, 2); anything else is an error
    naming ``what`` (reshape(-1, 2) read an (N, 3) array as pairs of the wrong numbers), and so
    are NaN and infinities (they failed inside the k-d tree)."""
    a = np.asarray(xy, dtype=float)
    if a.shape == (2,):
        a = a[None]
    if a.ndim != 2 or a.shape[1] != 2:
        raise ValueError(f"{what} must be (N, 2) x, y in metres, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{what} must be finite, got NaN or infinite values in {int((~np.isfinite(a).all(axis=1)).sum())} of {len(a)}")
    return a


def _normalise(a: np.ndarray) -> np.ndarray:
    total = a.sum(axis=1, keepdims=True)
    out = np.full_like(a, 1.0 / a.shape[1])
    np.divide(a, total, out=out, where=total > 0)
    return out


def _extent(X: Observations) -> Bounds:
    if len(X) == 0:
        raise ValueError("no observations to fit the map on")
    return Bounds.of_points(X.xy)


# k-means++ seeding costs O(N K log K); on a subsample it is several times faster and the Lloyd
# iterations on all points that follow reach the same quality (inertia within 1% on ATC).
KMEANS_SEED_SAMPLE = 20_000


def _kmeans(xy: np.ndarray, k: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    n_sub = max(KMEANS_SEED_SAMPLE, 4 * k)
    sub = xy if len(xy) <= n_sub else xy[rng.choice(len(xy), n_sub, replace=False)]
    init, _ = kmeans_plusplus(sub, k, random_state=seed)
    return KMeans(n_clusters=k, init=init, n_init=1).fit(xy).cluster_centers_


mapfile.register_kind(LaceMap.kind, LaceMap.from_archive)
