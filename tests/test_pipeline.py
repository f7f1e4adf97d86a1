import numpy as np

from laced import mapfile
from laced.config import load_config
from laced.pipeline import Pipeline
from laced.resources import default_map
from laced.selection import select
from tests.walkers import walker_frames


def run(config, frames):
    pipe = Pipeline({"lace": mapfile.load(default_map())}, config, learn=False)
    return pipe, [pipe.process("t", f, i) for i, f in enumerate(frames)]


def test_single_output_is_the_methods_choice_from_all_drawn_samples():
    cfg = load_config(None, {"predict.select_samples": 20, "predict.samples": 5})
    pipe, outs = run(cfg, walker_frames(n_persons=6, duration_s=8.0))
    out = next(o for o in outs if o.message is not None)
    assert out.prediction.n_samples == 20 and pipe.drawn_samples == 20
    msg = out.message
    assert msg.select == "weighted"
    chosen = select(out.prediction, "weighted", None, pipe.options.select_temperature)[0]
    for i, person in enumerate(msg.persons):
        assert len(person.trajectories) == 5  # the first k drawn, ranked
        scores = [t.log_prob for t in person.trajectories]
        assert scores == sorted(scores, reverse=True) and person.best == 0
        np.testing.assert_allclose(person.output, chosen[i], atol=1e-4)
        np.testing.assert_allclose(sum(t.probability for t in person.trajectories), 1.0, atol=1e-5)


def test_default_daemon_draws_only_the_published_samples_and_paper_preset_outputs_the_best():
    pipe, outs = run(load_config(None, {}), walker_frames(n_persons=4, duration_s=6.0))
    out = next(o for o in outs if o.message is not None)
    assert out.prediction.n_samples == 5
    paper, outs = run(load_config(None, {"predict.preset": "paper"}), walker_frames(n_persons=4, duration_s=6.0))
    msg = next(o for o in outs if o.message is not None).message
    assert msg.select == "most-likely"
    for person in msg.persons:
        np.testing.assert_allclose(person.output, person.trajectories[person.best].points)


def test_published_dominance_is_the_lookup_of_the_nearest_usable_cluster_whichever_method(corridor_map, corridor_tracks):
    # LaCE-LHMP hands over the cluster its first step sampled; CVM has none, so the pipeline
    # asks the map's lookup itself. Both must publish the same on_map and KL, on and off the map,
    # with clusters that never saw data (unusable) among the labels.
    from laced.lace_map import LaceMap
    from laced.observations import Observations
    from laced.predictors.base import History
    from laced.tracks import resample

    b = corridor_map.bounds_
    empty = [[b.xmin, b.ymin], [b.xmax, b.ymax], [b.xmin, b.ymax]]
    obs = Observations.from_segments(resample(corridor_tracks))
    centres = np.vstack([empty, corridor_map.cluster_centers_])
    m = LaceMap(len(centres), centers=centres, bounds=tuple(b)).fit(obs)
    assert not m.usable_[:3].all() and m.usable_[3:].all()
    rng = np.random.default_rng(4)
    b = m.bounds_
    spread = np.column_stack([rng.uniform(b.xmin - 5, b.xmax + 5, 200), rng.uniform(b.ymin - 5, b.ymax + 5, 200)])
    near_centres = m.cluster_centers_[rng.integers(0, len(centres), 200)] + rng.normal(0, 0.8, (200, 2))
    current = np.vstack([spread, near_centres])
    hist = History(np.stack([current - [1.0, 0.0], current], axis=1), m.dt_s)
    answers = []
    for method in ("lace", "cvm"):
        pipe = Pipeline({"lace": m}, load_config(None, {"predict.method": method}), learn=False)
        pred = pipe.predictor.predict(hist, 3, 2, np.random.default_rng(0))
        assert (pred.start_cluster is not None) == (method == "lace")
        answers.append(pipe._dominance(current, pred))
    (on_lace, kl_lace), (on_cvm, kl_cvm) = answers
    np.testing.assert_array_equal(on_lace, on_cvm)
    np.testing.assert_array_equal(kl_lace, kl_cvm)
    assert 50 < on_lace.sum() < 350, on_lace.sum()
    usable = np.flatnonzero(m.usable_)
    d = np.linalg.norm(current[:, None] - m.cluster_centers_[usable][None], axis=2)
    nearest = usable[d.argmin(axis=1)]
    np.testing.assert_array_equal(on_lace, d.min(axis=1) <= 1.0)
    np.testing.assert_allclose(kl_lace[on_lace], m.kl_[nearest[on_lace]])
    assert np.isnan(kl_lace[~on_lace]).all()


