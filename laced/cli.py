"""The `laced` command line: thin wrappers, each calling one library function."""

from __future__ import annotations

import functools
import inspect
import json
import math
import os
import sys
import typing
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from laced import mapfile
from laced.errors import LacedError, NoWindowsError

app = typer.Typer(
    name="laced",
    help="Long-term human motion prediction with LaCE maps of dynamics. Units: metres, seconds, m/s.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
console = Console(soft_wrap=True)
err_console = Console(stderr=True, soft_wrap=True)


def _print_version(value: bool) -> None:
    if value:
        from laced import __version__

        console.print(f"laced {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[bool, typer.Option("--version", callback=_print_version, is_eager=True,
                                          help="Print laced's version and exit.")] = False,
) -> None:
    pass


def user_errors(fn):
    """Turn laced's own errors into one line on stderr and exit code 2, never a traceback."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except BrokenPipeError:
            # `laced info --json MAP | head -n 1`: the reader had what it wanted; not an error.
            _stdout_gone()
        except (LacedError, ValueError) as exc:
            _error_line(str(exc))
        except OSError as exc:
            # A path the user gave that cannot be read or written: a folder, a read-only or
            # missing place, a full disk. The errno text names it; a traceback would not help.
            names = [n for n in (exc.filename, exc.filename2) if n is not None]
            _error_line(f"{' -> '.join(map(str, names))}: {exc.strerror}" if names and exc.strerror else str(exc))
        except MemoryError as exc:
            # Settings far too fine (a time step of nanoseconds, a huge sample count): numpy
            # refuses the allocation up front and says how large it would have been.
            _error_line(f"out of memory: {str(exc) or 'an allocation failed'}; check the sizes and steps given")

    return wrapper


def _stdout_gone() -> None:
    """The reader of stdout stopped reading: point stdout at /dev/null, so that Python's own
    flush of it at exit does not fail on the closed pipe again."""
    os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())


def _error_line(message: str):
    from laced import journal

    at = f"<{journal.ERROR}>" if journal.is_journal(sys.stderr) else ""  # the journal's priority err
    err_console.print(f"{at}[bold red]laced: error:[/] {escape(message)}", highlight=False, soft_wrap=True)
    raise typer.Exit(2) from None


def _progress() -> Progress:
    return Progress(
        TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
        console=err_console, transient=True, disable=not err_console.is_terminal,
    )


def _bounds(text: Optional[str]):
    from laced.geometry import Bounds

    return None if text is None else Bounds.parse(text)


def _can_write(*outputs: Optional[Path], inputs=()) -> None:
    """Fail before the work, not after it, when an output file cannot be written, or is one of
    the command's ``inputs`` (a typo there wrote a map over the tracks or the recording it was
    made from)."""
    import tempfile

    read = {Path(p).resolve() for p in inputs or ()}
    for path in outputs:
        if path is None:
            continue
        if path.resolve() in read:
            raise LacedError(f"{path}: is also an input of this command; give another file name to write")
        if path.is_dir():
            raise LacedError(f"{path}: is a folder; give a file name to write")
        path.parent.mkdir(parents=True, exist_ok=True)
        try:  # a real write: permission bits say nothing for root or on a read-only mount
            with tempfile.TemporaryFile(dir=path.parent):
                pass
        except OSError as exc:
            raise LacedError(f"{path}: cannot write into {path.parent} ({exc.strerror})") from None


def _refuse_given(ctx: typer.Context, names, why: str) -> None:
    """An error naming the options among ``names`` given on the command line, which this run
    would otherwise ignore in silence."""
    flag = {p.name: max(p.opts, key=len) for p in ctx.command.params}
    given = [flag[n] for n in names if ctx.get_parameter_source(n).name not in ("DEFAULT", "DEFAULT_MAP")]
    if given:
        raise LacedError(f"{', '.join(given)}: {why}")


def _check_refinable(maps: dict, learning: bool, learn: Optional[bool]) -> None:
    """Refuse --save-map before the replay when it would refine nothing (the map written
    would be the one read)."""
    model = maps.get("lace")
    if model is None:
        why = "there is no LaCE map in this replay (only a LaCE map is refined)"
    elif not model.has_running_sums_:
        why = "the LaCE map has no running sums (imported), so it cannot be refined"
    elif not learning:
        why = "with --no-learn" if learn is False else "the log was recorded with learning off (add --learn)"
        why += ", the replay refines nothing"
    else:
        return
    raise LacedError(f"--save-map: {why}; there is no refined map to write")


def _default_tracks(paths: Optional[list[Path]], split: str) -> list[Path]:
    from laced.resources import sample_tracks

    return list(paths) if paths else [sample_tracks(split)]


BoundsOpt = Annotated[
    Optional[str], typer.Option("--bounds", help="Area XMIN,XMAX,YMIN,YMAX in metres (default: the data's extent).")
]


@app.command()
@user_errors
def build(
    ctx: typer.Context,
    tracks: Annotated[Optional[list[Path]], typer.Argument(help="Track files (ATC-style CSV). Default: the bundled sample's train split.")] = None,
    output: Annotated[Path, typer.Option("-o", "--output", help="Map file to write.")] = Path("map.lace"),
    clusters: Annotated[int, typer.Option(help="Number of K-means clusters K.")] = 500,
    bounds: BoundsOpt = None,
    dt: Annotated[float, typer.Option(help="Time step of the map (s); tracks are resampled to it.")] = 1.0,
    max_gap: Annotated[float, typer.Option(help="Split tracks at gaps longer than this (s).")] = 1.5,
    seed: Annotated[int, typer.Option(help="Seed of K-means.")] = 0,
    sigma_direction: Annotated[float, typer.Option(help="Measurement model direction sigma (degrees).")] = 15.0,
    sigma_speed: Annotated[float, typer.Option(help="Measurement model speed sigma (m/s).")] = 0.3,
    half_life: Annotated[Optional[float], typer.Option(help="Forgetting half-life for later refinement (s of data time).")] = None,
    compact: Annotated[bool, typer.Option(help="Store tables as float32, deflated (smaller file).")] = False,
    kind: Annotated[str, typer.Option(help="Map kind: lace (K-means clusters) or cliff (CLiFF-map on a grid).")] = "lace",
    grid: Annotated[float, typer.Option(help="cliff: grid spacing (m).")] = 1.0,
    radius: Annotated[float, typer.Option(help="cliff: a grid location uses the observations within this radius (m).")] = 1.0,
) -> None:
    """Build a map of dynamics from person tracks: LaCE (default) or CLiFF (--kind cliff)."""
    from laced.build import BuildOptions, build_lace_map

    # Each kind reads only its own settings; one of the other kind's, given, was silently ignored.
    others = {"cliff": ("clusters", "seed", "sigma_direction", "sigma_speed", "half_life"), "lace": ("grid", "radius")}
    _refuse_given(ctx, others.get(kind, ()), f"not a setting of a {kind} map (--kind {'lace' if kind == 'cliff' else 'cliff'} has it)")
    _can_write(output, inputs=tracks)
    if kind == "cliff":
        return _build_cliff(tracks, output, bounds, dt, max_gap, grid, radius, compact)
    if kind != "lace":
        raise LacedError(f"unknown map kind {kind!r}; choose lace or cliff")
    opts = BuildOptions(clusters, _bounds(bounds), dt, max_gap, seed, sigma_direction, sigma_speed, half_life)
    with err_console.status("building map") as status:
        model = build_lace_map(_default_tracks(tracks, "train"), opts, stage=status.update)
    mapfile.save(model, output, compact=compact)
    s = model.summary()
    console.print(
        f"wrote {output}: {s['clusters']} clusters from {s['observations']:,} observations, "
        f"KL median {s['kl_nats']['median']:.3f} nats"
    )


def _build_cliff(tracks, output, bounds, dt, max_gap, grid, radius, compact) -> None:
    from laced.build import CliffBuildOptions, build_cliff_map

    opts = CliffBuildOptions(grid_spacing_m=grid, radius_m=radius, bounds=_bounds(bounds), dt_s=dt, max_gap_s=max_gap)
    with err_console.status("building CLiFF-map") as status:
        model = build_cliff_map(_default_tracks(tracks, "train"), opts, stage=status.update)
    mapfile.save(model, output, compact=compact)
    s = model.summary()
    console.print(
        f"wrote {output}: CLiFF-map of {s['locations']} locations, {s['components']} components "
        f"from {s['observations']:,} observations"
    )


@app.command()
@user_errors
def info(
    map_file: Annotated[Path, typer.Argument(help="Map file.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False,
) -> None:
    """Describe a map file: kind, clusters, bounds, provenance, whether it can be refined, and the growth pool kept beside it (its name + .pool), if one."""
    from laced import poolfile
    from laced.report import summary_lines

    model = mapfile.load(map_file)
    s = model.summary()
    try:
        pool, pool_error = poolfile.load_beside(map_file), None
    except LacedError as exc:
        pool, pool_error = None, str(exc)
    if pool is not None:
        s["growth_pool"] = {"file": str(poolfile.pool_path(map_file)), "observations": len(pool)}
    if as_json:
        # Imported maps have no time span (NaN): JSON has no NaN, so it is written as null.
        print(json.dumps(_nan_to_null(s), indent=2, allow_nan=False))
        return
    # The version counts refinement batches (predictions carry it as map_version), not the file format.
    grows = " (one more with every refinement batch)" if s.get("has_running_sums") else ""
    console.print(f"[bold]{map_file}[/]: {s['kind']} map, map_version {s['version']}{grows}")
    for line in summary_lines({k: v for k, v in s.items() if k not in ("kind", "version")}):
        console.print(f"  {line}", highlight=False)
    if not s.get("has_running_sums", True):
        console.print("  [yellow]no running sums: this map predicts but cannot be refined (partial_fit)[/]")
    if pool_error is not None:
        console.print(f"  [yellow]{escape(pool_error)}: laced serve and replay leave it out[/]", highlight=False)


def _nan_to_null(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _nan_to_null(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_nan_to_null(v) for v in value]
    return value


@app.command("import-mat")
@user_errors
def import_mat(
    mat: Annotated[Path, typer.Argument(help="Authors' lace_laminar_*.mat.")],
    divergences: Annotated[Path, typer.Argument(help="Authors' lace_divergences_*.csv.")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Map file to write.")] = Path("imported.lace"),
    bounds: BoundsOpt = None,
) -> None:
    """Import the LaCE-LHMP authors' published map (laminar components and KL)."""
    from laced.import_mat import import_lace_mat

    _can_write(output, inputs=(mat, divergences))

    model = import_lace_mat(mat, divergences, _bounds(bounds))
    mapfile.save(model, output)
    console.print(f"wrote {output}: {model.n_clusters_} clusters (no running sums: predicts, cannot be refined)")


