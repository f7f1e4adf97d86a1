import gzip

import numpy as np
import pytest

from laced.datasets import load_tracks
from laced.errors import DataError


def write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_reads_atc_csv_ignoring_extra_columns_and_gz(tmp_path):
    text = "1.0,7,0.5,1.5,0.9,3.0\n2.0,7,1.5,1.5,0.9,3.0\n"
    p = write(tmp_path, "a.csv", text)
    gz = tmp_path / "b.csv.gz"
    gz.write_bytes(gzip.compress(text.encode()))
    for path in (p, gz):
        tr = load_tracks([path])
        np.testing.assert_allclose(tr.xy, [[0.5, 1.5], [1.5, 1.5]])
        assert tr.person.tolist() == [7, 7] and tr.sources == (str(path),)



def test_a_byte_order_mark_before_the_first_number_is_read_past(tmp_path):
    # Spreadsheet programs save "CSV UTF-8" with one; the rows are the same.
    text = "1.0,7,0.5,1.5\n2.0,7,1.5,1.5\n"
    p = tmp_path / "bom.csv"
    p.write_bytes(b"\xef\xbb\xbf" + text.encode())
    gz = tmp_path / "bom.csv.gz"
    gz.write_bytes(gzip.compress(b"\xef\xbb\xbf" + text.encode()))
    for path in (p, gz):
        tr = load_tracks([path])
        assert tr.t.tolist() == [1.0, 2.0] and tr.person.tolist() == [7, 7]
    p.write_bytes(b"\xef\xbb\xbf" + b"1.0,7,abc,1.5\n")
    with pytest.raises(DataError, match=r"bom\.csv:1: x_m is not a number: 'abc'"):
        load_tracks([p])

@pytest.mark.parametrize(
    "text, message",
    [
        ("1.0,7,0.5\n", r"a\.csv:1: expected at least 4 comma-separated columns"),
        ("1.0,7,0.5,1.0\n2.0,7,abc,1.0\n", r"a\.csv:2: x_m is not a number: 'abc'"),
        ("1.0,7,nan,1.0\n", r"a\.csv:1: NaN or infinite value"),
        ("# comment\n1.0,7,1.0,1.0\n2.0,7.5,1.0,1.0\n", r"a\.csv:3: person_id is not an integer"),
        ("", r"a\.csv: no rows"),
    ],
)
def test_bad_csv_gives_one_clear_line(tmp_path, text, message):
    p = write(tmp_path, "a.csv", text)
    with pytest.raises(DataError, match=message) as info:
        load_tracks([p])
    assert "\n" not in str(info.value)


def test_unknown_suffix_and_missing_file(tmp_path):
    with pytest.raises(DataError, match="unknown track file type"):
        load_tracks([write(tmp_path, "a.txt", "1,2,3,4\n")])
    with pytest.raises(DataError, match="no such file"):
        load_tracks([tmp_path / "missing.csv"])


def test_a_person_id_reused_by_another_file_at_the_same_time_is_another_person(tmp_path, caplog):
    # THOR-MAGNI numbers each scenario's persons from 1: person 1 of two files, walking at the
    # same time 10 m apart, was one track jumping 10 m every sample.
    from laced.observations import Observations
    from laced.tracks import resample

    t = 1e9 + np.arange(10.0)
    a, b, c = tmp_path / "a.csv", tmp_path / "b.csv", tmp_path / "c.csv"
    np.savetxt(a, np.column_stack([t, np.ones(10), t - t[0], np.zeros(10)]), delimiter=",")
    np.savetxt(b, np.column_stack([t, np.ones(10), t - t[0], np.full(10, 10.0)]), delimiter=",")
    # the same id later, not overlapping: the same person going on (an hourly split of ATC)
    np.savetxt(c, np.column_stack([t + 10, np.ones(10), t - t[0] + 10, np.zeros(10)]), delimiter=",")
    tracks = load_tracks([a, b, c])
    assert tracks.n_persons == 2
    assert "1 person id(s) (1) are used in an earlier file" in caplog.text
    obs = Observations.from_segments(resample(tracks, 1.0, 1.5))
    assert len(obs) == 19 + 9 and obs.speed.max() < 1.01  # a and c: one track of 20 points


def test_one_path_given_alone_is_one_file(tmp_path):
    # A string is iterable: load_tracks("a.csv") looked for files named "/", "t", "m", ...
    p = write(tmp_path, "a.csv", "1.0,7,0.5,1.5\n2.0,7,1.5,1.5\n")
    for given in (p, str(p)):
        tr = load_tracks(given)
        assert tr.sources == (str(p),) and len(tr) == 2


def test_a_map_built_from_one_path_given_alone_records_that_file(tmp_path):
    from laced.build import BuildOptions, build_lace_map

    rows = [f"{t}.0,{pid},{0.5 * t + pid},{0.3 * t + 2 * pid}\n" for pid in range(3) for t in range(20)]
    p = write(tmp_path, "a.csv", "".join(rows))
    m = build_lace_map(str(p), BuildOptions(clusters=2))
    assert m.sources_ == (str(p),)  # was one source per character of the path


def test_maps_and_tracks_given_alone_to_the_library_commands_are_one_file():
    from laced.commands import evaluate_tracks, load_maps
    from laced.evaluation import EvalConfig
    from laced.resources import default_map, sample_tracks

    # load_maps("site.lace") looked for a map file named "s" (its first character).
    maps = load_maps(str(default_map()))
    assert list(maps) == ["lace"]
    result = evaluate_tracks(str(sample_tracks("test")), maps, ["cvm"], EvalConfig(horizon_steps=3, seeds=(0,)))
    assert result.extra_config["tracks"] == [str(sample_tracks("test"))]


def test_bounds_given_as_a_tuple_as_the_maps_take_them_work_for_windows_and_builds(tmp_path):
    # Both failed on the tuple: "'tuple' object has no attribute 'contains'" / "'require_some'".
    from laced.build import BuildOptions, CliffBuildOptions, build_lace_map
    from laced.geometry import Bounds
    from laced.tracks import resample
    from laced.windows import cut_windows

    rows = [f"{t}.0,{pid},{0.5 * t + pid},{0.3 * t + 2 * pid}\n" for pid in range(3) for t in range(20)]
    p = write(tmp_path, "a.csv", "".join(rows))
    seg = resample(load_tracks(p))
    box = (0.0, 6.0, 0.0, 6.0)
    np.testing.assert_array_equal(cut_windows(seg, 2, 3, box).history, cut_windows(seg, 2, 3, Bounds(*box)).history)
    assert build_lace_map(p, BuildOptions(clusters=2, bounds=box)).bounds_ == Bounds(*box)
    assert CliffBuildOptions(bounds=box).bounds == Bounds(*box)
