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

    __slots__ = (
        "timeout",
        "rejoin",
        "burst",
        "alive",
        "silent",
        "good_run",
        "bad_run",
        "losses",
        "ever",
    )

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
        """One tick: a good sample (True), an invalid one (False) or none; whether alive now."""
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
        """The command to send for the wanted torques ``tau`` (three joints)."""
        t0, t1, t2 = tau
        last = self.last
        if not finite3(tau):  # the rare path: each bad component replaced by the last
            prev = last or (0.0, 0.0, 0.0)
            fixed = [t if math.isfinite(t) else p for t, p in zip(tau, prev, strict=True)]
            self.non_finite += sum(1 for t in tau if not math.isfinite(t))
            t0, t1, t2 = fixed
        l0, l1, l2 = self.limit
        c0 = -l0 if t0 < -l0 else l0 if t0 > l0 else t0
        c1 = -l1 if t1 < -l1 else l1 if t1 > l1 else t1
        c2 = -l2 if t2 < -l2 else l2 if t2 > l2 else t2
        if last is not None:
            (p0, p1, p2), (s0, s1, s2) = last, self.step
            c0 = p0 - s0 if c0 < p0 - s0 else p0 + s0 if c0 > p0 + s0 else c0
            c1 = p1 - s1 if c1 < p1 - s1 else p1 + s1 if c1 > p1 + s1 else c1
            c2 = p2 - s2 if c2 < p2 - s2 else p2 + s2 if c2 > p2 + s2 else c2
        if c0 != tau[0] or c1 != tau[1] or c2 != tau[2]:
            self.clipped += 1
        out = [c0, c1, c2]
        self.last = (c0, c1, c2)
        return out


def finite3(v: Sequence[float]) -> bool:
    """Whether a 3-vector is finite: its sum is (an inf or a NaN anywhere makes it NaN or
    inf; so would components beyond 1e308, which no state of these arms has)."""
    return math.isfinite(v[0] + v[1] + v[2])
