"""JSON text of point lists, written by numpy: the bulk of a prediction message.

A PredictionFrame is mostly coordinates (12,000 numbers at 50 persons x 6 paths x 20 steps).
Turning them into Python lists for the encoder costs more than predicting them, so the paths
are formatted here in a few array operations and handed to msgspec as ``msgspec.Raw``. The text
is byte for byte what ``msgspec.json.encode(np.round(xy, decimals).tolist())`` writes (a test
checks it): below ``MAX_ABS`` the shortest decimal that reads back as the rounded double is its
fixed-point form, trailing zeros dropped but one fraction digit kept, and msgspec writes that.

Every number is written at a fixed width (sign, integer digits in groups of four, point, four
fraction digits) straight into its place in the row, the characters not to keep (padding zeros,
a plus sign) written as NUL, which JSON text never holds; one comparison then masks them and
one masked copy packs the rows, a block of rows at a time so that the passes over it stay in
the cache. The characters of each four-digit group come from 10,000-entry tables, a single
32-bit gather per group, for both coordinates of every point at once.
"""

from __future__ import annotations

import threading
from functools import lru_cache

import msgspec
import numpy as np

# Values below 10 ** 8: doubles there are finer than 1e-8, so the fixed-point decimal with up
# to four fraction digits is the shortest one that reads back (and msgspec uses no exponent).
MAX_ABS = 1.0e8
MAX_DECIMALS = 4
# Rows written at a time: about a megabyte of buffer at 20 points a row.
BLOCK_ROWS = 1024

