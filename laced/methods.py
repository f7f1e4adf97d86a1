"""The registry of prediction methods, so evaluation, replay and the daemon build them alike."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from laced.errors import LacedError
from laced.predictors import CliffPredictor, CvmPredictor, LacePredictor, Predictor


@dataclass(frozen=True)
class MethodOptions:
    """Settings shared by all methods; each method reads the ones it needs."""

    radius_m: float = 1.0
    sigma_obs_steps: float = 1.5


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
    return LacePredictor(m, radius_m=opts.radius_m, sigma_obs_steps=opts.sigma_obs_steps)


# ---- CLiFF-LHMP (issue 5)
@register("cliff")
def _cliff(maps: dict[str, Any], opts: MethodOptions) -> Predictor:
    m = maps.get("cliff")
    if m is None:
        raise LacedError("method 'cliff' needs a CLiFF map (--cliff-map, or --map with a cliff map file)")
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
