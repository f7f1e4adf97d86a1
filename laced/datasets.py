"""Dataset adapters: each reads one file format into `Tracks`, chosen from an explicit registry."""

from __future__ import annotations

import gzip
import importlib
import logging
import warnings
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np

from laced.errors import DataError
from laced.tracks import Tracks

ATC_COLUMNS = "unix_time_s, person_id, x_m, y_m"
log = logging.getLogger(__name__)

Reader = Callable[[Path], Tracks]
READERS: dict[str, Reader] = {}
SUFFIXES: dict[str, str] = {}
# Readers defined in other modules, imported the first time a file with their suffix is read
# (they import this module, so they cannot be imported here at load time).
SUFFIX_MODULES: dict[str, str] = {".mcap": "laced.mcaplog"}


def register(name: str, *suffixes: str) -> Callable[[Reader], Reader]:
    """Register a reader under a format name and the file suffixes it claims."""

    def wrap(fn: Reader) -> Reader:
        READERS[name] = fn
        for s in suffixes:
            SUFFIXES[s] = name
        return fn

    return wrap


def format_of(path: Path) -> str:
    name = path.name.lower()
    for suffix, module in SUFFIX_MODULES.items():
        if name.endswith(suffix) and suffix not in SUFFIXES:
            importlib.import_module(module)
    for suffix in sorted(SUFFIXES, key=len, reverse=True):
        if name.endswith(suffix):
            return SUFFIXES[suffix]
    known = ", ".join(sorted(set(SUFFIXES) | set(SUFFIX_MODULES)))
    raise DataError(f"{path}: unknown track file type (known: {known})")


def load_tracks(paths: str | Path | Iterable[str | Path], fmt: str | None = None) -> Tracks:
    """Read and concatenate track files (one path given alone is one file); the format comes
    from each file's suffix unless given."""
    parts = []
    for p in as_paths(paths):
        path = Path(p)
        if not path.is_file():
            raise DataError(f"{path}: no such file")
        name = fmt or format_of(path)
        if name not in READERS:
            raise DataError(f"unknown track format {name!r} (known: {', '.join(sorted(READERS))})")
        parts.append(READERS[name](path))
    return Tracks.concatenate(separate_reused_ids(parts))


def as_paths(paths: str | Path | Iterable[str | Path]) -> list[str | Path]:
    """Track file paths as a list: one path given alone is one file (a string is iterable: its
    characters were taken for file names, "/", "t", "m", ...)."""
    return [paths] if isinstance(paths, (str, Path)) else list(paths)


def separate_reused_ids(parts: list[Tracks]) -> list[Tracks]:
    """The parts (one per file, in order) with a new person id wherever a later file uses an id
    that an earlier one gives someone seen at an overlapping time.

    Ids are only unique within a file in some datasets (each THOR-MAGNI scenario numbers its
    persons from 1), and two persons under one id were merged into one track jumping between
    them. An id that goes on in a later file without overlapping in time (a person crossing the
    hourly split of ATC) is the same person and keeps its id.
    """
    if len(parts) < 2 or not any(len(p) for p in parts):
        return parts
    next_id = max(int(p.person.max()) for p in parts if len(p)) + 1
    seen_id = np.zeros(0, dtype=np.int64)
    seen_lo = seen_hi = np.zeros(0)
    out = []
    for part in parts:
        ids, inverse = np.unique(part.person, return_inverse=True)
        inverse = inverse.ravel()
        lo, hi = _spans(ids.size, inverse, part.t)
        clash = np.zeros(ids.size, dtype=bool)
        if seen_id.size:
            at = np.minimum(np.searchsorted(seen_id, ids), seen_id.size - 1)
            clash = (seen_id[at] == ids) & (lo < seen_hi[at]) & (seen_lo[at] < hi)
        if clash.any():
            n = int(clash.sum())
            log.warning(
                "%s: %d person id(s) (%s%s) are used in an earlier file at overlapping times: kept apart as "
                "different persons (new ids from %d)", part.sources[0] if part.sources else "tracks", n,
                ", ".join(map(str, ids[clash][:5])), ", ..." if n > 5 else "", next_id)
            ids = ids.copy()
            ids[clash] = next_id + np.arange(n)
            next_id += n
            part = Tracks(part.t, ids[inverse], part.xy, part.sources)
        all_lo, all_hi = np.concatenate([seen_lo, lo]), np.concatenate([seen_hi, hi])
        seen_id, where = np.unique(np.concatenate([seen_id, ids]), return_inverse=True)
        seen_lo, seen_hi = _spans(seen_id.size, where.ravel(), all_lo, all_hi)
        out.append(part)
    return out


