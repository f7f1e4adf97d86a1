"""`laced replay`: feed a recorded log through the daemon's pipeline and score its predictions.

The logged track frames go through `laced.pipeline.Pipeline` (the daemon's buffers, predictor and
refinement) as fast as possible, each with the frame number the daemon gave it, so with the same
map, settings and seed the predictions are the ones the daemon published. Every prediction is
scored against where that person was actually observed later in the log (their raw samples,
interpolated at t + k dt within the same continuous track), with the metrics of `laced eval`.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from laced import mapfile, poolfile
from laced.client import forward_elapsed, paced
from laced.config import Config, with_overrides
from laced.datasets import as_paths
from laced.errors import DataError, LacedError
from laced.evaluation import EvalConfig, EvalResult, evaluate, method_result, score_prediction
from laced.intake import IDLE_CHECK_S, Timeline, take_token
from laced.methods import make_predictors
from laced.outgoing import Outgoing
from laced.keys import Keys
from laced.mcaplog import (
    METADATA_NAME, POOL_ATTACHMENT, LogContents, LoggedFrame, frames_to_tracks, map_attachment, read_track_frames,
    recorded_settings, source_restarts, source_runs,
)
from laced.messages import MapEvent
from laced.observations import Observations
from laced.pipeline import FrameOutput, Pipeline
from laced.tracks import Tracks
from laced.windows import Windows

log = logging.getLogger(__name__)

MAP_PREFIX = map_attachment("")


class TrackTruth:
    """Where each person was observed: raw samples split into continuous pieces at gaps longer
    than ``max_gap_s`` (as `laced.tracks.resample` splits them), interpolated at any time
    inside a piece."""

    def __init__(self, tracks: Tracks, max_gap_s: float) -> None:
        order = np.lexsort((tracks.t, tracks.person))
        t, person, xy = tracks.t[order], tracks.person[order], tracks.xy[order]
        if len(t):
            keep = np.concatenate([[True], (np.diff(person) != 0) | (np.diff(t) > 0)])
            t, person, xy = t[keep], person[keep], xy[keep]
        self._t0 = float(t.min()) if len(t) else 0.0
        # All persons on one increasing axis, person p's samples in [p * stride, (p + 1) * stride).
        self._stride = (float(t.max()) - self._t0 if len(t) else 0.0) + 4.0 * max_gap_s + 1.0
        self._u = person * self._stride + (t - self._t0)
        self._xy = xy
        new = np.concatenate([[True], (np.diff(person) != 0) | (np.diff(t) > max_gap_s)]) if len(t) else np.zeros(0, bool)
        first = np.flatnonzero(new)
        last = np.concatenate([first[1:] - 1, [len(t) - 1]]) if len(first) else first
        self._start, self._end = self._u[first], self._u[last]

    def future(self, person: np.ndarray, t_now: np.ndarray, dt_s: float, steps: int) -> tuple[np.ndarray, np.ndarray]:
        """Positions (W, steps, 2) at t_now + k dt, k = 1..steps, and whether the person's
        observed track covers all of them (W,)."""
        q = person * self._stride + (t_now - self._t0)
        piece = np.searchsorted(self._start, q, side="right") - 1
        ok = piece >= 0
        piece = np.maximum(piece, 0)
        ok &= q + steps * dt_s <= self._end[piece] + 1e-9
        u = q[:, None] + dt_s * np.arange(1, steps + 1)[None, :]
        pos = np.stack([np.interp(u, self._u, self._xy[:, j]) for j in (0, 1)], axis=-1)
        return pos, ok


@dataclass
class ReplayLog:
    """The frames of one or more log files (rotated files in order) and what they carried."""

    paths: list[Path]
    frames: list[LoggedFrame]
    contents: LogContents

    @classmethod
    def read(cls, paths: str | Path | Sequence[str | Path]) -> "ReplayLog":
        paths = as_paths(paths)  # one log given alone is one file, not one per character
        resolved = [Path(p).resolve() for p in paths]
        for i, r in enumerate(resolved):
            # The same file twice would feed (and score, and learn from) every frame twice.
            if r in resolved[:i]:
                raise DataError(f"{paths[i]}: given twice; give each rotated log file once, in order")
        contents = LogContents({}, {})
        frames: list[LoggedFrame] = []
        previous: tuple[str | Path, dict[str, str]] | None = None
        for p in paths:
            part = LogContents({}, {})
            frames += read_track_frames(p, part)
            header = part.metadata.get(METADATA_NAME)
            if header is not None:
                if previous is not None:
                    _check_follows(previous, (p, header))
                previous = (p, header)
            for k, v in part.metadata.items():
                contents.metadata.setdefault(k, v)
            for k, v in part.attachments.items():
                contents.attachments.setdefault(k, v)
            contents.truncated |= part.truncated
            contents.messages += part.messages
        if not frames:
            cut = " (it ends early: cut short by a crash?)" if contents.truncated else ""
            raise DataError(f"{', '.join(map(str, paths))}: no track frames in the log{cut}")
        return cls([Path(p) for p in paths], frames, contents)

    def recorded_config(self) -> dict[str, Any] | None:
        return recorded_settings(self.contents)

    def start_maps(self) -> dict[str, Any]:
        """The maps served when the first file began, by kind (empty if it carries none)."""
        maps = {}
        for name, data in self.contents.attachments.items():
            if name.startswith(MAP_PREFIX):
                # keyed by what the file holds: before map.<kind>, a CLiFF map went as map.lace
                m = mapfile.from_bytes(data, f"{self.paths[0]}:{name}")
                maps[m.kind] = m
        if not maps:
            header = self.contents.metadata.get(METADATA_NAME, {})
            index = int(header.get("file_index", 0))
            if index > 0:
                # Silently, a later file alone replayed on the bundled map (maybe of another dt).
                served = f" ({header['map_source']})" if header.get("map_source") else ""
                log.warning("%s is file %d of its recording and carries no map (older laced versions attached "
                            "the maps served%s to file 0 only), so this replay's predictions are not the ones it "
                            "published (give the files from the first, or the map with --map)",
                            self.paths[0], index, served)
        return maps

    def start_pool(self) -> Observations | None:
        """The observations pooled for map growth when the first file began (None if it carries
        none: nothing was pooled, or an older laced recorded it). A damaged pool is warned about
        and left out: the replay then grows the map later than the daemon did, if at all."""
        data = self.contents.attachments.get(POOL_ATTACHMENT)
        if data is None:
            return None
        try:
            return poolfile.from_bytes(data, f"{self.paths[0]}:{POOL_ATTACHMENT}")
        except LacedError as exc:
            log.warning("%s; replaying without it, so the map may grow unlike the daemon's", exc)
            return None


def pool_beside(map_file: Path | None) -> Observations | None:
    """The growth pool kept beside a map file given to replay (`laced.poolfile.load_beside`),
    None when it has none. A damaged one, or one written with another map, is warned about and
    left out: the replay then grows the map from the log's observations alone."""
    if map_file is None:
        return None
    try:
        return poolfile.load_beside(map_file)
    except LacedError as exc:
        log.warning("%s; replaying without it", exc)
        return None


