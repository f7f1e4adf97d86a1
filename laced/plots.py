"""Figures (matplotlib, Agg backend, PNG). Plotting only: inputs are results and maps."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from laced.report import label  # noqa: E402


def curves(result: dict[str, Any], path: str | Path, topk: bool = True) -> Path:
    """ADE and FDE (and top-k, where a method has it) against horizon, one line per method."""
    hz = result["horizons_s"]
    has_topk = topk and any(m["topk_ade"] is not None for m in result["methods"].values())
    rows = 2 if has_topk else 1
    fig, axes = plt.subplots(rows, 2, figsize=(10, 4 * rows), squeeze=False, constrained_layout=True)
    k = result["config"]["n_samples"]
    for name, m in result["methods"].items():
        name_label = label(name)
        for col, key in enumerate(("ade", "fde")):
            ax = axes[0, col]
            ax.plot(hz, m[key], label=name_label, marker=".")
            lo = [a - s for a, s in zip(m[key], m[f"{key}_std"])]
            hi = [a + s for a, s in zip(m[key], m[f"{key}_std"])]
            ax.fill_between(hz, lo, hi, alpha=0.2)
            if has_topk and m[f"topk_{key}"] is not None:
                axes[1, col].plot(hz, m[f"topk_{key}"], label=name_label, marker=".")
    for col, key in enumerate(("ADE", "FDE")):
        axes[0, col].set(title=key, xlabel="prediction horizon (s)", ylabel=f"{key} (m)")
        if has_topk:
            axes[1, col].set(title=f"top-{k} {key}", xlabel="prediction horizon (s)", ylabel=f"{key} (m)")
    for ax in axes.ravel():
        ax.grid(alpha=0.3)
        ax.legend()
    cfg = result["config"]
    fig.suptitle(f"{result['windows']:,} windows · protocol {cfg['protocol']} · {cfg['select']} of {k}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
