"""Every setting of `laced serve` (and of replay, which runs the same pipeline), in one Struct.

A TOML file (``--config laced.toml``, sections as below) and command-line overrides produce one
validated `Config`; `laced config show` prints the effective one as TOML. Units are in the
names (``_s`` seconds, ``_m`` metres, ``_bytes``) and in each field's description.
"""

from __future__ import annotations

import os
import socket
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal, Union

import msgspec

from laced.errors import LacedError
from laced.keys import DEFAULT_PREFIX, DEFAULT_SITE, validate_chunk, validate_prefix

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


def _f(description: str, **constraints: Any) -> msgspec.Meta:
    return msgspec.Meta(description=description, **constraints)


class Section(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """Base of every config section."""


class ZenohSettings(Section):
    mode: Annotated[Union[Literal["peer", "client", "router"], None], _f(
        "Zenoh mode; unset: peer, or what config_file says")] = None
    listen: Annotated[Union[list[str], None], _f(
        f"endpoints to listen on; unset: {DEFAULT_LISTEN} (peer/router without config_file)")] = None
    connect: Annotated[Union[list[str], None], _f("endpoints to connect to, e.g. tcp/127.0.0.1:7447")] = None
    multicast_scouting: Annotated[bool, _f("multicast scouting (off: explicit endpoints only), also over config_file's")] = False
    config_file: Annotated[Union[str, None], _f(
        "a zenoh JSON5 config file; mode/listen/connect above are applied on top when set")] = None


class Limits(Section):
    max_payload_bytes: Annotated[int, _f("largest track frame accepted (bytes)", ge=64)] = 1_048_576
    max_persons_per_frame: Annotated[int, _f("persons in one frame; larger frames are rejected", ge=1)] = 1000
    max_frames_per_s: Annotated[float, _f("frames per second accepted from one source (burst of 1 s)", gt=0)] = 50.0
    max_persons: Annotated[int, _f("persons tracked at once over all sources; new ones beyond are ignored", ge=1)] = 2000
    max_sources: Annotated[int, _f("distinct track sources accepted", ge=1)] = 64
    track_timeout_s: Annotated[float, _f("forget a person not seen for this long (data time, s)", gt=0)] = 3.0
    queue_frames: Annotated[int, _f("frames waiting for the worker; more are dropped and counted", ge=1)] = 256
    min_stamp_s: Annotated[float, _f(
        "frames stamped before this unix time (s) are rejected; default 2000-01-01, which catches "
        "trackers sending time since boot", ge=0)] = 946_684_800.0
    max_stamp_ahead_s: Annotated[float, _f(
        "frames stamped more than this ahead of this host's clock are rejected (s)", gt=0)] = 300.0
    max_stamp_age_s: Annotated[Union[Annotated[float, msgspec.Meta(gt=0)], None], _f(
        "frames stamped more than this behind this host's clock are rejected (s); unset: no limit, "
        "so recorded logs can be replayed")] = None
    restart_after_s: Annotated[float, _f(
        "a source whose frames are all stamped before its previous accepted one for this long (s, "
        "this host's clock) is taken as restarted (a tracker restarted, a log replayed again, a "
        "clock stepped back): its persons are forgotten and its new times accepted", gt=0)] = 2.0
    source_idle_s: Annotated[float, _f(
        "a source silent this long (s, this host's clock) is forgotten: its persons and its place "
        "among max_sources are freed", gt=0)] = 60.0
    log_interval_s: Annotated[float, _f(
        "each rejection reason is logged at most once per this interval (s), with a count", gt=0)] = 60.0


class PredictSettings(Section):
    method: Annotated[str, _f("prediction method from the registry (laced.methods): lace, cvm, cliff, ...")] = "lace"
    preset: Annotated[str, _f("method settings preset (laced.methods.PRESETS): default or paper")] = "default"
    horizon_s: Annotated[float, _f("prediction horizon (s, at most 600); rounded to steps of the map's dt", gt=0, le=600)] = 20.0
    obs_steps: Annotated[int, _f("observed velocities O_p before the current position", ge=1, le=50)] = 3
    samples: Annotated[int, _f("sampled trajectories per person (published; top-k)", ge=1, le=100)] = 5
    select_samples: Annotated[int, _f(
        "samples drawn for the single output (its 'output' field); 0: the published samples only, "
        "which keeps latency low (laced eval draws 20, about 1 % better ADE)", ge=0, le=200)] = 0
    seed: Annotated[int, _f("seed of the sampler; frame n uses the generator seeded (seed, n)", ge=0)] = 0
    # Bounded above: an infinite reach never finished building the nearest-centre grid.
    radius_m: Annotated[float, _f("map reach r_s: farther from every centre is off the map (m)", gt=0, le=1000)] = 1.0
    max_gap_s: Annotated[float, _f("a person's track restarts after a gap longer than this (s)", gt=0)] = 1.5
    encoding: Annotated[Literal["auto", "json", "msgpack"], _f(
        "prediction encoding; auto answers in the encoding of the track frame")] = "auto"


class LearnSettings(Section):
    enabled: Annotated[bool, _f("refine the map online (partial_fit) from the observed tracks")] = True
    batch_observations: Annotated[int, _f("observations per partial_fit batch", ge=1)] = 200
    growth: Annotated[bool, _f("add clusters where observations lie beyond the growth radius")] = True
    growth_radius_m: Annotated[float, _f("observations farther than this from every centre are pooled (m)", gt=0)] = 2.0
    growth_min_observations: Annotated[int, _f("pooled observations in one growth cell that add a cluster", ge=1)] = 50
    max_pooled: Annotated[int, _f("pooled observations kept (beyond, the sparsest cells' oldest are dropped and counted)", ge=1)] = 50_000
    max_clusters: Annotated[int, _f(
        "growth stops at this many clusters (each costs about 85 kB of memory and 15 kB of every snapshot)", ge=1)] = 5000
    half_life_s: Annotated[Union[Annotated[float, msgspec.Meta(gt=0)], None], _f(
        "forgetting half-life (s of data time); unset: the map's own; inf: none (forgetting off, also for a map that had one)")] = None


class SnapshotSettings(Section):
    state_dir: Annotated[Union[str, None], _f(
        "folder of map snapshots; the newest valid one is loaded at start, over --map")] = None
    interval_s: Annotated[float, _f("seconds between snapshots (and one at shutdown); skipped while the map is unchanged", gt=0)] = 300.0
    keep: Annotated[int, _f("snapshots kept in state_dir", ge=1)] = 3


class RecordSettings(Section):
    dir: Annotated[Union[str, None], _f("write MCAP recordings into this folder; unset: no recording")] = None
    rotate_bytes: Annotated[int, _f(
        "start a new file after this many bytes of messages (the maps each file begins with come on top)",
        ge=65_536)] = 256 * 1024 * 1024
    rotate_s: Annotated[float, _f(
        "start a new file after this many seconds, as the next frame comes (not while the file holds no message)",
        gt=0)] = 3600.0
    keep_bytes: Annotated[int, _f(
        "before each new file, the oldest recordings (laced-*.mcap) in dir, earlier runs' too, are deleted "
        "until the rest take at most this many bytes; the file being written comes on top; 0: keep all",
        ge=0)] = 16 * 1024**3
    chunk_bytes: Annotated[int, _f("MCAP chunk size (bytes); a crash loses at most the open chunk", ge=1024)] = 65_536
    flush_interval_s: Annotated[float, _f("close the open chunk and flush at least this often (s)", gt=0)] = 0.5
    queue_messages: Annotated[int, _f("messages waiting for the writer; more are dropped and counted", ge=1)] = 8192
    scene: Annotated[bool, _f("also record a foxglove.SceneUpdate channel (tracks and predicted paths)")] = True
    scene_max_hz: Annotated[float, _f(
        "at most this many scenes per second and source (Hz): building one costs about 25 us per person "
        "of Python, shared with the worker; tracks and predictions are always recorded in full", gt=0)] = 2.0
    retry_s: Annotated[float, _f(
        "after a write error (disk full, read-only folder) recording stops; a new file is tried this often (s)",
        gt=0)] = 30.0


class Config(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    prefix: Annotated[str, _f("first chunk(s) of every key")] = DEFAULT_PREFIX
    site: Annotated[str, _f("site chunk of every key")] = DEFAULT_SITE
    instance: Annotated[Union[str, None], _f("name of this daemon in its liveliness key; unset: host-pid")] = None
    maps: Annotated[list[str], _f("map files to serve, one per kind; empty: the bundled default map")] = []
    frame_id: Annotated[str, _f(
        "the coordinate frame of the maps: track frames in another frame_id (a leading / aside) are rejected (wrong_frame), "
        "since positions in odom or a robot's own frame would be predicted and learned from as map "
        "positions", min_length=1, max_length=128)] = "map"
    log_level: Annotated[Literal["debug", "info", "warning", "error"], _f("logging level")] = "info"
    zenoh: ZenohSettings = ZenohSettings()
    limits: Limits = Limits()
    predict: PredictSettings = PredictSettings()
    learn: LearnSettings = LearnSettings()
    snapshot: SnapshotSettings = SnapshotSettings()
    record: RecordSettings = RecordSettings()

    def __post_init__(self) -> None:
        validate_prefix(self.prefix)
        validate_chunk(self.site, "site")
        if self.instance is not None:
            validate_chunk(self.instance, "instance")
        if self.limits.track_timeout_s < self.predict.max_gap_s:
            # A shorter gap continues a person's track (laced.tracks.resample): forgetting them
            # sooner would split the online learning grid where `laced build` does not.
            raise ValueError(f"limits.track_timeout_s {self.limits.track_timeout_s:g} is shorter than "
                             f"predict.max_gap_s {self.predict.max_gap_s:g}; raise it or lower max_gap_s")
        lc = self.learn
        if lc.growth and lc.max_pooled < lc.growth_min_observations:
            # The pool never holds more: no cell would ever fill, and the map never grow, silently.
            raise ValueError(f"learn.max_pooled {lc.max_pooled} is below learn.growth_min_observations "
                             f"{lc.growth_min_observations}: the map could never grow; raise max_pooled")

    @property
    def instance_name(self) -> str:
        if self.instance:
            return self.instance
        host = "".join(c if c.isalnum() or c in "-_" else "-" for c in socket.gethostname())[:40] or "host"
        return f"{host}-{os.getpid()}"


def load_config(path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> Config:
    """The effective config: defaults, then the TOML file, then ``overrides`` ("section.key" or
    "key" -> value; None values are ignored). Errors name the file and the field."""
    data: dict[str, Any] = {}
    where = "defaults"
    if path is not None:
        where = str(path)
        try:
            with open(path, "rb") as fh:
                data = tomllib.load(fh)
        except FileNotFoundError:
            raise LacedError(f"{path}: no such config file") from None
        except OSError as exc:  # a folder, no permission
            raise LacedError(f"{path}: cannot read the config file ({exc.strerror or exc})") from None
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise LacedError(f"{path}: not valid TOML ({exc})") from None
    if any(v is not None for v in (overrides or {}).values()):
        where += " + command line"
    return _convert(_merge(data, overrides), where)


def with_overrides(config: Config, overrides: dict[str, Any], where: str = "overrides") -> Config:
    """``config`` with some settings replaced ("section.key" -> value; None is ignored)."""
    return _convert(_merge(msgspec.to_builtins(config), overrides), where)


def _merge(data: dict[str, Any], overrides: dict[str, Any] | None) -> dict[str, Any]:
    for dotted, value in (overrides or {}).items():
        if value is None:
            continue
        *sections, key = dotted.split(".")
        node = data
        for s in sections:
            node = node.setdefault(s, {})
            if not isinstance(node, dict):
                raise LacedError(f"config: {'.'.join(sections)} is not a section")
        node[key] = value
    return data


def _convert(data: dict[str, Any], where: str) -> Config:
    try:
        return msgspec.convert(data, Config)
    except (msgspec.ValidationError, ValueError) as exc:
        raise LacedError(f"config ({where}): {exc}") from None


def parse_assignment(text: str) -> tuple[str, Any]:
    """``section.key=value`` (value in TOML syntax, bare words taken as strings)."""
    key, sep, raw = text.partition("=")
    if not sep or not key.strip():
        raise LacedError(f"--set needs section.key=value, got {text!r}")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return key.strip(), value


def to_toml(config: Config) -> str:
    """The config as a TOML document, each setting with its description as a comment."""
    lines: list[str] = []
    info = msgspec.inspect.type_info(Config)

    def emit(fields, values) -> None:
        for f in fields:
            if isinstance(f.type, msgspec.inspect.StructType):
                continue
            desc = _description(f.type)
            if desc:
                lines.append(f"# {desc}")
            v = getattr(values, f.name)
            lines.append(f"{f.name} = {_toml_value(v)}" if v is not None else f"# {f.name} = (unset)")

    emit(info.fields, config)
    for f in info.fields:
        if isinstance(f.type, msgspec.inspect.StructType):
            lines.append("")
            lines.append(f"[{f.name}]")
            emit(f.type.fields, getattr(config, f.name))
    return "\n".join(lines) + "\n"


def _description(t: Any) -> str | None:
    if isinstance(t, msgspec.inspect.Metadata):
        return (t.extra_json_schema or {}).get("description") or _description(t.type)
    return None


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return msgspec.json.encode(v).decode()
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} as TOML")