def _check_follows(before: tuple[str | Path, dict[str, str]], after: tuple[str | Path, dict[str, str]]) -> None:
    """Refuse a recorded file that does not continue the one before: of another daemon run
    (replayed with the first run's settings and map, not its own) or of the same run but not
    later (its frames would go back in time). Files missing between them are only warned about:
    a deleted or damaged file leaves the rest worth scoring, but not as the daemon ran."""
    (p0, h0), (p1, h1) = before, after
    run0, run1 = (h0.get("instance"), h0.get("started_unix_s")), (h1.get("instance"), h1.get("started_unix_s"))
    if run0 != run1:
        raise DataError(
            f"{p1}: recorded by another daemon run ({run1[0]}) than {p0} ({run0[0]}); replay each run's files on "
            f"their own, since a replay uses the settings and map of its first file"
        )
    i0, i1 = int(h0.get("file_index", 0)), int(h1.get("file_index", 0))
    if i1 <= i0:
        raise DataError(f"{p1}: file {i1} of its recording, given after file {i0} ({p0}); give rotated files in order")
    if i1 > i0 + 1:
        missing = f"file {i0 + 1}" if i1 == i0 + 2 else f"files {i0 + 1}-{i1 - 1}"
        log.warning("%s: file %d of its recording follows file %d (%s): %s of the run not given, so the persons "
                    "walking across the gap and the map's learning there differ from the daemon's", p1, i1, i0, p0, missing)


def config_for(log_: ReplayLog, base: Config | None = None, overrides: dict[str, Any] | None = None) -> Config:
    """Settings to replay with: ``base`` if given, else the ones the daemon recorded, else the
    defaults; then ``overrides`` ("section.key" -> value)."""
    recorded = log_.recorded_config()
    if base is None:
        base = msgspec.convert(recorded, Config) if recorded else Config()
    return with_overrides(base, overrides or {})


