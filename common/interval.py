"""Time between the samples a driver hands a cycle."""

from __future__ import annotations

import math


class SampleInterval:
    """Seconds since the previous timestamp (the nominal period for the first one).

    A station never reads a clock: the driver gives each cycle its time. In lockstep the
    interval is always the period; a real-time loop that skipped a period after an
    overrun hands a longer one, and the estimators and integrals then cover the time
    that really passed.
    """

    __slots__ = ("nominal_s", "_last_ns")

    def __init__(self, nominal_s: float) -> None:
        self.nominal_s = nominal_s
        self._last_ns: int | None = None

    def reset(self) -> None:
        """Forget the previous timestamp."""
        self._last_ns = None

    def __call__(self, t_ns: int) -> float:
        """Interval from the previous call's ``t_ns`` to this one, in seconds."""
        last, self._last_ns = self._last_ns, t_ns
        return self.nominal_s if last is None else (t_ns - last) * 1e-9


def substeps(dt_s: float, max_step_s: float) -> int:
    """Equal sub-steps that cover ``dt_s`` with none longer than ``max_step_s`` (at least 1).

    A simulated plant integrates explicitly over the interval it is given, its
    environment (a hand, a plane) held; after a scheduler stall that interval can be
    tens of periods, and one such step of a stiff hand on a light device diverges. The
    plant is then stepped at its nominal rate over the stall, as physics would have run.
    """
    return max(1, math.ceil(dt_s / max_step_s - 1e-9))
