"""Time between the samples a driver hands a cycle."""

from __future__ import annotations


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
