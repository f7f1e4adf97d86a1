"""Import the CLiFF-LHMP authors' published CLiFF-maps (CSV, one row per mixture component)."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from laced.cliff_map import CliffMap
from laced.errors import MapFileError
from laced.geometry import TWO_PI, Bounds

COLUMNS = (
    "x", "y", "theta_mean_rad", "speed_mean", "cov_tt", "cov_ts", "cov_st", "cov_ss", "weight",
    "motion_ratio", "observation_ratio",
)


# Eigenvalue floor for covariances the file rounded to singular or indefinite ((rad, m/s)^2).
EIGEN_FLOOR = 1e-6


def import_cliff_csv(path: str | Path, dt_s: float = 1.0, bounds: Bounds | None = None) -> tuple[CliffMap, int]:
    """A CliffMap from ``x, y, theta_mean_rad, speed_mean, cov_tt, cov_ts, cov_st, cov_ss, weight,
    motion_ratio, observation_ratio`` rows (no header).

    Rows with the same (x, y) are one location's components; the ratios are per location. The
    weights are kept as published (some locations sum to less than 1; sampling normalises
    them). The file has no observation counts, time step or bounds: n_obs_ is NaN, ``dt_s`` is
    the time step the map is taken to describe (the authors' ATC maps: 1 s), bounds default to
    the extent of the locations plus half a grid spacing, and the grid spacing is read off the locations.

    The published maps hold a few covariances that rounding made singular or indefinite (32 of
    1,389 in the middle-area map have an eigenvalue below EIGEN_FLOOR); those eigenvalues are
    lifted to EIGEN_FLOOR so the components can be sampled. Returns the map and how many
    covariances were lifted.
    """
    path = Path(path)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # an empty file is reported below
            rows = np.loadtxt(path, delimiter=",", comments="#", ndmin=2)
    except FileNotFoundError:
        raise MapFileError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise MapFileError(f"{path}: cannot read ({exc})") from None
    except ValueError as exc:
        raise MapFileError(f"{path}: not a CLiFF-map CSV with columns {', '.join(COLUMNS)} ({exc})") from None
    if rows.shape[0] == 0:
        raise MapFileError(f"{path}: no rows (expected columns {', '.join(COLUMNS)})")
    if rows.shape[1] != len(COLUMNS):
        raise MapFileError(f"{path}: expected {len(COLUMNS)} columns ({', '.join(COLUMNS)}), got {rows.shape[1]}")
    _check_rows(path, rows)
    xy = np.round(rows[:, :2], 6)
    locations, location = np.unique(xy, axis=0, return_inverse=True)
    location = location.ravel()
    order = np.argsort(location, kind="stable")
    rows, location = rows[order], location[order]
    first = np.searchsorted(location, np.arange(len(locations)))
    for col in (9, 10):
        if np.any(np.abs(rows[:, col] - rows[first, col][location]) > 1e-9):
            raise MapFileError(f"{path}: {COLUMNS[col]} differs between rows of one location")
    cov = np.empty((len(rows), 2, 2))
    cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 0], cov[:, 1, 1] = rows[:, 4], rows[:, 5], rows[:, 5], rows[:, 7]
    cov, n_lifted = _lift(cov)
    spacing = _spacing(locations)
    if bounds is not None:
        bounds.require_some(locations, "map locations")
    model = CliffMap(grid_spacing_m=spacing, dt_s=dt_s, bounds=None if bounds is None else tuple(bounds))
    model._validate_params()  # fit() would; an imported map is never fitted (dt_s <= 0 got saved)
    if bounds is None:
        lo, hi = locations.min(axis=0) - spacing / 2, locations.max(axis=0) + spacing / 2
        bounds = Bounds(float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1]))
    model._set_learned(
        locations=locations,
        n_obs=np.full(len(locations), np.nan),
        motion_ratio=rows[first, 9],
        observation_ratio=rows[first, 10],
        component_location=location,
        means=np.column_stack([rows[:, 2] % TWO_PI, rows[:, 3]]),
        covariances=cov,
        weights=rows[:, 8],
        bounds=bounds,
        n_seen=0,
        time_span=(float("nan"), float("nan")),
        sources=(str(path),),
        version=1,
    )
    return model, n_lifted


def _lift(cov: np.ndarray) -> tuple[np.ndarray, int]:
    """Covariances with eigenvalues below EIGEN_FLOOR rebuilt with them raised to it."""
    values, vectors = np.linalg.eigh(cov)
    low = (values < EIGEN_FLOOR).any(axis=1)
    if low.any():
        v = np.maximum(values[low], EIGEN_FLOOR)
        cov = cov.copy()
        cov[low] = np.einsum("nij,nj,nkj->nik", vectors[low], v, vectors[low])
    return cov, int(low.sum())


def _check_rows(path: Path, rows: np.ndarray) -> None:
    """One message naming the first bad line and field."""
    problems = [
        (~np.isfinite(rows).all(axis=1), None, "NaN or infinite value"),
        (rows[:, 8] <= 0, 8, "must be positive"),
        (np.abs(rows[:, 5] - rows[:, 6]) > 1e-6 * (1 + np.abs(rows[:, 5])), 6, "must equal cov_ts (symmetric covariance)"),
        (rows[:, 4] <= 0, 4, "must be positive (a variance)"),
        (rows[:, 7] <= 0, 7, "must be positive (a variance)"),
        ((rows[:, 9] < 0) | (rows[:, 9] > 1), 9, "must be in [0, 1]"),
        ((rows[:, 10] < 0) | (rows[:, 10] > 1), 10, "must be in [0, 1]"),
    ]
    for bad, col, what in problems:
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            field = f"{COLUMNS[col]} " if col is not None else ""
            raise MapFileError(f"{path}:{_line_of(path, i)}: {field}{what}")


def _line_of(path: Path, row: int) -> int:
    """File line number (1-based) of data row ``row`` (0-based; comments and blank lines skipped)."""
    seen = -1
    with open(path, errors="replace") as fh:
        for line_no, line in enumerate(fh, start=1):
            if line.strip() and not line.lstrip().startswith("#"):
                seen += 1
                if seen == row:
                    return line_no
    return row + 1


def _spacing(locations: np.ndarray) -> float:
    """The smallest distance between distinct x or y coordinates of the locations (1.0 for one)."""
    steps = [np.diff(np.unique(locations[:, i])) for i in (0, 1)]
    steps = np.concatenate(steps)
    steps = steps[steps > 1e-6]
    return float(steps.min()) if steps.size else 1.0
