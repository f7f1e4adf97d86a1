"""Figures (matplotlib, Agg backend, PNG). Plotting only: inputs are results and maps."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from laced.report import label, single_output  # noqa: E402

# Pixels (bins) of one heatmap at most: 80 MB per float64 layer, far more than a figure shows.
MAX_CELLS = 10_000_000


def _check_step(name: str, step_m: float, bounds) -> None:
    """A heatmap's pixel or bin size (m): positive, and not so small the grid exhausts memory."""
    if not step_m > 0:
        raise ValueError(f"{name} must be positive (m), got {step_m:g}")
    width, height = bounds[1] - bounds[0], bounds[3] - bounds[2]
    cells = (width / step_m + 2) * (height / step_m + 2)
    if cells > MAX_CELLS:
        raise ValueError(
            f"{name} {step_m:g} m makes {cells:,.0f} cells over {width:g} x {height:g} m "
            f"(at most {MAX_CELLS:,}); choose a larger one"
        )


def curves(result: dict[str, Any], path: str | Path, topk: bool = True) -> Path:
    """ADE and FDE (and top-k, where a method has it) against horizon, one line per method."""
    hz = result["horizons_s"]
    has_topk = topk and any(m["topk_ade"] is not None for m in result["methods"].values())
    rows = 2 if has_topk else 1
    fig, axes = plt.subplots(rows, 2, figsize=(10, 4 * rows), squeeze=False, constrained_layout=True)
    k = result["config"]["n_samples"]
    for i, (name, m) in enumerate(result["methods"].items()):
        name_label = label(name)
        color = f"C{i}"  # one colour per method in every panel
        for col, key in enumerate(("ade", "fde")):
            ax = axes[0, col]
            ax.plot(hz, m[key], label=name_label, marker=".", color=color)
            lo = [a - s for a, s in zip(m[key], m[f"{key}_std"])]
            hi = [a + s for a, s in zip(m[key], m[f"{key}_std"])]
            ax.fill_between(hz, lo, hi, alpha=0.2, color=color)
            if has_topk and m[f"topk_{key}"] is not None:
                axes[1, col].plot(hz, m[f"topk_{key}"], label=name_label, marker=".", color=color)
    for col, key in enumerate(("ADE", "FDE")):
        axes[0, col].set(title=key, xlabel="prediction horizon (s)", ylabel=f"{key} (m)")
        if has_topk:
            axes[1, col].set(title=f"top-{k} {key}", xlabel="prediction horizon (s)", ylabel=f"{key} (m)")
    for ax in axes.ravel():
        ax.grid(alpha=0.3)
        ax.legend()
    cfg = result["config"]
    fig.suptitle(f"{result['windows']:,} windows · protocol {cfg['protocol']} · {single_output(cfg)}")
    return _save(fig, path)


# ---- figures of maps, errors and examples (issue 5)
# Cyclic (0 and 360 degrees get one colour) and saturated everywhere, so no arrow fades out.
DIRECTION_CMAP = "hsv"
KIND_TITLES = {"lace": "LaCE map: most likely direction per cluster",
               "cliff": "CLiFF-map: mean of the heaviest component per location"}


def _save(fig, path: str | Path) -> Path:
    """Write the figure; returns the path written, which gains ".png" when ``path`` has no suffix
    (matplotlib appends it, and the commands report the returned path)."""
    path = Path(path)
    if not path.suffix:
        path = path.with_name(path.name + ".png")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _area(ax, bounds) -> None:
    ax.set_xlim(bounds[0], bounds[1])
    ax.set_ylim(bounds[2], bounds[3])
    ax.set_aspect("equal")
    ax.set(xlabel="x (m)", ylabel="y (m)")


def _draw_flow(ax, model, alpha: float = 1.0, length_m: float = 0.8, width: float = 0.004):
    """Unit arrows of the dominant flow, coloured by direction; returns the quiver."""
    from laced.flow import dominant_flow

    f = dominant_flow(model)
    return ax.quiver(
        f.xy[:, 0], f.xy[:, 1], np.cos(f.direction), np.sin(f.direction), np.rad2deg(f.direction),
        cmap=DIRECTION_CMAP, clim=(0, 360), angles="xy", scale_units="xy", scale=1 / length_m,
        pivot="middle", width=width, alpha=alpha,
    )


def flow_map(maps: list[tuple[str, Any]], path: str | Path, bounds=None) -> Path:
    """The most likely flow direction per cluster (LaCE) or location (CLiFF) as coloured
    arrows over the area, one panel per map (the paper's Fig. 1 upper left and Fig. 3)."""
    n = len(maps)
    fig, axes = plt.subplots(1, n, figsize=(6.2 * n + 1, 6.8), squeeze=False, constrained_layout=True)
    q = None
    for ax, (name, model) in zip(axes[0], maps):
        q = _draw_flow(ax, model)
        _area(ax, bounds or model.bounds_)
        ax.set_title(f"{KIND_TITLES.get(model.kind, model.kind)}\n{name}", fontsize=10)
        ax.grid(alpha=0.2)
    bar = fig.colorbar(q, ax=axes.ravel().tolist(), shrink=0.8, ticks=[0, 90, 180, 270, 360])
    bar.set_label("direction of motion (deg, 0 = +x, 90 = +y)")
    return _save(fig, path)


