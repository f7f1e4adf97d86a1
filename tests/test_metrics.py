import numpy as np
import pytest

from laced.metrics import ade_fde, displacement, topk_ade_fde
from laced.windows import cut_windows, paper_track_filter
from laced.geometry import Bounds
from laced.tracks import Segments


def test_ade_fde_known_values():
    truth = np.zeros((2, 3, 2))
    pred = np.zeros((2, 3, 2))
    pred[0, :, 0] = [1.0, 2.0, 3.0]
    pred[1, :, 1] = [0.0, 0.0, 3.0]
    err = displacement(pred, truth)
    ade, fde, n = ade_fde(err)
    np.testing.assert_allclose(fde, [0.5, 1.0, 3.0])
    np.testing.assert_allclose(ade, [0.5, 0.75, (2.0 + 1.0) / 2])
    assert list(n) == [2, 2, 2]


def test_masked_horizons_average_only_windows_still_predicted():
    err = np.array([[1.0, 1.0, 1.0], [3.0, 3.0, 3.0]])
    valid = np.array([[True, True, True], [True, False, False]])
    ade, fde, n = ade_fde(err, valid)
    np.testing.assert_allclose(fde, [2.0, 1.0, 1.0])
    assert list(n) == [2, 1, 1]


def test_topk_takes_the_best_sample_per_window_and_horizon():
    truth = np.zeros((1, 2, 2))
    pred = np.zeros((1, 2, 2, 2))
    pred[0, 0, :, 0] = [1.0, 5.0]
    pred[0, 1, :, 0] = [4.0, 2.0]
    ade, fde = topk_ade_fde(displacement(pred, truth))
    np.testing.assert_allclose(fde, [1.0, 2.0])
    np.testing.assert_allclose(ade, [1.0, 3.0])


def _segments(lengths, xy=None):
    n = sum(lengths)
    xy = np.column_stack([np.arange(n, dtype=float), np.zeros(n)]) if xy is None else xy
    start = np.concatenate([[0], np.cumsum(lengths)])
    person = np.repeat(np.arange(len(lengths)), lengths)
    return Segments(1.0, np.arange(n, dtype=float), xy, person, start)


def test_windows_are_greedy_non_overlapping_and_inside_bounds():
    seg = _segments([30, 12, 55])
    w = cut_windows(seg, 3, 8)  # 12 points each
    # 30 -> 2 windows, 12 -> 1, 55 -> 4
    assert len(w) == 7
    np.testing.assert_allclose(w.history[0, -1], [3.0, 0.0])
    np.testing.assert_allclose(w.future[0, 0], [4.0, 0.0])
    # bounds: the current point x must be >= 10 -> first window of segment 0 starts at row 7
    inside = cut_windows(seg, 3, 8, Bounds(10.0, 1000.0, -1.0, 1.0))
    firsts = inside.history[:, -1, 0]
    assert firsts[0] == 10.0 and np.all(firsts >= 10.0)
    assert len(inside) == 1 + 1 + 4  # seg0 rows 7..18 then 19..30 no; seg1 one; seg2 four


def test_paper_filter_drops_pausing_tracks():
    walker = np.column_stack([np.arange(20.0), np.zeros(20)])
    pauser = walker.copy()
    pauser[8:14] = pauser[8]
    seg = _segments([20, 20], np.vstack([walker, pauser]))
    assert list(paper_track_filter(seg)) == [True, False]


def test_metrics_refuse_arrays_of_another_shape_by_name():
    from laced.metrics import ade_fde, displacement, topk_ade_fde

    # 2 windows of predictions against 3 of truth failed in numpy's broadcasting; (W, 1, 2)
    # truth was broadcast against every horizon of (W, T, 2) predictions without a word.
    with pytest.raises(ValueError, match=r"pred must be .* got \(2, 3, 2\) and \(3, 3, 2\)"):
        displacement(np.zeros((2, 3, 2)), np.zeros((3, 3, 2)))
    with pytest.raises(ValueError, match="pred must be"):
        displacement(np.zeros((2, 3, 2)), np.zeros((2, 1, 2)))
    with pytest.raises(ValueError, match=r"errors must be \(W, T\)"):
        ade_fde(np.ones(3))
    with pytest.raises(ValueError, match=r"errors must be \(W, S, T\)"):
        topk_ade_fde(np.ones((2, 4)))
    np.testing.assert_allclose(displacement([[[0, 0], [1, 1]]], [[[0, 0], [1, 2]]]), [[0.0, 1.0]])  # lists
