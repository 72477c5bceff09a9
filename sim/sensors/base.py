"""The sensor interface: built from its scenario block, polled at every control tick.

A sensor says whether it is due at time t, then reads the world's state (read-only) and returns the
messages for the recorder (and truth notes, which the recorder routes to the truth file, never to the log).
"""
from __future__ import annotations

from typing import Protocol

from sim.recording import TfMsg


class Sensor(Protocol):
    def static_transforms(self) -> list:
        """(parent, child, xyz m, quaternion wxyz) of the mount, for /tf_static."""

    def due(self, t: float) -> bool:
        """Whether a reading is due at sim time t, s."""

    def read(self, world, t: float) -> list:
        """The messages of one reading at sim time t, s."""


def static_tf(sensors: list, extra: list = ()) -> TfMsg:
    """One /tf_static message with every sensor's mount."""
    return TfMsg(0.0, [tf for s in sensors for tf in s.static_transforms()] + list(extra), static=True)


class Schedule:
    """A fixed-rate clock: due once per period, catching up by whole periods (no drift)."""

    def __init__(self, rate_hz: float, start: float = 0.0):
        self.period = 1.0 / rate_hz
        self.next = start

    def due(self, t: float) -> bool:
        """True (and advances) when t has reached the next tick, s."""
        if t + 1e-9 >= self.next:
            self.next += self.period
            return True
        return False