@app.command("import-cliff")
@user_errors
def import_cliff(
    csv: Annotated[Path, typer.Argument(help="Authors' CLiFF-map CSV (x, y, theta_mean_rad, speed_mean, cov_tt, cov_ts, cov_st, cov_ss, weight, motion_ratio, observation_ratio).")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Map file to write.")] = Path("imported.cliff"),
    dt: Annotated[float, typer.Option(help="Time step (s) the map describes (the authors' ATC maps: 1).")] = 1.0,
    bounds: BoundsOpt = None,
) -> None:
    """Import a CLiFF-map published by the CLiFF-LHMP authors."""
    from laced.import_cliff import import_cliff_csv

    _can_write(output, inputs=(csv,))

    model, lifted = import_cliff_csv(csv, dt, _bounds(bounds))
    mapfile.save(model, output)
    s = model.summary()
    note = f"; {lifted} near-singular covariances lifted to eigenvalues >= 1e-6" if lifted else ""
    console.print(f"wrote {output}: CLiFF-map of {s['locations']} locations, {s['components']} components{note}")


# Help of the method settings whose default the preset decides. The brackets are escaped: typer
# renders option help as rich markup, which took a bare "[preset]" for a style tag and dropped it.
FROM_PRESET = " \\[default: from --preset]"


@app.command("eval")
@user_errors
def eval_(
    tracks: Annotated[Optional[list[Path]], typer.Argument(help="Track files to score on. Default: the bundled sample's test split.")] = None,
    map_files: Annotated[Optional[list[Path]], typer.Option("--map", help="Map file(s), any kind; default: the bundled default maps.")] = None,
    cliff_maps: Annotated[Optional[list[Path]], typer.Option("--cliff-map", help="A CLiFF map file (the same as giving it to --map).")] = None,
    methods: Annotated[str, typer.Option(help="Comma-separated methods (cvm, lace, cliff).")] = "cvm,lace",
    obs: Annotated[int, typer.Option(help="Observed steps O_p (velocities) before the current point.")] = 3,
    horizon: Annotated[int, typer.Option(help="Prediction horizon in steps of the map's dt.")] = 20,
    samples: Annotated[int, typer.Option(help="Samples per person (k of top-k).")] = 5,
    seeds: Annotated[int, typer.Option(help="Number of seeds (0..N-1); mean and std are over seeds.")] = 3,
    bounds: BoundsOpt = None,
    protocol: Annotated[str, typer.Option(help="full (every window, full horizon), paper (the authors') or both.")] = "full",
    max_gap: Annotated[float, typer.Option(help="Split tracks at gaps longer than this (s).")] = 1.5,
    json_out: Annotated[Optional[Path], typer.Option("--json", help="Write the results as JSON here.")] = None,
    per_window: Annotated[bool, typer.Option("--per-window", help="Also write each window's position and errors into --json (for 'laced plot fde').")] = False,
    plot: Annotated[Optional[Path], typer.Option(help="Draw ADE/FDE against horizon into this PNG (--protocol both: OUT-full.png, OUT-paper.png).")] = None,
    # ---- method settings: a preset, and single settings that override it (README, "Beyond the paper")
    preset: Annotated[str, typer.Option(help="Method settings: default (laced's) or paper (the LaCE-LHMP paper's method and protocol of the single output).")] = "default",
    select: Annotated[Optional[str], typer.Option(help="Single output: most-likely, per-horizon, mean, weighted, median or mode." + FROM_PRESET)] = None,
    select_samples: Annotated[Optional[int], typer.Option(help="Samples drawn for the single output (top-k uses the first --samples of them; 0: --samples)." + FROM_PRESET)] = None,
    select_temperature: Annotated[Optional[float], typer.Option(help="Temperature (nats) of --select weighted." + FROM_PRESET)] = None,
    radius: Annotated[Optional[float], typer.Option(help="Map reach r_s (m): farther from every centre is off the map." + FROM_PRESET)] = None,
    beta_scale: Annotated[Optional[float], typer.Option(help="LaCE: beta = scale * 10 ** KL of the turn Delta * exp(-beta * Delta ** 2) towards a drawn direction; smaller turns more (paper: 1)." + FROM_PRESET)] = None,
    speed_estimate: Annotated[Optional[str], typer.Option(help="LaCE observed speed: speeds (mean speed, paper) or velocity (length of the mean velocity)." + FROM_PRESET)] = None,
    stand_speed: Annotated[Optional[float], typer.Option(help="LaCE: persons observed slower than this (m/s) stand still (0: off)." + FROM_PRESET)] = None,
    speed_relax: Annotated[Optional[float], typer.Option(help="LaCE: speed relaxes to the map's speeds with this time constant (s; 0: off, speed held)." + FROM_PRESET)] = None,
    turn_half_life: Annotated[Optional[float], typer.Option(help="LaCE: the observed turn rate carries on, fading with this half-life (s; 0: off)." + FROM_PRESET)] = None,
) -> None:
    """Score predictors on identical windows: ADE/FDE and top-k against horizon."""
    from laced.commands import evaluate_tracks, load_maps
    from laced.evaluation import EvalConfig
    from laced.methods import parse_methods, preset as method_preset
    from laced.report import comparison_table, eval_table
    from laced.resources import default_cliff_map, default_map

    _can_write(json_out, plot, inputs=[*(tracks or []), *(map_files or []), *(cliff_maps or [])])
    if per_window and json_out is None:
        raise LacedError("--per-window writes into the --json file: give --json OUT too")
    names = parse_methods(methods)
    if protocol not in ("full", "paper", "both"):
        raise LacedError(f"unknown protocol {protocol!r}; choose one of full, paper, both")
    given = {
        "select": select, "select_samples": select_samples, "select_temperature": select_temperature,
        "radius_m": radius, "beta_scale": beta_scale, "speed_estimate": speed_estimate,
        "stand_speed_m_s": stand_speed, "speed_relax_s": speed_relax, "turn_half_life_s": turn_half_life,
    }
    # 0 switches an optional setting off.
    off = ("select_samples", "speed_relax_s", "turn_half_life_s")
    opts = method_preset(preset, **{k: (None if k in off and v == 0 else v) for k, v in given.items() if v is not None})
    protocols = ["full", "paper"] if protocol == "both" else [protocol]
    configs = [
        EvalConfig(
            obs, horizon, samples, tuple(range(seeds)), opts.select, p,
            select_samples=opts.select_samples, select_temperature=opts.select_temperature,
        )
        for p in protocols
    ]
    if not map_files:
        map_files = [default_map()] + ([default_cliff_map()] if "cliff" in names and not cliff_maps else [])
    maps = load_maps(map_files, cliff_maps or [])
    runs = {}
    for cfg in configs:
        with _progress() as progress:
            task = progress.add_task(f"predicting ({cfg.protocol})", total=None)
            try:
                result = evaluate_tracks(
                    _default_tracks(tracks, "test"), maps, names, cfg, _bounds(bounds), opts,
                    max_gap, progress=lambda done, total: progress.update(task, completed=done, total=total),
                )
            except NoWindowsError as exc:
                # --protocol both where the paper protocol keeps no window (every track pauses,
                # common in a small room): the full run is still reported and written.
                if len(configs) == 1 or cfg.protocol != "paper":
                    raise
                err_console.print(f"[yellow]the paper protocol is left out: {exc}[/]")
                continue
        result.extra_config["preset"] = preset
        runs[cfg.protocol] = result.to_json(per_window=per_window)
        console.print(eval_table(runs[cfg.protocol]))
    if len(runs) > 1:
        console.print(comparison_table(runs))
    if json_out:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        out = runs[protocols[0]] if len(protocols) == 1 else {"protocols": runs}
        json_out.write_text(json.dumps(out, indent=1))
        console.print(f"wrote {json_out}")
    if plot:
        from laced import plots

        for name, run in runs.items():
            path = plot if len(runs) == 1 else plot.with_name(f"{plot.stem}-{name}{plot.suffix}")
            console.print(f"wrote {plots.curves(run, path)}")


@app.command()
@user_errors
def schemas(
    out: Annotated[Path, typer.Option(help="Folder to write the JSON Schemas into.")] = Path("schemas"),
) -> None:
    """Write the JSON Schemas of every wire message (generated from the message types)."""
    from laced import schemas as wire_schemas

    for path in wire_schemas.write(out):
        console.print(f"wrote {path}")


# ---------------------------------------------------------------------------- daemon (laced serve)
config_app = typer.Typer(help="Settings of laced serve: one TOML file plus command-line overrides.", no_args_is_help=True)
app.add_typer(config_app, name="config")

ConfigOpt = Annotated[Optional[Path], typer.Option("--config", help="TOML file with every setting (see 'laced config show').")]
SetOpt = Annotated[
    Optional[list[str]], typer.Option("--set", help="Override one setting: section.key=value (TOML value), repeatable.")
]


def _setup_logging(level: str, fmt: str = "%(asctime)s laced %(levelname)s %(name)s: %(message)s") -> None:
    import logging

    from laced.journal import handler

    logging.basicConfig(level=level.upper(), handlers=[handler(sys.stderr, fmt)])


def _effective_config(config_file: Optional[Path], assignments: Optional[list[str]], named: dict):
    from laced.config import load_config, parse_assignment
    from laced.methods import parse_methods, preset

    # The file, then the named flags, then --set (README): the most explicit comes last.
    overrides = {k: v for k, v in named.items() if v is not None}
    overrides.update(parse_assignment(a) for a in assignments or [])
    cfg = load_config(config_file, overrides)
    # The registry of methods and presets is checked here rather than in Config, which would
    # import every predictor (a second) into every client of laced.config.
    parse_methods(cfg.predict.method)
    preset(cfg.predict.preset)
    return cfg


@config_app.command("show")
@user_errors
def config_show(config_file: ConfigOpt = None, assignments: SetOpt = None) -> None:
    """Print the effective settings as TOML (defaults, then --config, then --set)."""
    from laced.config import to_toml

    print(to_toml(_effective_config(config_file, assignments, {})), end="")


@app.command()
@user_errors
def serve(
    config_file: ConfigOpt = None,
    map_files: Annotated[Optional[list[Path]], typer.Option("--map", help="Map file(s), one per kind; default: the bundled default map. A LaCE map's growth pool kept beside it (its name + .pool: site.lace.pool, by laced replay --save-map) is pooled again.")] = None,
    listen: Annotated[Optional[list[str]], typer.Option(help="Zenoh endpoint to listen on (default tcp/127.0.0.1:7447), repeatable.")] = None,
    connect: Annotated[Optional[list[str]], typer.Option(help="Zenoh endpoint to connect to, repeatable.")] = None,
    mode: Annotated[Optional[str], typer.Option(help="Zenoh mode: peer, client or router (default peer).")] = None,
    zenoh_config: Annotated[Optional[Path], typer.Option("--zenoh-config", help="Zenoh JSON5 config file (flags above apply on top).")] = None,
    prefix: Annotated[Optional[str], typer.Option(help="Key prefix (default laced).")] = None,
    site: Annotated[Optional[str], typer.Option(help="Site key chunk (default default).")] = None,
    state_dir: Annotated[Optional[Path], typer.Option(help="Folder of map snapshots; the newest valid one is loaded at start.")] = None,
    snapshot_interval: Annotated[Optional[float], typer.Option(help="Seconds between snapshots (default 300).")] = None,
    record: Annotated[Optional[Path], typer.Option(help="Record MCAP files into this folder.")] = None,
    learn: Annotated[Optional[bool], typer.Option("--learn/--no-learn", help="Refine the map online (default on).")] = None,
    method: Annotated[Optional[str], typer.Option(help="Prediction method (default lace).")] = None,
    horizon: Annotated[Optional[float], typer.Option(help="Prediction horizon in seconds (default 20, at most 600).")] = None,
    track_timeout: Annotated[Optional[float], typer.Option(help="Forget persons unseen for this long, s of their source's stamps (default 3); a source that goes silent altogether is forgotten after limits.source_idle_s (60 s).")] = None,
    max_persons: Annotated[Optional[int], typer.Option(help="Persons tracked at once at most (default 2000).")] = None,
    assignments: SetOpt = None,
) -> None:
    """Serve predictions over Zenoh: tracks in, ranked trajectories out, the map refined online.

    Keys: {prefix}/{site}/tracks/{source} (TrackFrame in), {prefix}/{site}/predictions/{source}
    (PredictionFrame out), queryables {prefix}/{site}/status and {prefix}/{site}/map (?format=lace:
    the map file), liveliness {prefix}/{site}/alive/{instance}. Stop with SIGTERM or Ctrl-C.
    """
    from laced.service import serve as run_service

    named = {
        "maps": [str(p) for p in map_files] if map_files else None,
        "zenoh.listen": listen, "zenoh.connect": connect, "zenoh.mode": mode,
        "zenoh.config_file": str(zenoh_config) if zenoh_config else None,
        "prefix": prefix, "site": site,
        "snapshot.state_dir": str(state_dir) if state_dir else None, "snapshot.interval_s": snapshot_interval,
        "record.dir": str(record) if record else None, "learn.enabled": learn, "predict.method": method,
        "predict.horizon_s": horizon, "limits.track_timeout_s": track_timeout, "limits.max_persons": max_persons,
    }
    cfg = _effective_config(config_file, assignments, named)
    _setup_logging(cfg.log_level)
    run_service(cfg)


@app.command()
@user_errors
def replay(
    ctx: typer.Context,
    logs: Annotated[list[Path], typer.Argument(help="MCAP log(s) (rotated files of one daemon run, in order).")],
    map_files: Annotated[Optional[list[Path]], typer.Option("--map", help="Map file(s); default: the map recorded in the log (with the observations it had pooled for growth), else the bundled default map. With learning on, a growth pool that --save-map kept beside a map file (its name + .pool: site.lace.pool) is pooled again.")] = None,
    learn: Annotated[Optional[bool], typer.Option("--learn/--no-learn", help="Refine the map while replaying (default: as recorded).")] = None,
    json_out: Annotated[Optional[Path], typer.Option("--json", help="Write the results as JSON here (the shape of laced eval --json).")] = None,
    save_map: Annotated[Optional[Path], typer.Option("--save-map", help="With learning on: write the LaCE map as the log refined it here, a map file for laced serve --map and replay --map, with the observations it pooled for growth beside it (its name + .pool: site.lace.pool); it may be the --map file, refined in place. Written also from a log too short to score (a warning says so).")] = None,
    seed: Annotated[Optional[int], typer.Option(help="Seed of the sampler (default: as recorded).")] = None,
    method: Annotated[Optional[str], typer.Option(help="Prediction method (default: as recorded).")] = None,
    config_file: ConfigOpt = None,
    assignments: SetOpt = None,
    publish: Annotated[bool, typer.Option("--publish", help="Instead of scoring, put the frames onto Zenoh at the recorded pace.")] = False,
    speed: Annotated[float, typer.Option(help="With --publish: pace factor, > 0 (2 = twice as fast).")] = 1.0,
    connect: Annotated[str, typer.Option(help="With --publish: Zenoh endpoint of the daemon.")] = "tcp/127.0.0.1:7447",
) -> None:
    """Score a recorded log through the daemon's pipeline: ADE/FDE in metres, as laced eval.

    Every prediction is scored against where its person was observed later in the log. With learning on, the observations still queued for a batch at the end of the log are applied then, as the daemon applies them when it stops: the map has then learned from every frame, and the recording of a daemon stopped by SIGTERM ends at the version of its final snapshot."""
    from laced.commands import load_map_files, load_maps
    from laced.config import load_config
    from laced.methods import parse_methods
    from laced.replay import ReplayLog, config_for, pool_beside, replay as run_replay
    from laced.replay import publish as publish_frames
    from laced.report import eval_table

    _setup_logging("warning")
    if publish:
        _refuse_given(ctx, ("map_files", "learn", "json_out", "save_map", "seed", "method", "assignments"),
                      "scoring settings; --publish only sends the frames")
        if not speed > 0:  # before reading the log and opening a session
            raise LacedError(f"--speed must be a positive pace factor, got {speed:g}")
    else:
        _refuse_given(ctx, ("speed", "connect"), "settings of --publish, which is not given")
    _can_write(json_out, inputs=[*logs, *(map_files or [])])
    _can_write(save_map, inputs=logs)  # over its --map: that map refined in place (written whole or not at all)
    log_ = ReplayLog.read(logs)
    if publish:
        from laced.keys import Keys
        from laced.transport import client_settings, open_session

        cfg = config_for(log_, load_config(config_file) if config_file else None, {})
        session = open_session(client_settings(connect))
        try:
            sent = publish_frames(log_, session, Keys(cfg.prefix, cfg.site), speed,
                                  max_frames_per_s=cfg.limits.max_frames_per_s, restart_after_s=cfg.limits.restart_after_s)
        finally:
            session.close()
        console.print(f"published {sent:,} frames to {connect}")
        return
    from laced.config import parse_assignment

    overrides = dict(parse_assignment(a) for a in assignments or [])
    overrides.update({"predict.seed": seed, "predict.method": method})
    cfg = config_for(log_, load_config(config_file) if config_file else None, overrides)
    parse_methods(cfg.predict.method)
    learning = cfg.learn.enabled if learn is None else learn
    pool = None  # a growth pool goes with its own map: the log's, or the one beside a --map file
    if map_files:
        maps, files = load_map_files(map_files)
        pool = pool_beside(files.get("lace")) if learning else None
    else:
        maps = log_.start_maps()
        if maps:
            pool = log_.start_pool()
        else:
            from laced.resources import default_map

            maps = load_maps([default_map()])
    if save_map is not None:
        _check_refinable(maps, learning, learn)
    with _progress() as progress:
        task = progress.add_task("replaying", total=len(log_.frames))
        # With --save-map a log whose persons are all tracked for less than the horizon (a
        # short corridor) still refines the map: it is written, with a warning that nothing was scored.
        out = run_replay(log_, maps, cfg, learn=learning, pool=pool, require_scores=save_map is None,
                         progress=lambda done, total: progress.update(task, completed=done, total=total))
    result = None if out.unscored else out.to_json()
    if result is not None:
        console.print(eval_table(result))
    else:
        skipped = f"; {json_out} not written" if json_out else ""
        console.print(f"[yellow]{escape(out.unscored + skipped)}[/]", highlight=False)
    console.print(
        f"{out.frames:,} frames replayed{' (log truncated)' if log_.contents.truncated else ''}, "
        f"{result['windows'] if result else 0:,} predictions scored; map version {out.map_version_start} -> {out.map_version_end} "
        f"(learning {'on' if out.learning else 'off'}"
        f"{f', {out.pool_restored:,} observations of its growth pool pooled again' if out.pool_restored else ''}"
        f"{f', the {out.flushed:,} observations still queued applied at the end of the log' if out.flushed else ''})"
    )
    if json_out and result is not None:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(result, indent=1))
        console.print(f"wrote {json_out}")
    if save_map is not None:
        from laced import poolfile

        refined = maps["lace"]
        kept = poolfile.save_with_map(refined, out.pool, save_map)
        console.print(f"wrote {save_map}: the refined map, version {int(refined.version_)}, {refined.n_clusters_:,} clusters"
                      + (f", and {kept}: the {len(out.pool):,} observations it pooled for growth" if kept else ""))


