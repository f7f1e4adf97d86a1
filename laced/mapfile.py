"""The map file: one self-describing, versioned archive (no pickle), written atomically.

Layout: a zip archive whose first member ``laced-map.json`` names the format, its version and
the map kind, followed by one ``.npy`` member per array. Any zip/npy reader can inspect it.
Each map kind registers how it turns into (meta, arrays) and back.
"""

from __future__ import annotations

import importlib
import io
import json
import os
import secrets
import time
import zipfile
import zlib
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from laced.errors import MapFileError

FORMAT = "laced-map"
FORMAT_VERSION = 1
HEADER = "laced-map.json"
# What reading a damaged member raises: the zip's CRC check, or zlib for a deflated member
# whose bytes no longer decompress (a bit flipped on disk).
_CORRUPT = (zipfile.BadZipFile, zlib.error, ValueError, OSError, EOFError)


class MapKind(Protocol):
    kind: str

    def to_archive(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]: ...


Loader = Callable[[dict[str, Any], dict[str, np.ndarray]], Any]
LOADERS: dict[str, Loader] = {}
# Modules that register a map kind when imported; loaded on first use to avoid import cycles.
KIND_MODULES = {"lace": "laced.lace_map", "cliff": "laced.cliff_map"}


def register_kind(kind: str, loader: Loader) -> None:
    LOADERS[kind] = loader


def as_sources(sources: str | Path | Iterable[str | Path]) -> tuple[str, ...]:
    """The ``sources`` a fit records, as a tuple of names: one path or name given alone is one
    source (a string is iterable: tuple("a.csv") would record five one-letter sources)."""
    if isinstance(sources, (str, Path)):
        return (str(sources),)
    return tuple(str(s) for s in sources)


def json_params(params: dict[str, Any]) -> dict[str, Any]:
    """A map's parameters as a file keeps them: numpy scalars (from np.arange, np.linspace) as
    the Python numbers JSON writes, everything else as it is."""
    return {k: v.item() if isinstance(v, np.generic) else v for k, v in params.items()}


def provenance(model: Any) -> dict[str, Any]:
    """The header's provenance of a fitted map: its sources, observation count and data time
    span (``sources_``, ``n_seen_``, ``t_min_``, ``t_max_``), and when and by which laced it was saved."""
    from laced import __version__

    return {
        "sources": list(model.sources_),
        "observations": int(model.n_seen_),
        "time_span_s": [model.t_min_, model.t_max_],
        "saved_unix_s": time.time(),
        "laced_version": __version__,
    }


def read_params(meta: dict[str, Any]) -> dict[str, Any]:
    """The constructor parameters from a header, for a map kind's loader: JSON's lists back into
    the tuples the constructors take (so get_params of a loaded map equals the saved one's)."""
    params = dict(meta["params"])
    if params.get("bounds") is not None:
        params["bounds"] = tuple(params["bounds"])
    return params


def read_provenance(meta: dict[str, Any]) -> dict[str, Any]:
    """n_seen, time_span and sources from a header, for a map kind's loader."""
    prov = meta.get("provenance", {})
    return {
        "n_seen": int(prov.get("observations", 0)),
        "time_span": tuple(prov.get("time_span_s", [float("nan"), float("nan")])),
        "sources": tuple(prov.get("sources", ())),
    }


def to_bytes(model: MapKind, compact: bool = False) -> bytes:
    """Serialise a map.

    Dense probability tables barely compress, so they are stored as they are (fast to load);
    mostly-zero arrays (counts) are deflated. ``compact`` stores large float tables as float32,
    deflated, for maps shipped in the package: refinement from a compact map continues within
    float32 rounding of where the full-precision map would.
    """
    meta, arrays = model.to_archive()
    header = {"format": FORMAT, "version": FORMAT_VERSION, "kind": model.kind, "compact": compact, **meta}
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr(HEADER, json.dumps(header, indent=1, sort_keys=True), compress_type=zipfile.ZIP_DEFLATED)
        for name, arr in arrays.items():
            arr = np.ascontiguousarray(arr)
            sparse = np.count_nonzero(arr) < arr.size / 2
            if compact and arr.dtype == np.float64 and arr.size > 4096:
                arr = arr.astype(np.float32)
            member = io.BytesIO()
            np.save(member, arr, allow_pickle=False)
            method = zipfile.ZIP_DEFLATED if (sparse or compact) else zipfile.ZIP_STORED
            zf.writestr(f"{name}.npy", member.getvalue(), compress_type=method)
    return buf.getvalue()


