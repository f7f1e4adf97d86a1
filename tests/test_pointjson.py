"""The numpy JSON writer of prediction paths gives exactly msgspec's bytes."""

import msgspec
import numpy as np
import pytest

from laced.outgoing import Outgoing
from laced.pointjson import MAX_ABS, PointWriter, formattable, msgpack_point_lists

point_lists = PointWriter().lists  # one writer throughout: its buffer is reused across shapes

enc = msgspec.json.Encoder()


def reference(xy, decimals):
    return enc.encode(np.round(xy, decimals).tolist())


@pytest.mark.parametrize("decimals", [1, 2, 3, 4])
@pytest.mark.parametrize("scale", [1e-4, 0.3, 40.0, 3e3, 2e5, 1e7])
def test_random_paths_match_msgspec(decimals, scale):
    xy = np.random.default_rng(int(scale * 10) + decimals).normal(0.0, scale, (23, 11, 2))
    assert formattable(xy)
    assert enc.encode(point_lists(xy, decimals)) == reference(xy, decimals)


def test_rows_longer_than_65535_characters_match_msgspec():
    # the per-row character counts switch to a wider type
    xy = np.random.default_rng(9).normal(0.0, 40.0, (3, 4000, 2))
    assert len(enc.encode(point_lists(xy[:1], 4))) > 2**16
    assert enc.encode(point_lists(xy, 4)) == reference(xy, 4)


def test_edge_values_match_msgspec():
    v = [0.0, -0.0, 4e-5, -4e-5, 5e-5, -5e-5, 1e-4, -1e-4, 0.5, 9999.99995, 10000.0, -10000.00004,
         12345678.12345, -99999999.99994, 1.0, 100.0, 0.00995, 123.4]
    xy = np.array(v + v[::-1]).reshape(1, -1, 2)
    for d in (1, 2, 3, 4):
        assert enc.encode(point_lists(xy, d)) == reference(xy, d)
    assert enc.encode(point_lists(np.zeros((3, 0, 2)), 4)) == b"[[],[],[]]"
    assert point_lists(np.zeros((0, 5, 2)), 4) == []


def test_formattable_refuses_what_it_cannot_write():
    assert not formattable(np.array([[[np.nan, 0.0]]]))
    assert not formattable(np.array([[[np.inf, 0.0]]]))
    assert not formattable(np.array([[[MAX_ABS, 0.0]]]))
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


def test_outgoing_json_is_the_struct_encoded():
    rng = np.random.default_rng(3)
    o = outgoing(rng.uniform(-50, 50, (7, 5, 20, 2)), rng.uniform(-50, 50, (7, 20, 2)))
    assert o.json == enc.encode(o.frame)
    assert o.msgpack == msgspec.msgpack.encode(o.frame)
    assert enc.encode(msgspec.json.decode(o.json, type=type(o.frame))) == o.json  # and it is schema-valid
    # beyond what the writer handles, the Struct is encoded as it is
    far = outgoing(np.full((1, 1, 3, 2), 2 * MAX_ABS), np.zeros((1, 3, 2)))
    assert far.json == enc.encode(far.frame)
    assert far.msgpack == msgspec.msgpack.encode(far.frame)


def test_more_rows_than_a_block():
    xy = np.random.default_rng(9).uniform(-80, 80, (2 * 1024 + 37, 3, 2))
    xy[1500] = 12345.5  # a wider block than the others
    assert enc.encode(point_lists(xy, 4)) == reference(xy, 4)


@pytest.mark.parametrize("steps", [0, 1, 15, 16, 20])
def test_msgpack_paths_match_msgspec(steps):
    xy = np.random.default_rng(steps).normal(0.0, 30.0, (9, steps, 2))
    assert msgspec.msgpack.encode(msgpack_point_lists(xy, 4)) == msgspec.msgpack.encode(np.round(xy, 4).tolist())
