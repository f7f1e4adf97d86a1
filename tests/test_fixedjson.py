"""The numpy JSON writer of prediction messages: JSON that strict parsers read back as exactly
the Struct's values (rounded doubles bit for bit, signed zeros too), at fixed widths."""

import json

import msgspec
import numpy as np
import pytest

from laced.fixedjson import MAX_ABS, FrameWriter, number_words
from laced.messages import PredictionFrame
from laced.outgoing import Outgoing, msgpack_point_lists

enc = msgspec.json.Encoder()


def texts(values, decimals):
    """number_words' text of each value, as str (the point put between, as the writer does)."""
    groups, words = number_words(np.asarray(values, dtype=float), decimals)
    as_text = [np.asarray(w, dtype=np.uint32).reshape(-1, 1).view(np.uint8).reshape(-1, 4) for w in words]
    out = []
    for i in range(len(as_text[0])):
        whole = b"".join(bytes(w[i]) for w in as_text[:groups])
        frac = b"".join(bytes(w[i]) for w in as_text[groups:])
        out.append((whole + b"." + frac).decode())
    return out


def check_numbers(values, decimals):
    values = np.asarray(values, dtype=float)
    written = texts(values, decimals)
    got = np.array([float(s) for s in written])
    assert np.array_equal(got.view(np.int64), np.round(values, decimals).view(np.int64)), (values, written)
    assert len({len(s) for s in written}) == 1
    assert all(json.loads(f"[{s}]") == [float(s)] for s in written)  # JSON, spaces and all
    return written


@pytest.mark.parametrize("decimals", [1, 2, 3, 4, 5, 6, 8])
@pytest.mark.parametrize("scale", [1e-4, 0.3, 40.0, 3e3, 2e5, 1e7])
def test_random_numbers_read_back_exactly(decimals, scale):
    v = np.random.default_rng(int(scale * 10) + decimals).normal(0.0, scale, 300)
    check_numbers(v, decimals)
    check_numbers(np.abs(v), decimals)  # no sign column then
    check_numbers(-np.abs(v), decimals)


def test_edge_numbers_read_back_exactly():
    v = [0.0, -0.0, 4e-5, -4e-5, 5e-5, -5e-5, 1e-4, -1e-4, 0.5, 9999.99995, 10000.0, -10000.00004,
         12345678.12345, -99999999.99994, 1.0, 100.0, 0.00995, 123.4, -999.4, 999.99996, -99.99996, MAX_ABS]
    for d in (1, 2, 3, 4, 6, 8):
        check_numbers(v, d)
        for value in v:  # each alone: its own width
            check_numbers([value], d)


def test_numbers_are_as_wide_as_the_widest_needs():
    # sign and digits right-aligned in groups of four columns; fraction digits, then spaces
    assert texts([1.5, -2.25, -0.0, 12.3456], 4) == ["   1.5000", "  -2.2500", "  -0.0000", "  12.3456"]
    assert texts([999.5, -7.0], 2) == [" 999.50  ", "  -7.00  "]
    assert texts([0.25, -3.5], 6) == ["   0.250000  ", "  -3.500000  "]
    # a fifth column (the sign of -1000) takes a second group, for every number of the call
    assert texts([-999.99996, 3.0], 4) == ["   -1000.0000", "       3.0000"]
    assert texts([9999.4, 3.0], 1) == ["9999.4   ", "   3.0   "]


def test_what_cannot_be_written_is_refused():
    for bad in (np.nan, np.inf, -np.inf, 2 * MAX_ABS, -2 * MAX_ABS):
        assert number_words(np.array([bad, 0.0]), 4) is None
    with pytest.raises(ValueError, match="decimals"):
        number_words(np.zeros(2), 9)


def outgoing(paths, log_prob=None, dominance=None, ids=None, on_map=None, writer=None):
    p, k1, t = paths.shape[:3]
    k = k1 - 1
    return Outgoing(
        header=dict(stamp_s=1.5e9, frame_id="map", map_version=3, dt_s=1.0, horizon_s=float(t), method="lace",
                    source="cam", select="most-likely"),
        ids=ids if ids is not None else [f"p{i}" for i in range(p)],
        on_map=on_map if on_map is not None else np.arange(p) % 2 == 1,
        laminar_dominance=dominance if dominance is not None else np.where(np.arange(p) % 3 == 0, np.nan, 0.25 * np.arange(p)),
        paths=paths,
        log_prob=log_prob if log_prob is not None else np.tile(-1.5 * np.arange(k), (p, 1)),
        probability=np.full((p, k), 1.0 / k),
        writer=writer or FrameWriter(),
    )


