"""The numpy JSON writer of prediction paths: JSON that reads back as exactly the rounded
doubles (signed zeros too), every number at one width."""

import json

import msgspec
import numpy as np
import pytest

from laced.outgoing import Outgoing
from laced.pointjson import MAX_ABS, PointWriter, formattable, msgpack_point_lists

point_lists = PointWriter().lists  # one writer throughout: its buffer is reused across shapes

enc = msgspec.json.Encoder()


def check_written(xy, decimals):
    """The rows read back (by the standard library's strict parser and by msgspec, each row and
    the list of them) as np.round's doubles bit for bit, and all have one length."""
    rows = point_lists(xy, decimals)
    want = np.round(xy, decimals).view(np.int64)
    for read in (lambda r: json.loads(bytes(r)), msgspec.json.decode):
        got = np.array([read(r) for r in rows]).reshape(xy.shape)
        assert np.array_equal(got.view(np.int64), want)
    whole = msgspec.json.decode(enc.encode(rows))
    assert np.array_equal(np.array(whole).reshape(xy.shape).view(np.int64), want)
    assert len({len(r) for r in rows}) == 1
    return rows


@pytest.mark.parametrize("decimals", [1, 2, 3, 4])
@pytest.mark.parametrize("scale", [1e-4, 0.3, 40.0, 3e3, 2e5, 1e7])
def test_random_paths_read_back_exactly(decimals, scale):
    rng = np.random.default_rng(int(scale * 10) + decimals)
    xy = rng.normal(0.0, scale, (23, 11, 2))
    assert formattable(xy)
    check_written(xy, decimals)
    check_written(np.abs(xy), decimals)  # no sign column then
    check_written(-np.abs(xy), decimals)


def test_numbers_are_as_wide_as_the_widest_needs():
    # sign and digits right-aligned in groups of four columns, four fraction columns
    assert bytes(point_lists(np.array([[[1.5, -2.25], [-0.0, 12.3456]]]), 4)[0]) == b"[[   1.5000,  -2.2500],[  -0.0000,  12.3456]]"
    assert bytes(point_lists(np.array([[[999.5, -7.0]]]), 2)[0]) == b"[[ 999.50  ,  -7.00  ]]"
    # a fifth column (the sign of -1000) takes a second group, for every number of the call
    assert bytes(point_lists(np.array([[[-999.99996, 3.0]]]), 4)[0]) == b"[[   -1000.0000,       3.0000]]"
    assert bytes(point_lists(np.array([[[9999.4, 3.0]]]), 1)[0]) == b"[[9999.4   ,   3.0   ]]"


def test_edge_values_read_back_exactly():
    v = [0.0, -0.0, 4e-5, -4e-5, 5e-5, -5e-5, 1e-4, -1e-4, 0.5, 9999.99995, 10000.0, -10000.00004,
         12345678.12345, -99999999.99994, 1.0, 100.0, 0.00995, 123.4, -999.4, 999.99996, -99.99996]
    xy = np.array(v + v[::-1]).reshape(1, -1, 2)
    for d in (1, 2, 3, 4):
        check_written(xy, d)
        for value in v:  # each alone: its own width
            check_written(np.array([[[value, 0.0], [0.0, value]]]), d)
    assert enc.encode(point_lists(np.zeros((3, 0, 2)), 4)) == b"[[],[],[]]"
    assert point_lists(np.zeros((0, 5, 2)), 4) == []


def test_what_cannot_be_written_is_refused():
    for bad in (np.nan, np.inf, -np.inf, 2 * MAX_ABS, -2 * MAX_ABS):
        xy = np.array([[[bad, 0.0]]])
        assert not formattable(xy)
        assert point_lists(xy, 4) is None
    assert not formattable(np.array([[[MAX_ABS, 0.0]]]))
    xy = np.zeros((2 * 1024 + 5, 2, 2))
    xy[-1, 0, 0] = np.nan  # in a later block than the first
    assert point_lists(xy, 4) is None
    with pytest.raises(ValueError, match="decimals"):
        point_lists(np.zeros((1, 1, 2)), 5)


def outgoing(points, output):
    p, k = points.shape[:2]
    return Outgoing(
        header=dict(stamp_s=1.5e9, frame_id="map", map_version=3, dt_s=1.0, horizon_s=float(points.shape[2]),
                    method="lace", source="cam", select="most-likely"),
        ids=[f"p{i}" for i in range(p)], on_map=[bool(i % 2) for i in range(p)],
        laminar_dominance=[None if i % 3 == 0 else 0.25 * i for i in range(p)], points=points,
        log_prob=[[-1.5 * j for j in range(k)] for _ in range(p)], probability=[[1.0 / k] * k for _ in range(p)],
        output=output, decimals=4,
    )


def test_outgoing_json_decodes_to_the_struct():
    rng = np.random.default_rng(3)
    o = outgoing(rng.uniform(-50, 50, (7, 5, 20, 2)), rng.uniform(-50, 50, (7, 20, 2)))
    decoded = msgspec.json.decode(o.json, type=type(o.frame))  # and so it is schema-valid
    assert decoded == msgspec.json.decode(enc.encode(o.frame), type=type(o.frame))
    assert json.loads(o.json) == msgspec.to_builtins(o.frame)
    assert o.msgpack == msgspec.msgpack.encode(o.frame)
    # beyond what the writer handles, the Struct is encoded as it is
    far = outgoing(np.full((1, 1, 3, 2), 2 * MAX_ABS), np.zeros((1, 3, 2)))
    assert far.json == enc.encode(far.frame)
    assert far.msgpack == msgspec.msgpack.encode(far.frame)


def test_more_rows_than_a_block():
    xy = np.random.default_rng(9).uniform(-80, 80, (2 * 1024 + 37, 3, 2))
    xy[1500] = 12345.5  # a wider block than the others
    rows = point_lists(xy, 4)
    assert np.array_equal(np.array(msgspec.json.decode(enc.encode(rows))), np.round(xy, 4))
    assert len(rows[1500]) > len(rows[0]) == len(rows[-1])


@pytest.mark.parametrize("steps", [0, 1, 15, 16, 20])
def test_msgpack_paths_match_msgspec(steps):
    xy = np.random.default_rng(steps).normal(0.0, 30.0, (9, steps, 2))
    assert msgspec.msgpack.encode(msgpack_point_lists(xy, 4)) == msgspec.msgpack.encode(np.round(xy, 4).tolist())