def logged_elapsed_ns(frames: Sequence[LoggedFrame]) -> np.ndarray:
    """Nanoseconds from the first frame to each, by the log times (the recording host's wall
    clock): a step back of that clock counts as no time passing."""
    return forward_elapsed(np.array([f.log_time_ns for f in frames], dtype=np.int64))


def run_pipeline(frames: Sequence[LoggedFrame], pipeline: Pipeline, on_events: Callable[[list[MapEvent]], None] | None = None) -> Iterator[FrameOutput]:
    """Every logged frame through the pipeline, in log order, as the daemon's worker does. Like
    the daemon, it forgets the sources silent for ``limits.source_idle_s``, by the times the
    frames were logged: a long log holds more sources over time than ``limits.max_sources``."""
    idle_ns, check_ns = int(pipeline.config.limits.source_idle_s * 1e9), int(IDLE_CHECK_S * 1e9)
    last_seen: dict[str, int] = {}
    next_check = -math.inf
    # The daemon's idleness runs on a monotonic clock: the log times' forward elapsed time.
    elapsed = logged_elapsed_ns(frames).tolist()
    for f, restarted, now in zip(frames, source_restarts(frames), elapsed):
        if now >= next_check:
            for source in [s for s, seen in last_seen.items() if now - seen > idle_ns]:
                del last_seen[source]
                pipeline.forget_source(source)
            next_check = now + check_ns
        if f.source not in last_seen and len(last_seen) >= pipeline.config.limits.max_sources:
            # The daemon took this new source, so its idle check (at moments of its own, not
            # these) had forgotten one: the one silent longest.
            oldest = min(last_seen, key=last_seen.__getitem__)
            del last_seen[oldest]
            pipeline.forget_source(oldest)
        last_seen[f.source] = now
        if restarted:  # as the daemon does, before the frame
            pipeline.forget_source(f.source)
        out = pipeline.process(f.source, f.frame, f.sequence)
        yield out
        events = pipeline.learn(out.observations)
        if on_events is not None and events:
            on_events(events)


@dataclass
class ReplayResult:
    result: EvalResult
    frames: int
    # With keep_predictions: each prediction message as published (.json, .msgpack, .frame).
    predictions: list[Outgoing] = field(default_factory=list)
    events: list[MapEvent] = field(default_factory=list)
    map_version_start: int = 0
    map_version_end: int = 0
    pool_restored: int = 0  # observations of the log's growth pool pooled before the first frame
    flushed: int = 0  # observations still queued for a batch at the log's end, applied then
    pool: Observations | None = None  # with learning on: the growth pool at the end (laced.poolfile)
    unscored: str | None = None  # why no prediction could be scored (then result is None: require_scores=False)
    learning: bool = False  # whether the map was refined

    def to_json(self) -> dict[str, Any]:
        return self.result.to_json()