@app.command()
@user_errors
def demo(
    speed: Annotated[float, typer.Option(help="Replay pace: 60 sends an hour of tracks in a minute.")] = 60.0,
    out: Annotated[Path, typer.Option(help="Folder for the daemon's recording, snapshots and log (an earlier run's "
                                           "snapshots are removed: each run starts from its map).")] = Path("laced-demo"),
    log_file: Annotated[Optional[Path], typer.Option("--log", help="Track log to replay (default: the bundled sample log).")] = None,
    map_files: Annotated[Optional[list[Path]], typer.Option("--map", help="Map file(s) to serve (default: the bundled default map); a site's own log wants its own map.")] = None,
) -> None:
    """Run the daemon with the default map (or --map), feed it the sample log (or --log) over Zenoh, show live scores."""
    from rich.live import Live
    from rich.table import Table

    from laced.commands import load_maps
    from laced.demo import run_demo
    from laced.resources import sample_log

    if map_files:
        load_maps(map_files, [])  # a missing or foreign file is named here, not as the daemon's exit code

    def view(st) -> Table:
        what = "sample log" if log_file is None else log_file.name  # --log: the operator's log, not the sample
        t = Table(title=f"laced demo · {what} at {speed:g}x · daemon log {st.log_file}", title_justify="left")
        for col in ("frames sent", "predictions", "persons predicted", "latency p50 / p99 (ms)", f"rolling ADE / FDE @20 s (m), last {len(st.ade)}"):
            t.add_column(col, justify="right")
        p50, p99 = st.latency_p(50), st.latency_p(99)
        ade, fde = st.rolling()
        t.add_row(
            f"{st.frames_sent:,} / {st.frames_total:,}", f"{st.predictions:,}", f"{st.persons:,}",
            "-" if p50 is None else f"{p50:.1f} / {p99:.1f}", "-" if ade is None else f"{ade:.2f} / {fde:.2f}",
        )
        return t

    with Live(console=err_console, refresh_per_second=4, transient=False) as live:
        state = run_demo(log_file or sample_log(), out, speed, on_update=lambda st: live.update(view(st)),
                         extra_args=[a for p in map_files or [] for a in ("--map", str(p))])
    err_console.print()
    s = state.status
    if s is not None:
        console.print(
            f"daemon: {s.frames_in:,} frames in, {s.frames_dropped} dropped, rejected {s.rejected or 'none'}, "
            f"{s.predictions_out:,} prediction frames, {s.observations_learned:,} observations learned "
            f"(map version {s.map_version}, {s.map_clusters} clusters), latency in the daemon p50 "
            f"{s.latency.p50_ms} ms"
        )
        slower = state.speed_kept_up(speed)
        if slower is not None:
            err_console.print(
                f"[yellow]the daemon fell behind: at --speed {speed:g} the log comes at about {state.frames_per_s:,.0f} frames/s, "
                f"faster than it predicts them, and {s.frames_dropped:,} frames found its inbox full; the live scores and "
                f"latency above are those of an overloaded daemon. --speed {slower:g} or lower keeps up.[/yellow]"
            )
    if state.recording:
        console.print(f"recorded {state.recording}\nscore it with: laced replay {state.recording}")

