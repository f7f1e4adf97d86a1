"""Performance figures of laced, printed as JSON (not a timed test: these machines are noisy).

    python tools/bench.py [--json OUT.json] [--atc ../shared/data/atc-1024] [--repeat 5]

Data: every atc-1024 file, middle area (-25,0,-10,15), when ../shared is present; otherwise the
bundled sample (said in the output as "data"). Targets on the 2-core development machine:
build_s <= 5 (K = 500, 131,611 observations, clustering included), load_s <= 0.05,
predict_1000x5x20_s <= 0.05, partial_fit_obs_per_s >= 200k (batches of 1000). Also measured:
predict_select_1000x20x20_s (the default single output: 20 samples and their weighted mean) and
predict_paper_1000x5x20_s (the paper's settings: every person simulated, none standing).
CLiFF-map (issue 5): cliff_build_s, the 1 m grid of the same area and observations (mean shift
and EM included; target: seconds), and cliff_predict_1000x5x20_s.

Daemon figures (``daemon``; skip with --no-daemon): `laced serve` as a second process on a free
loopback port (bundled default map, learning and recording on, 5 samples, 20 s horizon), fed by
this process over Zenoh with synthetic walkers inside the map's area. Targets: end-to-end
latency from track put to prediction received with 50 persons per frame at 10 Hz p50 <= 5 ms,
p99 <= 20 ms; 200 persons at 10 Hz for 60 s with no frame dropped, the daemon under one core
(cpu_percent < 100) and refinement keeping up (observations learned ~ observations made).
Each load runs against a fresh daemon; latency_50_persons_msgpack repeats the 50-person load in
msgpack (tracks and predictions; the targets are read on the JSON default). Each run also
prints cpu_probe_us_p10_p50_p90, a fixed pure-Python loop timed in this process
before each put: shared machines run it at two speeds, and the latency follows.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from laced import mapfile
from laced.build import observations_from_files
from laced.geometry import Bounds
from laced.lace_map import LaceMap
from laced.predictors import History, LacePredictor
from laced.predictors.lace import PAPER_SETTINGS
from laced.selection import DEFAULT_SELECT, DEFAULT_SELECT_SAMPLES, select
from laced.resources import sample_tracks
from laced.tracks import resample
from laced.datasets import load_tracks
from laced.windows import cut_windows
from toolargs import json_output

MIDDLE = Bounds(-25.0, 0.0, -10.0, 15.0)
DEFAULT_ATC = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "atc-1024"


def timed(fn, repeat: int) -> tuple[float, object]:
    """Median wall time of ``repeat`` runs and the last result."""
    times, out = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", type=json_output, help="also write the figures to this file")
    ap.add_argument("--atc", type=Path, default=DEFAULT_ATC,
                    help="folder of the atc-1024 CSVs (default: ../shared/data/atc-1024; absent: the bundled sample)")
    ap.add_argument("--repeat", type=int, default=5, help="runs of each timing, the median reported (builds: half as many)")
    ap.add_argument("--daemon", action=argparse.BooleanOptionalAction, default=True, help="measure laced serve too")
    ap.add_argument("--daemon-seconds", type=float, default=60.0, help="length of the 200-person run (s)")
    args = ap.parse_args()
    # Checked before the work: each was a traceback after the build (--repeat 0), after the
    # daemon had run (a short --daemon-seconds); --json's folder is checked as it is read.
    from daemon_bench import MIN_SECONDS, WARMUP_S, daemon_figures

    if args.repeat < 1:
        ap.error(f"--repeat must be at least 1, got {args.repeat}")
    if args.daemon and not MIN_SECONDS <= args.daemon_seconds < float("inf"):
        ap.error(f"--daemon-seconds must be at least {MIN_SECONDS:g} (the first {WARMUP_S:g} s are not measured), "
                 f"got {args.daemon_seconds:g}")

    files = sorted(args.atc.glob("atc-1024-*.csv")) if args.atc.is_dir() else []
    data = f"atc-1024 ({len(files)} files), middle area" if files else "bundled sample (atc-1024 not found)"
    files = files or [sample_tracks("train"), sample_tracks("test")]
    obs = observations_from_files(files, 1.0, 1.5)
    obs = obs[MIDDLE.contains(obs.xy)]
    figures: dict[str, object] = {"data": data, "machine": f"{platform.machine()} {os.cpu_count()} cpus"}

    build_s, model = timed(lambda: LaceMap(500, bounds=tuple(MIDDLE), random_state=0).fit(obs), max(1, args.repeat // 2))
    figures.update(build_s=round(build_s, 3), build_observations=len(obs), build_clusters=500)

    with tempfile.TemporaryDirectory() as tmp:
        path = mapfile.save(model, Path(tmp) / "bench.lace")
        load_s, _ = timed(lambda: mapfile.load(path), args.repeat)
        figures.update(load_s=round(load_s, 4), map_bytes=path.stat().st_size)

    windows = cut_windows(resample(load_tracks(files)), 3, 20, MIDDLE)
    rng = np.random.default_rng(0)
    pick = rng.choice(len(windows), 1000, replace=len(windows) < 1000)
    history = History(windows.history[pick], 1.0)
    predictor = LacePredictor(model)
    predictor.predict(history, 20, 5, rng)  # build the sampling tables outside the timing
    predict_s, _ = timed(lambda: predictor.predict(history, 20, 5, rng), args.repeat)
    figures.update(predict_1000x5x20_s=round(predict_s, 4), predict_persons=1000, predict_samples=5, predict_steps=20)
    # The default single output: the weighted mean of DEFAULT_SELECT_SAMPLES samples, selection included.
    m_sel = DEFAULT_SELECT_SAMPLES
    select_s, _ = timed(lambda: select(predictor.predict(history, 20, m_sel, rng), DEFAULT_SELECT), args.repeat)
    figures[f"predict_select_1000x{m_sel}x20_s"] = round(select_s, 4)
    paper = LacePredictor(model, **PAPER_SETTINGS)
    paper.predict(history, 20, 5, rng)
    paper_s, _ = timed(lambda: paper.predict(history, 20, 5, rng), args.repeat)
    figures["predict_paper_1000x5x20_s"] = round(paper_s, 4)

    centres = model.cluster_centers_
    refine = LaceMap(centers=centres, bounds=tuple(MIDDLE)).fit(obs[:1000])
    batches = [obs[i : i + 1000] for i in range(1000, len(obs) - 999, 1000)]
    t0 = time.perf_counter()
    for b in batches:
        refine.partial_fit(b)
    elapsed = time.perf_counter() - t0
    figures.update(
        partial_fit_obs_per_s=round(sum(len(b) for b in batches) / elapsed),
        partial_fit_batch=1000,
        partial_fit_observations=sum(len(b) for b in batches),
    )
    figures.update(cliff_figures(obs, history, rng, args.repeat))
    if args.daemon:
        figures["daemon"] = daemon_figures(args.daemon_seconds)
    text = json.dumps(figures, indent=1)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")


# ---- CLiFF-map (issue 5)
def cliff_figures(obs, history, rng, repeat: int) -> dict[str, object]:
    from laced.cliff_map import CliffMap
    from laced.predictors import CliffPredictor

    build_s, model = timed(lambda: CliffMap(bounds=tuple(MIDDLE)).fit(obs), max(1, repeat // 2))
    predictor = CliffPredictor(model)
    predictor.predict(history, 20, 5, rng)  # build the lookup tables outside the timing
    predict_s, _ = timed(lambda: predictor.predict(history, 20, 5, rng), repeat)
    return {
        "cliff_build_s": round(build_s, 3),
        "cliff_locations": model.n_locations_,
        "cliff_components": int(len(model.weights_)),
        "cliff_predict_1000x5x20_s": round(predict_s, 4),
    }


if __name__ == "__main__":
    main()
