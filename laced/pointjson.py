"""JSON text of point lists, written by numpy: the bulk of a prediction message.

A PredictionFrame is mostly coordinates (12,000 numbers at 50 persons x 6 paths x 20 steps).
Turning them into Python lists for the encoder costs more than predicting them, so the paths
are formatted here in a few array operations and handed to msgspec as ``msgspec.Raw``.

Every number of a call is written at one width, right-aligned: spaces, the sign, the integer
digits (as many columns as the widest number needs, in groups of four), a point and four
fraction columns (``decimals`` digits, trailing zeros kept, then spaces). JSON allows the
spaces around values, and a fixed-point decimal of the rounded value reads back as exactly
the double ``np.round(x, decimals)`` (a test checks it, against msgspec's own text). A fixed
width means no character is ever removed: compacting variable-length numbers out of a fixed
layout took a third of the writer's time, and its text is 10-20 % shorter only.

The characters of each four-digit group come from 10,000-entry tables, a single 32-bit
gather per group, for both coordinates of every point at once; the text buffer, with its
brackets and commas in place, is kept from call to call.
"""

from __future__ import annotations

import math
import threading
from functools import lru_cache

import msgspec
import numpy as np

# Values below 10 ** 8: doubles there are finer than 1e-8, so the fixed-point decimal with up
# to four fraction digits reads back as the rounded double.
MAX_ABS = 1.0e8
MAX_DECIMALS = 4
# Rows written at a time: about a megabyte of buffer at 20 points a row.
BLOCK_ROWS = 1024