def save(model: MapKind, path: str | Path, compact: bool = False) -> Path:
    """Write atomically: a temporary file in the same folder, fsync, rename, fsync the folder."""
    return save_bytes(to_bytes(model, compact), path)


def save_bytes(data: bytes, path: str | Path) -> Path:
    """`save` of a map's bytes (`to_bytes`) already made."""
    try:
        return write_atomic(data, path)
    except OSError as exc:
        # The error would name the temporary file (or only the folder); the user gave ``path``.
        raise MapFileError(f"{path}: cannot write the map ({exc.strerror or exc})") from None


def write_atomic(data: bytes, path: str | Path) -> Path:
    """Write map bytes (`to_bytes`) as `save` does: whole or not at all, even across a crash."""
    path = Path(path)
    directory = path.parent if str(path.parent) else Path(".")
    directory.mkdir(parents=True, exist_ok=True)
    fd, tmp = _create_temporary(directory, f".{path.name}.")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    dir_fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
    return path


def _create_temporary(directory: Path, prefix: str) -> tuple[int, Path]:
    """A new file of mode 0666 less the umask, as open() makes (maps are meant to be shared;
    a service's UMask keeps them to its group). mkstemp would make it 0600."""
    while True:
        tmp = directory / f"{prefix}{secrets.token_hex(6)}.tmp"
        try:
            return os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o666), tmp
        except FileExistsError:
            continue


def read_archive(data: bytes, name: str = "map") -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Header and arrays of a map archive, or MapFileError saying what is wrong."""
    try:
        zf = zipfile.ZipFile(io.BytesIO(data))
    except zipfile.BadZipFile:
        raise MapFileError(f"{name}: not a laced map file (truncated, or another format)") from None
    with zf:
        try:
            header = json.loads(zf.read(HEADER))
        except KeyError:
            raise MapFileError(f"{name}: a zip file but not a laced map (no {HEADER})") from None
        except _CORRUPT as exc:
            raise MapFileError(f"{name}: corrupt map header ({exc})") from None
        if not isinstance(header, dict):
            raise MapFileError(f"{name}: not a laced map file (its header is not a JSON object)")
        if header.get("format") != FORMAT:
            raise MapFileError(f"{name}: not a laced map file (format {header.get('format')!r})")
        version = header.get("version")
        if not isinstance(version, int):
            raise MapFileError(f"{name}: unreadable map file version {version!r} (expected an integer)")
        if version > FORMAT_VERSION:
            raise MapFileError(
                f"{name}: map file version {version} is newer than this laced reads "
                f"({FORMAT_VERSION}); upgrade laced"
            )
        arrays = {}
        for member in zf.namelist():
            if not member.endswith(".npy"):
                continue
            try:
                arrays[member[:-4]] = np.load(io.BytesIO(zf.read(member)), allow_pickle=False)
            except _CORRUPT as exc:
                raise MapFileError(f"{name}: corrupt array {member} ({exc})") from None
    return header, arrays


def from_bytes(data: bytes, name: str = "map") -> Any:
    header, arrays = read_archive(data, name)
    kind = header.get("kind")
    if kind not in LOADERS and kind in KIND_MODULES:
        importlib.import_module(KIND_MODULES[kind])
    if kind not in LOADERS:
        raise MapFileError(f"{name}: unknown map kind {kind!r} (known: {', '.join(sorted(LOADERS))})")
    try:
        return LOADERS[kind](header, arrays)
    # A hand-edited header or array of the wrong kind fails in the loader's indexing or lookups.
    except (KeyError, ValueError, TypeError, AttributeError, IndexError) as exc:
        raise MapFileError(f"{name}: inconsistent {kind} map ({exc})") from None


def load(path: str | Path) -> Any:
    """Load any registered map kind from a file."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise MapFileError(f"{path}: no such map file") from None
    except OSError as exc:
        raise MapFileError(f"{path}: cannot read ({exc.strerror})") from None
    return from_bytes(data, str(path))
