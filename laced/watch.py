"""`laced watch`: what the daemon predicts, live in a terminal, or one JSON line per message.

The view joins the two streams of a site: track frames (where each person is now and how fast
they move) and prediction frames (laminar dominance at their position and where the predicted
path ends after 5, 10 and 20 s: the method's single output, else the best-ranked sample). Frame rate and latency are measured over the last few
seconds of predictions received; latency is receive time minus the frame's stamp (tracker,
network and daemon together, plus any clock offset between hosts), and the daemon's own
processing latency comes from its status queryable.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import IO

import msgspec
import numpy as np
from rich.console import Group
from rich.table import Table
from rich.text import Text

from laced.client import Client, predicted_path
from laced.errors import LacedError
from laced.messages import PersonPrediction, PredictionFrame, Status, TrackFrame

HORIZONS_S = (5.0, 10.0, 20.0)
WINDOW_S = 5.0  # frame rate and latency over this many seconds
STALE_S = 5.0  # a source or person not heard of for this long leaves the view
SPEED_BASE_S = 0.5  # speed from positions at least this far apart in time (without vx/vy)
STATUS_EVERY_S = 2.0


@dataclass
class _Seen:
    """A tracked person's recent positions: (stamp_s, x_m, y_m), and the tracker's velocity."""

    points: deque = field(default_factory=lambda: deque(maxlen=64))
    velocity: tuple[float, float] | None = None
    received_s: float = 0.0

    def speed(self) -> float | None:
        if self.velocity is not None:
            return float(np.hypot(*self.velocity))
        t1, x1, y1 = self.points[-1]
        for t0, x0, y0 in reversed(self.points):
            if t1 - t0 >= SPEED_BASE_S:
                return float(np.hypot(x1 - x0, y1 - y0) / (t1 - t0))
        return None


@dataclass(frozen=True)
class Row:
    source: str
    id: str
    position: tuple[float, float] | None
    speed_m_s: float | None
    on_map: bool
    laminar_dominance: float | None
    best_probability: float
    ends: tuple[tuple[float, float] | None, ...]  # the predicted path at each of HORIZONS_S


class WatchState:
    """What `laced watch` has seen; fed from Zenoh threads, read by the view (thread-safe).

    ``received_s`` and ``now`` are seconds of time.monotonic(): on this host's wall clock, a
    step back (NTP) kept a tracker that stopped on view, and its frame rate and latency in the
    headline, for as long as the step. Latency is the wall time at receipt minus the stamp."""

    def __init__(self, horizons_s: tuple[float, ...] = HORIZONS_S) -> None:
        self.horizons_s = horizons_s
        self.frames = 0
        self.status: Status | None = None
        self.status_error: str | None = None
        self._lock = threading.Lock()
        self._latest: dict[str, tuple[float, PredictionFrame]] = {}  # by source
        self._received: deque = deque()  # (received_s, latency_s) of recent frames
        self._tracks: dict[tuple[str, str], _Seen] = {}

    def add_prediction(self, frame: PredictionFrame, received_s: float) -> None:
        with self._lock:
            self.frames += 1
            self._latest[frame.source] = (received_s, frame)
            self._received.append((received_s, time.time() - frame.stamp_s))
            while self._received and self._received[0][0] < received_s - WINDOW_S:
                self._received.popleft()

    def add_tracks(self, source: str, frame: TrackFrame, received_s: float) -> None:
        with self._lock:
            for p in frame.persons:
                seen = self._tracks.get((source, p.id))
                if seen is None:
                    seen = self._tracks[(source, p.id)] = _Seen()
                if seen.points and frame.stamp_s <= seen.points[-1][0]:
                    continue
                seen.points.append((frame.stamp_s, p.x_m, p.y_m))
                seen.velocity = (p.vx_m_s, p.vy_m_s) if p.vx_m_s is not None and p.vy_m_s is not None else None
                seen.received_s = received_s

    def rate_hz(self, now: float) -> float:
        """Prediction frames per second over the last WINDOW_S seconds."""
        with self._lock:
            times = [t for t, _ in self._received if t >= now - WINDOW_S]
        if len(times) < 2:
            return 0.0
        return (len(times) - 1) / max(times[-1] - times[0], 1e-9)

    def latency_ms(self, now: float) -> tuple[float, float] | None:
        """Median and 99th percentile of receive time minus stamp over the window, ms."""
        with self._lock:
            lat = [v for t, v in self._received if t >= now - WINDOW_S]
        if not lat:
            return None
        p50, p99 = np.percentile(np.asarray(lat) * 1e3, [50, 99])
        return float(p50), float(p99)

    def rows(self, now: float) -> list[Row]:
        """One row per person of each source's newest prediction frame, by source and id."""
        with self._lock:
            for key in [k for k, s in self._tracks.items() if s.received_s < now - STALE_S]:
                del self._tracks[key]
            # A source gone leaves the view and its frame goes too (a watch left running through
            # months of trackers that come and go kept every one's last frame).
            for source in [s for s, (t, _) in self._latest.items() if t < now - STALE_S]:
                del self._latest[source]
            latest = sorted((s, f) for s, (_, f) in self._latest.items())
            rows = []
            for source, frame in latest:
                for p in sorted(frame.persons, key=lambda p: (len(p.id), p.id)):
                    seen = self._tracks.get((source, p.id))
                    position = seen.points[-1][1:] if seen is not None else None
                    rows.append(Row(
                        source, p.id, position, seen.speed() if seen is not None else None, p.on_map,
                        p.laminar_dominance, p.trajectories[p.best].probability if p.trajectories else 0.0,
                        self._ends(p, frame.dt_s),
                    ))
        return rows

    def _ends(self, p: PersonPrediction, dt_s: float) -> tuple[tuple[float, float] | None, ...]:
        points = predicted_path(p)  # points[k - 1] is at stamp_s + k dt
        return tuple(path_at(points, h / dt_s) for h in self.horizons_s)


