"""The registry of prediction methods, so evaluation, replay and the daemon build them alike."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

from laced.errors import LacedError
from laced.predictors import CliffPredictor, CvmPredictor, LacePredictor, Predictor
from laced.predictors.lace import DEFAULT_SETTINGS, PAPER_SETTINGS
from laced.selection import DEFAULT_SELECT, DEFAULT_SELECT_SAMPLES, DEFAULT_TEMPERATURE


@dataclass(frozen=True)
class MethodOptions:
    """Settings shared by all methods; each method reads the ones it needs."""

    radius_m: float = 1.0
    sigma_obs_steps: float = 1.5
    # LaCE-LHMP beyond the paper (see LacePredictor; PRESETS["paper"] is the paper's method).
    beta_scale: float = DEFAULT_SETTINGS["beta_scale"]
    speed_estimate: str = DEFAULT_SETTINGS["speed_estimate"]
    stand_speed_m_s: float = DEFAULT_SETTINGS["stand_speed_m_s"]
    speed_relax_s: float | None = DEFAULT_SETTINGS["speed_relax_s"]
    turn_half_life_s: float | None = DEFAULT_SETTINGS["turn_half_life_s"]
    # The single output of a sampling method (laced.selection): how it is chosen, from how many
    # samples (top-k always uses the first k of them) and the temperature of "weighted".
    select: str = DEFAULT_SELECT
    select_samples: int | None = DEFAULT_SELECT_SAMPLES
    select_temperature: float = DEFAULT_TEMPERATURE


# Named configurations: "default" is laced's, "paper" the LaCE-LHMP paper's method
# (most likely of the k samples, speed held, beta = 10 ** KL, no standing or turn handling).
PRESETS: dict[str, MethodOptions] = {
    "default": MethodOptions(),
    "paper": MethodOptions(**PAPER_SETTINGS, select="most-likely", select_samples=None),
}


def preset(name: str, **overrides: Any) -> MethodOptions:
    """The options of a named preset with some fields replaced."""
    if name not in PRESETS:
        raise LacedError(f"unknown preset {name!r}; known: {', '.join(PRESETS)}")
    return replace(PRESETS[name], **overrides)


Factory = Callable[[dict[str, Any], MethodOptions], Predictor]
METHODS: dict[str, Factory] = {}


def register(name: str) -> Callable[[Factory], Factory]:
    def wrap(fn: Factory) -> Factory:
        METHODS[name] = fn
        return fn

    return wrap


@register("cvm")
def _cvm(maps: dict[str, Any], opts: MethodOptions) -> Predictor:
    return CvmPredictor(sigma_obs_steps=opts.sigma_obs_steps)


@register("lace")
def _lace(maps: dict[str, Any], opts: MethodOptions) -> Predictor:
    m = maps.get("lace")
    if m is None:
        raise LacedError("method 'lace' needs a LaCE map (--map)")
    return LacePredictor(
        m,
        radius_m=opts.radius_m,
        sigma_obs_steps=opts.sigma_obs_steps,
        beta_scale=opts.beta_scale,
        speed_estimate=opts.speed_estimate,
        stand_speed_m_s=opts.stand_speed_m_s,
        speed_relax_s=opts.speed_relax_s,
        turn_half_life_s=opts.turn_half_life_s,
    )


# ---- CLiFF-LHMP (issue 5)
@register("cliff")
def _cliff(maps: dict[str, Any], opts: MethodOptions) -> Predictor:
    m = maps.get("cliff")
    if m is None:
        raise LacedError("method 'cliff' needs a CLiFF map (a cliff map file given with --map)")
    return CliffPredictor(m, radius_m=opts.radius_m, sigma_obs_steps=opts.sigma_obs_steps)


def parse_methods(text: str) -> list[str]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    unknown = [n for n in names if n not in METHODS]
    if unknown or not names:
        raise LacedError(f"unknown method {', '.join(unknown) or text!r}; known: {', '.join(METHODS)}")
    return list(dict.fromkeys(names))


def make_predictors(names: list[str], maps: dict[str, Any], opts: MethodOptions | None = None) -> dict[str, Predictor]:
    """Predictors by name; ``maps`` holds loaded maps by kind ('lace', ...)."""
    opts = opts or MethodOptions()
    return {n: METHODS[n](maps, opts) for n in names}
