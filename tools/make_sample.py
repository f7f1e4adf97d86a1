"""Make the data shipped in the package from the full ATC day (needs ../shared/data).

Writes laced/data/atc-sample_{train,test}.csv.gz (hours 10-13 of 2012-10-24 (hour 12 has only a test file), persons who enter
the middle area, rows cropped to it plus a 5 m margin, the dataset's own train/test split) and
laced/data/default.lace (a LaCE map of the middle area built from the sample's train split) and
laced/data/default.cliff (a CLiFF-map of the same; --cliff-only rebuilds just that one).

    python tools/make_sample.py [--atc ../shared/data/atc-1024] [--cliff-only]
"""

from __future__ import annotations

import argparse
import gzip
import io
from pathlib import Path

import numpy as np

from laced import mapfile
from laced.build import BuildOptions, CliffBuildOptions, build_cliff_map, build_lace_map
from laced.geometry import Bounds

MIDDLE = Bounds(-25.0, 0.0, -10.0, 15.0)
MARGIN_M = 5.0
HOURS = (10, 11, 12, 13)
HEADER = (
    "# ATC pedestrian tracking dataset, 2012-10-24, hours {hours}, {split} split; persons entering the\n"
    "# middle area x in [-25, 0], y in [-10, 15] m, cropped to it plus 5 m. Columns: unix_time_s,\n"
    "# person_id, x_m, y_m. Free for research use with the citation: D. Brscic, T. Kanda, T. Ikeda,\n"
    "# T. Miyashita, 'Person tracking in large public spaces using 3D range sensors', IEEE Trans.\n"
    "# Human-Machine Systems, 2013. 1 Hz conversion: 'Fast Online Learning of CLiFF-maps' code (MIT).\n"
)


def crop(rows: np.ndarray) -> np.ndarray:
    inside = MIDDLE.contains(rows[:, 2:4])
    persons = np.unique(rows[inside, 1])
    keep = np.isin(rows[:, 1], persons)
    box = Bounds(MIDDLE.xmin - MARGIN_M, MIDDLE.xmax + MARGIN_M, MIDDLE.ymin - MARGIN_M, MIDDLE.ymax + MARGIN_M)
    return rows[keep & box.contains(rows[:, 2:4])]


def write_csv_gz(rows: np.ndarray, path: Path, header: str) -> None:
    buf = io.StringIO()
    buf.write(header)
    np.savetxt(buf, rows[:, :4], delimiter=",", fmt=["%.3f", "%d", "%.3f", "%.3f"])
    # mtime=0 keeps the file byte-identical from run to run.
    with open(path, "wb") as raw, gzip.GzipFile(fileobj=raw, mode="wb", mtime=0, compresslevel=9) as gz:
        gz.write(buf.getvalue().encode())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--atc", type=Path, default=Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "atc-1024",
                    help="folder of the atc-1024 CSVs (atc-1024-H_{train,test}.csv; default: ../shared/data/atc-1024)")
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "laced" / "data",
                    help="where to write the sample and the maps (default: the package's laced/data)")
    ap.add_argument("--cliff-only", action="store_true", help="rebuild only default.cliff from the shipped sample")
    args = ap.parse_args()
    # Checked before anything is written: with none of these files it was a ValueError traceback.
    wanted = [args.atc / f"atc-1024-{h}_{split}.csv" for h in HOURS for split in ("train", "test")]
    if not args.cliff_only and not all(any(f.exists() for f in wanted[i::2]) for i in (0, 1)):
        ap.error(f"{args.atc}: no atc-1024 train and test files of hours {HOURS[0]}-{HOURS[-1]} (atc-1024-H_train.csv, atc-1024-H_test.csv)")
    if args.cliff_only and not (args.out / "atc-sample_train.csv.gz").is_file():
        ap.error(f"--cliff-only rebuilds from the sample in --out, and {args.out} has no atc-sample_train.csv.gz")
    args.out.mkdir(parents=True, exist_ok=True)
    if not args.cliff_only:
        make_sample_and_lace_map(args)
    model = build_cliff_map([args.out / "atc-sample_train.csv.gz"], CliffBuildOptions(bounds=MIDDLE))
    model.sources_ = ("laced/data/atc-sample_train.csv.gz",)
    path = mapfile.save(model, args.out / "default.cliff", compact=True)
    print(f"{path}: {model.n_locations_} locations, {len(model.weights_)} components, {path.stat().st_size:,} bytes")


def make_sample_and_lace_map(args) -> None:
    for split in ("train", "test"):
        files = [args.atc / f"atc-1024-{h}_{split}.csv" for h in HOURS]
        parts = [np.loadtxt(f, delimiter=",", ndmin=2) for f in files if f.exists()]
        rows = crop(np.concatenate(parts))
        path = args.out / f"atc-sample_{split}.csv.gz"
        write_csv_gz(rows, path, HEADER.format(hours=f"{HOURS[0]}-{HOURS[-1]}", split=split))
        print(f"{path}: {len(rows):,} rows, {len(np.unique(rows[:, 1])):,} persons, {path.stat().st_size:,} bytes")
    model = build_lace_map([args.out / "atc-sample_train.csv.gz"], BuildOptions(bounds=MIDDLE))
    # Sources are recorded relative to the package so the shipped map names no build machine.
    model.sources_ = ("laced/data/atc-sample_train.csv.gz",)
    path = mapfile.save(model, args.out / "default.lace", compact=True)
    print(f"{path}: {model.n_clusters_} clusters, {model.n_seen_:,} observations, {path.stat().st_size:,} bytes")


if __name__ == "__main__":
    main()
