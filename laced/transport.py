"""Zenoh plumbing shared by the daemon and its clients (replay --publish, demo, benchmarks):
the mapping of `ZenohSettings` onto a `zenoh.Config`, and payload encodings."""

from __future__ import annotations

import json
import re
import time
from collections.abc import Callable, Sequence
from typing import Any

import msgspec
import zenoh

from laced.config import DEFAULT_LISTEN, ZenohSettings
from laced.errors import LacedError

JSON = "application/json"
MSGPACK = "application/msgpack"
OCTET = "application/octet-stream"
ENCODINGS = {"json": JSON, "msgpack": MSGPACK}

# zenoh's errors end with the Rust source location of the failure; users need the message only.
_RUST_LOCATION = re.compile(r"\s+at /\S+\.rs:\d+\.?")
# What its JSON5 parser says about a file, as Rust debug output or as a drawing over several lines.
_SERDE = re.compile(r'Message \{ msg: "(.*?)", location: Some\(Location \{ line: (\d+), column: (\d+) \}\) \}', re.S)
_INSERTED = re.compile(r"^Json5Err\((.*?)(?: \(line \d+, column \d+\))?\)$")
_PEST = re.compile(r"-->\s*(\d+):(\d+).*\n\s*=\s*(.+?)\s*$", re.S)


def zenoh_message(exc: BaseException) -> str:
    """A zenoh error's text on one line, without its Rust source locations; a JSON5 error as
    its message and where in the file."""
    text = _RUST_LOCATION.sub("", str(exc)).strip()
    text = _SERDE.sub(lambda m: f"{m.group(1)} (line {m.group(2)}, column {m.group(3)})", text)
    text = _PEST.sub(lambda m: f"line {m.group(1)}, column {m.group(2)}: {m.group(3)}", text)
    return " ".join(text.split())


# Files a zenoh config may name, read when the session opens.
_CONFIG_FILES = (
    "transport/link/tls/root_ca_certificate", "transport/link/tls/listen_certificate",
    "transport/link/tls/listen_private_key", "transport/link/tls/connect_certificate",
    "transport/link/tls/connect_private_key", "transport/auth/usrpwd/dictionary_file",
    "transport/auth/pubkey/public_key_file", "transport/auth/pubkey/private_key_file",
    "transport/auth/pubkey/known_keys_file",
)


def check_config_files(cfg: zenoh.Config, where: str) -> None:
    """Fail with one line naming the setting when a file the config names cannot be read. For a
    client's missing CA zenoh says only "Unable to connect", as for a router that is down, and
    a client would wait for that router in vain."""
    for key in _CONFIG_FILES:
        path = json.loads(cfg.get_json(key))
        if not path:
            continue
        try:
            with open(path, "rb"):
                pass
        except OSError as exc:
            raise LacedError(f"{where}: {key}: cannot read {path} ({exc.strerror or exc})") from None


def zenoh_config(z: ZenohSettings, default_listen: bool = True) -> zenoh.Config:
    """One `zenoh.Config` from the settings. Without a config file: mode peer, listening on
    tcp/127.0.0.1:7447 (when ``default_listen`` and not a client); multicast scouting is off
    unless asked for, so only explicit endpoints connect."""
    if z.config_file:
        try:
            cfg = zenoh.Config.from_file(z.config_file)
        except Exception as exc:  # zenoh raises its own error type for any bad file
            raise LacedError(f"{z.config_file}: not a usable zenoh config ({zenoh_message(exc)})") from None
        check_config_files(cfg, z.config_file)
    else:
        cfg = zenoh.Config()
    mode = z.mode or (None if z.config_file else "peer")
    listen = z.listen
    if listen is None and (not z.config_file or listens_by_default(cfg)):
        # Zenoh's own default is every interface; laced listens on loopback unless told otherwise.
        effective = mode or json.loads(cfg.get_json("mode")) or "peer"
        listen = [DEFAULT_LISTEN] if default_listen and effective != "client" else []
    for key, value, setting in (("mode", mode, "mode"), ("listen/endpoints", listen, "listen"),
                                ("connect/endpoints", z.connect, "connect"),
                                ("scouting/multicast/enabled", bool(z.multicast_scouting), "multicast_scouting")):
        if value is not None:
            insert(cfg, key, value, f"zenoh settings rejected: zenoh.{setting}")
    return cfg


