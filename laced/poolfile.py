"""The growth pool kept beside a snapshot: the observations the daemon pooled beyond its map's
reach (`OnlineRefiner.pool`) and had not grown clusters from yet. Without it a restart forgot
them, and a region walked rarely (fewer than ``learn.growth_min_observations`` between two
restarts) never grew. One file per snapshot, named after it, written before it (a snapshot on
disk has its pool, or had none)."""

from __future__ import annotations

import io
import zipfile
from pathlib import Path

import numpy as np

from laced.errors import LacedError
from laced.observations import Observations, check_observations

SUFFIX = ".pool"
_FIELDS = ("t", "xy", "speed", "direction")


def pool_path(snapshot: Path) -> Path:
    """Where the pool of ``snapshot`` (snapshot-...-vN.lace) goes: snapshot-...-vN.lace.pool."""
    return snapshot.with_name(snapshot.name + SUFFIX)


def to_bytes(pool: Observations) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **{name: getattr(pool, name) for name in _FIELDS})
    return buf.getvalue()


def load(path: Path) -> Observations:
    """The pool in ``path``, or an error naming the file and what is wrong with it."""
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {name: np.asarray(z[name], dtype=float) for name in _FIELDS}
        return check_observations(Observations(**arrays))
    except (OSError, ValueError, TypeError, KeyError, EOFError, zipfile.BadZipFile) as exc:
        raise LacedError(f"{path}: not a growth pool laced wrote ({exc})") from None
