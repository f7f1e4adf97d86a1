"""`laced router`: a Zenoh router from the eclipse-zenoh package, for hosts without zenohd.

The router is a Zenoh session opened in router mode: it accepts clients and peers on its
listen endpoints, routes between them and connects to other routers. It listens only on
loopback unless told otherwise, and multicast scouting is off unless the config file or a
flag turns it on (it does not cross routed networks, and it announces the host to everyone).
"""

from __future__ import annotations

import json
import logging
import threading
from collections import Counter
from collections.abc import Sequence
from pathlib import Path

import zenoh

from laced.errors import LacedError
from laced.notify import Notifier
from laced.transport import check_config_files, insert, listens_by_default, zenoh_message

log = logging.getLogger(__name__)

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
STATUS_INTERVAL_S = 5.0

def _get(cfg: zenoh.Config, key: str):
    return json.loads(cfg.get_json(key))


def router_config(
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    config_file: Path | None = None,
    multicast_scouting: bool | None = None,
) -> zenoh.Config:
    """The zenoh.Config of a router: the file (if any), then the arguments on top.

    ``listen`` and ``connect`` replace the file's endpoints when given. Without listen endpoints
    in either, the router listens on ``DEFAULT_LISTEN`` (zenoh's own default is every interface).
    ``multicast_scouting`` None keeps the file's setting, and off when the file has none.
    """
    if config_file is not None:
        try:
            cfg = zenoh.Config.from_file(str(config_file))
        except zenoh.ZError as exc:
            raise LacedError(f"{config_file}: {zenoh_message(exc)}") from None
        check_config_files(cfg, str(config_file))
    else:
        cfg = zenoh.Config()
    mode = _get(cfg, "mode")
    if mode not in (None, "router"):
        raise LacedError(f"{config_file}: mode is {mode!r}, but laced router runs mode 'router'")
    cfg.insert_json5("mode", json.dumps("router"))
    if listen:
        insert(cfg, "listen/endpoints", list(listen), "bad endpoint: --listen")
    elif listens_by_default(cfg):
        cfg.insert_json5("listen/endpoints", json.dumps([DEFAULT_LISTEN]))
    if connect:
        insert(cfg, "connect/endpoints", list(connect), "bad endpoint: --connect")
    if multicast_scouting is not None:
        cfg.insert_json5("scouting/multicast/enabled", json.dumps(multicast_scouting))
    elif _get(cfg, "scouting/multicast/enabled") is None:
        cfg.insert_json5("scouting/multicast/enabled", "false")
    return cfg


def connections(session: zenoh.Session) -> Counter:
    """Open transports by the kind of node at the other end ('client', 'peer', 'router')."""
    return Counter(str(t.whatami).lower() for t in session.info.transports())


def describe(counts: Counter) -> str:
    return ", ".join(f"{counts.get(kind, 0)} {kind}s" for kind in ("client", "peer", "router"))


def serve(cfg: zenoh.Config, stop: threading.Event, notifier: Notifier | None = None) -> None:
    """Run a router until ``stop`` is set; the session is closed however this returns.

    READY=1 goes to systemd once the listeners are bound. Each status round asks the zenoh
    runtime for its transports, and only a round that got an answer pings the watchdog, so a
    wedged runtime (not just a live Python thread) is what systemd restarts.
    """
    notifier = notifier or Notifier()
    try:
        session = zenoh.open(cfg)
    except zenoh.ZError as exc:
        raise LacedError(f"cannot start the router: {zenoh_message(exc)}") from None
    try:
        log.info("router %s listening on %s", session.zid(), ", ".join(_get(cfg, "listen/endpoints")))
        notifier.ready(f"routing: {describe(connections(session))}")
        interval = min(STATUS_INTERVAL_S, notifier.watchdog_interval_s or STATUS_INTERVAL_S)
        while not stop.wait(interval):
            notifier.status(f"routing: {describe(connections(session))}")
            notifier.watchdog()
        notifier.stopping("closing the router session")
    finally:
        session.close()
    log.info("router closed")
