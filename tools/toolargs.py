"""Argument types shared by the tools/ scripts."""

from __future__ import annotations

import argparse
from pathlib import Path


def json_output(value: str) -> Path:
    """An output file whose folder exists: checked as the arguments are read, so that a typo
    fails at once and not after minutes of work, the figures lost."""
    path = Path(value)
    if not path.parent.is_dir():
        raise argparse.ArgumentTypeError(f"{path}: no folder {path.parent}")
    return path
