"""The `laced` command line: thin wrappers, each calling one library function."""

from __future__ import annotations

import functools
import json
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from laced import mapfile
from laced.errors import LacedError

app = typer.Typer(
    name="laced",
    help="Long-term human motion prediction with LaCE maps of dynamics. Units: metres, seconds, m/s.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
console = Console(soft_wrap=True)
err_console = Console(stderr=True, soft_wrap=True)


def user_errors(fn):
    """Turn laced's own errors into one line on stderr and exit code 2, never a traceback."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except (LacedError, ValueError) as exc:
            err_console.print(f"[bold red]laced: error:[/] {exc}", highlight=False, soft_wrap=True)
            raise typer.Exit(2) from None

    return wrapper


def _progress() -> Progress:
    return Progress(
        TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
        console=err_console, transient=True, disable=not err_console.is_terminal,
    )


def _bounds(text: Optional[str]):
    from laced.geometry import Bounds

    return None if text is None else Bounds.parse(text)


def _default_tracks(paths: Optional[list[Path]], split: str) -> list[Path]:
    from laced.resources import sample_tracks

    return list(paths) if paths else [sample_tracks(split)]


BoundsOpt = Annotated[
    Optional[str], typer.Option("--bounds", help="Area XMIN,XMAX,YMIN,YMAX in metres (default: the data's extent).")
]


@app.command()
@user_errors
def build(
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
) -> None:
    """Build a LaCE map of dynamics from person tracks."""
    from laced.build import BuildOptions, build_lace_map

    opts = BuildOptions(clusters, _bounds(bounds), dt, max_gap, seed, sigma_direction, sigma_speed, half_life)
    with err_console.status("building map") as status:
        model = build_lace_map(_default_tracks(tracks, "train"), opts, stage=status.update)
    mapfile.save(model, output, compact=compact)
    s = model.summary()
    console.print(
        f"wrote {output}: {s['clusters']} clusters from {s['observations']:,} observations, "
        f"KL median {s['kl_nats']['median']:.3f} nats"
    )


@app.command()
@user_errors
def info(
    map_file: Annotated[Path, typer.Argument(help="Map file.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False,
) -> None:
    """Describe a map file: kind, clusters, bounds, provenance, whether it can be refined."""
    model = mapfile.load(map_file)
    s = model.summary()
    if as_json:
        print(json.dumps(s, indent=2))
        return
    console.print(f"[bold]{map_file}[/]: {s['kind']} map, version {s['version']}")
    for key, value in s.items():
        if key in ("kind", "version"):
            continue
        console.print(f"  {key}: {value}", highlight=False)
    if not s.get("has_running_sums", True):
        console.print("  [yellow]no running sums: this map predicts but cannot be refined (partial_fit)[/]")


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

    model = import_lace_mat(mat, divergences, _bounds(bounds))
    mapfile.save(model, output)
    console.print(f"wrote {output}: {model.n_clusters_} clusters (no running sums: predicts, cannot be refined)")


@app.command("eval")
@user_errors
def eval_(
    tracks: Annotated[Optional[list[Path]], typer.Argument(help="Track files to score on. Default: the bundled sample's test split.")] = None,
    map_files: Annotated[Optional[list[Path]], typer.Option("--map", help="Map file(s); default: the bundled default map.")] = None,
    methods: Annotated[str, typer.Option(help="Comma-separated methods (cvm, lace).")] = "cvm,lace",
    obs: Annotated[int, typer.Option(help="Observed steps O_p (velocities) before the current point.")] = 3,
    horizon: Annotated[int, typer.Option(help="Prediction horizon in steps of the map's dt.")] = 20,
    samples: Annotated[int, typer.Option(help="Samples per person (k of top-k).")] = 5,
    seeds: Annotated[int, typer.Option(help="Number of seeds (0..N-1); mean and std are over seeds.")] = 3,
    select: Annotated[str, typer.Option(help="Single output: most-likely, per-horizon or mean.")] = "most-likely",
    bounds: BoundsOpt = None,
    protocol: Annotated[str, typer.Option(help="full (every window, full horizon) or paper (the authors').")] = "full",
    radius: Annotated[float, typer.Option(help="Map reach r_s (m): farther from every centre is off the map.")] = 1.0,
    max_gap: Annotated[float, typer.Option(help="Split tracks at gaps longer than this (s).")] = 1.5,
    json_out: Annotated[Optional[Path], typer.Option("--json", help="Write the results as JSON here.")] = None,
    plot: Annotated[Optional[Path], typer.Option(help="Draw ADE/FDE against horizon into this PNG.")] = None,
) -> None:
    """Score predictors on identical windows: ADE/FDE and top-k against horizon."""
    from laced.commands import evaluate_tracks, load_maps
    from laced.evaluation import EvalConfig
    from laced.methods import MethodOptions, parse_methods
    from laced.report import eval_table
    from laced.resources import default_map

    names = parse_methods(methods)
    cfg = EvalConfig(obs, horizon, samples, tuple(range(seeds)), select, protocol)
    maps = load_maps(map_files or [default_map()])
    with _progress() as progress:
        task = progress.add_task("predicting", total=None)
        result = evaluate_tracks(
            _default_tracks(tracks, "test"), maps, names, cfg, _bounds(bounds), MethodOptions(radius_m=radius),
            max_gap, progress=lambda done, total: progress.update(task, completed=done, total=total),
        )
    out = result.to_json()
    console.print(eval_table(out))
    if json_out:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(out, indent=1))
        console.print(f"wrote {json_out}")
    if plot:
        from laced import plots

        plots.curves(out, plot)
        console.print(f"wrote {plot}")


@app.command()
@user_errors
def schemas(
    out: Annotated[Path, typer.Option(help="Folder to write the JSON Schemas into.")] = Path("schemas"),
) -> None:
    """Write the JSON Schemas of every wire message (generated from the message types)."""
    from laced import schemas as wire_schemas

    for path in wire_schemas.write(out):
        console.print(f"wrote {path}")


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
    import logging

    from laced.notify import Notifier
    from laced.router import router_config, serve
    from laced.shutdown import stop_on_signals

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    cfg = router_config(listen or (), connect or (), config, multicast_scouting)

    with stop_on_signals() as stop, Notifier.from_env() as notifier:
        serve(cfg, stop, notifier)


def main() -> None:
    app(prog_name="laced")


if __name__ == "__main__":
    sys.exit(main())