# --- deployment: laced router -------------------------------------------------------------


@app.command()
@user_errors
def router(
    listen: Annotated[Optional[list[str]], typer.Option("--listen", help="Endpoint to listen on (repeatable); default tcp/127.0.0.1:7447, loopback only.")] = None,
    connect: Annotated[Optional[list[str]], typer.Option("--connect", help="Endpoint of another router to connect to (repeatable).")] = None,
    config: Annotated[Optional[Path], typer.Option("--config", help="Zenoh config file (JSON5); --listen/--connect replace its endpoints.")] = None,
    multicast_scouting: Annotated[Optional[bool], typer.Option("--multicast-scouting/--no-multicast-scouting", help="UDP multicast scouting (default: the config file's setting, else off).")] = None,
) -> None:
    """Run a Zenoh router (for hosts without zenohd) until SIGTERM or Ctrl-C."""
    from laced.notify import Notifier
    from laced.router import router_config, serve
    from laced.shutdown import stop_on_signals

    _setup_logging("info", "%(levelname)s %(name)s: %(message)s")
    cfg = router_config(listen or (), connect or (), config, multicast_scouting)

    with stop_on_signals() as stop, Notifier.from_env() as notifier:
        serve(cfg, stop, notifier)


# ---- clients: laced watch (issue 7) ------------------------------------------------------
ConnectOpt = Annotated[Optional[list[str]], typer.Option("--connect", help="Zenoh endpoint of the daemon or a router, repeatable (default tcp/127.0.0.1:7447).")]
ListenOpt = Annotated[Optional[list[str]], typer.Option("--listen", help="Endpoint to listen on, repeatable (makes this a peer unless --mode says otherwise).")]
ModeOpt = Annotated[Optional[str], typer.Option("--mode", help="Zenoh mode: client (default) or peer.")]
ZenohConfigOpt = Annotated[Optional[Path], typer.Option("--zenoh-config", help="Zenoh JSON5 config file (the flags above apply on top).")]
SiteOpt = Annotated[str, typer.Option(help="Site key chunk.")]
PrefixOpt = Annotated[str, typer.Option(help="Key prefix.")]
WaitOpt = Annotated[float, typer.Option(help="Keep trying this many seconds to reach the endpoint (client mode needs it up).")]
# The options of every command that reaches a running daemon: (name, type, default).
_CLIENT_OPTIONS = (("connect", ConnectOpt, None), ("listen", ListenOpt, None), ("mode", ModeOpt, None),
                   ("zenoh_config", ZenohConfigOpt, None), ("site", SiteOpt, "default"), ("prefix", PrefixOpt, "laced"),
                   ("wait", WaitOpt, 0.0))


