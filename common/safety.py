"""What keeps a station safe whatever arrives: modes, the peer watchdog, the torque guard.

Pure, like the station cycles: no clock, no I/O. The numbers are in
:class:`~common.config.SafetyConfig`; the behaviour per station in
``master_station/station.py`` and ``slave_station/station.py``.

- :class:`PeerWatchdog` says whether the peer is alive from the station's own tick
  times: the age of the last good sample against a timeout, a burst of invalid ones, and
  after a loss a run of good samples before it counts as back.
- :class:`TorqueGuard` is the last stage before an actuator: every command finite,
  within the actuators' limits and stepping by a bounded amount a tick.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from enum import IntEnum


class Mode(IntEnum):
    """A station's mode, logged every cycle (column ``mode``)."""

    ENGAGED = 0  # following the peer
    HOLD = 1  # no usable peer: the slave holds its pose, the master renders no force
    FAULT = 2  # the station's own state is unusable (latched): the safe torque only


class PeerWatchdog:
    """Peer alive or not, from the station's own ticks with and without good samples.

    Alive from the first good sample. Lost when ``timeout_ticks`` ticks in a row brought
    no good sample, or ``bad_burst`` invalid ones came in a row; alive again after
    ``rejoin_samples`` good ones in a row. ``losses`` counts the transitions to lost.
    The age is counted in the station's own ticks, not in time: a stall of the station's
    own loop (the ticks it skipped) is not the peer's silence.
    """

    __slots__ = ("timeout", "rejoin", "burst", "alive", "silent", "good_run", "bad_run",
                 "losses", "ever")  # fmt: skip

    def __init__(self, timeout_ticks: int, rejoin_samples: int, bad_burst: int) -> None:
        self.timeout = timeout_ticks
        self.rejoin = rejoin_samples
        self.burst = bad_burst
        self.alive = False
        self.ever = False  # a first good sample came: the peer joined once
        self.silent = 0  # ticks since the last good sample
        self.good_run = 0
        self.bad_run = 0
        self.losses = 0

    def observe(self, good: bool | None) -> bool:
        """One tick: a good sample (True), an invalid one (False) or none; alive now?"""
        if good:
            self.silent = 0
            self.good_run += 1
            self.bad_run = 0
        else:
            self.silent += 1
            if good is not None:
                self.bad_run += 1
                self.good_run = 0
        if self.alive:
            if self.silent > self.timeout or self.bad_run >= self.burst:
                self.alive = False
                self.good_run = 0
                self.losses += 1
        elif good and (not self.ever or self.good_run >= self.rejoin):
            self.alive = self.ever = True
        return self.alive


class TorqueGuard:
    """Finite, saturated and rate-limited joint torques: the last stage to an actuator.

    A non-finite component is replaced by the previous command's (counted in
    ``non_finite``); then each component is clipped to ``+-limit`` and moved by at most
    ``step`` from the previous command (``clipped`` counts the ticks either changed
    anything). The first command is only saturated: there is no previous one to step
    from.
    """

    __slots__ = ("limit", "step", "last", "clipped", "non_finite")

    def __init__(self, limit_nm: Sequence[float], step_nm: Sequence[float]) -> None:
        self.limit = tuple(limit_nm)
        self.step = tuple(step_nm)
        self.last: tuple[float, ...] | None = None
        self.clipped = 0
        self.non_finite = 0

    def apply(self, tau: Sequence[float]) -> list[float]:
        """The command to send for the wanted torques ``tau``."""
        last = self.last
        out = []
        changed = False
        for i, t in enumerate(tau):
            prev = 0.0 if last is None else last[i]
            if not math.isfinite(t):
                self.non_finite += 1
                t = prev
                changed = True
            lim = self.limit[i]
            c = -lim if t < -lim else lim if t > lim else t
            if last is not None:
                s = self.step[i]
                c = prev - s if c < prev - s else prev + s if c > prev + s else c
            changed = changed or c != t
            out.append(c)
        if changed:
            self.clipped += 1
        self.last = tuple(out)
        return out


def all_finite(values: Sequence[float]) -> bool:
    """Whether every value is a finite float."""
    return all(math.isfinite(x) for x in values)
