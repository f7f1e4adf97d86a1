"""Online refinement of a LaCE map while it serves: small partial_fit batches and map growth.

Observations inside the map's bounds and within the growth radius of a centre are queued and
applied with `LaceMap.partial_fit` once ``batch_observations`` have gathered (each applied batch
raises the map version). With growth on, the others are pooled on a grid of cells the size of
the growth radius; when a cell holds ``growth_min_observations`` pooled observations a cluster
is added at their mean (`LaceMap.add_clusters`, bounds widened by the radius) and the pooled
observations now within reach are learned too. The pool is bounded (``max_pooled``); beyond it
the observations of the sparsest cells go first. Everything is driven by the data alone, so
replaying a log reproduces the same map versions.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from laced.lace_map import LaceMap
from laced.messages import GrowEvent, MapEvent, RefineEvent
from laced.observations import Observations

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RefineSettings:
    batch_observations: int = 200
    growth: bool = True
    growth_radius_m: float = 2.0
    growth_min_observations: int = 50
    max_pooled: int = 50_000
    max_clusters: int = 5000


class OnlineRefiner:
    """Feeds observations to ``lace_map`` (which it mutates) and reports what it changed."""

    def __init__(self, lace_map: LaceMap, settings: RefineSettings = RefineSettings()) -> None:
        if not lace_map.has_running_sums_:
            raise ValueError("the map has no running sums (imported); it can be served but not refined")
        self.map = lace_map
        self.settings = settings
        self._pending: list[Observations] = []
        self._n_pending = 0
        self._pool = Observations.empty()
        self._pool_new = 0
        self.learned = 0
        self.batches = 0
        self.clusters_added = 0
        self.pool_dropped = 0
        self.outside = 0
        self.pool_changes = 0  # how often the pool changed: a snapshot keeps it (laced.poolfile)
        self.at_max_clusters = settings.growth and lace_map.n_clusters_ >= settings.max_clusters
        if self.at_max_clusters:
            log.warning("the map has %d clusters, learn.max_clusters is %d: it will not grow",
                        lace_map.n_clusters_, settings.max_clusters)

    @property
    def pooled(self) -> int:
        return len(self._pool)

    @property
    def pool(self) -> Observations:
        """The observations pooled for growth, not yet in reach of a cluster."""
        return self._pool

    def restore_pool(self, obs: Observations) -> int:
        """Pool again the observations a snapshot kept (`pool`), so that growth goes on from
        them after a restart; those now within reach (another map) are queued to learn. Returns
        how many were pooled; none when growth is off."""
        if not len(obs) or not self.settings.growth or self.at_max_clusters:
            return 0
        near = self._reachable(obs)
        self._queue(obs[near])
        self._pool_in(obs[~near])
        return int(np.count_nonzero(~near))

    def add(self, obs: Observations) -> list[MapEvent]:
        """Take new observations; returns the map events of the batches and growth they caused."""
        if len(obs) == 0:
            return []
        near = self._reachable(obs)
        self._queue(obs[near])
        events: list[MapEvent] = []
        if self.settings.growth and not self.at_max_clusters:
            self._pool_in(obs[~near])
            if self._pool_new >= self.settings.growth_min_observations:
                events += self._grow()
        else:
            self.outside += int((~near).sum())
        if self._n_pending >= self.settings.batch_observations:
            events.append(self._apply())
        return events

    def flush(self) -> list[MapEvent]:
        """Apply the observations still queued (shutdown, snapshot)."""
        return [self._apply()] if self._n_pending else []

    # ------------------------------------------------------------------ internals
    def _reachable(self, obs: Observations) -> np.ndarray:
        inside = self.map.bounds_.contains(obs.xy)
        if not self.settings.growth:
            return inside  # exactly what partial_fit would use
        _, dist = self.map.assign(obs.xy)
        return inside & (dist <= self.settings.growth_radius_m)

    def _queue(self, obs: Observations) -> None:
        if len(obs):
            self._pending.append(obs)
            self._n_pending += len(obs)

    def _apply(self) -> RefineEvent:
        batch = Observations.concatenate(self._pending)
        self._pending, self._n_pending = [], 0
        self.map.partial_fit(batch)
        self.learned += len(batch)
        self.batches += 1
        return RefineEvent(
            stamp_s=float(batch.t.max()), map_version=int(self.map.version_), observations=len(batch),
            clusters=self.map.n_clusters_,
        )

    def _pool_in(self, obs: Observations) -> None:
        if not len(obs):
            return
        self._pool = Observations.concatenate([self._pool, obs])
        self._pool_new += len(obs)
        self.pool_changes += 1
        excess = len(self._pool) - self.settings.max_pooled
        if excess > 0:
            # The sparsest cells' observations go first (the oldest among equals): a pool that
            # dropped its oldest spread thin over a large new area, a few per cell, and never
            # filled a cell however long people walked there.
            inverse, counts = self._cells()
            keep = np.sort(np.argsort(counts[inverse], kind="stable")[excess:])
            self._pool = self._pool[keep]
            self.pool_dropped += excess

    def _cells(self) -> tuple[np.ndarray, np.ndarray]:
        """The growth cell of each pooled observation (an index, (N,)) and the pooled count of
        each cell, cells in (x, y) order."""
        cell = np.floor(self._pool.xy / self.settings.growth_radius_m).astype(np.int64)
        lo = cell.min(axis=0)
        span = cell.max(axis=0) - lo + 1
        if span[0] < 2**62 // span[1]:
            # One integer per cell in the same order: np.unique on rows costs ten times as much.
            _, inverse, counts = np.unique((cell[:, 0] - lo[0]) * span[1] + (cell[:, 1] - lo[1]),
                                           return_inverse=True, return_counts=True)
        else:
            _, inverse, counts = np.unique(cell, axis=0, return_inverse=True, return_counts=True)
        return inverse.ravel(), counts

    def _grow(self) -> list[MapEvent]:
        self._pool_new = 0
        r = self.settings.growth_radius_m
        inverse, counts = self._cells()
        full = np.flatnonzero(counts >= self.settings.growth_min_observations)
        room = self.settings.max_clusters - self.map.n_clusters_
        if len(full) > room:
            # Memory and snapshots grow with every cluster, and a large walked area (or a tracker
            # whose positions wander) would add them without end: the fullest cells first.
            full = np.sort(full[np.argsort(-counts[full], kind="stable")[:room]])
        if len(full) == 0:
            return []
        self.pool_changes += 1
        sums = np.stack([np.bincount(inverse, weights=self._pool.xy[:, j], minlength=len(counts)) for j in (0, 1)], axis=1)
        centers = sums[full] / counts[full, None]
        stamp = float(self._pool.t.max())
        self.map.add_clusters(centers, margin_m=r)
        self.clusters_added += len(centers)
        near = self._reachable(self._pool)
        self._queue(self._pool[near])
        self._pool = self._pool[~near]
        if self.map.n_clusters_ >= self.settings.max_clusters:
            log.warning("the map reached learn.max_clusters (%d) and grows no more: observations beyond "
                        "reach are no longer pooled (%d dropped now)", self.settings.max_clusters, len(self._pool))
            self.at_max_clusters = True
            self.pool_dropped += len(self._pool)
            self._pool = Observations.empty()
        return [
            GrowEvent(
                stamp_s=stamp, map_version=int(self.map.version_),
                centers=[tuple(c) for c in np.round(centers, 3).tolist()], clusters=self.map.n_clusters_,
                bounds_m=tuple(float(v) for v in self.map.bounds_),
            )
        ]
