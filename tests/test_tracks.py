import numpy as np
import pytest

from laced.observations import Observations, observed_motion, observed_turn_rate
from laced.tracks import Tracks, resample


def test_resample_linear_motion_is_exact_and_anchored_at_first_sample():
    t = np.array([10.0, 10.4, 11.9, 12.5, 13.05])
    xy = np.column_stack([2.0 * (t - 10.0), -1.0 * (t - 10.0)])
    seg = resample(Tracks(t, np.zeros(5, dtype=np.int64), xy), dt_s=0.5, max_gap_s=2.0)
    assert seg.n_segments == 1
    np.testing.assert_allclose(seg.t, 10.0 + 0.5 * np.arange(7))
    np.testing.assert_allclose(seg.xy[:, 0], 2.0 * (seg.t - 10.0))
    np.testing.assert_allclose(seg.xy[:, 1], -(seg.t - 10.0))


def test_resample_splits_at_gaps_and_persons_and_drops_short_pieces():
    t = np.array([0.0, 1.0, 2.0, 5.0, 6.0, 9.0, 0.0, 1.0])
    person = np.array([1, 1, 1, 1, 1, 1, 2, 2])
    xy = np.zeros((8, 2))
    seg = resample(Tracks(t, person, xy), dt_s=1.0, max_gap_s=1.5)
    # pieces: p1 [0,1,2], p1 [5,6], p1 [9] (dropped: one point), p2 [0,1]
    assert list(seg.lengths) == [3, 2, 2]
    assert list(seg.person[seg.start[:-1]]) == [1, 1, 2]


def test_resample_unsorted_input_and_duplicate_timestamps():
    t = np.array([2.0, 0.0, 1.0, 1.0])
    xy = np.array([[2.0, 0.0], [0.0, 0.0], [1.0, 0.0], [1.0, 0.0]])
    seg = resample(Tracks(t, np.zeros(4, dtype=np.int64), xy))
    np.testing.assert_allclose(seg.xy[:, 0], [0.0, 1.0, 2.0])


def test_observations_from_finite_differences():
    t = np.arange(4.0)
    xy = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 2.0], [1.0, 2.0]])
    obs = Observations.from_segments(resample(Tracks(t, np.zeros(4, dtype=np.int64), xy)))
    np.testing.assert_allclose(obs.speed, [1.0, 2.0, 0.0])
    np.testing.assert_allclose(obs.direction[:2], [0.0, np.pi / 2])
    np.testing.assert_allclose(obs.xy, xy[1:])


def test_observed_motion_weights_recent_velocities_most():
    # velocities (oldest first): 1 m/s east, 1 m/s east, 2 m/s north
    hist = np.array([[[0, 0], [1, 0], [2, 0], [2, 2]]], dtype=float)
    speed, heading = observed_motion(hist, 1.0, 1.5)
    w = np.exp(-0.5 * (np.array([3.0, 2.0, 1.0]) / 1.5) ** 2)
    np.testing.assert_allclose(speed, (w @ [1.0, 1.0, 2.0]) / w.sum())
    np.testing.assert_allclose(heading, np.arctan2(w[2], w[0] + w[1]))


def test_observed_motion_with_missing_leading_points_and_standing_person():
    hist = np.array(
        [[[np.nan, np.nan], [np.nan, np.nan], [0, 0], [0, 1.5]], [[3, 3], [3, 3], [3, 3], [3, 3]]], dtype=float
    )
    speed, heading = observed_motion(hist, 0.5)
    np.testing.assert_allclose(speed, [3.0, 0.0])
    np.testing.assert_allclose(heading, [np.pi / 2, 0.0])


def test_velocity_speed_estimate_ignores_jitter_and_matches_a_straight_walk():
    jitter = np.array([[[0, 0], [0.3, 0], [0, 0], [0.3, 0]]], dtype=float)  # 0.3 m/s back and forth
    straight = np.array([[[0, 0], [1, 1], [2, 2], [3, 3]]], dtype=float)
    w = np.exp(-0.5 * (np.array([3.0, 2.0, 1.0]) / 1.5) ** 2)
    s_speeds, _ = observed_motion(jitter, 1.0, 1.5, "speeds")
    s_velocity, _ = observed_motion(jitter, 1.0, 1.5, "velocity")
    np.testing.assert_allclose(s_speeds, 0.3)
    np.testing.assert_allclose(s_velocity, 0.3 * (w[0] - w[1] + w[2]) / w.sum())
    np.testing.assert_allclose(observed_motion(straight, 1.0, 1.5, "velocity")[0], np.sqrt(2))
    np.testing.assert_allclose(observed_motion(straight, 1.0, 1.5, "speeds")[0], np.sqrt(2))
    with pytest.raises(ValueError, match="speed estimate"):
        observed_motion(straight, 1.0, 1.5, "fast")


def test_turn_rate_of_a_walker_on_a_circle():
    omega, r, dt = 0.2, 5.0, 0.5  # rad/s, m, s
    a = omega * dt * np.arange(4)
    circle = np.stack([r * np.cos(a), r * np.sin(a)], axis=-1)[None]
    np.testing.assert_allclose(observed_turn_rate(circle, dt), omega, rtol=1e-9)
    np.testing.assert_allclose(observed_turn_rate(circle[:, ::-1], dt), -omega, rtol=1e-9)
    # steps slower than the floor carry no direction: no turn
    assert observed_turn_rate(circle * 0.01, dt)[0] == 0.0


@pytest.mark.parametrize(
    "t, person, xy, message",
    [
        ([0.0, 1.0, 2.0], [1, 1, 1], [[0, 0], [np.nan, 1], [2, 2]], "NaN or infinite t or xy"),  # spread by resample
        ([0.0, np.nan, 2.0], [1, 1, 1], [[0, 0], [1, 1], [2, 2]], "NaN or infinite t or xy"),  # track dropped silently
        (["0", "1"], [1, 1], [[0, 0], [1, 1]], "t must hold numbers"),  # failed inside np.diff
        ([0.0, 1.0], [1.5, 1.5], [[0, 0], [1, 1]], "person ids must be integers"),  # kept as a float id
    ],
)
def test_tracks_refuse_what_the_file_readers_refuse(t, person, xy, message):
    with pytest.raises(ValueError, match=message):
        Tracks(t, person, xy)


def test_tracks_take_integral_float_ids_as_integers():
    assert Tracks([0.0, 1.0], [3.0, 3.0], [[0, 0], [1, 1]]).person.dtype == np.int64


def test_resample_and_cut_windows_refuse_what_is_no_number_of_seconds_or_steps_by_name():
    from laced.windows import cut_windows

    tracks = Tracks([0.0, 1.0, 2.0], [7, 7, 7], [[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])
    for kwargs, name in (({"dt_s": None}, "dt_s"), ({"dt_s": "1"}, "dt_s"), ({"max_gap_s": None}, "max_gap_s")):
        with pytest.raises(ValueError, match=f"{name} must be a positive number of seconds"):  # was a TypeError
            resample(tracks, **kwargs)
    with pytest.raises(ValueError, match="need integers obs_steps"):  # was an IndexError
        cut_windows(resample(tracks), 1.0, 1)
