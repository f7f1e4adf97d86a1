"""A tracker bridge: publish a recorded track log to a laced daemon as a live tracker would.

    python tools/examples/tracker_bridge.py LOG [--connect tcp/HOST:7447] [--site default]
        [--speed 1] [--rate 10] [--source tracker] [--start S] [--duration S] [--keep-stamps]

LOG is a dataset CSV (ATC-style ``unix_time_s, person_id, x_m, y_m``, also .csv.gz: every
person's position is interpolated at --rate frames per second) or a TrackFrame MCAP log (as
`laced serve --record` writes: its frames and sources as recorded). Frames go out at the log's
own pace times --speed (2 = twice as fast): an MCAP log's pace is its log times (when the daemon
received each frame), not the stamps, which are each tracker's clock and go back where a tracker
restarted; --start and --duration count in the same time. Their stamps are shifted so the first frame is
stamped with the time it is sent, as a live tracker stamps its frames; --keep-stamps sends the
log's stamps unchanged. With --speed other than 1 the stamps keep the log's spacing (data
time), so the daemon sees the persons move at their real speed; faster, they run ahead of the
clock, and a daemon rejects frames more than limits.max_stamp_ahead_s (300 s) ahead: the bridge
warns before sending when some will be.

Everything goes through `laced.client`: the same messages, keys and Zenoh settings as the daemon.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import msgspec
import numpy as np

from laced.client import add_arguments, forward_elapsed, from_arguments, paced
from laced.config import Limits
from laced.datasets import load_tracks
from laced.errors import LacedError
from laced.framing import frames_from_tracks
from laced.mcaplog import read_track_frames


def read_frames(path: Path, rate_hz: float, max_gap_s: float, source: str | None) -> list[tuple[str, object, float]]:
    """(source, TrackFrame, pace time in unix s) of the log, oldest first. The pace time of a
    recorded frame is its log time: paced by stamps, the frames of a tracker restarted with its
    clock behind were all sent at once (or, stamped before the log's first frame, never)."""
    if path.suffix == ".mcap":
        return [(source or f.source, f.frame, f.log_time_ns / 1e9) for f in read_track_frames(path)]
    tracks = load_tracks([path])
    return [(source or "tracker", f, f.stamp_s) for f in frames_from_tracks(tracks, rate_hz, max_gap_s)]


def window(frames: list, start_s: float, duration_s: float | None) -> list:
    """The frames from ``start_s`` after the first, for ``duration_s`` seconds (pace time)."""
    if not frames:
        return frames
    t0 = frames[0][2] + start_s
    t1 = float("inf") if duration_s is None else t0 + duration_s
    return [f for f in frames if t0 <= f[2] <= t1]


def stamps_ahead(frames: list, speed: float) -> np.ndarray:
    """How far ahead of the clock (s) each frame's stamp is as it goes out, restamped from the
    first frame's send time: the stamps keep the log's spacing while the frames come ``speed``
    times as fast."""
    stamps = np.array([f[1].stamp_s for f in frames])
    return stamps - stamps[0] - forward_elapsed([f[2] for f in frames]) / speed


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("log", type=Path, help="track log: .csv, .csv.gz or .mcap")
    add_arguments(ap)
    ap.add_argument("--source", help="source key chunk (CSV default 'tracker'; MCAP default: as recorded)")
    ap.add_argument("--speed", type=float, default=1.0, help="pace factor: 2 sends twice as fast as recorded")
    ap.add_argument("--rate", type=float, default=10.0, help="CSV only: frames per second (Hz)")
    ap.add_argument("--max-gap", type=float, default=1.5, help="CSV only: a track gap longer than this (s) ends the person's piece")
    ap.add_argument("--start", type=float, default=0.0, help="skip this many seconds (data time) of the log")
    ap.add_argument("--duration", type=float, help="send only this many seconds (data time)")
    ap.add_argument("--keep-stamps", action="store_true", help="send the log's stamps instead of stamping at send time")
    ap.add_argument("--msgpack", action="store_true", help="encode frames as msgpack (default JSON)")
    args = ap.parse_args(argv)
    try:
        # --rate 0 (or a gap of 0) stopped in the framing with a ValueError traceback
        for name, value, unit in (("--speed", args.speed, ""), ("--rate", args.rate, " Hz"), ("--max-gap", args.max_gap, " s")):
            if not 0 < value < float("inf"):
                raise LacedError(f"{name} must be positive and finite, got {value:g}{unit}")
        frames = window(read_frames(args.log, args.rate, args.max_gap, args.source), args.start, args.duration)
        if not frames:
            raise LacedError(f"{args.log}: no track frames to send")
        with from_arguments(args, encoding="msgpack" if args.msgpack else "json") as client:
            # The daemon first: any consumer of the tracks (laced watch) matches the publisher too.
            deadline = time.monotonic() + args.wait
            client.wait_for_daemon(args.wait)
            for source in sorted({f[0] for f in frames}):
                client.wait_for_subscriber(max(deadline - time.monotonic(), 0.0), source)
            offset = 0.0 if args.keep_stamps else time.time() - frames[0][1].stamp_s
            limit = Limits().max_stamp_ahead_s
            ahead = 0 if args.keep_stamps else int(np.count_nonzero(stamps_ahead(frames, args.speed) > limit))
            if ahead:
                print(f"tracker_bridge: warning: at --speed {args.speed:g} the stamps run ahead of the clock: {ahead} of the "
                      f"{len(frames)} frames go out more than limits.max_stamp_ahead_s = {limit:g} s ahead, and a daemon "
                      "with that limit rejects them (stamp_in_future): lower --speed, send a shorter --duration, "
                      "or --keep-stamps", file=sys.stderr)
            persons = 0
            t_start = time.perf_counter()
            for i in paced([f[2] for f in frames], args.speed):
                source, frame, _ = frames[i]
                if offset:
                    frame = msgspec.structs.replace(frame, stamp_s=frame.stamp_s + offset)
                client.publish(frame, source)
                persons += len(frame.persons)
            took = time.perf_counter() - t_start
    except LacedError as exc:
        print(f"tracker_bridge: error: {exc}", file=sys.stderr)
        return 2
    keys = ", ".join(client.keys.tracks(s) for s in sorted({f[0] for f in frames}))
    print(f"published {len(frames)} frames ({persons} person observations) from {args.log} to {keys} in {took:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
