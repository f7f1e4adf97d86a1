import numpy as np
import pytest

from laced.buffers import TrackBuffers
from laced.observations import Observations
from laced.tracks import Tracks, resample


def _tracker_rows(seed=1, n_persons=25, n_frames=2500):
    """Raw samples of a 10 Hz tracker with jittered frame times, persons entering and leaving,
    and some tracks interrupted by gaps longer than max_gap."""
    rng = np.random.default_rng(seed)
    frame_t = 1e9 + np.cumsum(rng.uniform(0.08, 0.12, n_frames))
    rows = []
    for p in range(n_persons):
        a, b = sorted(rng.choice(n_frames, 2, replace=False))
        idx = np.arange(a, b)
        if p % 3 == 0 and len(idx) > 100:
            g = int(rng.integers(20, len(idx) - 40))
            idx = np.concatenate([idx[:g], idx[g + int(rng.integers(5, 40)):]])
        xy = np.cumsum(rng.normal(0, 0.1, (len(idx), 2)), axis=0) + rng.normal(0, 10, 2)
        rows += [(frame_t[i], p, q[0], q[1]) for i, q in zip(idx, xy)]
    rows = np.array(rows)
    return rows[np.argsort(rows[:, 0], kind="stable")]


def _feed(buf, rows, source=0):
    ts, starts = np.unique(rows[:, 0], return_index=True)
    ends = np.append(starts[1:], len(rows))
    for t, a, b in zip(ts, starts, ends):
        yield t, rows[a:b], buf.update(source, float(t), [str(int(x)) for x in rows[a:b, 1]], rows[a:b, 2:4])


def _sorted(o: Observations) -> Observations:
    return o[np.lexsort((o.xy[:, 1], o.xy[:, 0], o.t))]


def test_online_learning_grid_equals_offline_resample():
    rows = _tracker_rows()
    tracks = Tracks(rows[:, 0].copy(), rows[:, 1].astype(np.int64), rows[:, 2:4].copy())
    offline = _sorted(Observations.from_segments(resample(tracks, 1.0, 1.5)))
    buf = TrackBuffers(1.0, 3, 1.5, 3.0, 100, ring=64)
    online = _sorted(Observations.concatenate([ing.observations for _, _, ing in _feed(buf, rows)]))
    assert len(online) == len(offline) > 1000
    np.testing.assert_allclose(online.t, offline.t, atol=1e-9)
    np.testing.assert_allclose(online.xy, offline.xy, atol=1e-9)
    np.testing.assert_allclose(online.speed, offline.speed, atol=1e-9)
    np.testing.assert_allclose(np.cos(online.direction - offline.direction), 1.0, atol=1e-9)


def test_history_is_the_track_at_now_minus_j_dt():
    rows = _tracker_rows(seed=2, n_persons=6)
    buf = TrackBuffers(1.0, 3, 1.5, 3.0, 100, ring=64)
    checked = 0
    for t, frame, ing in _feed(buf, rows):
        for pid, hist, ok in zip(ing.ids, ing.history, ing.predictable):
            mine = rows[rows[:, 1] == int(pid)]
            mine = mine[mine[:, 0] <= t]
            # the current piece of this person: back to the last gap longer than max_gap
            gaps = np.flatnonzero(np.diff(mine[:, 0]) > 1.5)
            piece = mine[gaps[-1] + 1:] if len(gaps) else mine
            q = t - np.arange(3, -1, -1)
            inside = q >= piece[0, 0]
            want = np.column_stack([np.interp(q, piece[:, 0], piece[:, 2]), np.interp(q, piece[:, 0], piece[:, 3])])
            np.testing.assert_allclose(hist[inside], want[inside], atol=1e-9)
            assert np.isnan(hist[~inside]).all()
            assert ok == inside[-2:].all()
            checked += 1
    assert checked > 1000


