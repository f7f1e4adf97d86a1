"""What a user installs: the sdist and the wheel built from this tree, and the pinned versions."""

from __future__ import annotations

import re
import subprocess
import sys
import tarfile
import tomllib
import zipfile
from importlib import metadata
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

import laced

ROOT = Path(__file__).resolve().parents[1]

# The backend call pip or `python -m build` makes, in a Python that sees only the backend (-S:
# not this venv's own, older setuptools).
BACKEND_CALL = "import sys; sys.path.insert(0, sys.argv[1]); from setuptools import build_meta as b; print(getattr(b, sys.argv[2])(sys.argv[3]))"


def _backend(tmp: Path, requires: list[str]) -> Path:
    target = tmp / "backend"
    r = subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--disable-pip-version-check", "--target", str(target),
                        *requires], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot install the build backend {requires} from the package registry: {r.stderr.strip()[-300:]}")
    return target


def _build(backend: Path, source: Path, hook: str, out: Path) -> Path:
    out.mkdir(exist_ok=True)
    r = subprocess.run([sys.executable, "-S", "-c", BACKEND_CALL, str(backend), hook, str(out)], cwd=source,
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    return out / r.stdout.strip().splitlines()[-1]


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """(tracked files, sdist, wheel): the sdist built from a copy of the tracked files, the wheel
    from the unpacked sdist, as `python -m build` makes them."""
    r = subprocess.run(["git", "-C", str(ROOT), "ls-files", "-z"], capture_output=True)
    if r.returncode != 0:
        pytest.skip("not a git checkout: no list of the files the sdist must hold")
    tracked = sorted(p for p in r.stdout.decode().split("\0") if p and (ROOT / p).is_file())
    tmp = tmp_path_factory.mktemp("packaging")
    backend = _backend(tmp, tomllib.loads((ROOT / "pyproject.toml").read_text())["build-system"]["requires"])
    src = tmp / "src"
    for p in tracked:
        (src / p).parent.mkdir(parents=True, exist_ok=True)
        (src / p).write_bytes((ROOT / p).read_bytes())
    sdist = _build(backend, src, "build_sdist", tmp / "dist")
    with tarfile.open(sdist) as tar:
        # the filter argument came with Python 3.11.4
        tar.extractall(tmp / "unpacked", **({"filter": "data"} if hasattr(tarfile, "data_filter") else {}))
    (unpacked,) = (tmp / "unpacked").iterdir()
    wheel = _build(backend, unpacked, "build_wheel", tmp / "dist")
    return tracked, sdist, wheel


def test_the_sdist_holds_every_file_of_the_tree(built):
    # It held the package, README and the test_*.py files only: no conftest or test helpers,
    # no schemas/, tools/, deploy/, constraints.txt or Makefile, so its tests could not run.
    tracked, sdist, _ = built
    with tarfile.open(sdist) as tar:
        names = {n.split("/", 1)[1] for n in tar.getnames() if "/" in n}
    assert [p for p in tracked if p not in names and p != ".gitignore"] == []
    assert not [n for n in names if "__pycache__" in n or n.endswith(".pyc")]


def test_the_wheel_holds_the_package_and_its_data_and_nothing_else(built):
    tracked, _, wheel = built
    with zipfile.ZipFile(wheel) as zf:
        infos = zf.infolist()
    names = {i.filename for i in infos}
    assert [p for p in tracked if p.startswith("laced/") and p not in names] == []  # the bundled maps and logs too
    dist_info = f"laced-{laced.__version__}.dist-info/"
    assert sorted(n for n in names if not n.startswith(("laced/", dist_info))) == []
    assert sum(i.file_size for i in infos) < 8_000_000  # a few MB: the package data is most of it


def test_the_wheel_s_metadata_and_entry_point(built):
    _, _, wheel = built
    dist_info = f"laced-{laced.__version__}.dist-info/"
    with zipfile.ZipFile(wheel) as zf:
        meta = zf.read(dist_info + "METADATA").decode()
        entry_points = zf.read(dist_info + "entry_points.txt").decode()
    assert re.search(r"^Version: (.+)$", meta, re.M).group(1) == laced.__version__
    assert re.search(r"^Requires-Python: (.+)$", meta, re.M).group(1) == ">=3.11"
    assert "Provides-Extra: test" in meta and "License-Expression: MIT" in meta
    assert re.search(r"^laced = laced\.cli:main$", entry_points, re.M)


def _pins() -> dict[str, str]:
    pins = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            name, version = line.split("==")
            pins[canonicalize_name(name)] = version
    return pins


def test_constraints_pin_every_distribution_laced_and_its_tests_install():
    # cloudpickle (of joblib) and narwhals (of scikit-learn) were installed but not pinned, so
    # an install with -c constraints.txt took whatever version was newest that day.
    pins = _pins()
    needed, todo = {}, [("laced", {"test"})]
    while todo:
        name, extras = todo.pop()
        for spec in metadata.distribution(name).requires or []:
            req = Requirement(spec)
            if req.marker is not None and not any(req.marker.evaluate({"extra": e}) for e in extras | {""}):
                continue
            key = canonicalize_name(req.name)
            if key not in needed:
                needed[key] = metadata.version(req.name)
                todo.append((req.name, set(req.extras)))
    unpinned = sorted(k for k in needed if k not in pins)
    assert unpinned == []
    assert {k: v for k, v in needed.items() if pins[k] != v} == {}  # the venv was installed with them