def _client_command(command):
    """``command`` with the options that reach a daemon (_CLIENT_OPTIONS) added to its own; it
    takes them as ``open_client``, which opens that `laced.client.Client`."""

    @functools.wraps(command)
    def run(*args, **kwargs):
        opts = {name: kwargs.pop(name) for name, _, _ in _CLIENT_OPTIONS}
        return command(*args, open_client=functools.partial(_open_client, **opts), **kwargs)

    own = inspect.signature(command)
    hints = typing.get_type_hints(command, include_extras=True)  # the options' Annotated metadata, resolved
    kept = [p.replace(annotation=hints.get(p.name, p.annotation)) for p in own.parameters.values() if p.name != "open_client"]
    added = [inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=default, annotation=kind)
             for name, kind, default in _CLIENT_OPTIONS]
    run.__signature__ = own.replace(parameters=kept + added)
    return run


def _open_client(connect, listen, mode, zenoh_config, site, prefix, wait):
    from laced.client import Client

    return Client(connect, listen=listen, mode=mode, site=site, prefix=prefix, zenoh_config=zenoh_config, open_timeout_s=wait)


@app.command()
@user_errors
@_client_command
def watch(
    ctx: typer.Context,
    open_client,
    json_lines: Annotated[bool, typer.Option("--json", help="Print each prediction frame as one JSON line instead of the live view.")] = False,
    count: Annotated[Optional[int], typer.Option(help="Stop after this many prediction frames.", min=1)] = None,
    timeout: Annotated[Optional[float], typer.Option(help="With --json: give up (exit 2) when no frame arrives for this many seconds.")] = None,
) -> None:
    """Watch the persons the daemon predicts, live; Ctrl-C stops.

    Per person: id, position (m), speed (m/s), laminar dominance (KL, nats) and where the
    predicted path is after 5/10/20 s; the frame rate and latency (ms)."""
    from laced.shutdown import stop_on_signals
    from laced.watch import WatchState, echo, follow, render

    if not json_lines:
        _refuse_given(ctx, ("timeout",), "only with --json (the live view runs until Ctrl-C or --count)")
    _setup_logging("warning")
    with open_client() as client, stop_on_signals() as stop:
        if json_lines:
            try:
                echo(client, sys.stdout, count, timeout, stop)
            except BrokenPipeError:
                _stdout_gone()  # the reader stopped reading (`| head -n 1`): done, as after --count
            return
        import time

        from rich.live import Live

        state = WatchState()
        title = f"laced watch · {client.keys.base} via {', '.join(client.settings.connect or client.settings.listen or ['zenoh config'])}"
        rows = max(5, console.size.height - 8)
        with Live(console=console, refresh_per_second=4, auto_refresh=False) as live:
            follow(client, state, stop, lambda: live.update(render(state, time.monotonic(), title, rows, console.size.width), refresh=True), count)


