"""Type checks of what a library user passes in, at the entry points: Python's and numpy's
numbers alike (np.arange and np.linspace give numpy scalars). Anything else (None, a string)
is then refused by name instead of failing later in a comparison or deep inside numpy."""

from __future__ import annotations

from typing import Any

import numpy as np


def is_number(value: Any) -> bool:
    """An int or a float, Python's or numpy's (a bool too: Python takes it for an int)."""
    return isinstance(value, (int, float, np.integer, np.floating))


def is_integer(value: Any) -> bool:
    """An int, Python's or numpy's, and not a bool (no count or step is True)."""
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)