def cluster(model, index: int, path: str | Path, observations=None, max_speed_m_s: float = 3.0) -> Path:
    """One LaCE cluster in the direction-speed plane: raw histogram Gamma_R, laminar component
    Gamma_L and the observations behind them (the paper's Fig. 1)."""
    if not max_speed_m_s > 0:
        raise ValueError(f"max_speed_m_s (the top of the speed axis) must be positive, got {max_speed_m_s:g}")
    grid = model.grid
    extent = (0.0, 360.0, 0.0, grid.max_speed_m_s)
    raw = None if model.raw_ is None else model.raw_[index]
    panels = ((raw, "raw histogram $\\Gamma_R$"), (model.laminar_[index], "laminar component $\\Gamma_L$"))
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.6), constrained_layout=True, sharey=True)
    for ax, (table, title) in zip(axes, panels):
        if table is None:
            ax.text(0.5, 0.5, "not stored in this map\n(imported maps hold only $\\Gamma_L$)",
                    ha="center", va="center", transform=ax.transAxes)
        else:
            im = ax.imshow(table, origin="lower", aspect="auto", extent=extent, cmap="viridis", interpolation="nearest")
            fig.colorbar(im, ax=ax, label="probability per cell")
        ax.set_title(title)
    ax = axes[2]
    if observations is not None and len(observations):
        few = len(observations) < 500
        ax.scatter(np.rad2deg(observations.direction), observations.speed, s=16 if few else 5,
                   alpha=0.8 if few else 0.3, color="tab:blue", lw=0)
        ax.set_title(f"observations ({len(observations):,})")
    else:
        ax.text(0.5, 0.5, "no observations given\n(pass the tracks the map was built from)",
                ha="center", va="center", transform=ax.transAxes)
        ax.set_title("observations")
    for ax in axes:
        ax.set_xlim(0, 360)
        ax.set_xticks(range(0, 361, 90))
        ax.set_ylim(0, max_speed_m_s)
        ax.set_xlabel("direction (deg)")
    axes[0].set_ylabel("speed (m/s)")
    x, y = model.cluster_centers_[index]
    fig.suptitle(
        f"cluster {index} at ({x:.1f}, {y:.1f}) m: {model.n_obs_[index]:,.0f} observations in the map, "
        f"KL($\\Gamma_R$ || $\\Gamma_L$) = {model.kl_[index]:.3f} nats"
    )
    return _save(fig, path)


def kl_heatmap(model, path: str | Path, resolution_m: float = 0.2, reach_m: float = 1.0) -> Path:
    """KL(Gamma_R || Gamma_L) of the nearest cluster over the area, blank farther than
    ``reach_m`` from every used cluster (the paper's Fig. 4 left)."""
    b = model.bounds_
    _check_step("resolution_m", resolution_m, b)
    if not reach_m > 0:
        raise ValueError(f"reach_m must be positive, got {reach_m:g}")
    xs = np.arange(b.xmin, b.xmax + 1e-9, resolution_m)
    ys = np.arange(b.ymin, b.ymax + 1e-9, resolution_m)
    gx, gy = np.meshgrid(xs, ys)
    dist, idx = model.tree.query(np.column_stack([gx.ravel(), gy.ravel()]), k=1)
    kl = np.where((dist <= reach_m) & model.usable_[idx], model.kl_[idx], np.nan).reshape(gx.shape)
    fig, ax = plt.subplots(figsize=(7.5, 6.2), constrained_layout=True)
    im = ax.imshow(kl, origin="lower", extent=(xs[0], xs[-1], ys[0], ys[-1]), cmap="viridis", interpolation="nearest")
    fig.colorbar(im, ax=ax, shrink=0.85, label="KL($\\Gamma_R$ || $\\Gamma_L$) (nats); low = laminar")
    _area(ax, b)
    ax.set_title(f"laminar dominance per cluster ({model.n_clusters_} clusters)")
    return _save(fig, path)