@app.command("fetch-map")
@user_errors
@_client_command
def fetch_map(
    open_client,
    output: Annotated[Path, typer.Option("-o", "--output", help="Map file to write; the growth pool goes beside it (its name + .pool).")],
    timeout: Annotated[float, typer.Option(help="Give up (exit 2) when no daemon answers within this many seconds.")] = 30.0,
) -> None:
    """Save the map a running daemon serves now, refined so far, with the observations it pooled for growth beside it: a map file for laced serve --map (another daemon goes on learning and growing from it), laced replay --map and laced info."""
    _can_write(output)
    _setup_logging("warning")
    with open_client() as client:
        saved = client.save_map(output, timeout)
    m = saved.map
    console.print(f"wrote {output}: the {m.kind} map {client.keys.base} serves, version {int(getattr(m, 'version_', 0))}, "
                  f"{int(getattr(m, 'n_clusters_', 0)):,} clusters"
                  + (f", and {saved.pool_path}: the {saved.pooled:,} observations it pooled for growth" if saved.pool_path else ""))


# ---- figures: laced plot ... (issue 5)
plot_app = typer.Typer(help="Figures as PNG: map, cluster, kl, fde, curves, examples.", no_args_is_help=True)
app.add_typer(plot_app, name="plot")
OutOpt = Annotated[Path, typer.Option("-o", "--output", help="PNG file to write.")]