def insert(cfg: zenoh.Config, key: str, value: Any, what: str) -> None:
    """Set one value of a zenoh config, or a LacedError "{what} {value}: zenoh's reason"."""
    try:
        cfg.insert_json5(key, json.dumps(value))
    except Exception as exc:
        # The JSON text is ours: its Json5Err wrapper and 'line 1, column 1' say nothing.
        reason = _INSERTED.sub(r"\1", zenoh_message(exc))
        raise LacedError(f"{what} {value}: {reason}") from None


def listens_by_default(cfg: zenoh.Config) -> bool:
    """True when a config file leaves the listen endpoints at Zenoh's defaults."""
    return cfg.get_json("listen/endpoints") == zenoh.Config().get_json("listen/endpoints")


def zenoh_mode(z: ZenohSettings) -> str:
    """The mode a session with these settings runs in."""
    return json.loads(zenoh_config(z).get_json("mode")) or "peer"


def open_session(z: ZenohSettings, default_listen: bool = True, retry_s: float = 0.0,
                 alive: Callable[[], bool] | None = None) -> zenoh.Session:
    """Open a session; a client whose peer is not up yet retries for ``retry_s`` seconds
    (while ``alive()`` holds)."""
    deadline = time.monotonic() + retry_s
    while True:
        try:
            return zenoh.open(zenoh_config(z, default_listen))
        except zenoh.ZError as exc:
            if time.monotonic() >= deadline or (alive is not None and not alive()):
                raise LacedError(f"cannot open the zenoh session ({zenoh_message(exc)}); is the endpoint in use, or not up?") from None
            time.sleep(0.1)


def endpoints(z: ZenohSettings) -> str:
    """Where a session with these settings listens and connects, for the log."""
    cfg = zenoh_config(z)
    listen, connect = (json.loads(cfg.get_json(k)) for k in ("listen/endpoints", "connect/endpoints"))
    return f"listen {listen or 'nowhere'}, connect {connect or 'nowhere'}"


def client_settings(
    connect: str | Sequence[str] | None = None,
    listen: str | Sequence[str] | None = None,
    mode: str | None = None,
    config_file: str | None = None,
    multicast_scouting: bool = False,
) -> ZenohSettings:
    """The settings of a program that talks to a daemon (a tracker, a consumer, `laced watch`).

    Without a config file: mode client connecting to ``connect`` (default the daemon's default
    endpoint, tcp/127.0.0.1:7447) and listening nowhere; given ``listen`` endpoints, mode peer.
    With a config file, only the arguments given are applied on top of it.
    """
    connect, listen = _endpoints(connect), _endpoints(listen)
    if not config_file:
        mode = mode or ("peer" if listen else "client")
        connect = connect if connect is not None else ([] if listen else [DEFAULT_LISTEN])
        listen = listen or []
    try:
        return msgspec.convert(
            {"mode": mode, "listen": listen, "connect": connect, "config_file": config_file,
             "multicast_scouting": multicast_scouting}, ZenohSettings,
        )
    except msgspec.ValidationError as exc:
        raise LacedError(f"zenoh settings: {exc}") from None


def _endpoints(value: str | Sequence[str] | None) -> list[str] | None:
    return [value] if isinstance(value, str) else (None if value is None else list(value))


def encoding_name(encoding: Any) -> str:
    """The bare media type of a zenoh Encoding (no schema suffix)."""
    return str(encoding).split(";", 1)[0] if encoding is not None else ""


def is_msgpack(encoding: Any) -> bool:
    return encoding_name(encoding) == MSGPACK


def is_delete(sample: zenoh.Sample) -> bool:
    """A DELETE sample (a publisher's ``delete()``, a bridge dropping a key): it carries no
    message, so it is no bad one either, and subscribers of messages skip it."""
    return sample.kind == zenoh.SampleKind.DELETE


_json = msgspec.json.Encoder()
_msgpack = msgspec.msgpack.Encoder()


def encode(obj: Any, msgpack: bool = False) -> tuple[bytes, str]:
    """Payload bytes and their encoding name."""
    return (_msgpack.encode(obj), MSGPACK) if msgpack else (_json.encode(obj), JSON)