def check_message(o):
    """Strict parsers read the writer's JSON as the Struct's values, and it is schema-valid."""
    decoded = msgspec.json.decode(o.json, type=PredictionFrame)
    assert enc.encode(decoded) == enc.encode(o.frame)
    assert json.loads(o.json) == json.loads(enc.encode(o.frame))
    assert o.msgpack == msgspec.msgpack.encode(o.frame)


def test_messages_decode_to_the_struct():
    rng = np.random.default_rng(3)
    writer = FrameWriter()  # one writer throughout: its layouts change with the frames
    for p, k, t in [(7, 5, 20), (1, 1, 1), (3, 2, 0), (40, 3, 6), (2, 1, 20), (7, 5, 20)]:
        paths = rng.uniform(-50, 50, (p, k + 1, t, 2))
        o = outgoing(paths, log_prob=-rng.exponential(30, (p, k)), writer=writer)
        check_message(o)
    assert FrameWriter().persons([], np.zeros(0, bool), np.zeros(0), np.zeros((0, 2, 3, 2)), np.zeros((0, 1)),
                                 np.zeros((0, 1))) == b"[]"


def test_ids_of_any_length_and_characters():
    rng = np.random.default_rng(5)
    writer = FrameWriter()
    for ids in (["a", "bb", "ccc"], ['q"uote', "back\\slash", "ünï"], ["x" * 40, "y", "z" * 9], ["1", "2", "3"]):
        o = outgoing(rng.uniform(-5, 5, (3, 3, 4, 2)), ids=ids, writer=writer)
        check_message(o)
        assert [p["id"] for p in json.loads(o.json)["persons"]] == ids


def test_every_person_all_off_the_map_or_all_on_it():
    rng = np.random.default_rng(6)
    writer = FrameWriter()
    paths = rng.uniform(-5, 5, (4, 3, 5, 2))
    for dominance in (np.full(4, np.nan), np.array([0.5, 1.25, 3.0, 0.0]), np.full(4, np.nan)):
        # a null written over a field must not stay in the next frame's layout
        o = outgoing(paths, dominance=dominance, on_map=np.isfinite(dominance), writer=writer)
        check_message(o)


def test_beyond_what_the_writer_handles_the_struct_is_encoded_as_it_is():
    far = outgoing(np.full((1, 2, 3, 2), 2 * MAX_ABS))
    assert far.json == enc.encode(far.frame)
    assert far.msgpack == msgspec.msgpack.encode(far.frame)
    unscored = outgoing(np.zeros((2, 2, 3, 2)), log_prob=np.full((2, 1), -1e300))  # a sample scored -inf
    assert unscored.json == enc.encode(unscored.frame)


def test_more_persons_than_a_block_and_a_wider_one():
    rng = np.random.default_rng(9)
    paths = rng.uniform(-80, 80, (600, 3, 4, 2))
    paths[500, 0] = 12345.5  # every number of the frame one group wider
    o = outgoing(paths)
    check_message(o)


@pytest.mark.parametrize("steps", [0, 1, 15, 16, 20])
def test_msgpack_paths_match_msgspec(steps):
    xy = np.random.default_rng(steps).normal(0.0, 30.0, (9, steps, 2))
    assert msgspec.msgpack.encode(msgpack_point_lists(xy, 4)) == msgspec.msgpack.encode(np.round(xy, 4).tolist())


def test_a_frame_after_a_smaller_one_in_the_same_layout():
    # the last person's closing "]" of one frame is a comma again in the next, longer one
    rng = np.random.default_rng(11)
    writer = FrameWriter()
    for p in (2, 5, 3, 5):
        check_message(outgoing(rng.uniform(-5, 5, (p, 3, 4, 2)), writer=writer))
