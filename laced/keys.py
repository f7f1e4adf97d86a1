"""The Zenoh key layout of laced, shared by the daemon and its clients.

    {prefix}/{site}/tracks/{source}        TrackFrame from a tracker
    {prefix}/{site}/predictions/{source}   PredictionFrame from the daemon
    {prefix}/{site}/status                 queryable: counters, latency, map version
    {prefix}/{site}/map                    queryable: map summary; ?format=lace: the map file
    {prefix}/{site}/alive/{instance}       liveliness token while a daemon runs
"""

from __future__ import annotations

import re
from dataclasses import dataclass

DEFAULT_PREFIX = "laced"
DEFAULT_SITE = "default"

# A single Zenoh key chunk: no separators, wildcards or reserved characters.
_CHUNK = re.compile(r"^[A-Za-z0-9_\-.~+=:@]{1,64}$")


def validate_chunk(value: str, what: str) -> str:
    """``value`` if it is one plain key chunk, else ValueError naming ``what``."""
    if not isinstance(value, str) or not _CHUNK.match(value) or value in (".", ".."):
        raise ValueError(
            f"{what} must be one Zenoh key chunk of 1-64 letters, digits or _-.~+=:@ "
            f"(no '/', '*', '$', '?', '#', spaces), got {value!r}"
        )
    return value


def validate_prefix(value: str) -> str:
    """A prefix may have several chunks (``a/b``), each plain."""
    for chunk in str(value).split("/"):
        validate_chunk(chunk, "prefix chunk")
    return value


@dataclass(frozen=True)
class Keys:
    prefix: str = DEFAULT_PREFIX
    site: str = DEFAULT_SITE

    def __post_init__(self) -> None:
        validate_prefix(self.prefix)
        validate_chunk(self.site, "site")

    @property
    def base(self) -> str:
        return f"{self.prefix}/{self.site}"

    def tracks(self, source: str) -> str:
        return f"{self.base}/tracks/{validate_chunk(source, 'source')}"

    @property
    def tracks_all(self) -> str:
        return f"{self.base}/tracks/**"

    def predictions(self, source: str) -> str:
        return f"{self.base}/predictions/{validate_chunk(source, 'source')}"

    @property
    def predictions_all(self) -> str:
        return f"{self.base}/predictions/**"

    @property
    def status(self) -> str:
        return f"{self.base}/status"

    @property
    def map(self) -> str:
        return f"{self.base}/map"

    def alive(self, instance: str) -> str:
        return f"{self.base}/alive/{validate_chunk(instance, 'instance')}"

    @property
    def alive_all(self) -> str:
        return f"{self.base}/alive/*"

    def source_of(self, key: str, kind: str = "tracks") -> str:
        """The source chunk of a tracks/predictions key; ValueError if the key is not one."""
        head = f"{self.base}/{kind}/"
        if not key.startswith(head):
            raise ValueError(f"key {key!r} is not under {head}")
        return validate_chunk(key[len(head):], "source")
