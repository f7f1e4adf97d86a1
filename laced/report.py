"""Terminal text of results: evaluation tables (from the JSON shape of `EvalResult.to_json`) and
map summaries (from a map's ``summary()``)."""

from __future__ import annotations

import math
from datetime import datetime, timezone
from typing import Any

from rich.console import Group
from rich import box
from rich.table import Table
from rich.text import Text

LABELS = {"cvm": "CVM", "lace": "LaCE-LHMP", "cliff": "CLiFF-LHMP"}


def label(name: str) -> str:
    return LABELS.get(name, name)


def _pm(mean: float | None, std: float | None) -> str:
    if mean is None:
        return "-"
    return f"{mean:.3f}±{std:.3f}" if std else f"{mean:.3f}"


def _num(v: float | None, digits: int = 3) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def _ratio(a: float | None, b: float | None) -> str:
    return "-" if a is None or not b else f"{a / b:.3f}"


def single_output(cfg: dict[str, Any]) -> str:
    """How the single output was chosen, e.g. "weighted of 20": from the samples drawn for it,
    which are more than the k of top-k when select_samples says so."""
    return f"{cfg['select']} of {max(cfg['n_samples'], cfg.get('select_samples') or 0)}"


def report_horizons(n: int) -> list[int]:
    """Indices of the horizons shown in the curve table: 1 step, quarters of the horizon."""
    return sorted({0, max(0, n // 4 - 1), max(0, n // 2 - 1), max(0, 3 * n // 4 - 1), n - 1})


def eval_table(result: dict[str, Any]) -> Group:
    """A Table I-like summary at the full horizon and ADE / FDE at a few horizons."""
    hz = result["horizons_s"]
    cfg = result["config"]
    last = len(hz) - 1
    k = cfg["n_samples"]
    paper = cfg["protocol"] == "paper"
    title = (
        f"{result['windows']:,} windows, {result['persons']:,} persons · protocol {cfg['protocol']} · "
        f"{single_output(cfg)} · seeds {','.join(map(str, cfg['seeds']))}"
    )
    main = Table(
        title=f"{title}\nat {hz[last]:g} s, metres, mean±std over seeds; top-k: best of k = {k}",
        title_justify="left", box=box.SIMPLE_HEAD,
    )
    for col in ("method", "ADE", "FDE", "top-k\nADE", "top-k\nFDE", "ADE/FDE\n÷ CVM"):
        main.add_column(col, justify="left" if col == "method" else "right", no_wrap=True)
    if paper:
        main.add_column("scored", justify="right", no_wrap=True)
    ref = result["methods"].get("cvm")
    for name, m in result["methods"].items():
        row = [label(name), _pm(m["ade"][last], m["ade_std"][last]), _pm(m["fde"][last], m["fde_std"][last])]
        row += [_num((m["topk_ade"] or [None] * len(hz))[last]), _num((m["topk_fde"] or [None] * len(hz))[last])]
        row.append(
            "-" if ref is None else f"{_ratio(m['ade'][last], ref['ade'][last])}/{_ratio(m['fde'][last], ref['fde'][last])}"
        )
        if paper:
            row.append(f"{m['scored_windows'][last]:,}")
        main.add_row(*row)

    curve = Table(title="ADE/FDE (m) against horizon", title_justify="left", box=box.SIMPLE_HEAD)
    curve.add_column("method", no_wrap=True)
    cols = report_horizons(len(hz))
    for i in cols:
        curve.add_column(f"{hz[i]:g} s", justify="right", no_wrap=True)
    for name, m in result["methods"].items():
        curve.add_row(label(name), *(f"{_num(m['ade'][i], 2)}/{_num(m['fde'][i], 2)}" for i in cols))
    return Group(main, *coverage_line(result), curve)


def coverage_line(result: dict[str, Any]) -> list[Text]:
    """How many windows start on each method's map: a map of another place (or of part of this
    one) leaves most of them to CVM steps, which the table alone does not show."""
    on = {name: m["on_map_start"] for name, m in result["methods"].items() if m.get("on_map_start") is not None}
    if not on:
        return []
    radius = result["config"].get("radius_m")
    # A CLiFF-map has grid locations, not cluster centres.
    near = " or ".join(w for k, w in (("lace", "a centre"), ("cliff", "a CLiFF location")) if k in on) or "the map"
    reach = f"within {radius:g} m of {near}" if radius is not None else "within reach"
    return [Text(
        f"windows starting on the map ({reach}; off it a method steps as CVM): "
        + ", ".join(f"{label(name)} {100 * v:.0f} %" for name, v in on.items()),
        style="dim",
    )]


# ---- the paper's Table I under several protocols (issue 5)
def runs_of(data: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """The eval runs in a result file by protocol: one run, or {"protocols": {name: run}}."""
    if "protocols" in data:
        return dict(data["protocols"])
    return {data["config"]["protocol"]: data}


def comparison_table(runs: dict[str, dict[str, Any]]) -> Table:
    """Table I of the paper: per protocol and method, ADE / FDE (mean±std over seeds) and top-k
    ADE / FDE at the full horizon."""
    first = next(iter(runs.values()))
    hz = first["horizons_s"][-1]
    k = first["config"]["n_samples"]
    table = Table(
        title=f"Table I: at {hz:g} s, metres; {single_output(first['config'])}, top-k: best of {k}",
        title_justify="left", box=box.SIMPLE_HEAD,
    )
    for col in ("protocol", "method", "ADE / FDE", "top-k ADE / FDE", "scored"):
        table.add_column(col, justify="left" if col in ("protocol", "method") else "right", no_wrap=True)
    for protocol, run in runs.items():
        for i, (name, m) in enumerate(run["methods"].items()):
            scored = m["scored_windows"][-1] if "scored_windows" in m else run["windows"]
            table.add_row(
                protocol if i == 0 else "",
                label(name),
                f"{_pm(m['ade'][-1], m['ade_std'][-1])} / {_pm(m['fde'][-1], m['fde_std'][-1])}",
                "-" if m["topk_ade"] is None else f"{_num(m['topk_ade'][-1])} / {_num(m['topk_fde'][-1])}",
                f"{scored:,}",
                end_section=i == len(run["methods"]) - 1,
            )
    return table


# ---- laced info
def summary_lines(summary: dict[str, Any]) -> list[str]:
    """``key: value`` lines of a map summary, values written for a reader (units, separators,
    UTC times); `laced info --json` gives the raw numbers."""
    return [f"{key}: {_summary_value(key, value)}" for key, value in summary.items()]


def _param(value: Any) -> str:
    if isinstance(value, (list, tuple)):
        return ",".join(map(_param, value))
    return f"{value:g}" if isinstance(value, float) else str(value)


def _summary_value(key: str, value: Any) -> str:
    if key == "bounds_m":
        x0, x1, y0, y1 = value
        return f"x {x0:g}..{x1:g} m, y {y0:g}..{y1:g} m ({x1 - x0:g} x {y1 - y0:g} m)"
    if key == "time_span_s":
        t0, t1 = value
        if not (math.isfinite(t0) and math.isfinite(t1)):
            return "unknown (the source files do not say)"
        start, end = (datetime.fromtimestamp(t, timezone.utc) for t in (t0, t1))
        end_text = end.strftime("%H:%M:%S" if end.date() == start.date() else "%Y-%m-%d %H:%M:%S")
        return f"{start:%Y-%m-%d %H:%M:%S} .. {end_text} UTC ({(t1 - t0) / 3600:.1f} h)"
    if key == "growth_pool":
        return (f"{value['observations']:,} observations pooled beyond the map, in {value['file']} "
                "(laced serve --map and laced replay --map --learn pool them again)")
    if isinstance(value, dict) and key == "params":
        # As a constructor takes them (LaceMap(n_clusters=500, ...)), not as a Python dict.
        return ", ".join(f"{k}={'unset' if v is None else _param(v)}" for k, v in value.items())
    if isinstance(value, dict):
        return ", ".join(f"{k} {_summary_value(k, v)}" for k, v in value.items())
    if isinstance(value, bool):
        return str(value)
    if isinstance(value, int):
        return f"{value:,}"
    if isinstance(value, float):
        return f"{value:.4g}" if abs(value) < 1e4 else f"{value:,.0f}"
    if isinstance(value, list) and key == "sources":
        return ", ".join(map(str, value)) or "-"
    return str(value)
