"""The growth pool kept beside a snapshot: the observations the daemon pooled beyond its map's
reach (`OnlineRefiner.pool`) and had not grown clusters from yet. Without it a restart forgot
them, and a region walked rarely (fewer than ``learn.growth_min_observations`` between two
restarts) never grew. One file per snapshot, named after it, written before it (a snapshot on
disk has its pool, or had none). Recordings carry the pool too, as it was when each file began
(`laced.mcaplog.POOL_ATTACHMENT`), so that a replay which learns grows the map as the daemon did."""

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


def snapshot_of(pool: Path) -> Path:
    """The snapshot whose pool is ``pool`` (a `pool_path`)."""
    return pool.with_name(pool.name.removesuffix(SUFFIX))


def to_bytes(pool: Observations) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **{name: getattr(pool, name) for name in _FIELDS})
    return buf.getvalue()


def load(path: Path) -> Observations:
    """The pool in ``path``, or an error naming the file and what is wrong with it."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise LacedError(f"{path}: not a growth pool laced wrote ({exc})") from None
    return from_bytes(data, str(path))


def from_bytes(data: bytes, name: str) -> Observations:
    """The pool in ``data`` (a file's bytes, or a recording's attachment), or an error naming
    ``name`` and what is wrong with it."""
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            arrays = {field: np.asarray(z[field], dtype=float) for field in _FIELDS}
        return check_observations(Observations(**arrays))
    except (OSError, ValueError, TypeError, KeyError, EOFError, zipfile.BadZipFile) as exc:
        raise LacedError(f"{name}: not a growth pool laced wrote ({exc})") from None
