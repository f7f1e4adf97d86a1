"""Exceptions that reach the user as one clear line (the CLI maps them to exit code 2)."""


class LacedError(Exception):
    """Base class of every error laced reports to a user rather than as a traceback."""


class DataError(LacedError):
    """Input tracks that cannot be read: wrong format, bad values, nothing usable."""


class NoWindowsError(DataError):
    """Tracks that give no evaluation window under a protocol's rules (too short, all pausing)."""


class MapFileError(LacedError):
    """A map file that is missing, truncated, foreign or from a newer laced."""


class NotFittedError(LacedError, AttributeError):
    """A model used before it was fitted, or refined without the state that needs.

    Also an AttributeError (as scikit-learn's): a learned attribute of an unfitted model is
    missing, so ``hasattr`` and ``getattr(model, name, default)`` keep working on it."""
