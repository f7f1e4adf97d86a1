"""Import the LaCE-LHMP authors' published map (MATLAB .mat plus divergences CSV)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import scipy.io

from laced.errors import MapFileError
from laced.geometry import Bounds
from laced.lace_map import LaceMap


def import_lace_mat(mat_path: str | Path, divergences_csv: str | Path, bounds: Bounds | None = None) -> LaceMap:
    """A LaceMap from ``clustered_Laminar_flow`` (centers K x 2, idx, histogram 25 x 36 x K) and
    ``cluster_number,kl_divs,js_divs,x,y``.

    The authors publish only the laminar components, not the raw histograms or the filter's
    running sums, so the map predicts but cannot be refined. Observation counts per cluster come
    from ``idx``. Bounds default to the extent of the centres.
    """
    mat_path, divergences_csv = Path(mat_path), Path(divergences_csv)
    try:
        s = scipy.io.loadmat(mat_path)["clustered_Laminar_flow"][0][0]
        centers = np.asarray(s["centers"], dtype=float)
        hist = np.asarray(s["histogram"], dtype=float)
        idx = np.asarray(s["idx"]).ravel().astype(np.int64)
    except FileNotFoundError:
        raise MapFileError(f"{mat_path}: no such file") from None
    except (KeyError, IndexError, ValueError, TypeError, OSError, scipy.io.matlab.MatReadError) as exc:
        raise MapFileError(f"{mat_path}: not a LaCE .mat with clustered_Laminar_flow ({exc})") from None
    k = len(centers)
    if centers.shape != (k, 2) or hist.ndim != 3 or hist.shape[2] != k:
        raise MapFileError(f"{mat_path}: centers {centers.shape} and histogram {hist.shape} do not match")
    try:
        table = np.loadtxt(divergences_csv, delimiter=",", skiprows=1, ndmin=2)
    except (OSError, ValueError) as exc:
        raise MapFileError(f"{divergences_csv}: cannot read divergences ({exc})") from None
    if table.shape != (k, 5):
        raise MapFileError(f"{divergences_csv}: expected {k} rows of cluster_number,kl_divs,js_divs,x,y, got {table.shape}")
    order = np.argsort(table[:, 0])
    table = table[order]
    if not np.array_equal(table[:, 0], np.arange(1, k + 1)):
        raise MapFileError(f"{divergences_csv}: cluster_number must run 1..{k}")
    bad_kl = ~(np.isfinite(table[:, 1]) & (table[:, 1] >= 0))
    if bad_kl.any():
        # beta = 10 ** KL: NaN would make NaN headings, and a divergence is never negative.
        raise MapFileError(f"{divergences_csv}: kl_divs of cluster {int(np.flatnonzero(bad_kl)[0]) + 1} must be finite and >= 0")
    if np.abs(table[:, 3:5] - centers).max() > 1e-3:
        raise MapFileError(f"{divergences_csv}: x, y do not match the centres of {mat_path.name}")
    if bounds is not None:
        bounds.require_some(centers, "cluster centres")
    n_speed, n_direction = hist.shape[0], hist.shape[1]
    laminar = np.transpose(hist, (2, 0, 1))
    total = laminar.reshape(k, -1).sum(axis=1)
    # Normalising a histogram without mass (or with a negative or NaN entry) would hand the
    # predictor NaN probabilities to sample and score with.
    bad = ~(np.isfinite(laminar).all(axis=(1, 2)) & (laminar >= 0).all(axis=(1, 2)) & (total > 0))
    if bad.any():
        raise MapFileError(
            f"{mat_path}: histogram of cluster {int(np.flatnonzero(bad)[0]) + 1} is no distribution "
            "(it needs finite, non-negative entries summing to more than 0)"
        )
    laminar = laminar / total[:, None, None]
    n_obs = np.bincount(idx - 1, minlength=k).astype(float) if idx.size else np.ones(k)
    model = LaceMap(k, n_speed_bins=n_speed, n_direction_bins=n_direction)
    model._set_learned(
        centers=centers,
        bounds=bounds or Bounds.of_points(centers),
        laminar=laminar,
        kl=table[:, 1],
        n_obs=n_obs,
        sums=None,
        n_seen=int(idx.size),
        time_span=(float("nan"), float("nan")),
        sources=(str(mat_path), str(divergences_csv)),
        version=1,
    )
    return model
