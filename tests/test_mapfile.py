import copy
import io
import json
import os
import stat
import zipfile

import numpy as np
import pytest

from laced import mapfile
from laced.errors import MapFileError
from laced.lace_map import LaceMap
from tests.synthetic import random_observations


@pytest.fixture(scope="module")
def model():
    return LaceMap(12, random_state=0).fit(random_observations(n=2000), sources=("a.csv",))


def test_round_trip_keeps_everything_and_continues_identically(model, tmp_path):
    path = mapfile.save(model, tmp_path / "m.lace")
    loaded = mapfile.load(path)
    assert isinstance(loaded, LaceMap)
    np.testing.assert_array_equal(loaded.cluster_centers_, model.cluster_centers_)
    np.testing.assert_allclose(loaded.laminar_, model.laminar_, rtol=1e-12)
    np.testing.assert_allclose(loaded.raw_, model.raw_)
    np.testing.assert_allclose(loaded.kl_, model.kl_, rtol=1e-9)
    assert loaded.bounds_ == model.bounds_
    assert loaded.get_params() == model.get_params()
    assert loaded.sources_ == ("a.csv",) and loaded.n_seen_ == model.n_seen_
    more = random_observations(n=500, seed=9)
    more = more.__class__(more.t + 2000.0, more.xy, more.speed, more.direction)
    in_memory = copy.deepcopy(model).partial_fit(more)
    loaded.partial_fit(more)
    np.testing.assert_allclose(loaded.laminar_, in_memory.laminar_, rtol=1e-10)
    assert loaded.n_seen_ == in_memory.n_seen_


def test_file_is_self_describing_without_pickle(model, tmp_path):
    path = mapfile.save(model, tmp_path / "m.lace")
    with zipfile.ZipFile(path) as zf:
        names = zf.namelist()
        header = json.loads(zf.read("laced-map.json"))
    assert names[0] == "laced-map.json"
    assert header["format"] == "laced-map" and header["version"] == mapfile.FORMAT_VERSION
    assert header["kind"] == "lace" and header["has_running_sums"] is True
    assert {"centers.npy", "laminar.npy", "kl.npy", "cum_likelihood.npy", "raw_counts.npy"} <= set(names)
    assert header["provenance"]["observations"] == model.n_seen_
    assert not list(tmp_path.glob("*.tmp"))


def test_compact_map_is_smaller_and_close(model, tmp_path):
    full = mapfile.save(model, tmp_path / "full.lace")
    small = mapfile.save(model, tmp_path / "small.lace", compact=True)
    assert small.stat().st_size < full.stat().st_size
    np.testing.assert_allclose(mapfile.load(small).laminar_, model.laminar_, rtol=1e-5, atol=1e-9)


def test_truncated_file_is_a_clear_error(model, tmp_path):
    data = mapfile.to_bytes(model)
    bad = tmp_path / "t.lace"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(MapFileError, match="not a laced map file|corrupt"):
        mapfile.load(bad)


def test_foreign_and_missing_files(tmp_path):
    foreign = tmp_path / "f.lace"
    foreign.write_text("x,y\n1,2\n")
    with pytest.raises(MapFileError, match="not a laced map file"):
        mapfile.load(foreign)
    other_zip = tmp_path / "o.lace"
    with zipfile.ZipFile(other_zip, "w") as zf:
        zf.writestr("hello.txt", "hi")
    with pytest.raises(MapFileError, match="not a laced map"):
        mapfile.load(other_zip)
    with pytest.raises(MapFileError, match="no such map file"):
        mapfile.load(tmp_path / "missing.lace")


def test_newer_version_is_refused(model, tmp_path):
    data = mapfile.to_bytes(model)
    src = tmp_path / "m.lace"
    src.write_bytes(data)
    newer = tmp_path / "newer.lace"
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(newer, "w") as zout:
        for item in zin.namelist():
            content = zin.read(item)
            if item == "laced-map.json":
                header = json.loads(content)
                header["version"] = mapfile.FORMAT_VERSION + 1
                content = json.dumps(header).encode()
            zout.writestr(item, content)
    with pytest.raises(MapFileError, match="newer than this laced reads"):
        mapfile.load(newer)


