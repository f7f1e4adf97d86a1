"""From track files to a map: read, resample, difference, fit."""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from laced.cliff_map import CliffMap
from laced.datasets import as_paths, load_tracks
from laced.errors import DataError
from laced.geometry import Bounds
from laced.lace_map import LaceMap
from laced.observations import Observations
from laced.tracks import gap_hint, resample

Stage = Callable[[str], None]
log = logging.getLogger(__name__)
# Observations per cluster below which its laminar component rests on a handful of steps over
# hundreds of (speed, direction) cells: the paper's 500 clusters suit a day of a mall (ATC's
# middle area: about 260 each), not an hour of a small room.
FEW_PER_CLUSTER = 20


def _as_bounds(opts) -> None:
    """Bounds given as a tuple (xmin, xmax, ymin, ymax), as the maps take them, become a Bounds
    (the build failed on a tuple's missing .require_some)."""
    if opts.bounds is not None and not isinstance(opts.bounds, Bounds):
        object.__setattr__(opts, "bounds", Bounds.from_values(opts.bounds))


@dataclass(frozen=True)
class BuildOptions:
    clusters: int = 500
    bounds: Bounds | None = None
    dt_s: float = 1.0
    max_gap_s: float = 1.5
    seed: int = 0
    sigma_direction_deg: float = 15.0
    sigma_speed_m_s: float = 0.3
    half_life_s: float | None = None

    def __post_init__(self) -> None:
        _as_bounds(self)


def observations_from_files(paths: str | Path | Sequence[str | Path], dt_s: float, max_gap_s: float) -> Observations:
    paths = as_paths(paths)
    tracks = load_tracks(paths)
    obs = Observations.from_segments(resample(tracks, dt_s, max_gap_s))
    if len(obs) == 0:
        raise DataError(
            f"no usable motion in {len(paths)} file(s): every track is shorter than 2 points"
            + gap_hint(tracks, max_gap_s)
        )
    return obs


# A median walking speed above this (the top of a LaCE map's speed bins) is not people walking
# in metres and seconds: positions in millimetres or centimetres.
MAX_MEDIAN_SPEED_M_S = 5.0


def _observations(paths: Sequence[str | Path], opts, stage: Stage) -> Observations:
    """The tracks' observations on the map's time step; bounds that miss all of them are an error
    that says where the data is, and so are speeds no walker has (positions not in metres)."""
    stage("reading and resampling tracks")
    obs = observations_from_files(paths, opts.dt_s, opts.max_gap_s)
    if opts.bounds is not None:
        opts.bounds.require_some(obs.xy, "observations")
    median = float(np.median(obs.speed))
    if median > MAX_MEDIAN_SPEED_M_S:
        # Else a map of positions in millimetres was built without a word: every observation in
        # the fastest speed bin, every prediction off the map of the site in metres.
        raise DataError(
            f"the median speed of the {len(obs):,} observations is {median:,.1f} m/s, faster than anyone "
            f"walks (over {MAX_MEDIAN_SPEED_M_S:g} m/s): are x_m, y_m in metres? (millimetres give 1000 "
            f"times, centimetres 100 times the speed; they lie in x {obs.xy[:, 0].min():,.6g}.."
            f"{obs.xy[:, 0].max():,.6g}, y {obs.xy[:, 1].min():,.6g}..{obs.xy[:, 1].max():,.6g})"
        )
    return obs


def build_lace_map(paths: str | Path | Sequence[str | Path], opts: BuildOptions = BuildOptions(), stage: Stage | None = None) -> LaceMap:
    """Build a LaCE map from track files (the `laced build` command)."""
    paths = as_paths(paths)
    stage = stage or (lambda _: None)
    obs = _observations(paths, opts, stage)
    if len(obs) < FEW_PER_CLUSTER * opts.clusters:
        log.warning("%s clusters from %s observations, about %.1f each: each cluster's flow rests on a handful of "
                    "steps; --clusters %s or fewer suits this data (at least %d observations each)", f"{opts.clusters:,}",
                    f"{len(obs):,}", len(obs) / opts.clusters, f"{max(1, len(obs) // FEW_PER_CLUSTER):,}", FEW_PER_CLUSTER)
    stage(f"clustering and filtering {len(obs):,} observations")
    model = LaceMap(
        opts.clusters,
        dt_s=opts.dt_s,
        bounds=None if opts.bounds is None else tuple(opts.bounds),
        sigma_direction_deg=opts.sigma_direction_deg,
        sigma_speed_m_s=opts.sigma_speed_m_s,
        half_life_s=opts.half_life_s,
        random_state=opts.seed,
    )
    return model.fit(obs, sources=tuple(str(p) for p in paths))


# ---- CLiFF-map (issue 5)
@dataclass(frozen=True)
class CliffBuildOptions:
    grid_spacing_m: float = 1.0
    radius_m: float = 1.0
    bounds: Bounds | None = None
    dt_s: float = 1.0
    max_gap_s: float = 1.5
    bandwidth_direction_deg: float = 20.0
    bandwidth_speed_m_s: float = 0.3
    min_speed_m_s: float = 0.1

    def __post_init__(self) -> None:
        _as_bounds(self)


def build_cliff_map(
    paths: str | Path | Sequence[str | Path], opts: CliffBuildOptions = CliffBuildOptions(), stage: Stage | None = None
) -> CliffMap:
    """Build a CLiFF-map from track files (`laced build --kind cliff`)."""
    paths = as_paths(paths)
    stage = stage or (lambda _: None)
    obs = _observations(paths, opts, stage)
    stage(f"mean shift and EM on {len(obs):,} observations")
    model = CliffMap(
        grid_spacing_m=opts.grid_spacing_m,
        radius_m=opts.radius_m,
        dt_s=opts.dt_s,
        bounds=None if opts.bounds is None else tuple(opts.bounds),
        bandwidth_direction_deg=opts.bandwidth_direction_deg,
        bandwidth_speed_m_s=opts.bandwidth_speed_m_s,
        min_speed_m_s=opts.min_speed_m_s,
    )
    model.fit(obs, sources=tuple(str(p) for p in paths))
    if model.n_locations_ == 0:
        raise DataError(
            f"no grid location has {model.min_observations} moving observations within {opts.radius_m:g} m"
            + (f" inside {opts.bounds}" if opts.bounds else "")
        )
    return model
