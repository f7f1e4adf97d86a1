"""Wrong usage of the offline commands: one line on stderr naming what is wrong, exit code 2."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from laced.cli import app
from laced.cliff_map import _check_grid_size
from laced.geometry import Bounds
from laced.tracks import Tracks
from tests.faults import immutable
from tests.test_cli import corridor_csvs, write_csv  # noqa: F401 - the shared fixture

runner = CliRunner()
TOOLS = Path(__file__).resolve().parents[1] / "tools"


def one_line_error(r, *fragments: str) -> str:
    """The single output line of a failed command, checked to hold every fragment."""
    assert r.exit_code == 2, (r.exit_code, r.output, r.exception)
    assert "Traceback" not in r.output
    lines = [line for line in r.output.splitlines() if line.strip()]
    assert lines and lines[-1].startswith("laced: error:"), r.output
    for f in fragments:
        assert f in lines[-1], (f, lines[-1])
    return lines[-1]


@pytest.fixture(scope="module")
def corridor_map(corridor_csvs, tmp_path_factory):  # noqa: F811
    train, _ = corridor_csvs
    out = tmp_path_factory.mktemp("map") / "c.lace"
    r = runner.invoke(app, ["build", str(train), "-o", str(out), "--clusters", "30"])
    assert r.exit_code == 0, r.output
    return out


def test_outputs_that_cannot_be_written_are_one_line(corridor_csvs, corridor_map, tmp_path):  # noqa: F811
    train, test = corridor_csvs
    folder = tmp_path / "a folder"
    folder.mkdir()
    a_file = tmp_path / "plain.txt"
    a_file.write_text("x")
    # a map written onto a folder: the message names the path given, not the temporary file,
    # and comes before the build
    r = runner.invoke(app, ["build", str(train), "-o", str(folder), "--clusters", "10"])
    one_line_error(r, str(folder), "is a folder; give a file name to write")
    assert "clustering" not in r.output
    r = runner.invoke(app, ["eval", str(test), "--map", str(corridor_map), "--seeds", "1", "--json", str(a_file / "r.json")])
    one_line_error(r, str(a_file))
    r = runner.invoke(app, ["plot", "map", str(corridor_map), "-o", str(a_file / "m.png")])
    one_line_error(r, str(a_file))
    r = runner.invoke(app, ["config", "show", "--config", str(folder)])
    one_line_error(r, str(folder), "Is a directory")
    r = runner.invoke(app, ["plot", "curves", str(folder)])
    one_line_error(r, str(folder), "Is a directory")


def test_eval_help_says_where_method_defaults_come_from():
    # typer renders option help as rich markup; a bare "[preset]" vanished as a style tag.
    r = runner.invoke(app, ["eval", "--help"], env={"COLUMNS": "400", "TERMINAL_WIDTH": "400"})
    assert r.exit_code == 0
    select = next(line for line in r.output.splitlines() if "--select " in line)
    assert "[default: from --preset]" in select
    assert r.output.count("[default: from --preset]") == 9
    # beta is the inverse width of the turn kernel: it was called the kernel's width
    beta = next(line for line in r.output.splitlines() if "--beta-scale" in line)
    assert "smaller turns more" in beta and "width" not in beta


def test_bad_eval_settings_name_the_field(corridor_csvs, corridor_map):  # noqa: F811
    _, test = corridor_csvs
    base = ["eval", str(test), "--map", str(corridor_map)]
    for flag, value, message in [
        ("--obs", "0", "obs_steps must be >= 1, got 0"),
        ("--horizon", "-5", "horizon_steps must be >= 1, got -5"),
        ("--samples", "0", "n_samples must be >= 1, got 0"),
        ("--seeds", "0", "seeds must hold at least one seed"),
    ]:
        line = one_line_error(runner.invoke(app, [*base, flag, value]), message)
        assert "EvalConfig(" not in line


def test_negative_beta_scale_is_rejected(corridor_csvs, corridor_map):  # noqa: F811
    # exp(-beta Delta^2) with beta < 0 grows with the turn: the predictions were silently wild.
    _, test = corridor_csvs
    r = runner.invoke(app, ["eval", str(test), "--map", str(corridor_map), "--seeds", "1", "--beta-scale", "-1"])
    one_line_error(r, "beta_scale must be finite and >= 0, got -1.0")


def test_paper_protocol_that_drops_every_track_says_so(corridor_map, tmp_path):
    # People dawdling at 0.1 m/s: long tracks, so the full protocol has windows, but the paper's
    # pause filter (5 steps apart closer than 1 m) drops every one of them.
    n, steps = 6, 40
    t = np.tile(1e9 + np.arange(steps, dtype=float), n)
    person = np.repeat(np.arange(n), steps)
    xy = np.column_stack([np.tile(0.1 * np.arange(steps), n), np.repeat(np.arange(n, dtype=float), steps)])
    csv = write_csv(tmp_path / "slow.csv", Tracks(t, person, xy))
    base = ["eval", str(csv), "--map", str(corridor_map), "--methods", "cvm"]
    assert runner.invoke(app, base).exit_code == 0
    one_line_error(runner.invoke(app, [*base, "--protocol", "paper"]), "paper protocol", f"left 0 of {n} tracks")


def test_import_cliff_rejects_a_time_step_that_is_not_positive(tmp_path):
    csv = tmp_path / "c.csv"
    np.savetxt(csv, [[0, 0, 0.1, 1.2, 0.05, 0, 0, 0.02, 1.0, 1, 1.0]], delimiter=",")
    for dt in ("0", "-1"):
        out = tmp_path / f"dt{dt}.cliff"
        one_line_error(runner.invoke(app, ["import-cliff", str(csv), "--dt", dt, "-o", str(out)]), "dt_s must be positive")
        assert not out.exists()


def test_config_show_rejects_what_serve_would(tmp_path):
    one_line_error(runner.invoke(app, ["config", "show", "--set", "predict.method=magic"]), "unknown method 'magic'")
    toml = tmp_path / "c.toml"
    toml.write_text('[predict]\npreset = "papr"\n')
    one_line_error(runner.invoke(app, ["config", "show", "--config", str(toml)]), "unknown preset 'papr'")


def test_plot_sizes_are_checked(corridor_csvs, corridor_map, tmp_path):  # noqa: F811
    _, test = corridor_csvs
    kl = ["plot", "kl", str(corridor_map), "-o", str(tmp_path / "kl.png")]
    one_line_error(runner.invoke(app, [*kl, "--resolution", "0"]), "resolution_m must be positive")
    one_line_error(runner.invoke(app, [*kl, "--resolution", "0.0001"]), "choose a larger one")
    one_line_error(runner.invoke(app, [*kl, "--reach", "-1"]), "reach_m must be positive")
    result = tmp_path / "r.json"
    r = runner.invoke(app, ["eval", str(test), "--map", str(corridor_map), "--seeds", "1", "--json", str(result), "--per-window"])
    assert r.exit_code == 0, r.output
    assert json.loads(result.read_text())["per_window"]
    for size in ("0", "-1"):
        r = runner.invoke(app, ["plot", "fde", str(result), "--bin", size, "-o", str(tmp_path / "f.png")])
        one_line_error(r, "bin_m must be positive")
    r = runner.invoke(app, ["plot", "cluster", "0", str(test), "--map", str(corridor_map), "--max-speed", "0"])
    one_line_error(r, "max_speed_m_s")
    r = runner.invoke(app, ["plot", "examples", str(test), "--map", str(corridor_map), "--methods", "cvm", "--count", "-2"])
    one_line_error(r, "count must be >= 1")


def test_cliff_grid_too_fine_for_memory_is_one_line(corridor_csvs, tmp_path):  # noqa: F811
    train, _ = corridor_csvs
    base = ["build", str(train), "--kind", "cliff", "-o", str(tmp_path / "x.cliff")]
    one_line_error(runner.invoke(app, [*base, "--grid", "0.001"]), "grid locations", "choose a larger spacing")
    # checked without building: before the check, this fit laid out billions of candidates
    with pytest.raises(ValueError, match="choose a smaller radius"):
        _check_grid_size(Bounds(0, 50, 0, 50), 0.05, 30.0, 2_000)
    _check_grid_size(Bounds(0, 50, 0, 50), 1.0, 1.0, 200_000)  # the defaults on a busy area


def test_tracks_on_one_line_need_bounds(tmp_path):
    # Their extent has no area: the build used to fail on an internal radius, or write a map
    # that could not be loaded again.
    csv = tmp_path / "line.csv"
    csv.write_text("".join(f"{1e9 + k},{p},{k * 1.2 + p},0\n" for p in range(3) for k in range(20)))
    out = tmp_path / "line.lace"
    one_line_error(runner.invoke(app, ["build", str(csv), "-o", str(out), "--clusters", "2"]), "span no area", "bounds")
    assert runner.invoke(app, ["build", str(csv), "-o", str(out), "--clusters", "2", "--bounds=0,30,-1,1"]).exit_code == 0
    assert runner.invoke(app, ["info", str(out)]).exit_code == 0


def _csv_to_mcap(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(TOOLS / "csv_to_mcap.py"), *args], capture_output=True, text=True, timeout=120)


def test_csv_to_mcap_errors_are_one_line(corridor_csvs, tmp_path):  # noqa: F811
    train, _ = corridor_csvs
    out = tmp_path / "x.mcap"
    for args, message in [
        ((str(tmp_path / "missing.csv"), "-o", str(out)), "no such file"),
        ((str(train), "-o", str(out), "--rate", "0"), "--rate must be positive"),
        ((str(train), "-o", str(out), "--site", "a/b"), "site must be one Zenoh key chunk"),
        ((str(train), "-o", str(out), "--start", "1e6"), "no samples in the window"),
        ((str(train), "-o", str(tmp_path)), str(tmp_path)),
    ]:
        p = _csv_to_mcap(*args)
        assert p.returncode == 2, (args, p.stderr)
        lines = p.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("csv_to_mcap: error:") and message in lines[0], (args, p.stderr)
    assert not out.exists()
    p = _csv_to_mcap(str(train), "-o", str(out), "--rate", "2.5")
    assert p.returncode == 0, p.stderr
    assert "frames at 2.5 Hz" in p.stdout and out.stat().st_size > 0


def test_a_figure_named_without_suffix_is_reported_as_written(corridor_csvs, corridor_map, tmp_path):  # noqa: F811
    # matplotlib appends ".png" to such a name; the commands said they wrote the name as given.
    _, test = corridor_csvs
    r = runner.invoke(app, ["plot", "map", str(corridor_map), "-o", str(tmp_path / "flow")])
    assert r.exit_code == 0, r.output
    assert f"wrote {tmp_path / 'flow.png'}" in r.output and (tmp_path / "flow.png").is_file()
    r = runner.invoke(app, ["eval", str(test), "--map", str(corridor_map), "--seeds", "1", "--plot", str(tmp_path / "curves")])
    assert r.exit_code == 0, r.output
    assert f"wrote {tmp_path / 'curves.png'}" in r.output and (tmp_path / "curves.png").is_file()


def test_info_json_of_an_imported_map_is_valid_json(tmp_path):
    # An imported map has no time span (NaN), and json.dumps wrote it as NaN, which JSON lacks.
    csv, out = tmp_path / "c.csv", tmp_path / "c.cliff"
    np.savetxt(csv, [[0, 0, 0.1, 1.2, 0.05, 0, 0, 0.02, 1.0, 1, 1.0]], delimiter=",")
    assert runner.invoke(app, ["import-cliff", str(csv), "-o", str(out)]).exit_code == 0
    r = runner.invoke(app, ["info", str(out), "--json"])
    assert r.exit_code == 0, r.output

    def refuse(constant):
        raise ValueError(f"not JSON: {constant}")

    summary = json.loads(r.output, parse_constant=refuse)
    assert summary["time_span_s"] == [None, None] and summary["kind"] == "cliff"


def test_a_max_gap_below_the_sampling_interval_is_named(corridor_csvs, corridor_map, tmp_path):  # noqa: F811
    # 1 Hz tracks with --max-gap 0.5 are split at every sample; the error said only that no
    # track was long enough.
    train, test = corridor_csvs
    r = runner.invoke(app, ["build", str(train), "-o", str(tmp_path / "x.lace"), "--max-gap", "0.5"])
    one_line_error(r, "sampled every 1 s", "max_gap_s = 0.5")
    r = runner.invoke(app, ["eval", str(test), "--map", str(corridor_map), "--max-gap", "0.5"])
    one_line_error(r, "no evaluation windows", "sampled every 1 s", "max_gap_s = 0.5")


def test_positions_not_in_metres_are_named_before_a_map_is_built(corridor_tracks, tmp_path):
    # A site's export in millimetres built a map without a word: every observation in the
    # fastest speed bin (5 m/s and over), the map's area 1000 times the site's.
    mm = Tracks(corridor_tracks.t, corridor_tracks.person, corridor_tracks.xy * 1000.0)
    path = write_csv(tmp_path / "mm.csv", mm)
    for kind_args in (["--clusters", "30"], ["--kind", "cliff"]):
        r = runner.invoke(app, ["build", str(path), "-o", str(tmp_path / "mm.map"), *kind_args])
        one_line_error(r, "m/s, faster than anyone walks", "are x_m, y_m in metres?")
        assert not (tmp_path / "mm.map").exists()
    metres = write_csv(tmp_path / "m.csv", corridor_tracks)  # the same walks in metres build
    assert runner.invoke(app, ["build", str(metres), "-o", str(tmp_path / "m.lace"), "--clusters", "30"]).exit_code == 0


def test_an_empty_mcap_log_says_it_is_empty(tmp_path):
    # The reader's EndOfFile has no text, and the message ended in "()".
    log = tmp_path / "empty.mcap"
    log.write_bytes(b"")
    one_line_error(runner.invoke(app, ["replay", str(log)]), "not a readable MCAP file (empty file)")


def test_eval_and_replay_check_their_outputs_before_the_work(corridor_csvs, corridor_map, tmp_path):  # noqa: F811
    # An output folder nobody may write into (chattr +i: not even root) failed only after the
    # whole evaluation, which on a day of data is minutes.
    _, test = corridor_csvs
    locked = tmp_path / "locked"
    locked.mkdir()
    with immutable(locked):
        for option in ("--json", "--plot"):
            r = runner.invoke(app, ["eval", str(test), "--map", str(corridor_map), option, str(locked / "out")])
            line = one_line_error(r, str(locked / "out"), "cannot write into")
            assert "ADE" not in r.output and "wrote" not in r.output, line
        r = runner.invoke(app, ["replay", str(tmp_path / "missing.mcap"), "--json", str(locked / "r.json")])
        one_line_error(r, "cannot write into")
    r = runner.invoke(app, ["eval", str(test), "--map", str(corridor_map), "--json", str(tmp_path)])
    one_line_error(r, "is a folder")


def test_a_step_far_too_fine_for_memory_is_one_line(corridor_csvs, tmp_path):  # noqa: F811
    # A nanosecond time step asks numpy for terabytes, which it refuses at once (a traceback).
    train, _ = corridor_csvs
    r = runner.invoke(app, ["build", str(train), "--dt", "1e-9", "-o", str(tmp_path / "x.lace")])
    one_line_error(r, "out of memory: Unable to allocate")


def test_a_missing_cliff_map_is_asked_for_with_an_option_the_command_has(corridor_csvs, corridor_map):  # noqa: F811
    # The message sent 'laced plot examples' users to --cliff-map, which only eval has.
    _, test = corridor_csvs
    r = runner.invoke(app, ["plot", "examples", str(test), "--map", str(corridor_map), "--methods", "cvm,cliff"])
    line = one_line_error(r, "needs a CLiFF map", "--map")
    assert "--cliff-map" not in line


def test_replay_refuses_a_log_given_twice(tmp_path):
    # Every frame was replayed, scored and learned from twice, silently.
    from laced.resources import sample_log

    log = tmp_path / "a.mcap"
    log.write_bytes(sample_log().read_bytes())
    r = runner.invoke(app, ["replay", str(log), str(tmp_path / "." / "a.mcap")])
    one_line_error(r, "given twice")


def test_build_refuses_the_other_kinds_settings(corridor_csvs, tmp_path):  # noqa: F811
    # '--kind cliff --clusters 100' built a CLiFF-map and ignored --clusters without a word.
    train, _ = corridor_csvs
    out = str(tmp_path / "x.map")
    r = runner.invoke(app, ["build", str(train), "--kind", "cliff", "--clusters", "100", "--half-life", "60", "-o", out])
    one_line_error(r, "--clusters, --half-life: not a setting of a cliff map")
    one_line_error(runner.invoke(app, ["build", str(train), "--grid", "0.5", "-o", out]), "--grid: not a setting of a lace map")
    assert runner.invoke(app, ["build", str(train), "--kind", "cliff", "--grid", "2", "-o", out]).exit_code == 0


def test_table_i_and_the_curves_figure_name_the_samples_the_single_output_used(
    corridor_csvs, corridor_map, tmp_path, monkeypatch  # noqa: F811
):
    # The default single output is the weighted mean of 20 samples (top-k: the first 5); Table I
    # and the figure's title said "weighted of 5" while the run's own header said "of 20".
    import matplotlib.figure

    titles = []
    suptitle = matplotlib.figure.Figure.suptitle
    monkeypatch.setattr(matplotlib.figure.Figure, "suptitle", lambda fig, t, **kw: titles.append(t) or suptitle(fig, t, **kw))
    _, test = corridor_csvs
    png = tmp_path / "c.png"
    r = runner.invoke(app, ["eval", str(test), "--map", str(corridor_map), "--seeds", "1", "--protocol", "both", "--plot", str(png)])
    assert r.exit_code == 0, r.output
    assert "Table I: at 20 s, metres; weighted of 20, top-k: best of 5" in r.output
    assert len(titles) == 2 and all("weighted of 20" in t for t in titles), titles


def test_protocol_both_reports_the_full_run_when_the_paper_protocol_keeps_no_window(corridor_map, tmp_path):  # noqa: F811
    # Every track pauses (standing 6 s): the paper protocol drops them all, and --protocol both
    # stopped with its error after printing the full run, whose JSON was never written.
    t = np.arange(40.0)
    x = np.where(t < 10, t, np.where(t < 16, 10.0, t - 6.0))
    rows = [(2e9 + k + 100 * p, p, x[k] + 3 * p, 0.5 * p) for p in range(3) for k in range(len(t))]
    csv = tmp_path / "pausing.csv"
    np.savetxt(csv, np.array(rows), delimiter=",", fmt=["%.3f", "%d", "%.3f", "%.3f"])
    js = tmp_path / "both.json"
    r = runner.invoke(app, ["eval", str(csv), "--map", str(corridor_map), "--seeds", "1", "--protocol", "both",
                            "--json", str(js)])
    assert r.exit_code == 0, r.output
    assert "paper protocol is left out" in r.output and "--protocol full scores them all" in r.output
    assert list(json.loads(js.read_text())["protocols"]) == ["full"]
    r = runner.invoke(app, ["eval", str(csv), "--map", str(corridor_map), "--seeds", "1", "--protocol", "paper"])
    one_line_error(r, "no evaluation windows under the paper protocol")


def test_options_that_would_do_nothing_are_refused(corridor_csvs, corridor_map, tmp_path):  # noqa: F811
    # Each of these ran and silently ignored the option the user gave.
    from laced.resources import sample_log

    _, test = corridor_csvs
    r = runner.invoke(app, ["eval", str(test), "--map", str(corridor_map), "--per-window"])
    one_line_error(r, "--per-window writes into the --json file")
    r = runner.invoke(app, ["replay", str(sample_log()), "--speed", "10", "--connect", "tcp/127.0.0.1:9"])
    one_line_error(r, "--speed, --connect: settings of --publish")
    r = runner.invoke(app, ["replay", str(sample_log()), "--publish", "--json", str(tmp_path / "r.json"), "--no-learn"])
    one_line_error(r, "--learn, --json: scoring settings; --publish only sends the frames")


def test_replay_refuses_to_save_a_map_it_would_not_refine(tmp_path):
    # The map written would have been the one read, as if it had learned from the log.
    from laced.resources import default_cliff_map, sample_log
    from tests.test_import_mat import write_reference

    mat, div, *_ = write_reference(tmp_path)
    imported = tmp_path / "imported.lace"
    assert runner.invoke(app, ["import-mat", str(mat), str(div), "-o", str(imported)]).exit_code == 0
    out = tmp_path / "refined.lace"
    for args, why in (
        (["--no-learn"], "with --no-learn, the replay refines nothing"),
        (["--learn", "--map", str(default_cliff_map()), "--method", "cliff"], "there is no LaCE map in this replay"),
        (["--learn", "--map", str(imported)], "the LaCE map has no running sums (imported), so it cannot be refined"),
    ):
        r = runner.invoke(app, ["replay", str(sample_log()), *args, "--save-map", str(out)])
        one_line_error(r, f"--save-map: {why}", "there is no refined map to write")
        assert "predictions scored" not in r.output and not out.exists()


def test_bounds_that_miss_every_point_say_where_the_points_are(corridor_csvs, tmp_path):  # noqa: F811
    # They were accepted by the importers, and a map "of" an empty area was written.
    from tests.test_import_mat import write_reference

    train, _ = corridor_csvs
    mat, div, centers, _, _ = write_reference(tmp_path)
    cliff = tmp_path / "c.csv"
    np.savetxt(cliff, [[0, 0, 0.1, 1.2, 0.05, 0, 0, 0.02, 1.0, 1, 1.0]], delimiter=",")
    far = "--bounds=100,200,100,200"
    for args, what in (
        (["import-mat", str(mat), str(div)], "4 cluster centres"),
        (["import-cliff", str(cliff)], "1 map locations"),
        (["build", str(train), "--clusters", "5"], "observations"),
        (["build", "--kind", "cliff", str(train)], "observations"),
    ):
        out = tmp_path / "out.map"
        one_line_error(runner.invoke(app, [*args, far, "-o", str(out)]), f"bounds 100,200,100,200 hold none of the", what, "they lie in x")
        assert not out.exists()
    lo, hi = centers.min(axis=0), centers.max(axis=0)
    inside = f"--bounds={lo[0] - 1},{hi[0] + 1},{lo[1] - 1},{hi[1] + 1}"
    assert runner.invoke(app, ["import-mat", str(mat), str(div), inside, "-o", str(tmp_path / "ok.lace")]).exit_code == 0


def test_a_publish_pace_that_is_not_positive_is_named_before_any_work():
    # It was found only after the log was read and the Zenoh session opened, as 'speed must be
    # positive' without the option's name. Nothing listens at the endpoint: no session is opened.
    from laced.resources import sample_log

    for speed in ("0", "-2", "nan"):
        r = runner.invoke(app, ["replay", str(sample_log()), "--publish", "--speed", speed, "--connect", "tcp/127.0.0.1:9"])
        one_line_error(r, "--speed must be a positive pace factor")


@pytest.mark.parametrize("command", [["info", "--json"], ["config", "show"]])
def test_output_into_a_reader_that_stopped_ends_quietly(command):
    # `laced info --json MAP | head -n 1`: printed 'laced: error: [Errno 32] Broken pipe' and
    # exited 2 whenever the reader had gone before the output was written.
    from laced.resources import default_map

    args = [*command, str(default_map())] if command[0] == "info" else command
    read_end, write_end = os.pipe()
    os.close(read_end)  # the reader is gone before anything is written: every write fails
    try:
        proc = subprocess.run([sys.executable, "-m", "laced", *args], stdout=write_end, stderr=subprocess.PIPE,
                              text=True, timeout=120)
    finally:
        os.close(write_end)
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr


def test_the_daemon_bench_explains_its_arguments():
    # README: `python tools/daemon_bench.py 60`; its --help (and --no-record) were read as the
    # number of seconds: a ValueError traceback.
    r = subprocess.run([sys.executable, str(TOOLS / "daemon_bench.py"), "--help"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "seconds" in r.stdout and "--no-record" in r.stdout, r.stderr
    r = subprocess.run([sys.executable, str(TOOLS / "daemon_bench.py"), "sixty"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr and "invalid float value" in r.stderr


def test_an_output_that_is_also_an_input_is_refused_before_the_work(corridor_csvs, corridor_map, tmp_path):  # noqa: F811
    # `laced build day.csv -o day.csv` wrote the map over the tracks it was built from, and
    # `replay LOG --save-map LOG` (or --json LOG) would have written over the recording.
    from laced.resources import sample_log

    train, test = corridor_csvs
    log = tmp_path / "a.mcap"
    log.write_bytes(sample_log().read_bytes())
    for args, victim in (
        (["build", str(train), "-o", str(train)], train),
        (["eval", str(test), "--map", str(corridor_map), "--json", str(corridor_map)], corridor_map),
        (["eval", str(test), "--map", str(corridor_map), "--json", str(test)], test),
        (["replay", str(log), "--learn", "--save-map", str(log)], log),
        (["replay", str(log), "--json", str(tmp_path / "." / log.name)], log),
    ):
        before = victim.read_bytes()
        one_line_error(runner.invoke(app, args), str(victim.name), "is also an input of this command")
        assert victim.read_bytes() == before
    # The one output that may be an input: --save-map over its --map refines that map in place.
    _refined_in_place(log, tmp_path / "site.lace")


def _refined_in_place(log, site):
    """``site``, a copy of the bundled map, refined in place by a replay of ``log``."""
    from laced import mapfile
    from laced.resources import default_map

    site.write_bytes(default_map().read_bytes())
    r = runner.invoke(app, ["replay", str(log), "--learn", "--map", str(site), "--save-map", str(site)])
    assert r.exit_code == 0, r.output
    assert mapfile.load(site).version_ > mapfile.load(default_map()).version_
    return r


def test_a_refined_map_keeps_its_growth_pool_for_the_next_replay(tmp_path, caplog):
    """What the sample log pooled beyond the map is kept beside the map --save-map writes, and
    pooled again by a replay of that map; not once another map is written over the file."""
    from laced import poolfile
    from laced.resources import default_map, sample_log

    log, site = sample_log(), tmp_path / "site.lace"
    r = _refined_in_place(log, site)
    pool = poolfile.pool_path(site)
    kept = len(poolfile.load(pool))
    assert kept > 0 and f"and {pool}: the {kept:,} observations it pooled for growth" in " ".join(r.output.split())
    info = runner.invoke(app, ["info", str(site), "--json"])
    assert json.loads(info.output)["growth_pool"] == {"file": str(pool), "observations": kept}
    info = runner.invoke(app, ["info", str(site)])
    assert f"growth_pool: {kept:,} observations pooled beyond the map, in {pool}" in " ".join(info.output.split())
    r = runner.invoke(app, ["replay", str(log), "--learn", "--map", str(site)])
    assert r.exit_code == 0, r.output
    assert f"{kept:,} observations of its growth pool pooled again" in " ".join(r.output.split())
    site.write_bytes(default_map().read_bytes())  # another map, written by another tool
    r = runner.invoke(app, ["replay", str(log), "--learn", "--map", str(site)])
    assert r.exit_code == 0, r.output
    assert "growth pool pooled again" not in r.output
    assert f"{pool}: written with another map than {site}" in caplog.text and "replaying without it" in caplog.text
    info = runner.invoke(app, ["info", str(site)])
    assert info.exit_code == 0 and "growth_pool" not in info.output
    assert f"{pool}: written with another map than {site}" in " ".join(info.output.split())
