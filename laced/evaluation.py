"""Scoring predictors on identical windows: ADE/FDE and top-k against horizon, over seeds.

Two protocols:
  full  (default): every window, every method predicted to the full horizon.
  paper: the authors' protocol for comparison with their Table I: tracks that pause are dropped
         (any two positions 5 steps apart closer than 1 m), map-based trajectories stop before
         their first point off the map, and each horizon is scored on the windows still predicted.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from laced.checks import is_integer
from laced.geometry import Bounds
from laced.metrics import ade_fde, displacement, topk_ade_fde
from laced.predictors.base import History, Prediction, Predictor
from laced.selection import DEFAULT_SELECT, DEFAULT_SELECT_SAMPLES, DEFAULT_TEMPERATURE, SELECT_MODES, select
from laced.tracks import Segments
from laced.windows import Windows, cut_windows, paper_track_filter

PROTOCOLS = ("full", "paper")
Progress = Callable[[int, int], None]


@dataclass(frozen=True)
class EvalConfig:
    """How windows are cut and scored. Lengths are in steps of the windows' time step (the
    maps' dt_s): at 0.4 s, horizon_steps=50 is 20 s. obs_steps: observed velocities before the
    current point; n_samples: k of top-k; seeds: one run of each sampling method per seed;
    select: how the single output is chosen (laced.selection), from select_samples samples,
    select_temperature in nats; protocol: "full" or "paper" (module docstring); batch_size:
    windows predicted at a time (memory)."""

    obs_steps: int = 3
    horizon_steps: int = 20
    n_samples: int = 5
    seeds: tuple[int, ...] = (0, 1, 2)
    select: str = DEFAULT_SELECT
    protocol: str = "full"
    batch_size: int = 2000
    # Samples drawn for the single output; top-k always uses the first n_samples of them. None
    # or fewer than n_samples: n_samples.
    select_samples: int | None = DEFAULT_SELECT_SAMPLES
    # Of the "weighted" selection, in nats.
    select_temperature: float = DEFAULT_TEMPERATURE

    @property
    def drawn_samples(self) -> int:
        return max(self.n_samples, self.select_samples or 0)

    def __post_init__(self) -> None:
        # Integers as Python ints (numpy's do not write to the JSON): 2.5 steps or a bare seed
        # failed deep inside window cutting or evaluate.
        for name in ("obs_steps", "horizon_steps", "n_samples", "batch_size", "select_samples"):
            value = getattr(self, name)
            if value is not None or name != "select_samples":
                if not is_integer(value):
                    raise ValueError(f"{name} must be an integer, got {value!r}")
                object.__setattr__(self, name, int(value))
        seeds = self.seeds
        if is_integer(seeds) or isinstance(seeds, str) or not all(is_integer(v) for v in np.atleast_1d(seeds)):
            raise ValueError(f"seeds must be a sequence of integer seeds such as (0, 1, 2), got {seeds!r}")
        object.__setattr__(self, "seeds", tuple(int(v) for v in seeds))
        if self.select not in SELECT_MODES:
            raise ValueError(f"unknown selection {self.select!r}; choose one of {', '.join(SELECT_MODES)}")
        if self.protocol not in PROTOCOLS:
            raise ValueError(f"unknown protocol {self.protocol!r}; choose one of {', '.join(PROTOCOLS)}")
        if self.select_samples is not None and self.select_samples < 1:
            raise ValueError(f"select_samples must be >= 1 or None, got {self.select_samples}")
        if not self.select_temperature > 0:
            raise ValueError(f"select_temperature must be positive, got {self.select_temperature}")
        for name in ("obs_steps", "horizon_steps", "n_samples", "batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not self.seeds:
            raise ValueError("seeds must hold at least one seed, got none")


@dataclass
class MethodResult:
    """Per-seed curves, each (n_seeds, T); errors (n_seeds, W, T) of the chosen output (NaN where
    a trajectory was not predicted); topk_* None for deterministic methods; on_map_start
    (n_seeds,), the fraction of windows whose current point is on the method's map (within reach
    of it), None for a method without a map."""

    ade: np.ndarray
    fde: np.ndarray
    scored: np.ndarray
    topk_ade: np.ndarray | None
    topk_fde: np.ndarray | None
    errors: np.ndarray = field(repr=False)
    on_map_start: np.ndarray | None = None

    def summary(self) -> dict[str, Any]:
        def mean(a):
            return None if a is None else _floats(a.mean(axis=0))

        def std(a):
            return _floats(a.std(axis=0))

        return {
            "ade": mean(self.ade),
            "fde": mean(self.fde),
            "ade_std": std(self.ade),
            "fde_std": std(self.fde),
            "topk_ade": mean(self.topk_ade),
            "topk_fde": mean(self.topk_fde),
            "on_map_start": None if self.on_map_start is None else round(float(self.on_map_start.mean()), 4),
        }


@dataclass
class EvalResult:
    windows: Windows
    config: EvalConfig
    methods: dict[str, MethodResult]
    extra_config: dict[str, Any] = field(default_factory=dict)

    @property
    def horizons_s(self) -> list[float]:
        # Rounded off the float product: at dt 0.4 s, 3 steps were 1.2000000000000002 s in the JSON.
        return [round(h * self.windows.dt_s, 9) for h in range(1, self.config.horizon_steps + 1)]

    def to_json(self, per_window: bool = False) -> dict[str, Any]:
        """Summary curves per method; with ``per_window`` also each window's current position
        and its displacement errors at every horizon (mean over seeds), for maps of errors."""
        methods = {}
        for name, r in self.methods.items():
            entry = r.summary()
            if self.config.protocol == "paper":
                entry["scored_windows"] = [int(v) for v in r.scored.min(axis=0)]
            methods[name] = entry
        cfg = asdict(self.config)
        cfg["seeds"] = list(self.config.seeds)
        cfg["dt_s"] = self.windows.dt_s
        cfg.update(self.extra_config)
        out = {
            "windows": len(self.windows),
            "persons": self.windows.n_persons,
            "horizons_s": self.horizons_s,
            "methods": methods,
            "config": cfg,
        }
        if per_window:
            out["per_window"] = self.per_window()
        return out

    def per_window(self) -> dict[str, Any]:
        """Current position (W, 2) and, per method, errors (W, T) of the chosen output averaged
        over seeds (None where no seed predicted that step), rounded to millimetres."""
        errors = {}
        for name, r in self.methods.items():
            with np.errstate(invalid="ignore"), warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns: not predicted
                mean = np.nanmean(r.errors, axis=0)
            errors[name] = [_floats(row, 3) for row in mean]
        return {"xy": np.round(self.windows.current, 3).tolist(), "errors": errors}


def prepare_windows(seg: Segments, cfg: EvalConfig, bounds: Bounds | None) -> Windows:
    """Windows of the protocol: the paper protocol first drops tracks that pause."""
    if cfg.protocol == "paper":
        seg = seg.select(paper_track_filter(seg))
    return cut_windows(seg, cfg.obs_steps, cfg.horizon_steps, bounds)


def evaluate(
    predictors: Mapping[str, Predictor], windows: Windows, cfg: EvalConfig, progress: Progress | None = None
) -> EvalResult:
    """Score every predictor on the same windows, once per seed (once for deterministic ones)."""
    if len(windows) == 0:
        raise ValueError("no evaluation windows: tracks too short for obs + 1 + horizon points inside the bounds")
    if windows.future.shape[1] != cfg.horizon_steps or windows.history.shape[1] != cfg.obs_steps + 1:
        raise ValueError("windows were cut for a different obs/horizon than the config")
    runs = {name: (1 if p.deterministic else len(cfg.seeds)) for name, p in predictors.items()}
    batches = range(0, len(windows), cfg.batch_size)
    total = sum(runs.values()) * len(batches)
    done = 0
    results = {}
    for name, predictor in predictors.items():
        per_seed = []
        for seed in cfg.seeds[: runs[name]]:
            rng = np.random.default_rng(seed)
            parts = []
            for lo in batches:
                parts.append(_score_batch(predictor, windows[lo : lo + cfg.batch_size], cfg, rng))
                done += 1
                if progress is not None:
                    progress(done, total)
            per_seed.append(_merge(parts))
        results[name] = _combine(per_seed, len(cfg.seeds), not predictor.deterministic, predictor.uses_map)
    return EvalResult(windows=windows, config=cfg, methods=results)


def _score_batch(predictor: Predictor, w: Windows, cfg: EvalConfig, rng: np.random.Generator) -> dict:
    stochastic = not predictor.deterministic
    steps = cfg.horizon_steps + int(_looks_ahead(cfg, stochastic))
    pred = predictor.predict(History(w.history, w.dt_s), steps, cfg.drawn_samples, rng)
    return score_prediction(pred, w.future, cfg, stochastic=stochastic)


def _looks_ahead(cfg: EvalConfig, stochastic: bool) -> bool:
    """Whether a prediction to score needs one step beyond the horizon: under the paper protocol
    a point counts only if it is on the map itself, which the step leaving it records."""
    return cfg.protocol == "paper" and stochastic


def score_prediction(pred: Prediction, future: np.ndarray, cfg: EvalConfig, stochastic: bool) -> dict:
    """Errors of one batch of predictions (cfg.drawn_samples each) against the true future
    (W, T, 2); combine batches with `method_result`. Shared by `evaluate` and `laced replay`.
    Under the paper protocol a map-based prediction must reach T + 1 steps (`_looks_ahead`)."""
    valid = None
    if _looks_ahead(cfg, stochastic):
        t = cfg.horizon_steps
        if pred.horizon_steps != t + 1:
            raise ValueError(f"the paper protocol scores {t} steps of a prediction of {t + 1}, got {pred.horizon_steps}")
        # The authors' code stops a trajectory before its first point without a map cluster
        # within reach: point h counts where the steps from points 0..h all used the map. The
        # step beyond the horizon only says that of point T; it is neither scored nor ranked.
        valid = np.cumprod(pred.on_map, axis=2).astype(bool)[:, :, 1:]
        pred = Prediction(pred.positions[:, :, :t], pred.step_log_prob[:, :, :t], pred.on_map[:, :, :t], pred.start_cluster)
    chosen, chosen_valid = select(pred, cfg.select, valid, cfg.select_temperature)
    err = displacement(chosen, future)
    # Top-k on exactly k samples: the first k of the draw (samples are exchangeable).
    k = cfg.n_samples
    err_s = displacement(pred.positions[:, :k], future)
    return {
        "err": np.where(chosen_valid, err, np.nan),
        "valid": chosen_valid,
        "err_s": err_s,
        "valid_s": None if valid is None else valid[:, :k],
        "start_on": pred.on_map[:, 0, 0],
    }


def method_result(parts: list[dict], stochastic: bool, uses_map: bool) -> MethodResult:
    """One seed's scored batches (from `score_prediction`) as a MethodResult."""
    return _combine([_merge(parts)], 1, stochastic, uses_map)


