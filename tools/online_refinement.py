"""The README's online-refinement table: a map of hour 9 of atc-1024, refined while hours 10-20
stream through the daemon's pipeline, against the frozen hour-9 map and against maps rebuilt in
batch from all data seen so far.

    python tools/online_refinement.py [--atc ../shared/data/atc-1024] [--json OUT.json]

Data: every atc-1024 file (train and test) of each hour, as 1 Hz track frames (tools/csv_to_mcap
framing). Nothing is tuned: the daemon's defaults (K = 500 over the data's extent, 5 samples,
their single output scored as `laced replay` scores it, 20 s horizon, growth radius 2 m, batches
of 200 observations).
Every prediction is scored at 20 s against where that person was observed (replay scoring);
rows group predictions by the hour they were made in.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from laced.build import BuildOptions, build_lace_map
from laced.config import Config
from laced.datasets import load_tracks
from laced.framing import frames_from_tracks
from laced.mcaplog import LogContents, LoggedFrame
from laced.metrics import ade_fde
from laced.replay import ReplayLog, replay
from toolargs import json_output

DEFAULT_ATC = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "atc-1024"
HOURS = range(10, 21)


def hour_files(atc: Path, hours) -> list[Path]:
    return sorted(p for h in hours for p in atc.glob(f"atc-1024-{h}_*.csv"))


def as_log(files: list[Path], name: str) -> ReplayLog:
    frames = [LoggedFrame("atc", i, 0, f) for i, f in enumerate(frames_from_tracks(load_tracks(files), 1.0))]
    return ReplayLog([Path(name)], frames, LogContents({}, {}))


def local_hour(t: np.ndarray) -> np.ndarray:
    # ATC times are unix seconds; the mall is in Japan (UTC+9).
    return ((t // 3600 + 9) % 24).astype(int)


def by_hour(out, method: str) -> dict[int, tuple[float, float, int]]:
    r = out.result
    err = r.methods[method].errors[0]  # (W, T)
    hours = local_hour(r.windows.t_now)
    rows = {}
    for h in np.unique(hours):
        e = err[hours == h]
        ade, fde, n = ade_fde(e)
        rows[int(h)] = (float(ade[-1]), float(fde[-1]), int(len(e)))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--atc", type=Path, default=DEFAULT_ATC,
                    help="folder of the atc-1024 CSVs, hours 9-20 (default: ../shared/data/atc-1024)")
    ap.add_argument("--json", type=json_output, help="also write the table's figures (ADE, FDE in m; predictions) here")
    args = ap.parse_args()
    # Checked before the minutes of work: a missing folder was a DataError traceback (--json's
    # folder is checked as it is read).
    missing = [h for h in (9, *HOURS) if not hour_files(args.atc, [h])]
    if missing:
        ap.error(f"{args.atc}: no atc-1024 files of hours {', '.join(map(str, missing))} (atc-1024-H_*.csv)")
    t0 = time.time()
    config = Config()
    opts = BuildOptions(clusters=500)
    stream = as_log(hour_files(args.atc, HOURS), "atc-1024 hours 10-20")
    print(f"{len(stream.frames):,} frames of hours 10-20 ({time.time() - t0:.0f} s)", flush=True)

    hour9 = build_lace_map(hour_files(args.atc, [9]), opts)
    frozen = replay(stream, {"lace": hour9}, config, learn=False)
    print(f"frozen done ({time.time() - t0:.0f} s)", flush=True)
    online_map = build_lace_map(hour_files(args.atc, [9]), opts)
    online = replay(stream, {"lace": online_map}, config, learn=True)
    print(f"online done: map v{online.map_version_start} -> v{online.map_version_end}, "
          f"{online_map.n_clusters_} clusters ({time.time() - t0:.0f} s)", flush=True)
    rows = {"cvm": by_hour(frozen, "cvm"), "frozen": by_hour(frozen, "lace"), "online": by_hour(online, "lace"), "batch": {}}
    for h in HOURS:
        seen = build_lace_map(hour_files(args.atc, range(9, h)), opts)
        part = replay(as_log(hour_files(args.atc, [h]), f"hour {h}"), {"lace": seen}, config, learn=False, baseline=False)
        rows["batch"].update({k: v for k, v in by_hour(part, "lace").items() if k == h})
        print(f"batch hour {h} done ({time.time() - t0:.0f} s)", flush=True)

    late = [h for h in HOURS if h >= 15]

    def pooled(kind: str, hours) -> tuple[float, float, int]:
        vals = [rows[kind][h] for h in hours if h in rows[kind]]
        n = sum(v[2] for v in vals)
        return (sum(v[0] * v[2] for v in vals) / n, sum(v[1] * v[2] for v in vals) / n, n)

    print("\n| hours | predictions | CVM | hour-9 map, frozen | hour-9 map, refined online | rebuilt from all data seen |")
    print("|---|---|---|---|---|---|")
    for label, hs in [*((str(h), [h]) for h in HOURS), ("15-20", late), ("10-20", list(HOURS))]:
        cells = [pooled(k, hs) for k in ("cvm", "frozen", "online", "batch")]
        print(f"| {label} | {cells[1][2]:,} | " + " | ".join(f"{a:.2f} / {f:.2f}" for a, f, _ in cells) + " |")
    print(f"\nonline map: v{online.map_version_start} -> v{online.map_version_end}, {online_map.n_clusters_} clusters "
          f"(hour-9 map {hour9.n_clusters_}); {time.time() - t0:.0f} s")
    if args.json:
        args.json.write_text(json.dumps({k: {str(h): v for h, v in r.items()} for k, r in rows.items()}, indent=1))


if __name__ == "__main__":
    main()