def test_expiry_limits_and_stale_samples():
    buf = TrackBuffers(1.0, 3, 1.5, timeout_s=3.0, max_persons=2)
    xy = np.zeros((3, 2))
    ing = buf.update(0, 100.0, ["a", "b", "c"], xy)
    assert ing.ids == ["a", "b"] and ing.rejected["persons_limit"] == 1 and buf.n_tracked == 2
    assert ing.first_rejected == {"persons_limit": 2}  # the entry the log names
    ing = buf.update(0, 100.0, ["a"], xy[:1])
    assert ing.ids == [] and ing.rejected["stale_sample"] == 1 and ing.first_rejected == {"stale_sample": 0}
    # listed twice in one frame: neither entry is taken, the person keeps their last sample
    ing = buf.update(0, 101.0, ["a", "a"], np.array([[5.0, 0.0], [6.0, 0.0]]))
    assert ing.ids == [] and ing.rejected["duplicate_person"] == 2 and ing.first_rejected == {"duplicate_person": 0}
    ing = buf.update(0, 101.4, ["a"], np.array([[1.4, 0.0]]))
    assert ing.ids == ["a"] and not ing.rejected
    np.testing.assert_allclose(ing.history[0, -2:], [[0.4, 0], [1.4, 0]])
    # b has not been seen for more than 3 s of its source's time: forgotten, the slot reused
    ing = buf.update(0, 103.9, ["c"], xy[:1])
    assert ing.ids == ["c"] and buf.n_tracked == 2
    # another source's clock does not expire source 0's persons
    buf.update(1, 200.0, [], np.zeros((0, 2)))
    assert buf.n_tracked == 2
    # a source gone silent is forgotten as a whole, its slots reused
    assert buf.forget_source(0) == 2 and buf.n_tracked == 0
    assert buf.update(1, 201.0, ["x", "y"], xy[:2]).ids == ["x", "y"]
    ing = TrackBuffers(1.0, 3, 1.5, 3.0, 10).update(0, 100.0, ["b", "a", "b"], xy)
    assert ing.ids == ["a"] and ing.first_rejected == {"duplicate_person": 0}


def test_invalid_settings_are_named():
    with pytest.raises(ValueError, match="dt_s=0"):
        TrackBuffers(0, 3, 1.5, 3.0, 10)


def test_persons_expire_on_the_frame_a_full_scan_would_expire_them():
    # Two sources at their own clocks, persons coming and going, some frames out of order:
    # the tracked set after every frame is the brute-force rule's (seen within the timeout of
    # their source's frame time), although the buffers scan only when someone may be due.
    rng = np.random.default_rng(7)
    buf = TrackBuffers(1.0, 3, 1.5, timeout_s=3.0, max_persons=500)
    last: dict[tuple[int, str], float] = {}
    clock = {0: 1000.0, 1: 5000.0}
    expired = 0
    for _ in range(3000):
        src = int(rng.integers(2))
        clock[src] += float(rng.uniform(0.05, 0.3))
        stamp = clock[src] - (float(rng.uniform(0.5, 2.0)) if rng.random() < 0.05 else 0.0)
        ids = sorted({str(i) for i in rng.integers(0, 40, int(rng.integers(0, 8)))})
        gone = [k for k, t in last.items() if k[0] == src and t < stamp - 3.0]
        expired += len(gone)
        for k in gone:
            del last[k]
        for pid in ids:
            if last.get((src, pid), -np.inf) < stamp:
                last[(src, pid)] = stamp
        buf.update(src, stamp, ids, rng.normal(0, 5, (len(ids), 2)))
        assert {k for k in buf._key if k is not None} == set(last)
    assert expired > 100


def test_a_recorded_log_with_persons_listed_twice_reads_offline_as_the_buffers_took_it():
    # A tracker lists some persons twice in a frame (a ghost entry 3 m off). The buffers take
    # neither entry; `laced build`/`eval` on the recording must see the same track (they took
    # the first entry, so the offline learning grid had points the daemon never learned).
    from laced.mcaplog import LoggedFrame, frames_to_tracks
    from laced.messages import PersonObservation, TrackFrame

    rows = _tracker_rows(seed=3, n_persons=8, n_frames=600)
    rng = np.random.default_rng(3)
    logged = []
    ts, starts = np.unique(rows[:, 0], return_index=True)
    for n, (t, a, b) in enumerate(zip(ts, starts, np.append(starts[1:], len(rows)))):
        persons = [PersonObservation(id=int(r[1]), x_m=r[2], y_m=r[3]) for r in rows[a:b]]
        if rng.random() < 0.2:
            ghost = persons[int(rng.integers(len(persons)))]
            persons.insert(0, PersonObservation(id=ghost.id, x_m=ghost.x_m + 3.0, y_m=ghost.y_m))
        logged.append(LoggedFrame("cam", n, int(t * 1e9), TrackFrame(stamp_s=float(t), persons=persons)))
    buf = TrackBuffers(1.0, 3, 1.5, 3.0, 100, ring=64)
    online, dropped = [], 0
    for f in logged:
        xy = np.array([(p.x_m, p.y_m) for p in f.frame.persons])
        ing = buf.update(0, f.frame.stamp_s, [p.id for p in f.frame.persons], xy)
        online.append(ing.observations)
        dropped += ing.rejected["duplicate_person"]
    assert dropped > 50
    online = _sorted(Observations.concatenate(online))
    offline = _sorted(Observations.from_segments(resample(frames_to_tracks(logged)[0], 1.0, 1.5)))
    assert len(online) == len(offline) > 80
    np.testing.assert_allclose(online.xy, offline.xy, atol=1e-9)