def _wrote(path: Path) -> None:
    console.print(f"wrote {path}")


def _lace_map(path: Path):
    model = mapfile.load(path)
    if model.kind != "lace":
        raise LacedError(f"{path}: a {model.kind} map; this figure needs a LaCE map")
    return model


def _result(path: Path, protocol: Optional[str]) -> dict:
    from laced.report import runs_of

    try:
        runs = runs_of(json.loads(path.read_text()))
    except FileNotFoundError:
        raise LacedError(f"{path}: no such file") from None
    except (ValueError, KeyError, TypeError) as exc:
        raise LacedError(f"{path}: not a 'laced eval --json' result ({exc})") from None
    if protocol is None:
        return next(iter(runs.values()))
    if protocol not in runs:
        raise LacedError(f"{path}: no {protocol!r} run (it has {', '.join(runs)})")
    return runs[protocol]


ProtocolOpt = Annotated[Optional[str], typer.Option(help="Which run of a --protocol both result (default: the first).")]


@plot_app.command("map")
@user_errors
def plot_map(
    map_files: Annotated[Optional[list[Path]], typer.Argument(help="Map file(s), LaCE or CLiFF; one panel each. Default: the bundled default maps (LaCE and CLiFF).")] = None,
    output: OutOpt = Path("map.png"),
    bounds: BoundsOpt = None,
) -> None:
    """Most likely flow direction per cluster / location as coloured arrows."""
    from laced import plots
    from laced.resources import default_maps

    paths = map_files or default_maps()
    _wrote(plots.flow_map([(p.name, mapfile.load(p)) for p in paths], output, _bounds(bounds)))


