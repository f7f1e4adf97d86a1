"""Files shipped inside the package: a small ATC sample and a default map built from it."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

SAMPLE_SPLITS = ("train", "test")


def data_path(name: str) -> Path:
    return Path(str(resources.files("laced") / "data" / name))


def sample_tracks(split: str = "test") -> Path:
    """Bundled ATC sample (2012-10-24, hours 10-13, middle area with a 5 m margin), by split."""
    if split not in SAMPLE_SPLITS:
        raise ValueError(f"unknown sample split {split!r}; choose one of {', '.join(SAMPLE_SPLITS)}")
    return data_path(f"atc-sample_{split}.csv.gz")


def default_map() -> Path:
    """The default LaCE map, built from the bundled sample's train split (tools/make_sample.py)."""
    return data_path("default.lace")


def default_cliff_map() -> Path:
    """The default CLiFF-map, built from the bundled sample's train split (tools/make_sample.py)."""
    return data_path("default.cliff")


def default_maps() -> list[Path]:
    """The default maps, LaCE and CLiFF, what the commands that take any kind of map use."""
    return [default_map(), default_cliff_map()]


def sample_log() -> Path:
    """Bundled TrackFrame MCAP log: the first hour of the sample's test split at 5 Hz
    (tools/csv_to_mcap.py laced/data/atc-sample_test.csv.gz --rate 5 --duration 3600)."""
    return data_path("atc-sample.mcap")