def _spans(n: int, group: np.ndarray, lo_values: np.ndarray, hi_values: np.ndarray | None = None):
    """Per group 0..n-1 the least of ``lo_values`` and the greatest of ``hi_values`` (default: the same)."""
    lo = np.full(n, np.inf)
    hi = np.full(n, -np.inf)
    np.minimum.at(lo, group, lo_values)
    np.maximum.at(hi, group, lo_values if hi_values is None else hi_values)
    return lo, hi


@register("atc-csv", ".csv", ".csv.gz")
def read_atc_csv(path: Path) -> Tracks:
    """ATC-style CSV without header: ``unix_time_s, person_id, x_m, y_m[, ...]``.

    Extra columns (the datasets' own speed and angle) are ignored: they disagree with the
    positions, so laced derives motion from positions only. Lines starting with '#' are comments.
    """
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # an empty file is reported below
            # utf-8-sig: spreadsheet programs write a byte-order mark before the first number.
            data = np.loadtxt(path, delimiter=",", usecols=(0, 1, 2, 3), comments="#", ndmin=2, encoding="utf-8-sig")
    except (ValueError, IndexError):
        raise DataError(_locate_csv_problem(path)) from None
    except (OSError, EOFError, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: cannot read ({exc})") from None
    if data.shape[0] == 0:
        raise DataError(f"{path}: no rows (expected columns {ATC_COLUMNS})")
    bad = ~np.isfinite(data).all(axis=1)
    if bad.any():
        raise DataError(_row_message(path, int(np.flatnonzero(bad)[0]), "NaN or infinite value"))
    pid = data[:, 1]
    frac = pid != np.round(pid)
    if frac.any():
        raise DataError(_row_message(path, int(np.flatnonzero(frac)[0]), "person_id is not an integer"))
    return Tracks(
        t=data[:, 0].copy(),
        person=pid.astype(np.int64),
        xy=np.ascontiguousarray(data[:, 2:4]),
        sources=(str(path),),
    )


def _open_text(path: Path):
    if path.name.lower().endswith(".gz"):
        return gzip.open(path, "rt", encoding="utf-8-sig", errors="replace")
    return open(path, encoding="utf-8-sig", errors="replace")


def _row_message(path: Path, row: int, what: str) -> str:
    """Message naming the file line of data row ``row`` (0-based, comments skipped)."""
    line_no = 0
    with _open_text(path) as fh:
        seen = -1
        for line_no, line in enumerate(fh, start=1):
            if line.lstrip().startswith("#") or not line.strip():
                continue
            seen += 1
            if seen == row:
                break
    return f"{path}:{line_no}: {what} (expected columns {ATC_COLUMNS})"


def _locate_csv_problem(path: Path) -> str:
    """Slow scan, run only after the fast reader failed, to name the first bad line."""
    with _open_text(path) as fh:
        for line_no, line in enumerate(fh, start=1):
            text = line.strip()
            if not text or text.startswith("#"):
                continue
            fields = text.split(",")
            if len(fields) < 4:
                return f"{path}:{line_no}: expected at least 4 comma-separated columns ({ATC_COLUMNS}), got {len(fields)}"
            for name, value in zip(("unix_time_s", "person_id", "x_m", "y_m"), fields[:4]):
                try:
                    float(value)
                except ValueError:
                    return f"{path}:{line_no}: {name} is not a number: {value.strip()[:40]!r}"
    return f"{path}: not an ATC-style CSV (expected columns {ATC_COLUMNS})"
