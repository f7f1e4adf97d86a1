"""A stand-in people tracker for the fault tests, run as its own process:

    python -m tests.tracker ENDPOINT SOURCE [RATE_HZ]

publishes `TrackFrame`s stamped with this host's clock on ``laced/default/tracks/SOURCE`` as a
Zenoh client of ENDPOINT, until killed. Persons walk circles around the middle of the bundled
map's area, so every frame has predictable persons.
"""

from __future__ import annotations

import sys
import time

import msgspec
import numpy as np

from laced.keys import Keys
from laced.transport import client_settings, open_session

N_PERSONS = 8


def frame(t: float) -> bytes:
    i = np.arange(N_PERSONS)
    angle = 0.15 * t + i * 2 * np.pi / N_PERSONS  # 1.2 m/s on circles of 8 m
    x, y = -12.5 + 8 * np.cos(angle), 2.5 + 8 * np.sin(angle)
    return msgspec.json.encode({"stamp_s": t, "persons": [{"id": int(k), "x_m": float(a), "y_m": float(b)}
                                                          for k, a, b in zip(i, x, y)]})


def main(endpoint: str, source: str, rate_hz: float = 10.0) -> None:
    session = open_session(client_settings(endpoint), retry_s=30.0)
    pub = session.declare_publisher(Keys().tracks(source))
    period = 1.0 / rate_hz
    next_t = time.monotonic()
    while True:
        pub.put(frame(time.time()), encoding="application/json")
        next_t += period
        time.sleep(max(0.0, next_t - time.monotonic()))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], *(float(a) for a in sys.argv[3:4]))
