"""Angles and rectangular areas shared by maps, predictors and evaluation."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

TWO_PI = 2.0 * np.pi


def wrap_angle(a: np.ndarray | float, out: np.ndarray | None = None) -> np.ndarray:
    """Map angles (radians) into [-pi, pi). With ``out`` (may be ``a`` itself) the result is
    written there, without temporaries: hot paths on small arrays count every operation."""
    if out is None:
        return (np.asarray(a) + np.pi) % TWO_PI - np.pi
    np.add(a, np.pi, out=out)
    np.remainder(out, TWO_PI, out=out)
    out -= np.pi
    return out


class Bounds(NamedTuple):
    """Axis-aligned area in metres; both edges inclusive."""

    xmin: float
    xmax: float
    ymin: float
    ymax: float

    @classmethod
    def parse(cls, text: str) -> "Bounds":
        """Parse ``XMIN,XMAX,YMIN,YMAX`` (metres)."""
        parts = [p.strip() for p in text.split(",")]
        if len(parts) != 4:
            raise ValueError(f"bounds need XMIN,XMAX,YMIN,YMAX, got {text!r}")
        try:
            values = [float(p) for p in parts]
        except ValueError:
            raise ValueError(f"bounds need four numbers, got {text!r}") from None
        return cls.from_values(values)

    @classmethod
    def from_values(cls, values) -> "Bounds":
        try:
            values = [float(v) for v in values]
        except (TypeError, ValueError):
            raise ValueError(f"bounds need four numbers XMIN, XMAX, YMIN, YMAX (m), got {values!r}") from None
        if len(values) != 4:  # else a TypeError from the tuple's constructor
            raise ValueError(f"bounds need four numbers XMIN, XMAX, YMIN, YMAX (m), got {len(values)}: {values}")
        b = cls(*values)
        if not all(np.isfinite(b)):
            raise ValueError(f"bounds must be finite, got {tuple(b)}")
        if b.xmin >= b.xmax or b.ymin >= b.ymax:
            raise ValueError(f"bounds need XMIN < XMAX and YMIN < YMAX, got {tuple(b)}")
        return b

    @classmethod
    def of_points(cls, xy: np.ndarray) -> "Bounds":
        """The extent of points (N, 2); it must have an area (a map of points on one line could
        be neither searched nor loaded again)."""
        lo = xy.min(axis=0)
        hi = xy.max(axis=0)
        b = cls(float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1]))
        if not (b.xmin < b.xmax and b.ymin < b.ymax):
            raise ValueError(
                f"the positions span no area (x {b.xmin:g}..{b.xmax:g} m, y {b.ymin:g}..{b.ymax:g} m); "
                "give the bounds XMIN,XMAX,YMIN,YMAX explicitly"
            )
        return b

    def contains(self, xy: np.ndarray) -> np.ndarray:
        """Boolean mask of points (..., 2) inside the area."""
        x = xy[..., 0]
        y = xy[..., 1]
        return (x >= self.xmin) & (x <= self.xmax) & (y >= self.ymin) & (y <= self.ymax)

    def require_some(self, xy: np.ndarray, what: str) -> None:
        """Raise ValueError naming the points' extent when none of xy (N, 2) lies inside: given
        bounds that miss every point of a map describe nothing of it (often swapped axes or
        another unit)."""
        if len(xy) and not self.contains(xy).any():
            lo, hi = xy.min(axis=0), xy.max(axis=0)
            raise ValueError(
                f"bounds {self} hold none of the {len(xy):,} {what} (they lie in x {lo[0]:.1f}..{hi[0]:.1f} m, "
                f"y {lo[1]:.1f}..{hi[1]:.1f} m)"
            )

    def __str__(self) -> str:
        return f"{self.xmin:g},{self.xmax:g},{self.ymin:g},{self.ymax:g}"