_ZERO, _MINUS, _DOT, _COMMA, _OPEN, _CLOSE, _SPACE = b"0-.,[] "
_DIGITS = (np.arange(10_000)[:, None] // np.array([1000, 100, 10, 1])) % 10  # (10000, 4)
# Powers of ten from 10: how many a value reaches is its number of digits less one.
_POWERS = 10 ** np.arange(1, 10, dtype=np.int64)


def _as32(table: np.ndarray) -> np.ndarray:
    """(10000, 4) bytes -> (10000,) uint32: a row in one gather."""
    return np.ascontiguousarray(table, dtype=np.uint8).view(np.uint32).ravel()


_CHARS = _as32(_DIGITS + _ZERO)
# Integer groups: spaces before the first nonzero digit; the group ending the number keeps its
# units digit even when zero ("0.5"), a zero group before it is all spaces.
_LEAD = np.logical_or.accumulate(_DIGITS != 0, axis=1)
_LEAD_LAST = _LEAD.copy()
_LEAD_LAST[:, 3] = True
_LEAD_CHARS = _as32(np.where(_LEAD, _DIGITS + _ZERO, _SPACE))
_LEAD_LAST_CHARS = _as32(np.where(_LEAD_LAST, _DIGITS + _ZERO, _SPACE))
# What turns the space in column c (0..3) of a group's word into a minus sign (little-endian:
# column c is byte c of the uint32).
_TO_MINUS = ((_MINUS - _SPACE) << (8 * np.arange(4))).astype(np.uint32)
# The same for the column before the first digit of a one-group number of value v (v < 1000).
_MINUS_BEFORE = np.where(_LEAD_LAST.sum(axis=1) < 4, _TO_MINUS[(3 - _LEAD_LAST.sum(axis=1)) % 4], 0).astype(np.uint32)


@lru_cache(maxsize=MAX_DECIMALS)
def _fraction_chars(decimals: int) -> np.ndarray:
    """Fractions f < 10**decimals as four columns: ``decimals`` digits, then spaces ("07  " for
    .07 at 2 decimals)."""
    digits = _DIGITS[: 10**decimals, 4 - decimals :] + _ZERO
    spaces = np.full((len(digits), 4 - decimals), _SPACE)
    return _as32(np.concatenate([digits, spaces], axis=1))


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

    def lists(self, xy: np.ndarray, decimals: int) -> list[msgspec.Raw] | None:
        """The JSON of each row of xy (B, T, 2), ``[[x, y], ...]`` rounded to ``decimals``
        (1..4), as B Raw values; None when xy is not ``formattable`` (checked on the way, from
        the extremes the layout needs anyway: a pass of its own cost 0.1 ms of a frame)."""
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
                block = self._block(xy[start : start + BLOCK_ROWS], decimals)
                if block is None:
                    return None
                rows += block
        return rows

    def _block(self, xy: np.ndarray, decimals: int) -> list[msgspec.Raw] | None:
        b, t = xy.shape[0], xy.shape[1]
        # The rounded value is k / 10**d with k = rint(x 10**d), exactly as np.round computes it.
        # Its integer and fraction parts in floating point: k is an integer below 2**53, so the
        # correctly rounded k / 10**d never reaches the next integer and floor() is exact.
        scale = 10.0**decimals
        k = np.rint(xy * scale)
        # What formattable() accepts rounds to at most MAX_ABS (and still reads back exactly);
        # NaN compares False.
        top, bottom = float(k.max()), float(k.min())
        if not (top <= MAX_ABS * scale and -bottom <= MAX_ABS * scale):
            return None
        negative = np.signbit(k)  # -0.0 is written "-0.0000", which reads back as -0.0
        a = np.abs(k)
        whole = np.floor(a / scale)
        frac = (a - whole * scale).astype(np.int64)
        whole = whole.astype(np.int64)
        # Integer columns: the widest number's digits, or a negative one's and its sign. From
        # the extremes of k: whole is monotone in |k|, so those are its largest values.
        columns = len(str(math.floor(max(top, 0.0) / scale)))
        if bottom < 0:
            columns = max(columns, 1 + len(str(math.floor(-bottom / scale))))
        groups = -(-columns // 4)
        text, words, fraction = self._buffers(b, t, groups)
        signed = bottom <= 0  # a -0.0 has its sign too
        if signed and groups > 1:
            # The sign's column, just before the first digit: 4 groups - digits - 1.
            sign_at = 4 * groups - 2 - np.searchsorted(_POWERS, whole, side="right")
        # Both coordinates at once: the views step from x to y within each point.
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
            if signed and groups == 1:
                chars += _MINUS_BEFORE.take(low) * negative
            elif signed:
                chars += _TO_MINUS.take(sign_at & 3) * (negative & (sign_at >> 2 == g))
            words[g][...] = chars
        fraction[...] = _fraction_chars(decimals).take(frac)
        data = text.tobytes()
        view, width = memoryview(data), text.shape[1]
        return [msgspec.Raw(view[i : i + width]) for i in range(0, len(data), width)]

    def _buffers(self, b: int, t: int, groups: int):
        """Text rows (b, 1 + t * width) laid out for t points of ``groups`` integer groups, the
        fixed characters written once: each point is "[x,y]," (the row's last comma a "]") and
        each row opens with "["; each number is the integer groups, a point and four fraction
        columns. Also (b, t, 2) views of the numbers' integer group words (one view per group)
        and fraction words."""
        n = 4 * groups + 1 + 4
        width = 2 * n + 4
        if self._layout != (t, groups) or self._rows < b:
            rows = min(BLOCK_ROWS, max(b, 2 * self._rows if self._layout == (t, groups) else b))
            self._text = np.empty((rows, 1 + t * width), dtype=np.uint8)
            self._text[:, 0] = _OPEN
            pts = self._text[:, 1:].reshape(rows, t, width)
            pts[..., 0] = _OPEN
            pts[..., 1 + n] = _COMMA
            pts[..., 4 * groups + 1] = _DOT
            pts[..., 2 + n + 4 * groups] = _DOT
            pts[..., -2] = _CLOSE
            pts[..., -1] = _COMMA
            pts[:, -1, -1] = _CLOSE

            def numbers(offset: int) -> np.ndarray:
                # the uint32 at byte ``offset`` of each number's field, by (row, point, coordinate)
                strides = (self._text.strides[0], width, n + 1)
                return np.ndarray((rows, t, 2), dtype=np.uint32, buffer=self._text, offset=2 + offset, strides=strides)

            self._views = ([numbers(4 * g) for g in range(groups)], numbers(4 * groups + 1))
            self._layout, self._rows = (t, groups), rows
        words, fraction = self._views
        return self._text[:b], [w[:b] for w in words], fraction[:b]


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