def replay(
    log_: ReplayLog,
    maps: dict[str, Any],
    config: Config,
    learn: bool,
    keep_predictions: bool = False,
    baseline: bool = True,
    progress: Callable[[int, int], None] | None = None,
    pool: Observations | None = None,
    require_scores: bool = True,
) -> ReplayResult:
    """Replay ``log_`` through a fresh pipeline over ``maps`` and score every prediction (and,
    with ``baseline``, CVM from the same histories). With learning on, ``pool`` (the log's
    `ReplayLog.start_pool` when ``maps`` are its own, or the one beside a map file) is pooled
    for growth first, as the daemon pooled it again from its snapshot. With learning on, the
    observations still queued for a batch at the end of the log are applied then, as the
    daemon applies them when it stops: the refined map (``maps["lace"]``, refined in place) has
    then learned from every frame, and a gracefully stopped daemon's recording ends at the
    version of its final snapshot; ``pool`` of the result is what it pooled for growth then.
    A log in which no prediction can be scored (every person tracked for less than the horizon)
    is an error, or, without ``require_scores``, a result without scores that says why
    (``unscored``): the map was refined all the same."""
    pipeline = Pipeline(maps, config, learn=learn)
    restored = pipeline.refiner.restore_pool(pool) if pool is not None and pipeline.refiner is not None else 0
    tracks, keys = frames_to_tracks(log_.frames)
    number = {k: i for i, k in enumerate(keys)}
    truth = TrackTruth(tracks, config.predict.max_gap_s)
    steps, dt = pipeline.horizon_steps, pipeline.dt_s
    # Scored as the daemon published: its single output and top-k on the published samples.
    opts = pipeline.options
    cfg = EvalConfig(
        obs_steps=config.predict.obs_steps, horizon_steps=steps, n_samples=config.predict.samples,
        seeds=(config.predict.seed,), select=opts.select, protocol="full", select_samples=pipeline.drawn_samples,
        select_temperature=opts.select_temperature,
    )
    stochastic = not pipeline.predictor.deterministic
    parts, hist, fut, person, t_now = [], [], [], [], []
    predicted = 0  # frames that gave a prediction
    out = ReplayResult(result=None, frames=0, map_version_start=pipeline.map_version, pool_restored=restored,  # type: ignore[arg-type]
                       learning=pipeline.learning)
    total = len(log_.frames)
    runs = source_runs(log_.frames)  # the numbering of frames_to_tracks
    for n, o in enumerate(run_pipeline(log_.frames, pipeline, out.events.extend)):
        out.frames += 1
        if progress is not None and n % 200 == 0:
            progress(n, total)
        if o.prediction is None:
            continue
        predicted += 1
        if keep_predictions:
            out.predictions.append(o.outgoing)
        who = np.array([number[(o.source, pid, runs[n])] for pid in o.ids], dtype=np.int64)
        now = np.full(len(who), o.stamp_s)
        future, ok = truth.future(who, now, dt, steps)
        if not ok.any():
            continue
        pred = o.prediction
        if not ok.all():
            pred = type(pred)(pred.positions[ok], pred.step_log_prob[ok], pred.on_map[ok])
        parts.append(score_prediction(pred, future[ok], cfg, stochastic))
        hist.append(o.history[ok])
        fut.append(future[ok])
        person.append(who[ok])
        t_now.append(now[ok])
    if progress is not None:
        progress(total, total)
    unscored = None
    if not predicted:
        # Said as "no person was observed for the horizon after a prediction", of a log in which
        # no prediction was made at all (a tracker too slow for max_gap_s, frames with no persons).
        unscored = (f"no prediction in the log to score: no person in its {out.frames:,} frames was tracked for the map's "
                    f"time step ({dt:g} s) without a gap longer than predict.max_gap_s ({config.predict.max_gap_s:g} s)")
    elif not parts:
        unscored = (f"no prediction in the log could be scored: no person was observed for the {steps * dt:g} s "
                    f"after a prediction (the horizon)")
    if unscored is not None and require_scores:
        raise DataError(unscored)
    last = pipeline.flush()
    out.events += last
    out.flushed = sum(e.observations for e in last)
    out.pool = pipeline.refiner.pool if pipeline.refiner is not None else None
    out.map_version_end = pipeline.map_version
    if unscored is not None:
        out.unscored = unscored
        return out
    windows = Windows(
        history=np.concatenate(hist), future=np.concatenate(fut), person=np.concatenate(person),
        t_now=np.concatenate(t_now), segment=np.zeros(sum(len(p) for p in person), dtype=np.int64), dt_s=dt,
    )
    methods = {}
    if baseline and pipeline.method != "cvm":
        # CVM on the very same histories: the reference row of the table, as in laced eval.
        cvm = make_predictors(["cvm"], maps, pipeline.options)
        methods.update(evaluate(cvm, windows, cfg).methods)
    methods[pipeline.method] = method_result(parts, stochastic, pipeline.predictor.uses_map)
    result = EvalResult(windows=windows, config=cfg, methods=methods)
    result.extra_config.update(
        replay=[str(p) for p in log_.paths], learn=pipeline.learning, frames=out.frames,
        truncated=log_.contents.truncated, radius_m=config.predict.radius_m, max_gap_s=config.predict.max_gap_s,
        map_version_start=out.map_version_start, map_version_end=out.map_version_end,
        maps={k: list(getattr(m, "sources_", ())) for k, m in maps.items()},
    )
    out.result = result
    return out


def over_rate_limit(frames: Sequence[LoggedFrame], speed: float, max_frames_per_s: float) -> dict[str, int]:
    """Per source, how many of its frames sent at the log's pace times ``speed`` a daemon's
    token bucket (`laced.intake`: ``max_frames_per_s`` a second, bursts of one second's worth)
    would reject as rate_limit; only the sources with any."""
    elapsed = logged_elapsed_ns(frames) / 1e9 / speed
    tokens: dict[str, tuple[float, float]] = {}  # source: (tokens, refilled at)
    over: dict[str, int] = {}
    for f, now in zip(frames, elapsed.tolist()):
        passes, have = take_token(*tokens.get(f.source, (max_frames_per_s, now)), now, max_frames_per_s)
        if not passes:
            over[f.source] = over.get(f.source, 0) + 1
        tokens[f.source] = (have, now)
    return over