def fde_heatmap(
    result: dict[str, Any], path: str | Path, method: str = "lace", horizon_s: float | None = None,
    bin_m: float = 1.0, min_windows: int = 3,
) -> Path:
    """Mean FDE at a horizon of the windows starting in each bin of ``bin_m`` (by the window's
    current position), from an eval run written with per-window errors (Fig. 4 right)."""
    pw = result.get("per_window")
    if pw is None:
        raise ValueError("this result has no per-window errors; write it with 'laced eval --json OUT --per-window'")
    if method not in pw["errors"]:
        raise ValueError(f"method {method!r} is not in this result (it has {', '.join(pw['errors'])})")
    hz = result["horizons_s"]
    col = len(hz) - 1 if horizon_s is None else _horizon_index(hz, horizon_s)
    xy = np.asarray(pw["xy"], dtype=float).reshape(-1, 2)
    err = np.asarray(pw["errors"][method], dtype=float)[:, col]
    ok = np.isfinite(err)
    bounds = result["config"].get("bounds") or [xy[:, 0].min(), xy[:, 0].max(), xy[:, 1].min(), xy[:, 1].max()]
    _check_step("bin_m", bin_m, bounds)
    ex = np.arange(bounds[0], bounds[1] + bin_m, bin_m)
    ey = np.arange(bounds[2], bounds[3] + bin_m, bin_m)
    total, _, _ = np.histogram2d(xy[ok, 0], xy[ok, 1], bins=(ex, ey), weights=err[ok])
    count, _, _ = np.histogram2d(xy[ok, 0], xy[ok, 1], bins=(ex, ey))
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(count >= min_windows, total / count, np.nan)
    if not np.isfinite(mean).any():
        raise ValueError(f"no {bin_m:g} m bin holds {min_windows} windows (the busiest holds {int(count.max(initial=0))}): lower --min-windows or widen --bin")
    fig, ax = plt.subplots(figsize=(7.5, 6.2), constrained_layout=True)
    im = ax.imshow(mean.T, origin="lower", extent=(ex[0], ex[-1], ey[0], ey[-1]), cmap="magma_r", interpolation="nearest")
    fig.colorbar(im, ax=ax, shrink=0.85, label=f"mean FDE at {hz[col]:g} s (m)")
    _area(ax, bounds)
    ax.set_title(
        f"{label(method)}: FDE at {hz[col]:g} s by start position, {bin_m:g} m bins\n"
        f"{int(ok.sum()):,} windows, bins with at least {min_windows} shown · protocol {result['config']['protocol']}",
        fontsize=10,
    )
    return _save(fig, path)


def _horizon_index(horizons: list[float], horizon_s: float) -> int:
    i = int(np.argmin(np.abs(np.asarray(horizons) - horizon_s)))
    if abs(horizons[i] - horizon_s) > 1e-6:
        raise ValueError(f"horizon {horizon_s:g} s is not in this result (it has {horizons[0]:g}..{horizons[-1]:g} s)")
    return i


def examples(windows, predictions: dict[str, Any], maps: dict[str, Any], path: str | Path, margin_m: float = 2.0) -> Path:
    """Observed track (green), ground truth (red) and the samples of each method shaded by rank
    (darkest = most likely) over that method's map (the paper's Fig. 6 and 7); one row per
    window, one column per method."""
    rows, cols = len(windows), len(predictions)
    fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 4.4 * rows), squeeze=False, constrained_layout=True)
    backdrop = {"lace": "lace", "cliff": "cliff"}
    fallback = next(iter(maps.values()), None)
    for r in range(rows):
        hist, fut = windows.history[r], windows.future[r]
        now = hist[-1:]
        for c, (name, pred) in enumerate(predictions.items()):
            ax = axes[r, c]
            pos = pred.positions[r]
            order = np.argsort(-pred.log_prob[r])
            pts = np.vstack([hist, fut, pos.reshape(-1, 2)])
            pts = pts[np.isfinite(pts).all(axis=1)]
            lo, hi = pts.min(axis=0) - margin_m, pts.max(axis=0) + margin_m
            model = maps.get(backdrop.get(name, ""), fallback)
            if model is not None:
                _draw_flow(ax, model, alpha=0.35, length_m=0.6, width=0.006)
            shades = plt.cm.Blues(np.linspace(0.95, 0.35, len(order)))
            for rank in range(len(order) - 1, -1, -1):
                line = np.vstack([now, pos[order[rank]]])
                ax.plot(line[:, 0], line[:, 1], color=shades[rank], lw=2.4 if rank == 0 else 1.2,
                        zorder=4 if rank == 0 else 3, label="most likely sample" if rank == 0 else None)
            if len(order) > 1:
                ax.plot([], [], color=shades[-1], lw=1.2, label="other samples (lighter = less likely)")
            ax.plot(hist[:, 0], hist[:, 1], color="tab:green", lw=2.4, marker=".", zorder=5, label="observed")
            truth = np.vstack([now, fut])
            ax.plot(truth[:, 0], truth[:, 1], color="tab:red", lw=2.0, zorder=5, label="ground truth")
            ax.plot(*now[0], marker="o", color="black", ms=4, zorder=6)
            best = pos[order[0]]
            fde = float(np.linalg.norm(best[-1] - fut[-1]))
            half = float((hi - lo).max()) / 2
            mid = (lo + hi) / 2
            _area(ax, (mid[0] - half, mid[0] + half, mid[1] - half, mid[1] + half))
            ax.set_title(
                f"{label(name)} · person {windows.person[r]}: most likely FDE {fde:.1f} m at "
                f"{len(fut) * windows.dt_s:g} s", fontsize=9,
            )
            ax.grid(alpha=0.2)
    # The legend goes where it has every entry: the first method with several samples.
    sampled = [c for c, p in enumerate(predictions.values()) if p.n_samples > 1]
    axes[0, sampled[0] if sampled else 0].legend(loc="best", fontsize=8, framealpha=0.85)
    return _save(fig, path)