def test_missing_array_is_a_clear_error(model, tmp_path):
    src = tmp_path / "m.lace"
    src.write_bytes(mapfile.to_bytes(model))
    broken = tmp_path / "b.lace"
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(broken, "w") as zout:
        for item in zin.namelist():
            if item != "centers.npy":
                zout.writestr(item, zin.read(item))
    with pytest.raises(MapFileError, match="inconsistent lace map"):
        mapfile.load(broken)


@pytest.mark.parametrize("member", ["laced-map.json", "a deflated array"])
def test_a_corrupt_compressed_member_is_a_clear_error(model, tmp_path, member):
    # A bit flipped on disk inside a deflated member makes zlib fail, not the zip's CRC check:
    # the daemon skips a snapshot only on MapFileError, so anything else stopped its start.
    data = bytearray(mapfile.to_bytes(model))
    with zipfile.ZipFile(io.BytesIO(data)) as zf:
        deflated = [i for i in zf.infolist() if i.compress_type == zipfile.ZIP_DEFLATED]
    info = next(i for i in deflated if (i.filename == "laced-map.json") == (member == "laced-map.json"))
    at = info.header_offset
    name_len, extra_len = (int.from_bytes(data[at + k: at + k + 2], "little") for k in (26, 28))
    data[at + 30 + name_len + extra_len] = 0xFF  # a final block of the reserved type 3: "invalid block type"
    bad = tmp_path / "bad.lace"
    bad.write_bytes(bytes(data))
    with pytest.raises(MapFileError, match="corrupt"):
        mapfile.load(bad)


def test_a_saved_map_gets_the_permissions_the_umask_allows(model, tmp_path):
    # Under laced.service (UMask=0027) snapshots were world-readable (0644) beside 0640
    # recordings: the mode was forced, not left to the umask.
    old = os.umask(0o027)
    try:
        path = mapfile.save(model, tmp_path / "m.lace")
    finally:
        os.umask(old)
    assert stat.S_IMODE(path.stat().st_mode) == 0o640
    assert not list(tmp_path.glob(".*.tmp"))


def _rewritten(data: bytes, header=None, arrays=None) -> bytes:
    """The map bytes with the header replaced by ``header`` (any JSON value) and some arrays
    replaced."""
    out = io.BytesIO()
    with zipfile.ZipFile(io.BytesIO(data)) as zin, zipfile.ZipFile(out, "w") as zout:
        for item in zin.namelist():
            content = zin.read(item)
            if item == mapfile.HEADER and header is not None:
                content = json.dumps(header(json.loads(content))).encode()
            elif arrays and item[:-4] in arrays:
                member = io.BytesIO()
                np.save(member, arrays[item[:-4]])
                content = member.getvalue()
            zout.writestr(item, content)
    return out.getvalue()


@pytest.mark.parametrize(
    "header, arrays, message",
    [
        (lambda h: [1], None, "header is not a JSON object"),
        (lambda h: 3, None, "header is not a JSON object"),
        (lambda h: {**h, "version": "1"}, None, "unreadable map file version '1'"),
        (lambda h: {**h, "provenance": "x"}, None, "inconsistent lace map"),
        (None, {"posterior_total": np.float64(1.0)}, "inconsistent lace map"),
    ],
    ids=["list header", "number header", "version string", "provenance string", "0-d array"],
)
def test_a_hand_edited_header_or_array_is_a_clear_error(model, header, arrays, message):
    # Each raised AttributeError or IndexError (a traceback), or a misleading "newer" message.
    with pytest.raises(MapFileError, match=message):
        mapfile.from_bytes(_rewritten(mapfile.to_bytes(model), header, arrays))


def test_a_map_written_onto_a_folder_names_the_path_given(model, tmp_path):
    # Not the temporary file the atomic write made beside it.
    folder = tmp_path / "a folder"
    folder.mkdir()
    with pytest.raises(MapFileError, match=r"a folder: cannot write the map \(Is a directory\)") as exc:
        mapfile.save(model, folder)
    assert ".a folder." not in str(exc.value) and list(tmp_path.iterdir()) == [folder]