def _merge(parts: list[dict]) -> dict:
    err = np.concatenate([p["err"] for p in parts])
    valid = np.concatenate([p["valid"] for p in parts])
    err_s = np.concatenate([p["err_s"] for p in parts])
    valid_s = None if parts[0]["valid_s"] is None else np.concatenate([p["valid_s"] for p in parts])
    ade, fde, scored = ade_fde(np.nan_to_num(err), None if valid.all() else valid)
    tk_ade, tk_fde = topk_ade_fde(err_s, valid_s)
    start_on = np.concatenate([p["start_on"] for p in parts]).mean()
    return {"ade": ade, "fde": fde, "scored": scored, "topk_ade": tk_ade, "topk_fde": tk_fde, "errors": err,
            "start_on": start_on}


def _combine(per_seed: list[dict], n_seeds: int, stochastic: bool, uses_map: bool) -> MethodResult:
    # A deterministic method gives the same numbers for every seed: repeat its single run.
    reps = per_seed if len(per_seed) == n_seeds else per_seed * n_seeds

    def stack(key):
        return np.stack([r[key] for r in reps])

    return MethodResult(
        ade=stack("ade"),
        fde=stack("fde"),
        scored=stack("scored"),
        topk_ade=stack("topk_ade") if stochastic else None,
        topk_fde=stack("topk_fde") if stochastic else None,
        errors=stack("errors"),
        on_map_start=stack("start_on") if uses_map else None,
    )


def _floats(a: np.ndarray, digits: int = 6) -> list[float | None]:
    return [None if not np.isfinite(v) else round(float(v), digits) for v in a]
