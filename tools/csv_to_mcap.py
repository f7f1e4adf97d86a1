"""Convert dataset track CSVs (ATC-style, as `laced build` reads them) into a TrackFrame MCAP log
at a tracker-like rate, the format `laced serve --record` writes and `laced replay` reads.

    python tools/csv_to_mcap.py TRACKS.csv[.gz]... -o LOG.mcap [--rate 5] [--start S] [--duration S]
        [--source tracker] [--prefix laced] [--site default]

Every person's position is interpolated at each frame time (multiples of 1/rate s) inside the
continuous pieces of their track (split at gaps longer than --max-gap s); empty frames are left
out. --start/--duration (s from the first sample) cut a time window.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from laced.datasets import load_tracks
from laced.errors import LacedError
from laced.framing import frames_from_tracks, write_track_log
from laced.keys import Keys
from laced.tracks import Tracks


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("tracks", nargs="+", type=Path, help="track CSVs (unix_time_s, person_id, x_m, y_m[, ...]; .csv or .csv.gz)")
    ap.add_argument("-o", "--output", type=Path, required=True, help="the MCAP log to write")
    ap.add_argument("--rate", type=float, default=5.0, help="frames per second (Hz; default: %(default)s)")
    ap.add_argument("--max-gap", type=float, default=1.5, help="split tracks at gaps longer than this (s; default: %(default)s)")
    ap.add_argument("--start", type=float, default=0.0, help="skip this many seconds from the first sample")
    ap.add_argument("--duration", type=float, default=None, help="keep this many seconds (default: all)")
    ap.add_argument("--source", default="tracker", help="tracker name: frames go on {prefix}/{site}/tracks/{source} (default: %(default)s)")
    ap.add_argument("--prefix", default="laced", help="key prefix, as the daemon's (default: %(default)s)")
    ap.add_argument("--site", default="default", help="site name, as the daemon's (default: %(default)s)")
    args = ap.parse_args()
    try:
        convert(args)
    except (LacedError, ValueError) as exc:
        fail(str(exc))
    except OSError as exc:
        fail(f"{exc.filename or args.output}: {exc.strerror or exc}")


def fail(message: str) -> None:
    """One line on stderr and exit code 2, as the laced command line does."""
    print(f"csv_to_mcap: error: {message}", file=sys.stderr)
    sys.exit(2)


def convert(args: argparse.Namespace) -> None:
    # Checked before any work: a bad key or rate would otherwise fail after the output was opened.
    keys = Keys(args.prefix, args.site)
    # inf or a gap of 0 would write a single frame without a word
    for name, value, unit in (("--rate", args.rate, "Hz"), ("--max-gap", args.max_gap, "s")):
        if not 0 < value < np.inf:
            raise ValueError(f"{name} must be positive and finite ({unit}), got {value:g}")
    tracks = load_tracks(args.tracks)
    t0 = float(tracks.t.min()) + args.start
    t1 = np.inf if args.duration is None else t0 + args.duration
    keep = (tracks.t >= t0) & (tracks.t <= t1)
    if not keep.any():
        window = "to the end" if args.duration is None else f"--duration {args.duration:g} s"
        raise ValueError(
            f"no samples in the window --start {args.start:g} s, {window} (the tracks span "
            f"{float(tracks.t.max() - tracks.t.min()):g} s)"
        )
    tracks = Tracks(tracks.t[keep], tracks.person[keep], tracks.xy[keep], tracks.sources)
    args.output.parent.mkdir(parents=True, exist_ok=True)
    n = write_track_log(frames_from_tracks(tracks, args.rate, args.max_gap), args.output, keys, args.source)
    print(f"wrote {args.output}: {n:,} frames at {args.rate:g} Hz from {tracks.n_persons:,} persons ({args.output.stat().st_size:,} bytes)")


if __name__ == "__main__":
    main()
