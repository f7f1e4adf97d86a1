from pathlib import Path

import msgspec
import pytest

from laced import schemas
from laced.keys import Keys, validate_chunk
from laced.messages import TrackFrame

SCHEMA_DIR = Path(__file__).resolve().parents[1] / "schemas"


def test_committed_schemas_match_the_structs():
    generated = schemas.generate()
    committed = {p.name[: -len(".schema.json")] for p in SCHEMA_DIR.glob("*.schema.json")}
    assert committed == set(generated), "run: laced schemas --out schemas"
    for name, s in generated.items():
        text = (SCHEMA_DIR / f"{name}.schema.json").read_text()
        assert text == schemas.render(s), f"schemas/{name}.schema.json drifted; run: laced schemas --out schemas"


def test_track_frame_decodes_and_normalises_integer_ids():
    frame = msgspec.json.decode(b'{"stamp_s": 1.5e9, "persons": [{"id": 7, "x_m": 1, "y_m": 2}]}', type=TrackFrame)
    assert frame.persons[0].id == "7" and frame.frame_id == "map"
    assert frame.persons[0].vx_m_s is None


@pytest.mark.parametrize(
    "payload, where",
    [
        (b'{"stamp_s": 1.5e9, "persons": [{"id": 7, "x_m": 1e12, "y_m": 2}]}', "$.persons[0].x_m"),
        (b'{"stamp_s": 1.5e9, "persons": [{"id": 7, "x_m": 1, "y_m": 2, "z_m": 0}]}', "$.persons[0]"),
        (b'{"stamp_s": "now", "persons": []}', "$.stamp_s"),
        (b'{"stamp_s": 1.5e9, "persons": [{"id": "", "x_m": 1, "y_m": 2}]}', "$.persons[0].id"),
    ],
)
def test_bad_frames_name_the_field(payload, where):
    with pytest.raises(msgspec.ValidationError) as info:
        msgspec.json.decode(payload, type=TrackFrame)
    assert where in str(info.value)


def test_nan_is_rejected_in_msgpack():
    data = msgspec.msgpack.encode({"stamp_s": 1.5e9, "persons": [{"id": "a", "x_m": float("nan"), "y_m": 0.0}]})
    with pytest.raises(msgspec.ValidationError, match="x_m"):
        msgspec.msgpack.decode(data, type=TrackFrame)


def test_keys_layout_and_chunk_validation():
    k = Keys("laced", "mall")
    assert k.tracks("lidar1") == "laced/mall/tracks/lidar1"
    assert k.tracks_all == "laced/mall/tracks/**"
    assert k.source_of("laced/mall/tracks/lidar1") == "lidar1"
    for bad in ("a/b", "*", "x y", "", "$x", "a#"):
        with pytest.raises(ValueError, match="one Zenoh key chunk"):
            validate_chunk(bad, "site")
    with pytest.raises(ValueError):
        k.source_of("laced/mall/tracks/a/b")