_ZERO, _MINUS, _DOT, _COMMA, _OPEN, _CLOSE = b"0-.,[]"
_DIGITS = (np.arange(10_000)[:, None] // np.array([1000, 100, 10, 1])) % 10  # (10000, 4)


def _as32(table: np.ndarray) -> np.ndarray:
    """(10000, 4) bytes -> (10000,) uint32: a row in one gather."""
    return np.ascontiguousarray(table, dtype=np.uint8).view(np.uint32).ravel()


_CHARS = _as32(_DIGITS + _ZERO)
# Integer groups: digits from the first nonzero one on, NUL before it; the group ending the
# number keeps its units digit even when zero ("0.5"), a zero group before it keeps nothing.
_LEAD = np.logical_or.accumulate(_DIGITS != 0, axis=1)
_LEAD_LAST = _LEAD.copy()
_LEAD_LAST[:, 3] = True
_LEAD_CHARS = _as32(np.where(_LEAD, _DIGITS + _ZERO, 0))
_LEAD_LAST_CHARS = _as32(np.where(_LEAD_LAST, _DIGITS + _ZERO, 0))


@lru_cache(maxsize=MAX_DECIMALS)
def _fraction_chars(decimals: int) -> np.ndarray:
    """Fractions f < 10**decimals as four characters ("0007" for .07 at 2 decimals): the
    leading 4 - decimals are padding (NUL); the rest are kept up to the last nonzero one, the
    first always."""
    nz = _DIGITS[: 10**decimals] != 0
    keep = np.logical_or.accumulate(nz[:, ::-1], axis=1)[:, ::-1].copy()
    keep[:, 4 - decimals] = True
    keep[:, : 4 - decimals] = False
    return _as32(np.where(keep, _DIGITS[: 10**decimals] + _ZERO, 0))


def formattable(xy: np.ndarray) -> bool:
    """Whether `PointWriter.lists` can write xy: finite and every |value| below MAX_ABS."""
    return bool(xy.size == 0 or (np.abs(xy) < MAX_ABS).all())  # NaN compares False


class PointWriter:
    """Writes point lists (see the module docstring). It keeps its text buffer between calls:
    the brackets and commas stay in place and fresh pages are not faulted in every frame.
    Calls are serialised by a lock; the bytes returned never share the buffer."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._layout = None
        self._rows = 0

    def lists(self, xy: np.ndarray, decimals: int) -> list[msgspec.Raw]:
        """The JSON of each row of xy (B, T, 2), ``[[x, y], ...]`` rounded to ``decimals``
        (1..4), as B Raw values. No validation beyond shapes (hot path): check ``formattable``."""
        if not 1 <= decimals <= MAX_DECIMALS:
            raise ValueError(f"decimals must be 1..{MAX_DECIMALS}, got {decimals}")
        b, t = xy.shape[0], xy.shape[1]
        if b == 0:
            return []
        if t == 0:
            return [msgspec.Raw(b"[]")] * b
        with self._lock:
            rows = []
            # In blocks of rows: each pass over a block then works in cache.
            for start in range(0, b, BLOCK_ROWS):
                rows += self._block(xy[start : start + BLOCK_ROWS], decimals)
        return rows

    def _block(self, xy: np.ndarray, decimals: int) -> list[msgspec.Raw]:
        b, t = xy.shape[0], xy.shape[1]
        # The rounded value is k / 10**d with k = rint(x 10**d), exactly as np.round computes it.
        # Its integer and fraction parts in floating point: k is an integer below 2**53, so the
        # correctly rounded k / 10**d never reaches the next integer and floor() is exact.
        scale = 10.0**decimals
        k = np.rint(xy * scale)
        negative = np.signbit(k)  # -0.0 is written "-0.0", as msgspec does
        a = np.abs(k)
        whole = np.floor(a / scale)
        frac = (a - whole * scale).astype(np.int64)
        whole = whole.astype(np.int64)
        groups = max(1, -(-len(str(int(whole.max()))) // 4))
        text, keep, (sign, words, fraction) = self._buffers(b, t, groups)
        # Both coordinates at once: the views step from x to y within each point.
        np.multiply(negative, _MINUS, out=sign, casting="unsafe")  # NUL for a positive number
        rest, started = whole, None
        for g in range(groups):
            low = rest
            if g < groups - 1:
                low, rest = np.divmod(rest, 10_000 ** (groups - 1 - g))
            chars = (_LEAD_LAST_CHARS if g == groups - 1 else _LEAD_CHARS).take(low)
            if started is not None:
                chars = np.where(started, _CHARS.take(low), chars)
                started |= low > 0
            elif g < groups - 1:
                started = low > 0
            words[g][...] = chars
        fraction[...] = _fraction_chars(decimals).take(frac)
        np.not_equal(text, 0, out=keep)
        data = text.ravel().compress(keep.ravel()).tobytes()  # compress: faster than [mask]
        # Characters kept per row, summed in the narrowest type that holds a row's length (a
        # third of the time of count_nonzero), then their running total.
        per_row = np.add.reduce(keep.view(np.uint8), axis=1, dtype=np.uint16 if keep.shape[1] < 2**16 else np.int64)
        ends = np.cumsum(per_row, dtype=np.int64).tolist()
        view = memoryview(data)
        return [msgspec.Raw(view[s:e]) for s, e in zip([0, *ends[:-1]], ends)]

    def _buffers(self, b: int, t: int, groups: int):
        """Text rows (b, 1 + t * width) laid out for t points of ``groups`` integer groups, the
        fixed characters written once: each point is "[x,y]," (the row's last comma a "]") and
        each row opens with "["; each number is a sign, the integer groups, a point and four
        fraction digits. Also room for the rows' keep-mask, and (b, t, 2) views of the numbers'
        sign bytes, integer group words (one view per group) and fraction words."""
        n = 1 + 4 * groups + 1 + 4
        width = 2 * n + 4
        if self._layout != (t, groups) or self._rows < b:
            rows = min(BLOCK_ROWS, max(b, 2 * self._rows if self._layout == (t, groups) else b))
            self._text = np.empty((rows, 1 + t * width), dtype=np.uint8)
            self._keep = np.empty(self._text.shape, dtype=bool)
            self._text[:, 0] = _OPEN
            pts = self._text[:, 1:].reshape(rows, t, width)
            pts[..., 0] = _OPEN
            pts[..., 1 + n] = _COMMA
            pts[..., 1 + 4 * groups + 1] = _DOT
            pts[..., 2 + n + 4 * groups + 1] = _DOT
            pts[..., -2] = _CLOSE
            pts[..., -1] = _COMMA
            pts[:, -1, -1] = _CLOSE

            def numbers(dtype, offset: int) -> np.ndarray:
                # byte ``offset`` of each number's field, by (row, point, coordinate)
                strides = (self._text.strides[0], width, n + 1)
                return np.ndarray((rows, t, 2), dtype=dtype, buffer=self._text, offset=2 + offset, strides=strides)

            self._views = (
                numbers(np.uint8, 0),
                [numbers(np.uint32, 1 + 4 * g) for g in range(groups)],
                numbers(np.uint32, 2 + 4 * groups),
            )
            self._layout, self._rows = (t, groups), rows
        sign, words, fraction = self._views
        return self._text[:b], self._keep[:b], (sign[:b], [w[:b] for w in words], fraction[:b])


# A point in msgpack as msgspec writes it: a 2-array of two float64 (big-endian).
_MSGPACK_POINT = np.dtype([("array", "u1"), ("fx", "u1"), ("x", ">f8"), ("fy", "u1"), ("y", ">f8")])


def msgpack_point_lists(xy: np.ndarray, decimals: int) -> list[msgspec.Raw]:
    """The msgpack of each row of xy (B, T, 2) rounded to ``decimals``, as B Raw values: what
    ``msgspec.msgpack.encode(np.round(xy, decimals).tolist())`` writes for each row. Every
    row has the same length, so no packing is needed. xy must be finite (``formattable``)."""
    b, t = xy.shape[0], xy.shape[1]
    header = bytes([0x90 | t]) if t < 16 else b"\xdc" + t.to_bytes(2, "big") if t < 2**16 else b"\xdd" + t.to_bytes(4, "big")
    rows = np.empty((b, len(header) + t * _MSGPACK_POINT.itemsize), dtype=np.uint8)
    rows[:, : len(header)] = np.frombuffer(header, dtype=np.uint8)
    pts = rows[:, len(header) :].view(_MSGPACK_POINT)  # (B, T)
    pts["array"], pts["fx"], pts["fy"] = 0x92, 0xCB, 0xCB
    rounded = np.round(xy, decimals)
    pts["x"], pts["y"] = rounded[..., 0], rounded[..., 1]
    data = rows.tobytes()
    view, width = memoryview(data), rows.shape[1]
    return [msgspec.Raw(view[i * width : (i + 1) * width]) for i in range(b)]