def behind_after_restarts(frames: Sequence[LoggedFrame], speed: float, restart_after_s: float) -> dict[str, int]:
    """Per source, how many of its frames sent at the log's pace times ``speed`` a daemon rejects
    as out_of_order (`laced.intake.Timeline`): where a tracker restarted in the log its stamps go
    back, and a daemon takes it as restarted only once it has stayed behind for
    ``restart_after_s``; only the sources with any."""
    elapsed = logged_elapsed_ns(frames) / 1e9 / speed
    timelines: dict[str, Timeline] = {}
    behind: dict[str, int] = {}
    for f, now in zip(frames, elapsed.tolist()):
        timeline = timelines.setdefault(f.source, Timeline())
        if timeline.order(f.frame.stamp_s, now, restart_after_s) in ("repeat", "behind"):
            behind[f.source] = behind.get(f.source, 0) + 1
    return behind


def _warn_rejected(per_source: dict[str, int], total: int, before: str, why: str) -> None:
    """Warn of the frames a daemon would reject, counted per source: "{before}N of the {total}
    frames (per source) {why}"."""
    if per_source:
        log.warning("%s%d of the %d frames (%s) %s", before, sum(per_source.values()), total,
                    ", ".join(f"{s}: {k}" for s, k in sorted(per_source.items())), why)


def publish(log_: ReplayLog, session, keys: Keys, speed: float = 1.0, stop: Callable[[], bool] | None = None,
            on_frame: Callable[[LoggedFrame, float], None] | None = None, max_frames_per_s: float | None = None,
            restart_after_s: float | None = None) -> int:
    """Put the logged frames onto Zenoh at the recorded pace times ``speed``; returns the number
    of frames sent. The pace is the log times (when the daemon recorded each frame; a converted
    dataset's are its stamps): frame stamps are each tracker's clock, and a tracker whose clock
    is off, or that restarted with it behind, would stall the replay or flush the rest at once.
    With ``max_frames_per_s`` (the daemon's ``limits.max_frames_per_s``), a pace the daemon
    would reject part of is warned about before sending; with ``restart_after_s``
    (``limits.restart_after_s``), so are the frames it rejects after a tracker restart."""
    if max_frames_per_s is not None:
        # Else the frames went out, "published N frames" was all it said, and the daemon (at the
        # default 50 frames/s, a 2.5 Hz log at --speed 60) predicted a third of them.
        _warn_rejected(over_rate_limit(log_.frames, speed, max_frames_per_s), len(log_.frames), f"at --speed {speed:g}, ",
                       f"come faster than limits.max_frames_per_s = {max_frames_per_s:g} frames/s per source and a daemon "
                       "with that limit rejects them (rate_limit): lower --speed or raise the daemon's limit "
                       "(--set limits.max_frames_per_s=...)")
    if restart_after_s is not None:
        # The daemon that recorded the log rejected a restarted tracker's frames for
        # restart_after_s too, but those are not in the log: here it rejects the next ones,
        # speed times as much log time.
        _warn_rejected(behind_after_restarts(log_.frames, speed, restart_after_s), len(log_.frames), "",
                       "come after a tracker restarted in the log (stamps going back): a daemon rejects them "
                       "(out_of_order) until the source has stayed behind its last stamp for limits.restart_after_s = "
                       f"{restart_after_s:g} s ({restart_after_s * speed:g} s of the log at --speed {speed:g})")
    enc = msgspec.json.Encoder()
    publishers: dict[str, Any] = {}
    sent = 0
    try:
        for i in paced([f.log_time_ns / 1e9 for f in log_.frames], speed, stop):
            f = log_.frames[i]
            pub = publishers.get(f.source)
            if pub is None:
                pub = publishers[f.source] = session.declare_publisher(keys.tracks(f.source))
            t_put = time.perf_counter()
            if on_frame is not None:
                # Before the put: an answer to the frame can come back before put() returns.
                on_frame(f, t_put)
            pub.put(enc.encode(f.frame), encoding="application/json")
            sent += 1
        if sent and not any(pub.matching_status.matching for pub in publishers.values()):
            log.warning("nothing subscribes to %s: no daemon serving %s received the frames", keys.tracks_all, keys.base)
    finally:
        for pub in publishers.values():
            pub.undeclare()
    return sent
