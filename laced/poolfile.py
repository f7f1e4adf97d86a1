"""The growth pool kept beside a snapshot: the observations the daemon pooled beyond its map's
reach (`OnlineRefiner.pool`) and had not grown clusters from yet. Without it a restart forgot
them, and a region walked rarely (fewer than ``learn.growth_min_observations`` between two
restarts) never grew. One file per snapshot, named after it, written before it (a snapshot on
disk has its pool, or had none). Recordings carry the pool too, as it was when each file began
(`laced.mcaplog.POOL_ATTACHMENT`), so that a replay which learns grows the map as the daemon did.

A map file that `laced replay --save-map` refined, or that `laced fetch-map` saved, gets its
pool beside it in the same way, so that `laced serve --map` and `laced replay --map` go on
growing from it. Every pool laced writes names the map file it goes with (the SHA-256 of its
bytes): a map written over later by another command does not take on the pool of the one
before. Pools written by an older laced name none, and are taken as they are."""

from __future__ import annotations

import hashlib
import io
import zipfile
from pathlib import Path

import numpy as np

from laced import mapfile
from laced.errors import LacedError
from laced.observations import Observations, check_observations

SUFFIX = ".pool"
_FIELDS = ("t", "xy", "speed", "direction")
_MAP_DIGEST = "map_sha256"


def pool_path(snapshot: Path) -> Path:
    """Where the pool of ``snapshot`` (snapshot-...-vN.lace) goes: snapshot-...-vN.lace.pool."""
    return snapshot.with_name(snapshot.name + SUFFIX)


def snapshot_of(pool: Path) -> Path:
    """The snapshot whose pool is ``pool`` (a `pool_path`)."""
    return pool.with_name(pool.name.removesuffix(SUFFIX))


def to_bytes(pool: Observations, map_bytes: bytes | None = None) -> bytes:
    """The file bytes of ``pool``; with ``map_bytes``, naming the map file they go with."""
    buf = io.BytesIO()
    named = {} if map_bytes is None else {_MAP_DIGEST: np.array(_digest(map_bytes))}
    np.savez(buf, **{name: getattr(pool, name) for name in _FIELDS}, **named)
    return buf.getvalue()


def load(path: Path) -> Observations:
    """The pool in ``path``, or an error naming the file and what is wrong with it."""
    return _read(path)[0]


def from_bytes(data: bytes, name: str) -> Observations:
    """The pool in ``data`` (a file's bytes, or a recording's attachment), or an error naming
    ``name`` and what is wrong with it."""
    return _parse(data, name)[0]


def load_beside(map_path: Path) -> Observations | None:
    """The pool kept beside the map file ``map_path`` (a snapshot, or a map `save_with_map`
    wrote), None when it has none; an error naming the pool file when it is damaged or was
    written with another map file than the one at ``map_path`` now."""
    path = pool_path(Path(map_path))
    if not path.exists():
        return None
    pool, digest = _read(path)
    if digest is not None:
        try:
            now = _digest(Path(map_path).read_bytes())
        except OSError as exc:
            raise LacedError(f"{path}: cannot read the map it goes with ({exc.strerror or exc})") from None
        if now != digest:
            raise LacedError(f"{path}: written with another map than {map_path} (the map was written over after it)")
    return pool


def save_with_map(model: mapfile.MapKind, pool: Observations | None, map_path: Path) -> Path | None:
    """Write the map ``model`` at ``map_path`` (as `laced.mapfile.save`) and ``pool`` beside it
    (`write_with_map`). Returns the pool's path when one was written."""
    data = mapfile.to_bytes(model)
    return write_with_map(data, to_bytes(pool, data) if pool is not None and len(pool) else None, map_path)


def write_with_map(map_bytes: bytes, pool_bytes: bytes | None, map_path: Path) -> Path | None:
    """Write a map file's bytes at ``map_path`` and its pool file's bytes beside it, the pool
    first: a map on disk then has its pool, or had none. None removes the pool an earlier map
    there had. Returns the pool's path when one was written."""
    path = pool_path(Path(map_path))
    try:
        if pool_bytes is None:
            path.unlink(missing_ok=True)
            path = None
        else:
            mapfile.write_atomic(pool_bytes, path)
    except OSError as exc:
        raise LacedError(f"{path}: cannot write the growth pool ({exc.strerror or exc})") from None
    mapfile.save_bytes(map_bytes, map_path)
    return path


def check_names(pool_bytes: bytes, map_bytes: bytes, name: str) -> Observations:
    """The pool in ``pool_bytes``, which must name the map file ``map_bytes``; else an error
    naming ``name``."""
    pool, digest = _parse(pool_bytes, name)
    if digest is None:
        raise LacedError(f"{name}: a growth pool that names no map")
    if digest != _digest(map_bytes):
        raise LacedError(f"{name}: a growth pool written with another map than the one it came with")
    return pool


def _read(path: Path) -> tuple[Observations, str | None]:
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise LacedError(f"{path}: not a growth pool laced wrote ({exc})") from None
    return _parse(data, str(path))


def _parse(data: bytes, name: str) -> tuple[Observations, str | None]:
    """The pool in ``data`` and the digest of the map file it names (None: a pool an older
    laced wrote, which names none)."""
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            arrays = {field: np.asarray(z[field], dtype=float) for field in _FIELDS}
            digest = str(z[_MAP_DIGEST]) if _MAP_DIGEST in z.files else None
        return check_observations(Observations(**arrays)), digest
    except (OSError, ValueError, TypeError, KeyError, EOFError, zipfile.BadZipFile) as exc:
        raise LacedError(f"{name}: not a growth pool laced wrote ({exc})") from None


def _digest(map_bytes: bytes) -> str:
    return hashlib.sha256(map_bytes).hexdigest()
