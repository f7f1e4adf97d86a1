"""Ablation and final tables of laced's LaCE-LHMP settings beyond the paper (README, "Beyond the paper").

    python tools/ablation.py validation [--atc DIR] [--json OUT]   # tuning figures (map hours only)
    python tools/ablation.py test [--atc DIR] [--json OUT]         # hours 15-20, once, at the end
    python tools/ablation.py thor [--thor DIR] [--json OUT]        # THOR-MAGNI check

validation: two folds carved out of the reference benchmark's map hours 9-14 of atc-1024: map
  9-12 / score 13-14 and map 11-14 / score 9-10 (all files of those hours, middle area), windows
  of both folds pooled. Figures are ratios to CVM on the same windows; the paired difference to
  the default row is over windows (seed-averaged), with its standard error.
test: the reference benchmark (map 9-14, score 15-20) for CVM, the paper preset and the defaults,
  with the paired difference to CVM and its standard error.
thor: each THOR-MAGNI scenario split by time (map: the first two thirds of its time span,
  score: the last third), resampled to 1 s (the paper's protocol) and at its own 0.4 s.
All use the library's evaluation (the numbers `laced eval` prints), 3 seeds, 5 samples for top-k.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from laced.datasets import load_tracks
from laced.evaluation import EvalConfig, evaluate, prepare_windows
from laced.geometry import Bounds
from laced.lace_map import LaceMap
from laced.methods import PRESETS, MethodOptions, make_predictors
from laced.observations import Observations
from laced.tracks import Tracks, resample
from toolargs import json_output

MIDDLE = Bounds(-25.0, 0.0, -10.0, 15.0)
SHARED = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
DEFAULT = PRESETS["default"]
PAPER = PRESETS["paper"]
MAP_FIELDS = ("n_clusters", "sigma_direction_deg", "sigma_speed_m_s")


@dataclass(frozen=True)
class Row:
    name: str
    opts: MethodOptions
    map_params: dict = field(default_factory=dict)


def validation_rows() -> list[Row]:
    d = DEFAULT
    build_up = PAPER
    rows = [Row("paper: most likely of 5", PAPER)]
    for name, change in [
        ("+ observed speed = length of mean velocity", {"speed_estimate": "velocity"}),
        ("+ standing below 0.5 m/s", {"stand_speed_m_s": 0.5}),
        ("+ beta = 0.3 * 10^KL", {"beta_scale": 0.3}),
        ("+ turn rate carried on (half-life 0.6 s)", {"turn_half_life_s": 0.6}),
        ("+ weighted mean of 20 (T = 30 nats): default", {"select": "weighted", "select_samples": 20}),
    ]:
        build_up = replace(build_up, **change)
        rows.append(Row(name, build_up))
    variants = [
        ("select most likely of 5", {"select": "most-likely", "select_samples": None}),
        ("select most likely of 20", {"select": "most-likely"}),
        ("select per-horizon of 5", {"select": "per-horizon", "select_samples": None}),
        ("select mean of 5", {"select": "mean", "select_samples": None}),
        ("select mean of 20", {"select": "mean"}),
        ("select weighted of 5", {"select_samples": None}),
        ("select weighted of 50", {"select_samples": 50}),
        ("select weighted T = 10", {"select_temperature": 10.0}),
        ("select weighted T = 100", {"select_temperature": 100.0}),
        ("select geometric median of 20", {"select": "median"}),
        ("select end-point mode of 20", {"select": "mode"}),
        ("speed estimate: mean speed (paper)", {"speed_estimate": "speeds"}),
        ("no standing", {"stand_speed_m_s": 0.0}),
        ("standing below 0.4 m/s", {"stand_speed_m_s": 0.4}),
        ("standing below 0.6 m/s", {"stand_speed_m_s": 0.6}),
        ("beta = 0.2 * 10^KL", {"beta_scale": 0.2}),
        ("beta = 0.5 * 10^KL", {"beta_scale": 0.5}),
        ("beta = 10^KL (paper)", {"beta_scale": 1.0}),
        ("r_s = 0.7 m", {"radius_m": 0.7}),
        ("r_s = 1.5 m", {"radius_m": 1.5}),
        ("no turn carried on", {"turn_half_life_s": None}),
        ("turn half-life 1.5 s", {"turn_half_life_s": 1.5}),
        ("speed model: relax to map speed, tau 20 s", {"speed_relax_s": 20.0}),
        ("speed model: relax to map speed, tau 5 s", {"speed_relax_s": 5.0}),
        ("no map (all steps off the map): CVM + the above", {"radius_m": 1e-9}),
    ]
    rows += [Row(name, replace(d, **change)) for name, change in variants]
    rows += [
        Row(f"map {name}", d, {key: value})
        for name, key, value in [
            ("K = 250", "n_clusters", 250),
            ("K = 1000", "n_clusters", 1000),
            ("sigma_w = 10 deg", "sigma_direction_deg", 10.0),
            ("sigma_w = 25 deg", "sigma_direction_deg", 25.0),
            ("sigma_v = 0.2 m/s", "sigma_speed_m_s", 0.2),
            ("sigma_v = 0.5 m/s", "sigma_speed_m_s", 0.5),
        ]
    ]
    return rows


def atc_files(atc: Path, hours) -> list[Path]:
    files = sorted(f for h in hours for f in atc.glob(f"atc-1024-{h}_*.csv"))
    if not files:
        raise SystemExit(f"no atc-1024 files of hours {list(hours)} in {atc}")
    return files


def fit_map(tracks: Tracks, dt_s: float, max_gap_s: float, bounds: Bounds | None, **params) -> LaceMap:
    obs = Observations.from_segments(resample(tracks, dt_s, max_gap_s))
    k = params.pop("n_clusters", 500)
    return LaceMap(k, dt_s=dt_s, bounds=None if bounds is None else tuple(bounds), random_state=0, **params).fit(obs)


def eval_config(opts: MethodOptions, horizon: int, seeds: int) -> EvalConfig:
    return EvalConfig(
        3, horizon, 5, tuple(range(seeds)), opts.select, "full",
        select_samples=opts.select_samples, select_temperature=opts.select_temperature,
    )


def window_errors(lace_map: LaceMap, windows, opts: MethodOptions, horizon: int, seeds: int, method: str = "lace"):
    """Per-window ADE and FDE at the full horizon (seed means), top-k ADE there, ADE(h) curve."""
    cfg = eval_config(opts, horizon, seeds)
    r = evaluate(make_predictors([method], {"lace": lace_map}, opts), windows, cfg).methods[method]
    err = r.errors.mean(axis=0)  # (W, T), mean over seeds
    topk = None if r.topk_ade is None else float(r.topk_ade[:, -1].mean())
    return {"ade": err.mean(axis=1), "fde": err[:, -1], "topk_ade": topk, "curve": r.ade.mean(axis=0),
            "topk_fde": None if r.topk_fde is None else float(r.topk_fde[:, -1].mean())}


def validation(args) -> dict:
    folds = [([9, 10, 11, 12], [13, 14]), ([11, 12, 13, 14], [9, 10])]
    data = []
    for map_hours, val_hours in folds:
        map_tracks = load_tracks(atc_files(args.atc, map_hours))
        windows = prepare_windows(resample(load_tracks(atc_files(args.atc, val_hours))), eval_config(DEFAULT, 20, 1), MIDDLE)
        cvm = window_errors(None, windows, DEFAULT, 20, 1, "cvm")
        data.append((map_tracks, windows, cvm))
    maps: dict[tuple, list[LaceMap]] = {}
    results = []
    for row in validation_rows():
        key = tuple(sorted(row.map_params.items()))
        if key not in maps:
            maps[key] = [fit_map(t, 1.0, 1.5, MIDDLE, **row.map_params) for t, _, _ in data]
        per_fold = [window_errors(m, w, row.opts, 20, args.seeds) for m, (_, w, _) in zip(maps[key], data)]
        results.append((row, per_fold))
        print(f"  {row.name}", flush=True)
    cvm_ade = np.concatenate([c["ade"] for _, _, c in data])
    cvm_fde = np.concatenate([c["fde"] for _, _, c in data])
    cvm_curves = [c["curve"] for _, _, c in data]
    n = np.array([len(w) for _, w, _ in data])
    ref = next(pf for row, pf in results if row.name.endswith(": default"))
    ref_ade = np.concatenate([f["ade"] for f in ref])
    ref_fde = np.concatenate([f["fde"] for f in ref])
    table = []
    for row, pf in results:
        ade = np.concatenate([f["ade"] for f in pf])
        fde = np.concatenate([f["fde"] for f in pf])
        topk = float(np.sum([f["topk_ade"] * k for f, k in zip(pf, n)]) / n.sum())
        worst = max(float(np.max(f["curve"] / c)) for f, c in zip(pf, cvm_curves))
        d_ade = ade - ref_ade
        d_fde = fde - ref_fde
        table.append({
            "row": row.name,
            "ade_ratio": ade.mean() / cvm_ade.mean(),
            "fde_ratio": fde.mean() / cvm_fde.mean(),
            "topk_ade_ratio": topk / cvm_ade.mean(),
            "worst_horizon_ratio": worst,
            "d_ade_vs_default": d_ade.mean(), "d_ade_se": d_ade.std(ddof=1) / np.sqrt(len(d_ade)),
            "d_fde_vs_default": d_fde.mean(), "d_fde_se": d_fde.std(ddof=1) / np.sqrt(len(d_fde)),
        })
    print(f"\nvalidation: {int(n.sum())} windows ({n[0]} of hours 13-14 on a 9-12 map, {n[1]} of hours 9-10 on an 11-14 map); "
          f"CVM ADE@20 {cvm_ade.mean():.3f} m, FDE@20 {cvm_fde.mean():.3f} m\n")
    print("| configuration | ADE@20 / CVM | FDE@20 / CVM | top-5 ADE@20 / CVM | worst ADE(h) / CVM | ΔADE@20 vs default (m) | ΔFDE@20 vs default (m) |")
    print("|---|---|---|---|---|---|---|")
    for t in table:
        print(f"| {t['row']} | {t['ade_ratio']:.3f} | {t['fde_ratio']:.3f} | {t['topk_ade_ratio']:.3f} | {t['worst_horizon_ratio']:.3f} "
              f"| {t['d_ade_vs_default']:+.3f} ± {t['d_ade_se']:.3f} | {t['d_fde_vs_default']:+.3f} ± {t['d_fde_se']:.3f} |")
    return {"windows": n.tolist(), "cvm_ade": cvm_ade.mean(), "cvm_fde": cvm_fde.mean(), "rows": table}


def compare(lace_map: LaceMap, windows, horizon: int, seeds: int, label: str) -> list[dict]:
    """CVM, the paper preset and the defaults on the same windows, with paired differences to CVM;
    "worst" is the largest ADE(h) / CVM over the horizons from 1 s."""
    from_1s = np.arange(1, horizon + 1) * windows.dt_s >= 1.0 - 1e-9
    cvm = window_errors(lace_map, windows, DEFAULT, horizon, 1, "cvm")
    out = [{"method": "CVM", "ade": cvm["ade"].mean(), "fde": cvm["fde"].mean(), "curve": cvm["curve"].tolist()}]
    for name, opts in [("LaCE-LHMP, paper preset (most likely of 5)", PAPER), ("LaCE-LHMP, laced defaults", DEFAULT)]:
        r = window_errors(lace_map, windows, opts, horizon, seeds)
        d_ade = r["ade"] - cvm["ade"]
        d_fde = r["fde"] - cvm["fde"]
        se = lambda d: float(d.std(ddof=1) / np.sqrt(len(d)))  # noqa: E731
        out.append({
            "method": name, "ade": r["ade"].mean(), "fde": r["fde"].mean(),
            "topk_ade": r["topk_ade"], "topk_fde": r["topk_fde"],
            "d_ade": d_ade.mean(), "d_ade_se": se(d_ade), "d_fde": d_fde.mean(), "d_fde_se": se(d_fde),
            "worst_horizon_ratio": float(np.max((r["curve"] / cvm["curve"])[from_1s])),
            "ade_1_step_ratio": float(r["curve"][0] / cvm["curve"][0]),
            "curve": r["curve"].tolist(),
        })
    print(f"\n{label}: {len(windows)} windows of {windows.n_persons} persons\n")
    print("| method | ADE@H | FDE@H | top-5 ADE / FDE@H | ADE / FDE vs CVM | ΔADE vs CVM | ΔFDE vs CVM | worst ADE(h >= 1 s) / CVM | ADE(1 step) / CVM |")
    print("|---|---|---|---|---|---|---|---|---|")
    c = out[0]
    print(f"| CVM | {c['ade']:.3f} | {c['fde']:.3f} | - | 1 / 1 | - | - | 1 | 1 |")
    for r in out[1:]:
        print(f"| {r['method']} | {r['ade']:.3f} | {r['fde']:.3f} | {r['topk_ade']:.3f} / {r['topk_fde']:.3f} "
              f"| {r['ade'] / c['ade']:.3f} / {r['fde'] / c['fde']:.3f} | {r['d_ade']:+.3f} ± {r['d_ade_se']:.3f} "
              f"| {r['d_fde']:+.3f} ± {r['d_fde_se']:.3f} | {r['worst_horizon_ratio']:.3f} | {r['ade_1_step_ratio']:.3f} |")
    return out


def test(args) -> dict:
    lace_map = fit_map(load_tracks(atc_files(args.atc, range(9, 15))), 1.0, 1.5, MIDDLE)
    windows = prepare_windows(resample(load_tracks(atc_files(args.atc, range(15, 21)))), eval_config(DEFAULT, 20, 1), MIDDLE)
    return {"atc_15_20": compare(lace_map, windows, 20, args.seeds, "reference benchmark (map 9-14, scored on 15-20), H = 20 s")}


def thor(args) -> dict:
    out = {}
    for scenario in ("A", "B"):
        tracks = load_tracks([args.thor / f"magni-{scenario}.csv"])
        cut = tracks.t.min() + (tracks.t.max() - tracks.t.min()) * 2.0 / 3.0
        early = tracks.t < cut
        part = lambda m: Tracks(tracks.t[m], tracks.person[m], tracks.xy[m])  # noqa: E731
        for dt_s, horizon in ((1.0, 20), (0.4, 50)):
            max_gap = 1.5 * dt_s
            lace_map = fit_map(part(early), dt_s, max_gap, None)
            cfg = eval_config(DEFAULT, horizon, 1)
            windows = prepare_windows(resample(part(~early), dt_s, max_gap), cfg, None)
            label = f"THOR-MAGNI {scenario}, dt = {dt_s:g} s, H = {horizon} steps ({horizon * dt_s:g} s)"
            out[f"{scenario}_{dt_s:g}"] = compare(lace_map, windows, horizon, args.seeds, label)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("part", choices=["validation", "test", "thor"])
    ap.add_argument("--atc", type=Path, default=SHARED / "atc-1024",
                    help="folder of the atc-1024 CSVs (validation, test; default: ../shared/data/atc-1024)")
    ap.add_argument("--thor", type=Path, default=SHARED / "thor-magni",
                    help="folder of magni-A.csv and magni-B.csv (thor; default: ../shared/data/thor-magni)")
    ap.add_argument("--seeds", type=int, default=3, help="random seeds each LaCE-LHMP figure is averaged over (default: 3)")
    ap.add_argument("--json", type=json_output, help="also write the figures here (ADE, FDE in m)")
    args = ap.parse_args()
    # Checked before the work: --seeds 0 failed at the end, a missing THOR-MAGNI file with a
    # DataError traceback (--json's folder is checked as it is read).
    if args.seeds < 1:
        ap.error(f"--seeds must be at least 1, got {args.seeds}")
    if args.part == "thor":
        missing = [f.name for f in (args.thor / "magni-A.csv", args.thor / "magni-B.csv") if not f.is_file()]
        if missing:
            ap.error(f"{args.thor}: no {' or '.join(missing)}")
    else:
        hours = range(9, 15) if args.part == "validation" else range(9, 21)
        missing = [h for h in hours if not any(args.atc.glob(f"atc-1024-{h}_*.csv"))]
        if missing:
            ap.error(f"{args.atc}: no atc-1024 files of hours {', '.join(map(str, missing))} (atc-1024-H_*.csv)")
    result = {"validation": validation, "test": test, "thor": thor}[args.part](args)
    if args.json:
        args.json.write_text(json.dumps(result, indent=1, default=float) + "\n")


if __name__ == "__main__":
    main()
