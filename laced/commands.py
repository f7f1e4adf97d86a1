"""Library functions behind the CLI commands: file I/O and orchestration, no terminal output."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

from laced import mapfile
import numpy as np

from laced.build import observations_from_files
from laced.datasets import as_paths, load_tracks
from laced.errors import LacedError, NoWindowsError
from laced.evaluation import EvalConfig, EvalResult, Progress, evaluate, prepare_windows
from laced.geometry import Bounds
from laced.methods import MethodOptions, make_predictors
from laced.observations import Observations
from laced.predictors import History, Prediction
from laced.tracks import gap_hint, resample
from laced.windows import Windows, cut_windows, paper_track_filter


def load_maps(
    paths: str | Path | Sequence[str | Path], cliff_paths: str | Path | Sequence[str | Path] = ()
) -> dict[str, Any]:
    """Load map files and index them by kind; two maps of one kind is an error. ``cliff_paths``
    (the `--cliff-map` spelling) must hold CLiFF maps. One path given alone is one file."""
    return load_map_files(paths, cliff_paths)[0]


def load_map_files(
    paths: str | Path | Sequence[str | Path], cliff_paths: str | Path | Sequence[str | Path] = ()
) -> tuple[dict[str, Any], dict[str, Path]]:
    """`load_maps`, and the file each map came from, by kind (a LaCE map's growth pool is kept
    beside its file: `laced.poolfile.load_beside`)."""
    paths, cliff_paths = as_paths(paths), as_paths(cliff_paths)
    maps: dict[str, Any] = {}
    files: dict[str, Path] = {}
    for p in [*paths, *cliff_paths]:
        m = mapfile.load(p)
        if p in cliff_paths and m.kind != "cliff":
            raise LacedError(f"{p}: a {m.kind} map, not a CLiFF map (give it with --map)")
        if m.kind in maps:
            raise LacedError(f"{p}: a second {m.kind} map; give one map per kind")
        maps[m.kind], files[m.kind] = m, Path(p)
    return maps, files


def evaluate_tracks(
    track_paths: str | Path | Sequence[str | Path],
    maps: dict[str, Any],
    methods: list[str],
    cfg: EvalConfig,
    bounds: Bounds | None = None,
    options: MethodOptions = MethodOptions(),
    max_gap_s: float = 1.5,
    progress: Progress | None = None,
) -> EvalResult:
    """The `laced eval` command: resample at the map's dt, cut windows, score every method."""
    track_paths = as_paths(track_paths)
    predictors = make_predictors(methods, maps, options)
    windows = _windows(track_paths, maps, cfg, bounds, max_gap_s)
    result = evaluate(predictors, windows, cfg, progress)
    result.extra_config.update(
        bounds=None if bounds is None else list(bounds),
        radius_m=options.radius_m,
        method_options=asdict(options),
        max_gap_s=max_gap_s,
        tracks=[str(p) for p in track_paths],
        maps={k: list(getattr(m, "sources_", ())) for k, m in maps.items()},
    )
    return result


def _windows(track_paths, maps, cfg: EvalConfig, bounds: Bounds | None, max_gap_s: float) -> Windows:
    """The evaluation windows of the protocol, on the maps' time step."""
    dt_s = common_dt(maps)
    track_paths = as_paths(track_paths)
    tracks = load_tracks(track_paths)
    seg = resample(tracks, dt_s, max_gap_s)
    windows = prepare_windows(seg, cfg, bounds)
    if len(windows) == 0:
        need = cfg.obs_steps + 1 + cfg.horizon_steps
        if cfg.protocol == "paper" and len(cut_windows(seg, cfg.obs_steps, cfg.horizon_steps, bounds)):
            kept = int(paper_track_filter(seg).sum())
            raise NoWindowsError(
                f"no evaluation windows under the paper protocol: it drops every track that pauses (two "
                f"positions 5 steps apart closer than 1 m), which left {kept} of {seg.n_segments} tracks and "
                f"none of them with {need} consecutive points at {dt_s:g} s; --protocol full scores them all"
            )
        raise NoWindowsError(
            f"no evaluation windows in {len(track_paths)} file(s): no track has "
            f"{need} consecutive points at {dt_s:g} s"
            + (f" with its current point inside {bounds}" if bounds else "")
            + gap_hint(tracks, max_gap_s)
        )
    return windows


# ---- figures (issue 5)
def cluster_observations(model: Any, track_paths: Sequence[str | Path], index: int, max_gap_s: float = 1.5) -> Observations:
    """The observations of the tracks that fall into one cluster of a LaCE map (inside its bounds)."""
    if not 0 <= index < model.n_clusters_:
        raise LacedError(f"cluster {index} does not exist: the map has clusters 0..{model.n_clusters_ - 1}")
    obs = observations_from_files(track_paths, model.dt_s, max_gap_s)
    obs = obs[model.bounds_.contains(obs.xy)]
    labels, _ = model.assign(obs.xy)
    return obs[labels == index]


def example_predictions(
    track_paths: str | Path | Sequence[str | Path],
    maps: dict[str, Any],
    methods: list[str],
    cfg: EvalConfig,
    bounds: Bounds | None = None,
    count: int = 3,
    seed: int = 0,
    picks: Sequence[int] = (),
    min_travel_m: float = 5.0,
    options: MethodOptions = MethodOptions(),
    max_gap_s: float = 1.5,
) -> tuple[Windows, dict[str, Prediction]]:
    """Windows for example figures and every method's samples on them.

    ``picks`` chooses windows by index; otherwise ``count`` are drawn (seeded) among those
    whose ground truth ends at least ``min_travel_m`` from the current point.
    """
    if not picks and count < 1:
        raise LacedError(f"count must be >= 1 (windows to draw), got {count}")
    predictors = make_predictors(methods, maps, options)
    windows = _windows(track_paths, maps, cfg, bounds, max_gap_s)
    if picks:
        bad = [i for i in picks if not 0 <= i < len(windows)]
        if bad:
            raise LacedError(f"window {bad[0]} does not exist: there are windows 0..{len(windows) - 1}")
        chosen = np.asarray(picks, dtype=np.int64)
    else:
        travel = np.linalg.norm(windows.future[:, -1] - windows.current, axis=1)
        pool = np.flatnonzero(travel >= min_travel_m)
        pool = pool if len(pool) else np.arange(len(windows))
        chosen = np.sort(np.random.default_rng(seed).choice(pool, min(count, len(pool)), replace=False))
    w = windows[chosen]
    history = History(w.history, w.dt_s)
    preds = {
        name: p.predict(history, cfg.horizon_steps, cfg.n_samples, np.random.default_rng(seed))
        for name, p in predictors.items()
    }
    return w, preds


def common_dt(maps: dict[str, Any]) -> float:
    """The time step shared by the maps (1 s without any); different steps are an error."""
    dts = {float(m.dt_s) for m in maps.values() if getattr(m, "dt_s", None)}
    if len(dts) > 1:
        raise LacedError(f"maps have different time steps {sorted(dts)}; build them at one dt")
    return dts.pop() if dts else 1.0
