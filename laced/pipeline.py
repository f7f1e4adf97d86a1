"""The one path from track frames to predictions and map refinement, shared by `laced serve`
and `laced replay`: track buffers, batch prediction, prediction messages, learning batches.

Frame n of a run is predicted with ``np.random.default_rng((seed, n))`` and refinement depends
on the data alone, so feeding the same frames in the same order gives the same predictions.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from laced.buffers import TrackBuffers
from laced.commands import common_dt
from laced.config import Config
from laced.errors import LacedError
from laced.lace_map import LaceMap
from laced.messages import MapEvent, PredictionFrame, TrackFrame
from laced.methods import make_predictors, preset
from laced.observations import Observations
from laced.outgoing import Outgoing
from laced.fixedjson import FrameWriter
from laced.predictors.base import History, Prediction
from laced.refine import OnlineRefiner, RefineSettings
from laced.selection import select

log = logging.getLogger(__name__)

# Beyond this many half-lives (weight below 0.1 %) forgetting wipes the map: worth a warning.
FORGOTTEN_HALF_LIVES = 10
# Frames running in which a source's every track starts over after a gap before that is said.
GAP_FRAMES_WARNED = 5

# Published coordinates are rounded to 0.1 mm: far below tracking noise, and it halves the JSON.
POINT_DECIMALS = 4
# Published scores (log_prob, probability, laminar_dominance) are rounded to 1e-6.
SCORE_DECIMALS = 6


@dataclass
class FrameOutput:
    """What one frame produced. ids, history (P, O + 1, 2) and prediction cover the persons
    predicted, in the order of the message's persons; outgoing is that message (None when no
    person was predictable); observations are the new learning-grid points of the frame."""

    source: str
    index: int
    stamp_s: float
    ids: list[str]
    history: np.ndarray
    prediction: Prediction | None
    outgoing: Outgoing | None
    observations: Observations
    rejected: Counter = field(default_factory=Counter)
    first_rejected: dict[str, int] = field(default_factory=dict)  # reason: frame index of its first entry

    @property
    def message(self) -> PredictionFrame | None:
        return None if self.outgoing is None else self.outgoing.frame


class Pipeline:
    """Buffers, predictor and (optionally) the online refiner of one run.

    maps: loaded maps by kind; the 'lace' map, if any, gives on_map and laminar dominance and is
    the one refined (it is mutated in place). learn: override ``config.learn.enabled``.
    """

    def __init__(self, maps: dict[str, Any], config: Config, learn: bool | None = None) -> None:
        self.config = config
        p = config.predict
        self.maps = maps
        self.dt_s = common_dt(maps)
        self.horizon_steps = max(1, int(round(p.horizon_s / self.dt_s)))
        self.method = p.method
        self.options = preset(p.preset, radius_m=p.radius_m, select_samples=p.select_samples or None)
        self.predictor = make_predictors([p.method], maps, self.options)[p.method]
        self.lace_map: LaceMap | None = maps.get("lace")
        lim = config.limits
        # Enough raw samples per person to cover O * dt at the highest accepted frame rate.
        ring = int(np.clip(np.ceil(p.obs_steps * self.dt_s * lim.max_frames_per_s) + 2, 8, 512))
        self.buffers = TrackBuffers(self.dt_s, p.obs_steps, p.max_gap_s, lim.track_timeout_s, lim.max_persons, ring)
        self.sources: dict[str, int] = {}
        self._next_source_id = 0
        self._writer = FrameWriter(POINT_DECIMALS, SCORE_DECIMALS)
        self._ahead: tuple[int, np.random.Generator] | None = None  # see prepare
        self.refiner: OnlineRefiner | None = None
        self._age_checked = False
        self._gap_frames: dict[str, int] = {}  # per source: frames running in which every track started over
        want_learning = config.learn.enabled if learn is None else learn
        if want_learning:
            self.refiner = self._make_refiner()
        # The first frame then costs what the others do, not the build of the lookup tables.
        self._warm_up()

    def _make_refiner(self) -> OnlineRefiner | None:
        m, lc = self.lace_map, self.config.learn
        if m is None:
            log.warning("learning is on but no LaCE map is loaded; serving without refinement")
            return None
        if not m.has_running_sums_:
            log.warning("the LaCE map has no running sums (imported); serving it frozen")
            return None
        if lc.half_life_s is not None:
            # inf forgets nothing: the map's half-life is then dropped (also from its snapshots),
            # not kept as inf, which would rescale every sum at every batch for nothing.
            m.half_life_s = None if math.isinf(lc.half_life_s) else lc.half_life_s
        return OnlineRefiner(
            m,
            RefineSettings(lc.batch_observations, lc.growth, lc.growth_radius_m, lc.growth_min_observations, lc.max_pooled,
                           lc.max_clusters),
        )

    @property
    def learning(self) -> bool:
        return self.refiner is not None

    def source_id(self, source: str) -> int | None:
        """Integer id of a source; None once ``limits.max_sources`` distinct ones are known."""
        sid = self.sources.get(source)
        if sid is None:
            if len(self.sources) >= self.config.limits.max_sources:
                return None
            sid = self.sources[source] = self._next_source_id
            self._next_source_id += 1
        return sid

    def forget_source(self, source: str) -> int:
        """Forget a source that went silent and its persons (how many); its place is free."""
        sid = self.sources.pop(source, None)
        self._gap_frames.pop(source, None)
        return 0 if sid is None else self.buffers.forget_source(sid)

    def process(self, source: str, frame: TrackFrame, index: int) -> FrameOutput:
        """Ingest frame ``index`` of ``source`` and predict its predictable persons in one batch."""
        sid = self.source_id(source)
        if sid is None:
            raise LacedError(f"more than {self.config.limits.max_sources} sources")
        persons = frame.persons
        ids = [p.id for p in persons]
        # Column by column: a list of floats fills an array faster than a list of pairs does.
        xy = np.empty((len(persons), 2))
        xy[:, 0] = [p.x_m for p in persons]
        xy[:, 1] = [p.y_m for p in persons]
        ing = self.buffers.update(sid, frame.stamp_s, ids, xy)
        n_predicted = int(np.count_nonzero(ing.predictable))
        if n_predicted == len(ing.ids):  # everyone (most frames): the buffers' own list and array
            predicted, history = ing.ids, ing.history
        else:
            keep = np.flatnonzero(ing.predictable)
            predicted, history = [ing.ids[i] for i in keep.tolist()], ing.history[keep]
        self._note_gaps(source, ing.gaps, n_predicted)
        out = FrameOutput(
            source=source, index=index, stamp_s=frame.stamp_s, ids=predicted, history=history, prediction=None,
            outgoing=None, observations=ing.observations, rejected=ing.rejected, first_rejected=ing.first_rejected,
        )
        if n_predicted == 0:
            return out
        pred = self.predictor.predict(History(out.history, self.dt_s), self.horizon_steps, self.drawn_samples,
                                      self._generator(index))
        out.prediction = pred
        out.outgoing = self._outgoing(source, frame, out.ids, out.history[:, -1], pred)
        return out

    def prepare(self, index: int) -> None:
        """Make frame ``index``'s generator ahead, between frames. Made on the frame's own clock
        it cost 0.1-0.2 ms of a 50-person frame: the seeding code runs once a frame, so it always
        meets cold caches (measured after the 100 ms between frames at 10 Hz)."""
        self._ahead = (index, np.random.default_rng((self.config.predict.seed, index)))

    def _generator(self, index: int) -> np.random.Generator:
        """``default_rng((seed, index))``: the one `prepare` made when it is frame ``index``'s."""
        ahead, self._ahead = self._ahead, None
        if ahead is not None and ahead[0] == index:
            return ahead[1]
        return np.random.default_rng((self.config.predict.seed, index))

    def _note_gaps(self, source: str, gaps: int, predictable: int) -> None:
        """A tracker slower than 1 / predict.max_gap_s starts every track over at every frame:
        nobody is ever predicted and nothing is rejected, so say why once in a while."""
        if predictable:
            self._gap_frames.pop(source, None)
        if predictable or not gaps:
            return
        n = self._gap_frames[source] = self._gap_frames.get(source, 0) + 1
        if n == GAP_FRAMES_WARNED:
            gap = self.config.predict.max_gap_s
            log.warning("source %s: every person's track started over in %d frames running (samples more than "
                        "predict.max_gap_s %g s apart), so none is predicted; a tracker slower than %.3g Hz needs "
                        "a longer predict.max_gap_s", source, n, gap, 1.0 / gap)

    @property
    def drawn_samples(self) -> int:
        """Samples drawn per person: the published ones, or more for the single output."""
        return max(self.config.predict.samples, self.options.select_samples or 0)

    def single_output(self, pred: Prediction) -> np.ndarray:
        """The method's one trajectory per person (P, T, 2), chosen as `laced eval` chooses it."""
        if self.predictor.deterministic:
            return pred.positions[:, 0]
        return select(pred, self.options.select, None, self.options.select_temperature)[0]

    def learn(self, obs: Observations) -> list[MapEvent]:
        """Refine the map with a frame's observations; when that changed the map, rebuild the
        predictor's tables now (between frames) rather than on the next frame's clock."""
        if self.refiner is None or not len(obs):
            return []
        if not self._age_checked:
            self._age_checked = True
            self._warn_if_forgotten(obs)
        events = self.refiner.add(obs)
        if events:
            self._warm_up()
        return events

    def _warn_if_forgotten(self, obs: Observations) -> None:
        """Say so when forgetting will wipe the map: its data ended many half-lives before the
        first observation learned (a 2012 map served today with a half-life of a week), so the
        first batch scales all it learned to nothing and the map starts over from that batch."""
        m = self.lace_map
        if m.half_life_s is None or not m.n_seen_:
            return
        gap_s = float(obs.t.max()) - m.t_max_
        lives = gap_s / m.half_life_s
        if lives > FORGOTTEN_HALF_LIVES:
            log.warning("the map's data ends %.3g s before the first observation learned, %.0f forgetting half-lives "
                        "(%g s): the first refinement batch scales what the map learned by 2^-%.0f, so it starts over "
                        "from the new observations; serve a recent map, a longer learn.half_life_s, or none",
                        gap_s, lives, m.half_life_s, lives)

    def _warm_up(self) -> None:
        """A throw-away prediction (its own generator: the frames' draws are untouched), so that
        tables derived lazily from the map are fresh before the next frame arrives."""
        xy = np.array([[[0.0, 0.0], [self.dt_s, 0.0]]])
        self.predictor.predict(History(xy, self.dt_s), 1, 1, np.random.default_rng(0))

    def flush(self) -> list[MapEvent]:
        return self.refiner.flush() if self.refiner is not None else []

    @property
    def map_version(self) -> int:
        return int(getattr(self.lace_map, "version_", 0)) if self.lace_map is not None else 0

    def _outgoing(self, source: str, frame: TrackFrame, ids: list[str], current: np.ndarray, pred: Prediction) -> Outgoing:
        on_map, kl = self._dominance(current, pred)
        # The published samples are the first k drawn (as top-k is scored), ranked by score.
        k = min(self.config.predict.samples, pred.n_samples)
        score = pred.log_prob[:, :k]  # (P, k)
        rank = np.argsort(-score, axis=1, kind="stable")
        rows = np.arange(len(rank))[:, None]
        score = score[rows, rank]
        finite = np.where(np.isfinite(score), score, -1e300)
        w = np.exp(finite - finite[:, :1])
        prob = w / w.sum(axis=1, keepdims=True)
        header = dict(
            stamp_s=frame.stamp_s, frame_id=frame.frame_id, map_version=self.map_version, dt_s=self.dt_s,
            horizon_s=self.horizon_steps * self.dt_s, method=self.method, source=source,
            select="constant-velocity" if self.predictor.deterministic else self.options.select,
        )
        p, _, t = pred.positions.shape[:3]
        paths = np.empty((p, k + 1, t, 2))
        paths[:, :k] = pred.positions[rows, rank]
        paths[:, k] = self.single_output(pred)
        return Outgoing(header=header, ids=ids, on_map=on_map, laminar_dominance=kl, paths=paths, log_prob=finite,
                        probability=prob, writer=self._writer)

    def _dominance(self, current: np.ndarray, pred: Prediction) -> tuple[np.ndarray, np.ndarray]:
        """On the map (a usable centre within r_s, as the LaCE predictor decides it) and the KL
        of the nearest such cluster, per person: the LaCE predictor's own answer when it gives
        one, else the same lookup."""
        m = self.lace_map
        if m is None:
            return pred.on_map[:, :, 0].any(axis=1), np.full(len(current), np.nan)
        p = self.predictor
        mine = getattr(p, "lace_map", None) is m and p.radius_m == self.config.predict.radius_m
        if pred.start_cluster is not None and mine:
            cluster = pred.start_cluster
        else:
            cluster = m.nearest_usable(current, self.config.predict.radius_m)[2]
        on = cluster >= 0
        return on, np.where(on, m.kl_.take(cluster, mode="clip"), np.nan)