@pytest.mark.parametrize("rate_hz", [1.0, 2.5, 10.0, 30.0])
def test_history_at_a_grid_time_is_laced_eval_s_window(rate_hz):
    # A map of dt 0.4 s (as THOR-MAGNI's): wherever a frame falls on the track's grid, the
    # daemon's history is the window `laced eval` cuts there (resample + cut_windows); the
    # difference is the rounding of unix stamps (about 2e-7 s).
    from laced.windows import cut_windows

    rng = np.random.default_rng(int(rate_hz * 10))
    t = 1.7e9 + 0.123 + np.arange(int(60 * rate_hz)) / rate_hz
    xy = np.cumsum(rng.normal(0, 0.05, (len(t), 2)), axis=0) + np.column_stack([1.2 * (t - t[0]), np.zeros(len(t))])
    windows = cut_windows(resample(Tracks(t, np.zeros(len(t), np.int64), xy), 0.4, 1.5), 5, 5)
    buf = TrackBuffers(0.4, 5, 1.5, 3.0, 4, ring=64)
    history = {k: buf.update(0, float(s), ["7"], xy[k:k + 1]).history[0] for k, s in enumerate(t)}
    at = np.searchsorted(t, windows.t_now - 1e-6)
    on_grid = np.abs(t[np.minimum(at, len(t) - 1)] - windows.t_now) < 1e-6
    assert on_grid.sum() >= 2
    for i in np.flatnonzero(on_grid):
        np.testing.assert_allclose(history[at[i]], windows.history[i], atol=1e-5)


@pytest.mark.parametrize("ring", [4, 64])
def test_history_after_restarts_and_slots_reused_across_sources(ring):
    # The history search reads a window of each person's ring and relies on what lies before
    # their samples there: nothing of an earlier piece of theirs (a gap shorter than O dt) nor
    # of a slot's earlier occupant (another source, whose clock is 1000 s ahead). Persons come,
    # go, pause and are refused at the persons limit; trackers run at 1 to 30 Hz. Every
    # history is the current piece's interpolation (its newest ``ring`` samples), NaN before it.
    rng = np.random.default_rng(11)
    dt, steps, max_gap = 1.0, 3, 1.5
    buf = TrackBuffers(dt, steps, max_gap, 3.0, 12, ring=ring)
    clock = {0: 1000.0, 1: 2000.0}
    rate = {0: 30.0, 1: 1.0}
    seen: dict[tuple[int, str], list[tuple[float, float, float]]] = {}
    checked = nan_rows = refused = 0
    for k in range(3000):
        src = int(rng.integers(2))
        if k % 500 == 0:
            rate[src] = float(rng.choice([1.0, 2.5, 10.0, 30.0]))
        clock[src] += rng.uniform(0.7, 1.3) / rate[src] + (rng.uniform(1.6, 2.9) if rng.random() < 0.02 else 0.0)
        ids = sorted({str(i) for i in rng.integers(0, 16, int(rng.integers(0, 10)))})
        xy = rng.normal(0, 5, (len(ids), 2))
        ing = buf.update(src, clock[src], ids, xy)
        refused += ing.rejected["persons_limit"]
        taken = {pid: p for pid, p in zip(ids, xy)}
        for pid, hist in zip(ing.ids, ing.history):
            samples = seen.setdefault((src, pid), [])
            if samples and clock[src] - samples[-1][0] > max_gap:
                samples.clear()  # a new piece
            samples.append((clock[src], *taken[pid]))
            piece = np.array(samples[-ring:])
            q = clock[src] - dt * np.arange(steps, -1, -1)
            inside = q >= piece[0, 0]
            want = np.column_stack([np.interp(q, piece[:, 0], piece[:, 1]), np.interp(q, piece[:, 0], piece[:, 2])])
            np.testing.assert_allclose(hist[inside], want[inside], rtol=0, atol=1e-9)
            assert np.isnan(hist[~inside]).all()
            checked += 1
            nan_rows += int((~inside).sum())
    assert checked > 5000 and nan_rows > 1000 and refused > 100