def test_a_half_life_that_will_wipe_the_map_is_warned_about_once(caplog):
    # The bundled map's data is of 2012: learning today with a half-life of a day scales all it
    # learned by 2^-5000 at the first batch, which silently replaced the map by that batch.
    frames = walker_frames(n_persons=4, duration_s=6.0, t0=1.7e9)

    def learn(half_life_s):
        cfg = load_config(None, {"learn.half_life_s": half_life_s, "learn.batch_observations": 5})
        pipe = Pipeline({"lace": mapfile.load(default_map())}, cfg, learn=True)
        caplog.clear()
        with caplog.at_level("WARNING", logger="laced.pipeline"):
            for i, f in enumerate(frames):
                pipe.learn(pipe.process("t", f, i).observations)
        return pipe, [r.getMessage() for r in caplog.records]

    pipe, said = learn(86_400.0)
    assert len(said) == 1 and "forgetting half-lives (86400 s): the first refinement batch scales" in said[0]
    assert pipe.lace_map.n_obs_.sum() < 100  # what it warned of: the 39,848 of 2012 are gone
    pipe, said = learn(1e10)  # three centuries: 2 % of the map forgotten, nothing said
    assert said == [] and pipe.lace_map.n_obs_.sum() > 38_000


def test_an_infinite_half_life_switches_off_a_maps_own_forgetting():
    # A half-life once set was carried by the map and its snapshots: no setting turned it off.
    frames = walker_frames(n_persons=4, duration_s=6.0, t0=1.7e9)
    served = mapfile.load(default_map())
    served.half_life_s = 86_400.0  # as a snapshot of a daemon that forgot brings it
    cfg = load_config(None, {"learn.half_life_s": float("inf"), "learn.batch_observations": 5})
    pipe = Pipeline({"lace": served}, cfg, learn=True)
    for i, f in enumerate(frames):
        pipe.learn(pipe.process("t", f, i).observations)
    assert pipe.refiner.batches > 0 and pipe.lace_map.n_obs_.sum() > 39_848  # nothing of 2012 forgotten
    assert mapfile.from_bytes(mapfile.to_bytes(pipe.lace_map)).half_life_s is None


def test_a_tracker_too_slow_for_max_gap_is_told_why_nobody_is_predicted(caplog):
    # Every 2 s is over predict.max_gap_s (1.5 s): each sample starts its person's track over,
    # so nobody is ever predicted, and nothing was rejected or logged.
    def predicted(rate_hz):
        pipe = Pipeline({"lace": mapfile.load(default_map())}, load_config(None), learn=False)
        caplog.clear()
        with caplog.at_level("WARNING", logger="laced.pipeline"):
            n = sum(pipe.process("slow", f, i).prediction is not None
                    for i, f in enumerate(walker_frames(n_persons=3, rate_hz=rate_hz, duration_s=30.0)))
        return n, [r.getMessage() for r in caplog.records]

    n, said = predicted(0.5)
    assert n == 0 and len(said) == 1
    assert "source slow: every person's track started over in 5 frames running" in said[0]
    assert "slower than 0.667 Hz needs a longer predict.max_gap_s" in said[0]
    n, said = predicted(1.0)
    assert n > 10 and said == []


def test_predicted_persons_are_the_buffers_predictable_ones_whether_or_not_all_are():
    # A frame where everyone is predictable hands the buffers' arrays on as they are; one where
    # someone has just entered picks the predictable rows. Both are what the buffers say.
    from laced.buffers import TrackBuffers

    frames = walker_frames(n_persons=8, duration_s=20.0)
    pipe = Pipeline({"lace": mapfile.load(default_map())}, load_config(None, {}), learn=False)
    b = pipe.buffers
    twin = TrackBuffers(b.dt_s, b.obs_steps, b.max_gap_s, b.timeout_s, b.max_persons, b.ring)
    kinds = set()
    for i, frame in enumerate(frames):
        out = pipe.process("t", frame, i)
        xy = np.array([(p.x_m, p.y_m) for p in frame.persons]).reshape(-1, 2)
        ing = twin.update(0, frame.stamp_s, [p.id for p in frame.persons], xy)
        assert out.ids == [pid for pid, ok in zip(ing.ids, ing.predictable) if ok]
        np.testing.assert_array_equal(out.history, ing.history[ing.predictable])
        assert (out.prediction is None) == (not out.ids)
        if out.prediction is not None:
            assert len(out.prediction.positions) == len(out.ids)
        kinds.add((bool(ing.predictable.any()), bool(ing.predictable.all())))
    assert {(True, True), (True, False)} <= kinds


def test_a_generator_made_ahead_gives_the_frame_its_own_draws():
    # The worker makes frame n + 1's generator between frames; a prepared one for another
    # frame (a frame that was rejected meanwhile) must not be used.
    frames = walker_frames(n_persons=5, duration_s=8.0)
    _, plain = run(load_config(None, {}), frames)
    pipe = Pipeline({"lace": mapfile.load(default_map())}, load_config(None, {}), learn=False)
    ahead = []
    for i, f in enumerate(frames):
        ahead.append(pipe.process("t", f, i))
        pipe.prepare(i + 1 if i % 3 else i + 2)  # every third, the wrong frame's
    got = [o.prediction.positions for o in ahead if o.prediction is not None]
    want = [o.prediction.positions for o in plain if o.prediction is not None]
    assert len(got) == len(want) > 5 and all(np.array_equal(a, b) for a, b in zip(got, want))
    # and a generator is used once: the same frame number again draws afresh, as before
    pipe.prepare(7)
    first = pipe._generator(7).random()
    assert pipe._generator(7).random() == first
