"""Dataset adapters: each reads one file format into `Tracks`, chosen from an explicit registry."""

from __future__ import annotations

import gzip
import importlib
import warnings
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np

from laced.errors import DataError
from laced.tracks import Tracks

ATC_COLUMNS = "unix_time_s, person_id, x_m, y_m"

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


def load_tracks(paths: Iterable[str | Path], fmt: str | None = None) -> Tracks:
    """Read and concatenate track files; the format comes from each file's suffix unless given."""
    parts = []
    for p in paths:
        path = Path(p)
        if not path.is_file():
            raise DataError(f"{path}: no such file")
        name = fmt or format_of(path)
        if name not in READERS:
            raise DataError(f"unknown track format {name!r} (known: {', '.join(sorted(READERS))})")
        parts.append(READERS[name](path))
    return Tracks.concatenate(parts)


@register("atc-csv", ".csv", ".csv.gz")
def read_atc_csv(path: Path) -> Tracks:
    """ATC-style CSV without header: ``unix_time_s, person_id, x_m, y_m[, ...]``.

    Extra columns (the datasets' own speed and angle) are ignored: they disagree with the
    positions, so laced derives motion from positions only. Lines starting with '#' are comments.
    """
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # an empty file is reported below
            data = np.loadtxt(path, delimiter=",", usecols=(0, 1, 2, 3), comments="#", ndmin=2)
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
        return gzip.open(path, "rt", errors="replace")
    return open(path, errors="replace")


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
