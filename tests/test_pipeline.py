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
