"""A prediction consumer for a robot: who is predicted to come near it, and when.

    python tools/examples/proximity_alert.py --robot=X,Y --radius R [--within 20] [--any]
        [--connect tcp/HOST:7447] [--site default] [--json] [--count N] [--duration S]

For every prediction frame from the daemon, each person whose predicted path (the method's
single output, else the best-ranked trajectory) comes within --radius metres of the robot at
(X, Y) (metres, in the map frame) inside the next --within seconds is reported with the time
until it first does (s after the frame's stamp, linear between the person's tracked position
and the path's points). With --any, every sampled trajectory counts too: the report adds the
probability that the person comes that close (the sum over the trajectories that do) and the
earliest time among them.

Text output reports a person when they start to be predicted near, when the predicted time
changes by more than --resolution s, and when they no longer are; --json prints one line per
person and frame instead: {"stamp_s", "source", "id", "in_s", "at_s", "closest_m",
"any_probability", "any_in_s"} (in_s and at_s null when only other trajectories come near).
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time

import numpy as np

from laced.client import add_arguments, from_arguments, predicted_path
from laced.errors import LacedError
from laced.messages import PredictionFrame, TrackFrame


def entry_times(points: np.ndarray, robot: np.ndarray, radius_m: float, dt_s: float, t_first_s: float) -> np.ndarray:
    """Seconds until each trajectory first comes within ``radius_m`` of ``robot``; nan if never.

    points: float64 (..., K, 2), point j at ``t_first_s + j dt`` after the stamp. Between points
    the motion is taken as linear.
    """
    d2 = ((points - robot) ** 2).sum(axis=-1)
    inside = d2 <= radius_m**2
    hit = inside.any(axis=-1)
    k = np.argmax(inside, axis=-1)  # first point inside
    prev = np.take_along_axis(points, np.maximum(k - 1, 0)[..., None, None], axis=-2)[..., 0, :]
    cur = np.take_along_axis(points, k[..., None, None], axis=-2)[..., 0, :]
    # where the segment prev -> cur crosses the circle: |f + s e| = r for the smaller s in [0, 1]
    e, f = cur - prev, prev - robot
    a = (e**2).sum(axis=-1)
    b = (f * e).sum(axis=-1)
    c = (f**2).sum(axis=-1) - radius_m**2
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.clip((-b - np.sqrt(np.maximum(b * b - a * c, 0.0))) / a, 0.0, 1.0)
    s = np.where(a > 0, s, 1.0)
    t = np.where(k == 0, t_first_s, t_first_s + (k - 1 + s) * dt_s)
    return np.where(hit, t, np.nan)


def near(frame: PredictionFrame, robot: np.ndarray, radius_m: float, within_s: float,
         now: dict[str, tuple[float, float]] | None = None) -> list[dict]:
    """The persons of ``frame`` predicted within the radius inside ``within_s``, as report rows.
    ``now``: each person's position at the frame's stamp, where the tracks showed it (so that a
    person already near is reported at 0 s); without it, the first predicted point (at dt) is
    the earliest time."""
    rows = []
    # Up to the first point at or after within_s (entries later than within_s are dropped below):
    # rounding within_s / dt looked 4.8 s ahead for --within 5 at dt 0.4 s, and 3.2 s for 3.
    steps = int(np.ceil(within_s / frame.dt_s - 1e-9))
    now = now or {}
    for p in frame.persons:
        paths = [predicted_path(p)] + [t.points for t in p.trajectories]  # the path, then the samples
        pts = np.array([path[:steps] for path in paths], dtype=float).reshape(len(paths), -1, 2)
        if pts.shape[1] == 0:
            continue
        t_first = frame.dt_s
        if p.id in now:
            pts = np.concatenate([np.broadcast_to(np.asarray(now[p.id], dtype=float), (len(pts), 1, 2)), pts], axis=1)
            t_first = 0.0
        times = entry_times(pts, robot, radius_m, frame.dt_s, t_first)
        times = np.where(times <= within_s + 1e-9, times, np.nan)
        hit = np.isfinite(times)
        if not hit.any():
            continue
        prob = np.array([t.probability for t in p.trajectories])
        path_in, sample_hit = times[0], hit[1:]
        rows.append({
            "stamp_s": frame.stamp_s, "source": frame.source, "id": p.id,
            "in_s": None if np.isnan(path_in) else round(float(path_in), 2),
            "at_s": None if np.isnan(path_in) else round(frame.stamp_s + float(path_in), 2),
            "closest_m": round(float(np.sqrt(((pts[0] - robot) ** 2).sum(axis=-1).min())), 2),
            "any_probability": round(float(prob[sample_hit].sum()), 4),
            "any_in_s": round(float(times[1:][sample_hit].min()), 2) if sample_hit.any() else None,
        })
    return rows


class TrackPositions:
    """Where each person was at the recent frame stamps of each source, from the track frames.
    A prediction is made from a track frame already on the wire, but the two come from different
    publishers, so the prediction can arrive first: ``at`` waits a little for its frame."""

    def __init__(self, keep: int = 64, forget_s: float = 60.0, clock=time.monotonic) -> None:
        self.keep = keep
        self.forget_s = forget_s
        self._clock = clock
        self._frames: dict[str, dict[float, dict[str, tuple[float, float]]]] = {}
        self._heard: dict[str, float] = {}  # when each source's newest frame arrived
        self._arrived = threading.Condition()

    def add(self, source: str, frame: TrackFrame) -> None:
        now = self._clock()
        with self._arrived:
            # A source not heard of for forget_s is gone (a robot running for months sees
            # trackers come and go): its frames go too.
            for gone in [s for s, t in self._heard.items() if t < now - self.forget_s]:
                del self._heard[gone], self._frames[gone]
            self._heard[source] = now
            frames = self._frames.setdefault(source, {})
            frames[frame.stamp_s] = {p.id: (p.x_m, p.y_m) for p in frame.persons}
            while len(frames) > self.keep:
                del frames[next(iter(frames))]
            self._arrived.notify_all()

    def at(self, source: str, stamp_s: float, wait_s: float = 0.1) -> dict[str, tuple[float, float]] | None:
        with self._arrived:
            self._arrived.wait_for(lambda: stamp_s in self._frames.get(source, {}), wait_s)
            return self._frames.get(source, {}).get(stamp_s)


def _robot(text: str) -> np.ndarray:
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--robot takes X,Y in metres, got {text!r}") from None
    return np.array([x, y])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--robot", type=_robot, required=True, help="robot position X,Y (m, map frame)")
    ap.add_argument("--radius", type=float, required=True, help="alert radius around the robot (m)")
    ap.add_argument("--within", type=float, default=20.0, help="look this far ahead (s)")
    ap.add_argument("--any", action="store_true", help="also any sampled trajectory, with the probability")
    ap.add_argument("--resolution", type=float, default=1.0, help="text output: report again when the time changes by more (s)")
    add_arguments(ap)
    ap.add_argument("--json", action="store_true", help="one JSON line per person and frame")
    ap.add_argument("--count", type=int, help="stop after this many prediction frames")
    ap.add_argument("--duration", type=float, help="stop after this many seconds")
    ap.add_argument("--timeout", type=float, default=None, help="give up (exit 2) when no prediction arrives for this long (s)")
    args = ap.parse_args(argv)
    if not args.radius > 0 or not args.within > 0:
        ap.error("--radius and --within must be positive")
    # Were not checked: --count 0 or a --duration <= 0 ended at once with nothing said, a
    # --timeout <= 0 reported that no prediction had come.
    for name, value in (("--count", args.count), ("--duration", args.duration), ("--timeout", args.timeout)):
        if value is not None and not value > 0:
            ap.error(f"{name} must be positive, got {value:g}")
    if not args.resolution >= 0:
        ap.error(f"--resolution must be at least 0 s, got {args.resolution:g}")
    reported: dict[tuple[str, str], float] = {}
    frames = 0
    try:
        with from_arguments(args) as client:
            end = None if args.duration is None else time.monotonic() + args.duration
            positions = TrackPositions()
            client.on_tracks(positions.add)
            with client.predictions(timeout_s=args.timeout) as stream:
                print(f"listening on {stream.key}", file=sys.stderr, flush=True)
                while args.count is None or frames < args.count:
                    wait = args.timeout
                    if end is not None:
                        left = end - time.monotonic()
                        if left <= 0:
                            break
                        wait = left if wait is None else min(wait, left)
                    try:
                        frame = stream.get(wait)
                    except LacedError:
                        if end is not None and time.monotonic() >= end:
                            break
                        raise
                    frames += 1
                    rows = near(frame, args.robot, args.radius, args.within, positions.at(frame.source, frame.stamp_s))
                    if not args.any:
                        rows = [r for r in rows if r["in_s"] is not None]
                    if args.json:
                        for r in rows:
                            print(json.dumps(r), flush=True)
                        continue
                    _report_changes(frame, rows, reported, args)
    except LacedError as exc:
        print(f"proximity_alert: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        pass
    return 0


def _report_changes(frame: PredictionFrame, rows: list[dict], reported: dict, args) -> None:
    now = {(r["source"], r["id"]): r for r in rows}
    stamp = time.strftime("%H:%M:%S", time.localtime(frame.stamp_s)) + f".{int(frame.stamp_s * 10) % 10}"
    for key, r in now.items():
        t = r["in_s"] if r["in_s"] is not None else r["any_in_s"]
        if key in reported and abs(reported[key] - t) <= args.resolution:
            continue
        reported[key] = t
        what = (f"predicted within {args.radius:g} m of the robot in {r['in_s']:.1f} s" if r["in_s"] is not None
                else f"predicted path stays farther than {args.radius:g} m")
        if args.any and r["any_in_s"] is not None:
            what += f"; p={r['any_probability']:.2f} that a sampled trajectory comes that close, earliest in {r['any_in_s']:.1f} s"
        print(f"{stamp} {r['source']}/{r['id']}: {what}", flush=True)
    for key in [k for k in reported if k[0] == frame.source and k not in now]:
        del reported[key]
        print(f"{stamp} {key[0]}/{key[1]}: no longer predicted within {args.radius:g} m", flush=True)


if __name__ == "__main__":
    sys.exit(main())
