"""The persons of a PredictionFrame as JSON text, written by numpy at fixed widths.

A prediction message is mostly numbers (12,000 coordinates at 50 persons x 6 paths x 20 steps).
Building the lists and Structs of them for msgspec cost more than predicting them, so the whole
``persons`` array is written here into a byte template and handed to msgspec as one
``msgspec.Raw``.

Every field of a frame has one width for all persons, so that each person's text is a row of
the same length: numbers are right-aligned (spaces, the sign, the integer digits in groups of
four columns, a point, the fraction digits in groups of four, trailing zeros kept, then
spaces), ids are padded after their closing quote, ``true`` takes a space after it. JSON allows
the spaces around values, and the fixed-point decimal of a value rounded to d decimals reads
back as exactly the double ``np.round(x, d)`` (tests check both, with strict parsers). Nothing
is then removed or moved: the brackets, keys and commas of a layout are written once and kept
from frame to frame, and each number is a few 32-bit gathers from 10,000-entry tables written
straight into its place.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from functools import lru_cache

import msgspec
import numpy as np

# Values up to 10 ** 8: doubles there are finer than 1e-8, so the fixed-point decimal with up to
# eight fraction digits reads back as the rounded double.
MAX_ABS = 1.0e8
MAX_DECIMALS = 8
# Id columns come in steps of this many, so that ids of varying length seldom change the layout.
ID_STEP = 8

_ZERO, _MINUS, _SPACE = b"0- "
_DIGITS = (np.arange(10_000)[:, None] // np.array([1000, 100, 10, 1])) % 10  # (10000, 4)
# Powers of ten from 10: how many a value reaches is its number of digits less one.
_POWERS = 10 ** np.arange(1, 10, dtype=np.int64)
_JSON = msgspec.json.Encoder()


def _as32(table: np.ndarray) -> np.ndarray:
    """(10000, 4) bytes -> (10000,) uint32: a row in one gather."""
    return np.ascontiguousarray(table, dtype=np.uint8).view(np.uint32).ravel()


_CHARS = _as32(_DIGITS + _ZERO)
# Integer groups: spaces before the first nonzero digit; the group ending the integer part
# keeps its units digit even when zero ("0.5"), a zero group before it is all spaces.
_LEAD = np.logical_or.accumulate(_DIGITS != 0, axis=1)
_LEAD_LAST = _LEAD.copy()
_LEAD_LAST[:, 3] = True
_LEAD_CHARS = _as32(np.where(_LEAD, _DIGITS + _ZERO, _SPACE))
_LEAD_LAST_CHARS = _as32(np.where(_LEAD_LAST, _DIGITS + _ZERO, _SPACE))
# What turns the space in column c (0..3) of a word into a minus sign (little-endian: column c
# is byte c of the uint32).
_TO_MINUS = ((_MINUS - _SPACE) << (8 * np.arange(4))).astype(np.uint32)
# The same for the column before the first digit of a one-group integer part v (v < 1000).
_DIGIT_COUNT = _LEAD_LAST.sum(axis=1)
_MINUS_BEFORE = np.where(_DIGIT_COUNT < 4, _TO_MINUS[(3 - _DIGIT_COUNT) % 4], 0).astype(np.uint32)


@lru_cache(maxsize=4)
def _fraction_chars(digits: int) -> np.ndarray:
    """Fraction parts f < 10**digits as four columns: ``digits`` digits, then spaces ("07  " for
    .07 at 2 digits)."""
    chars = _DIGITS[: 10**digits, 4 - digits :] + _ZERO
    spaces = np.full((len(chars), 4 - digits), _SPACE)
    return _as32(np.concatenate([chars, spaces], axis=1))


def number_words(values: np.ndarray, decimals: int) -> tuple[int, list[np.ndarray]] | None:
    """The text of each value rounded to ``decimals`` (1..8), all at one width, as uint32 words
    shaped like ``values`` (not empty): ``groups`` integer words, then ceil(decimals / 4)
    fraction words (the point between them is the caller's). None when a value is NaN,
    infinite or beyond MAX_ABS."""
    if not 1 <= decimals <= MAX_DECIMALS:
        raise ValueError(f"decimals must be 1..{MAX_DECIMALS}, got {decimals}")
    # The rounded value is k / 10**d with k = rint(x 10**d), exactly as np.round computes it.
    # Its integer and fraction parts in floating point: k is an integer below 2**53, so the
    # correctly rounded k / 10**d never reaches the next integer and floor() is exact.
    scale = 10.0**decimals
    k = np.rint(values * scale)
    top, bottom = float(k.max()), float(k.min())
    if not (top <= MAX_ABS * scale and -bottom <= MAX_ABS * scale):  # NaN compares False
        return None
    negative = np.signbit(k)  # -0.0 is written "-0.0", which reads back as -0.0
    a = np.abs(k)
    whole = np.floor(a / scale)
    frac = (a - whole * scale).astype(np.int64)
    whole = whole.astype(np.int64)
    # Integer columns: the widest number's digits, or a negative one's and its sign. From the
    # extremes of k: whole grows with |k|, so those give its largest values.
    columns = len(str(math.floor(max(top, 0.0) / scale)))
    if bottom < 0:
        columns = max(columns, 1 + len(str(math.floor(-bottom / scale))))
    groups = -(-columns // 4)
    signed = bottom <= 0  # a -0.0 has its sign too
    if signed and groups > 1:
        sign_at = 4 * groups - 2 - np.searchsorted(_POWERS, whole, side="right")  # before the first digit
    words = []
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
        words.append(chars)
    for first in range(0, decimals, 4):
        digits = min(4, decimals - first)
        part = frac if digits == decimals else frac // 10 ** (decimals - first - digits) % 10**digits
        words.append(_fraction_chars(digits).take(part))
    return groups, words


class _Template:
    """One person's text being laid out: constant bytes, and blank fields whose offsets are noted."""

    def __init__(self) -> None:
        self.parts: list[bytes] = []
        self.size = 0

    def text(self, b: bytes) -> None:
        self.parts.append(b)
        self.size += len(b)

    def blank(self, width: int) -> int:
        at = self.size
        self.text(b" " * width)
        return at

    def number(self, groups: int, decimals: int) -> int:
        """A number field: integer columns, the point, fraction columns; its offset."""
        at, width = self.size, _number_width(groups, decimals)
        self.text(b" " * (4 * groups) + b"." + b" " * (width - 4 * groups - 1))
        return at

    def points(self, steps: int, groups: int, decimals: int) -> int:
        """[[x,y],...] of ``steps`` points; the offset of the first x."""
        self.text(b"[")
        at = self.size + 1
        for i in range(steps):
            self.text(b"[")
            self.number(groups, decimals)
            self.text(b",")
            self.number(groups, decimals)
            self.text(b"]," if i < steps - 1 else b"]")
        self.text(b"]")
        return at


def _number_width(groups: int, decimals: int) -> int:
    """Columns of a number: ``groups`` integer words, the point, the fraction words."""
    return 4 * groups + 1 + 4 * -(-decimals // 4)


def _word_column(i: int, groups: int) -> int:
    """Where the i-th word of `number_words` starts in its field: the integer words, then the
    fraction words after the point."""
    return 4 * i if i < groups else 4 * i + 1


@dataclass
class _Layout:
    """Where each field of a person's row lies, and the rows' buffer with the constants in place."""

    key: tuple[int, ...]  # (paths k, steps, point groups, score groups, id columns)
    width: int  # of a row, its trailing comma included
    id_at: int
    on_map_at: int
    dominance_at: int
    scores_at: tuple[int, int]  # log_prob, probability of the first path
    path_stride: int
    points_at: int  # the first x of the first path
    output_at: int
    point_stride: int
    y_offset: int
    buffer: np.ndarray  # (1 + rows * width,) uint8: "[" and the rows


class FrameWriter:
    """Writes the ``persons`` of prediction frames (see the module docstring). It keeps the last
    layout's buffer: its constants stay in place and fresh pages are not faulted in every
    frame. Calls are serialised by a lock; the bytes returned never share the buffer."""

    def __init__(self, point_decimals: int = 4, score_decimals: int = 6) -> None:
        self.point_decimals = point_decimals
        self.score_decimals = score_decimals
        self._lock = threading.Lock()
        self._layout: _Layout | None = None

    def persons(
        self, ids: list[str], on_map: np.ndarray, dominance: np.ndarray, paths: np.ndarray, log_prob: np.ndarray,
        probability: np.ndarray,
    ) -> bytes | None:
        """The JSON array of the persons: ids (P), on_map (P,) bool, dominance (P,) (NaN:
        null), paths (P, k + 1, T, 2): the k ranked paths and the output, log_prob and
        probability (P, k). None when a number is not writable (NaN, infinite, too large)."""
        p, k1, t = paths.shape[:3]
        if p == 0:
            return b"[]"
        known = np.isfinite(dominance)
        scores = np.concatenate([log_prob.ravel(), probability.ravel(), np.where(known, dominance, 0.0)])
        point_words = number_words(paths, self.point_decimals) if t else (1, [])
        score_words = number_words(scores, self.score_decimals)
        if point_words is None or score_words is None:
            return None
        id_text = [_JSON.encode(i) for i in ids]
        id_width = ID_STEP * -(-max(map(len, id_text)) // ID_STEP)
        with self._lock:
            lay = self._layout_for(p, k1 - 1, t, point_words[0], score_words[0], id_width)
            rows = lay.buffer[1 : 1 + p * lay.width].reshape(p, lay.width)
            self._write_numbers(lay, point_words, score_words, p, k1 - 1, t)
            rows[:, lay.id_at : lay.id_at + id_width] = np.frombuffer(
                b"".join(s.ljust(id_width) for s in id_text), dtype=np.uint8).reshape(p, id_width)
            rows[:, lay.on_map_at : lay.on_map_at + 5] = _BOOLS[on_map.astype(np.intp)]
            dom = rows[:, lay.dominance_at : lay.dominance_at + _number_width(score_words[0], self.score_decimals)]
            dom[:, 4 * score_words[0]] = ord(".")  # a null written over it last frame
            if not known.all():
                dom[~known] = np.frombuffer(b"null".ljust(dom.shape[1]), dtype=np.uint8)
            rows[-1, -1] = ord("]")
            data = lay.buffer[: 1 + p * lay.width].tobytes()
            rows[-1, -1] = ord(",")
        return data

    def _write_numbers(self, lay: _Layout, point_words, score_words, p: int, k: int, t: int) -> None:
        buf, w = lay.buffer, lay.width

        def view(offset: int, shape: tuple[int, ...], strides: tuple[int, ...]) -> np.ndarray:
            return np.ndarray(shape, dtype=np.uint32, buffer=buf, offset=1 + offset, strides=(w, *strides))

        pg, pw = point_words
        if t:
            for i, word in enumerate(pw):
                col = _word_column(i, pg)
                view(lay.points_at + col, (p, k, t, 2), (lay.path_stride, lay.point_stride, lay.y_offset))[...] = word[:, :k]
                view(lay.output_at + col, (p, t, 2), (lay.point_stride, lay.y_offset))[...] = word[:, k]
        sg, sw = score_words
        n_scores = p * k
        for i, word in enumerate(sw):
            col = _word_column(i, sg)
            for at, part in zip(lay.scores_at, (word[:n_scores], word[n_scores : 2 * n_scores])):
                view(at + col, (p, k), (lay.path_stride,))[...] = part.reshape(p, k)
            view(lay.dominance_at + col, (p,), ())[...] = word[2 * n_scores :]

    def _layout_for(self, p: int, k: int, t: int, point_groups: int, score_groups: int, id_width: int) -> _Layout:
        key = (k, t, point_groups, score_groups, id_width)
        lay = self._layout
        same = lay is not None and lay.key == key
        if not same or len(lay.buffer) < 1 + p * lay.width:
            rows = max(p, 2 * (len(lay.buffer) // lay.width) if same else p)
            self._layout = lay = self._build(key, rows)
        return lay

    def _build(self, key: tuple[int, ...], rows: int) -> _Layout:
        k, t, pg, sg, id_width = key
        pd, sd = self.point_decimals, self.score_decimals
        tm = _Template()
        tm.text(b'{"id":')
        id_at = tm.blank(id_width)
        tm.text(b',"on_map":')
        on_map_at = tm.blank(5)
        tm.text(b',"laminar_dominance":')
        dominance_at = tm.number(sg, sd)
        tm.text(b',"best":0,"trajectories":[')
        starts = []
        for j in range(k):
            starts.append(tm.size)
            tm.text(b'{"points":')
            points_at = tm.points(t, pg, pd)
            tm.text(b',"log_prob":')
            lp_at = tm.number(sg, sd)
            tm.text(b',"probability":')
            pr_at = tm.number(sg, sd)
            tm.text(b"}," if j < k - 1 else b"}")
            if j == 0:
                first = (points_at, lp_at, pr_at)
        tm.text(b'],"output":')
        output_at = tm.points(t, pg, pd)
        tm.text(b"},")
        row = np.frombuffer(b"".join(tm.parts), dtype=np.uint8)
        buffer = np.empty(1 + rows * len(row), dtype=np.uint8)
        buffer[0] = ord("[")
        buffer[1:].reshape(rows, len(row))[...] = row
        n = _number_width(pg, pd)
        return _Layout(
            key=key, width=len(row), id_at=id_at, on_map_at=on_map_at, dominance_at=dominance_at,
            scores_at=(first[1], first[2]), path_stride=starts[1] - starts[0] if k > 1 else len(row),
            points_at=first[0], output_at=output_at, point_stride=2 * n + 4, y_offset=n + 1, buffer=buffer,
        )


_BOOLS = np.frombuffer(b"false" + b"true ", dtype=np.uint8).reshape(2, 5)