def path_at(points: list[tuple[float, float]], k: float) -> tuple[float, float] | None:
    """The path at step ``k`` (points[j - 1] is step j; between steps linearly interpolated), None
    outside steps 1..len(points). Not rounded to a step: at dt 0.4 s that shows the path at
    4.8 s under "@5 s"."""
    j = round(k)
    if abs(k - j) < 1e-9:
        return tuple(points[j - 1]) if 1 <= j <= len(points) else None
    lo = math.floor(k)
    if lo < 1 or lo + 1 > len(points):
        return None
    f = k - lo
    (x0, y0), (x1, y1) = points[lo - 1], points[lo]
    return (x0 + f * (x1 - x0), y0 + f * (y1 - y0))


def _xy(p: tuple[float, float] | None) -> str:
    return "-" if p is None else f"{p[0]:.1f},{p[1]:.1f}"


def _num(v: float | None, fmt: str) -> str:
    return "-" if v is None else format(v, fmt)


def _ms(v: float | None) -> str:
    """Milliseconds, or seconds once that is easier to read (a log replayed with its old stamps)."""
    if v is None:
        return "-"
    return f"{v:.1f} ms" if abs(v) < 10_000 else f"{v / 1e3:,.0f} s"


# Between two columns of the table: a space, the rule, a space.
COLUMN_GAP = 3
ID_COLUMNS = 12  # ids are cut to this before a horizon goes
MIN_ID_COLUMNS = 6


def render(state: WatchState, now: float, title: str = "laced watch", max_rows: int = 40,
           width: int | None = None) -> Group:
    """The view: a headline (frames, rate, latency, daemon) and a table of persons: position
    (x,y m) and speed (m/s) from the tracks, laminar dominance (KL, nats; "off map" beyond the
    map's reach), the probability of the best-ranked sample and where the predicted path is
    after each horizon.

    Fitted to ``width`` columns (the terminal's) without cutting a number short: the headline
    breaks between its phrases, the source column goes when one source is in view (the headline
    names it), then the horizons before the last, and long ids are cut (with an ellipsis) last."""
    rows = state.rows(now)
    lat = state.latency_ms(now)
    sources = sorted({r.source for r in rows})
    one_source = len(sources) == 1 and width is not None
    seen = (f"{state.frames:,} prediction frames, {state.rate_hz(now):.1f} frames/s, {len(rows)} persons"
            + (f" of {sources[0]}" if one_source else ""))
    head = Text(_pack([title, seen, f"latency stamp→here p50 {_ms(lat and lat[0])} / p99 {_ms(lat and lat[1])}"], width))
    head.stylize("bold", 0, len(title))
    s = state.status
    if s is not None:
        head.append("\n" + _pack([
            f"daemon {s.instance}: map v{s.map_version}, {s.map_clusters} clusters, learning "
            f"{'on' if s.learning else 'off'}, {s.persons_tracked} tracked",
            f"processing p50 {_num(s.latency.p50_ms, '.1f')} / p99 {_num(s.latency.p99_ms, '.1f')} ms, "
            f"{s.frames_dropped} frames dropped, rejected {sum(s.rejected.values())}",
        ], width))
    elif state.status_error:
        head.append(f"\ndaemon status: {state.status_error}", style="yellow")
    shown = rows[:max_rows]
    columns = {"source": [r.source for r in shown], "id": [r.id for r in shown],
               "x,y m": [_xy(r.position) for r in shown], "m/s": [_num(r.speed_m_s, ".2f") for r in shown],
               "KL": [_num(r.laminar_dominance, ".2f") if r.on_map else "off map" for r in shown],
               "p best": [f"{r.best_probability:.2f}" for r in shown]}
    for i, h in enumerate(state.horizons_s):
        columns[f"@{h:g} s"] = [_xy(r.ends[i]) for r in shown]
    id_width = _fit(columns, width, one_source) if width is not None else None
    table = Table(show_edge=False, pad_edge=False, header_style="bold")
    for name in columns:
        left = name in ("source", "id")
        table.add_column(name, justify="left" if left else "right", no_wrap=True,
                         max_width=id_width if name == "id" else None, overflow="ellipsis")
    for cells in zip(*columns.values()):
        table.add_row(*cells)
    parts = [head, table]
    if len(rows) > max_rows:
        parts.append(Text(f"... and {len(rows) - max_rows} more persons"))
    return Group(*parts)


