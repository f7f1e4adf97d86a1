"""Library functions behind the CLI commands: file I/O and orchestration, no terminal output."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

from laced import mapfile
from laced.build import observations_from_files  # noqa: F401 - re-exported for callers
from laced.datasets import load_tracks
from laced.errors import LacedError
from laced.evaluation import EvalConfig, EvalResult, Progress, evaluate, prepare_windows
from laced.geometry import Bounds
from laced.methods import MethodOptions, make_predictors
from laced.tracks import resample


def load_maps(paths: Sequence[str | Path]) -> dict[str, Any]:
    """Load map files and index them by kind; two maps of one kind is an error."""
    maps: dict[str, Any] = {}
    for p in paths:
        m = mapfile.load(p)
        if m.kind in maps:
            raise LacedError(f"{p}: a second {m.kind} map; give one map per kind")
        maps[m.kind] = m
    return maps


def evaluate_tracks(
    track_paths: Sequence[str | Path],
    maps: dict[str, Any],
    methods: list[str],
    cfg: EvalConfig,
    bounds: Bounds | None = None,
    options: MethodOptions = MethodOptions(),
    max_gap_s: float = 1.5,
    progress: Progress | None = None,
) -> EvalResult:
    """The `laced eval` command: resample at the map's dt, cut windows, score every method."""
    dt_s = _common_dt(maps)
    predictors = make_predictors(methods, maps, options)
    seg = resample(load_tracks(track_paths), dt_s, max_gap_s)
    windows = prepare_windows(seg, cfg, bounds)
    if len(windows) == 0:
        raise LacedError(
            f"no evaluation windows in {len(track_paths)} file(s): no track has "
            f"{cfg.obs_steps + 1 + cfg.horizon_steps} consecutive points at {dt_s:g} s"
            + (f" with its current point inside {bounds}" if bounds else "")
        )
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


def _common_dt(maps: dict[str, Any]) -> float:
    dts = {float(m.dt_s) for m in maps.values() if getattr(m, "dt_s", None)}
    if len(dts) > 1:
        raise LacedError(f"maps have different time steps {sorted(dts)}; build them at one dt")
    return dts.pop() if dts else 1.0