@plot_app.command("cluster")
@user_errors
def plot_cluster(
    index: Annotated[int, typer.Argument(help="Cluster index (0-based, as in 'laced info').")],
    tracks: Annotated[Optional[list[Path]], typer.Argument(help="Tracks for the observations panel. Default: the bundled train split.")] = None,
    map_file: Annotated[Optional[Path], typer.Option("--map", help="LaCE map; default: the bundled default map.")] = None,
    max_speed: Annotated[float, typer.Option(help="Top of the speed axis (m/s).")] = 3.0,
    max_gap: Annotated[float, typer.Option(help="Split tracks at gaps longer than this (s).")] = 1.5,
    output: OutOpt = Path("cluster.png"),
) -> None:
    """Raw histogram, laminar component and observations of one cluster (direction x speed)."""
    from laced import plots
    from laced.commands import cluster_observations
    from laced.resources import default_map

    model = _lace_map(map_file or default_map())
    obs = cluster_observations(model, _default_tracks(tracks, "train"), index, max_gap)
    _wrote(plots.cluster(model, index, output, obs, max_speed))


@plot_app.command("kl")
@user_errors
def plot_kl(
    map_file: Annotated[Optional[Path], typer.Argument(help="LaCE map; default: the bundled default map.")] = None,
    resolution: Annotated[float, typer.Option(help="Pixel size (m).")] = 0.2,
    reach: Annotated[float, typer.Option(help="Blank farther than this from every cluster centre (m).")] = 1.0,
    output: OutOpt = Path("kl.png"),
) -> None:
    """KL(raw || laminar) per cluster as a heatmap over the area."""
    from laced import plots
    from laced.resources import default_map

    _wrote(plots.kl_heatmap(_lace_map(map_file or default_map()), output, resolution, reach))


@plot_app.command("fde")
@user_errors
def plot_fde(
    result: Annotated[Path, typer.Argument(help="JSON written by 'laced eval --json'.")],
    method: Annotated[str, typer.Option(help="Method to map (cvm, lace, cliff).")] = "lace",
    horizon: Annotated[Optional[float], typer.Option(help="Horizon (s); default: the longest.")] = None,
    bin_size: Annotated[float, typer.Option("--bin", help="Bin size (m).")] = 1.0,
    min_windows: Annotated[int, typer.Option(help="Leave bins with fewer windows blank.")] = 3,
    protocol: ProtocolOpt = None,
    output: OutOpt = Path("fde.png"),
) -> None:
    """FDE at a horizon, binned over the area by each window's current position."""
    from laced import plots

    _wrote(plots.fde_heatmap(_result(result, protocol), output, method, horizon, bin_size, min_windows))


@plot_app.command("curves")
@user_errors
def plot_curves(
    result: Annotated[Path, typer.Argument(help="JSON written by 'laced eval --json'.")],
    protocol: ProtocolOpt = None,
    output: OutOpt = Path("curves.png"),
) -> None:
    """ADE / FDE and top-k against horizon for every method of an eval run."""
    from laced import plots

    _wrote(plots.curves(_result(result, protocol), output))


@plot_app.command("examples")
@user_errors
def plot_examples(
    tracks: Annotated[Optional[list[Path]], typer.Argument(help="Track files. Default: the bundled sample's test split.")] = None,
    map_files: Annotated[Optional[list[Path]], typer.Option("--map", help="Map file(s), any kind; default: the bundled default maps.")] = None,
    methods: Annotated[Optional[str], typer.Option(help="Comma-separated methods, one column each. Default: cvm and the method of each map (cvm,cliff,lace with the bundled maps).")] = None,
    count: Annotated[int, typer.Option(help="Number of windows (rows), drawn at random.")] = 3,
    window: Annotated[Optional[list[int]], typer.Option(help="Pick windows by index instead (repeatable).")] = None,
    min_travel: Annotated[float, typer.Option(help="Draw only windows whose person ends this far away (m).")] = 5.0,
    obs: Annotated[int, typer.Option(help="Observed steps O_p.")] = 3,
    horizon: Annotated[int, typer.Option(help="Prediction horizon in steps of the map's dt.")] = 15,
    samples: Annotated[int, typer.Option(help="Samples per person.")] = 10,
    seed: Annotated[int, typer.Option(help="Seed of the window draw and the samples.")] = 0,
    bounds: BoundsOpt = None,
    radius: Annotated[float, typer.Option(help="Map reach r_s (m).")] = 1.0,
    preset: Annotated[str, typer.Option(help="Method settings: paper (the paper's figures) or default (laced's).")] = "paper",
    output: OutOpt = Path("examples.png"),
) -> None:
    """Observed track, ground truth and ranked samples of each method over its map."""
    from laced import plots
    from laced.commands import example_predictions, load_maps
    from laced.evaluation import EvalConfig
    from laced.methods import parse_methods, preset as method_preset
    from laced.resources import default_maps

    maps = load_maps(map_files or default_maps())
    # Not always cvm,cliff,lace: a site with a LaCE map only was told 'cliff' needs a CLiFF map.
    names = parse_methods(methods or ",".join(["cvm"] + [k for k in ("cliff", "lace") if k in maps]))
    cfg = EvalConfig(obs_steps=obs, horizon_steps=horizon, n_samples=samples)
    windows, preds = example_predictions(
        _default_tracks(tracks, "test"), maps, names, cfg, _bounds(bounds), count, seed, window or (),
        min_travel, method_preset(preset, radius_m=radius),
    )
    _wrote(plots.examples(windows, preds, maps, output))


def _one_line_paragraphs(*apps: typer.Typer) -> None:
    """Docstrings are wrapped for the source, and typer prints their line breaks as they are
    before wrapping again to the terminal: each paragraph becomes one line so it wraps once."""
    for a in apps:
        for command in a.registered_commands:
            text = command.help or inspect.getdoc(command.callback) or ""
            command.help = "\n\n".join(" ".join(p.split()) for p in text.split("\n\n")) or None


_one_line_paragraphs(app, config_app, plot_app)


def main() -> None:
    app(prog_name="laced")


if __name__ == "__main__":
    sys.exit(main())