def _pack(phrases: list[str], width: int | None, sep: str = "  ·  ") -> str:
    """The phrases on one line, or broken between them where a line would pass ``width``."""
    out = phrases[0]
    line = len(out)
    for p in phrases[1:]:
        if width is not None and line + len(sep) + len(p) > width:
            out += "\n" + p
            line = len(p)
        else:
            out += sep + p
            line += len(sep) + len(p)
    return out


def _fit(columns: dict[str, list[str]], width: int, drop_source: bool) -> int:
    """Drop columns from ``columns`` (in place) until the table fits ``width``, and say how
    wide the ids may be: the source goes (when ``drop_source``), then ids longer than
    ID_COLUMNS are cut, then the horizons before the last go, then the ids are cut further."""
    def need(name: str) -> int:
        return max([len(name), *map(len, columns[name])])

    if drop_source:
        del columns["source"]
    horizons = [n for n in columns if n.startswith("@")]
    ids = need("id")
    while True:
        room = width - sum(need(n) for n in columns if n != "id") - COLUMN_GAP * (len(columns) - 1)
        if room >= min(ids, ID_COLUMNS) or len(horizons) <= 1:
            return max(MIN_ID_COLUMNS, min(ids, room))
        del columns[horizons.pop(0)]


def follow(client: Client, state: WatchState, stop: threading.Event, on_tick: Callable[[], None],
           count: int | None = None, tick_s: float = 0.25) -> None:
    """Feed ``state`` from the client's tracks and predictions and its daemon's status, calling
    ``on_tick`` every ``tick_s`` until ``stop`` is set or ``count`` prediction frames arrived."""
    tracks = client.on_tracks(lambda source, frame: state.add_tracks(source, frame, time.monotonic()))
    predictions = client.on_predictions(lambda frame: state.add_prediction(frame, time.monotonic()))

    def poll_status() -> None:
        while not stop.is_set():
            try:
                state.status, state.status_error = client.status(timeout_s=STATUS_EVERY_S), None
            except LacedError as exc:
                state.status_error = str(exc)
            stop.wait(STATUS_EVERY_S)

    poller = threading.Thread(target=poll_status, name="laced-watch-status", daemon=True)
    poller.start()
    try:
        while not stop.wait(tick_s):
            on_tick()
            if count is not None and state.frames >= count:
                break
    finally:
        stop.set()
        predictions.close()
        tracks.close()
        poller.join(STATUS_EVERY_S + 1.0)
        on_tick()


_json = msgspec.json.Encoder()


def echo(client: Client, out: IO[str], count: int | None = None, timeout_s: float | None = None,
         stop: threading.Event | None = None) -> int:
    """Write each prediction frame as one JSON line to ``out`` (whatever encoding it came in);
    after ``count`` frames, or when ``stop`` is set, stop. LacedError if none arrives for
    ``timeout_s``. Returns the frames written."""
    written = 0
    with client.predictions(queue_size=1024) as stream:
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while count is None or written < count:
            if stop is not None and stop.is_set():
                break
            wait = 0.2 if deadline is None else min(0.2, deadline - time.monotonic())
            try:
                frame = stream.get(max(wait, 0.0))
            except LacedError:
                if deadline is not None and time.monotonic() >= deadline:
                    raise LacedError(f"no prediction on {stream.key} within {timeout_s:g} s") from None
                continue
            out.write(_json.encode(frame).decode() + "\n")
            out.flush()
            written += 1
            if timeout_s is not None:
                deadline = time.monotonic() + timeout_s
    return written
