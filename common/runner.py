"""The real-time runner: the one owner of time for a 1 kHz loop.

Timing discipline (upkie's ``SynchronousClock``): deadlines are absolute points of a grid
``start + k * period`` on ``time.perf_counter_ns`` (CLOCK_MONOTONIC on Linux, so one grid
is shared by every process of a host). The loop sleeps until ``spin_us`` before the
deadline, then spins. After an overrun the loop does not burst to catch up: it resumes at
the first grid point after "now" (at most one period away) and counts the grid points it
skipped. Keeping to the grid, rather than re-arming from "now", keeps ``t`` a multiple of
the period and keeps the master's and the slave's clocks on the same grid, so the
``t_send_ns`` stamps of the messages stay comparable across processes.
"""

from __future__ import annotations

import functools
import resource
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from common.bounded import LogHistogram, percentiles
from common.messages import StartAnnouncement

DEFAULT_CAPACITY = 16_384
"""Ring of the last periods and steps (16 s at 1 kHz); the run's figures are folded
into fixed-size histograms a window at a time, so nothing grows with the run."""
FOLD_EVERY = 1000
"""Ticks between two folds of the ring into the histograms (one numpy pass, ~30 us)."""
LATE_PERIODS = 2
"""A period longer than this many nominal periods is counted as late (``late``)."""
DEFAULT_SPIN_US = 50.0
"""Spin before a deadline, after sleeping: a sleep under SCHED_FIFO with 1 ns timer slack
wakes about 20 us late (p50; 50 us p99 on the 2-core VM), so 50 us of spin puts the tick
within a microsecond of its deadline for about 5 % of a core. Every microsecond spun is
taken from the other processes of a small host; the simulated plants integrate on the
nominal period, so a later start of the tick changes nothing of the control."""
OVERLOAD_STEP_SHARE = 0.8
"""A tick longer than this share of the period is slow (:class:`OverloadMonitor`)."""
OVERLOAD_FRACTION = 0.01
"""A window with more than this fraction of its ticks slow, or late, is overloaded."""

StopCondition = threading.Event | Callable[[], bool] | None


class OverloadMonitor:
    """Whether a loop keeps its period, judged over windows of ``window`` ticks.

    A window is overloaded when more than :data:`OVERLOAD_FRACTION` of its ticks were
    slow (a step over :data:`OVERLOAD_STEP_SHARE` of the period: the step p99 is then
    above it) or late (grid points skipped, or a period over :data:`LATE_PERIODS`
    periods). :meth:`observe` is a few comparisons per tick; at the end of an overloaded
    window it returns that window's figures (``on_overload`` of the runner says them).
    Pure: it is given the durations, it reads no clock.
    """

    __slots__ = (
        "period_ns",
        "slow_ns",
        "window",
        "limit",
        "n",
        "slow",
        "late",
        "windows",
        "overloaded_windows",
        "first_s",
        "worst",
    )

    def __init__(self, period_ns: int, window: int) -> None:
        self.period_ns = period_ns
        self.slow_ns = OVERLOAD_STEP_SHARE * period_ns
        self.window = max(1, window)
        self.limit = OVERLOAD_FRACTION * self.window
        self.n = self.slow = self.late = 0
        self.windows = 0
        self.overloaded_windows = 0
        self.first_s: float | None = None  # grid time (s) of the first overloaded window's end
        self.worst: dict[str, Any] | None = None  # the window with the most slow + late ticks

    def observe(
        self, step_ns: int, period_ns: int, skipped: int, t_ns: int
    ) -> dict[str, Any] | None:
        """One tick: its step and period, the grid points skipped after it, its grid time."""
        self.n += 1
        if step_ns > self.slow_ns:
            self.slow += 1
        if period_ns > LATE_PERIODS * self.period_ns:
            self.late += 1
        self.late += skipped
        if self.n < self.window:
            return None
        slow, late = self.slow, self.late
        self.n = self.slow = self.late = 0
        self.windows += 1
        if slow <= self.limit and late <= self.limit:
            return None
        self.overloaded_windows += 1
        figures = {"t_s": t_ns * 1e-9, "ticks": self.window, "slow": slow, "late": late}
        if self.first_s is None:
            self.first_s = figures["t_s"]
        if self.worst is None or slow + late > self.worst["slow"] + self.worst["late"]:
            self.worst = figures
        return figures


def _never() -> bool:
    """A stop condition that never holds."""
    return False


def _stop_predicate(stop: StopCondition) -> Callable[[], bool]:
    """``stop`` as the function the loop polls each cycle: an Event's ``is_set``,
    :func:`_never` for ``None``, or ``stop`` itself."""
    if isinstance(stop, threading.Event):
        return stop.is_set
    if stop is None:
        return _never
    return stop


class RealtimeRunner:
    """Calls ``tick(t_ns)`` on an absolute grid of ``period_s`` deadlines.

    ``t_ns`` is the scheduled time relative to the grid origin (0, 1e6, 2e6, ... at
    1 kHz, as in lockstep). The runner asks the OS for nothing: its caller does
    (:mod:`deploy.run.realtime_os`: SCHED_FIFO, affinity, timer slack) and records what
    was granted in :attr:`obtained`. ``clock`` (ns) and ``sleep`` (s) are the only sources of time:
    injected, a fake pair drives the loop deterministically (tests/test_runner.py).
    Whether the loop keeps its period is judged every second (:class:`OverloadMonitor`);
    ``on_overload(figures)``, when given, is called at the end of each overloaded second,
    from the loop (a caller that prints keeps it rare and short).
    """

    def __init__(
        self,
        period_s: float,
        tick: Callable[[int], None],
        *,
        spin_us: float = DEFAULT_SPIN_US,
        capacity: int = DEFAULT_CAPACITY,
        name: str = "loop",
        period_ns_buffer: np.ndarray | None = None,
        clock: Callable[[], int] = time.perf_counter_ns,
        sleep: Callable[[float], None] = time.sleep,
        on_overload: Callable[[dict[str, Any]], None] | None = None,
    ) -> None:
        if not period_s > 0:
            raise ValueError(f"period_s must be > 0, got {period_s!r}")
        self.period_ns = round(period_s * 1e9)
        self.tick = tick
        self.clock = clock
        self.sleep = sleep
        self.spin_ns = round(spin_us * 1e3)
        self.name = name
        self.on_overload = on_overload
        self.overload = OverloadMonitor(self.period_ns, round(1e9 / self.period_ns))
        # ``period_ns_buffer``: optional int64 ring to record periods into (e.g. shared).
        # Filled now: every page is faulted in before the loop, not during it.
        self._period = (
            np.full(max(1, capacity), 0, dtype=np.int64)
            if period_ns_buffer is None
            else period_ns_buffer
        )
        self._step = np.full(self._period.shape[0], 0, dtype=np.int64)
        self.fold_every = max(1, min(FOLD_EVERY, self._period.shape[0] // 2))
        self.period_hist = LogHistogram()
        self.step_hist = LogHistogram()
        self.late = 0
        self._folded = 0  # cycles already in the histograms
        self.cycles = 0
        self.overruns = 0
        self.skipped = 0
        self.first_index = 0
        self.last_index = -1
        self.obtained: dict[str, Any] = {}
        self.wall_s = 0.0
        self.cpu_used: dict[str, float] | None = None  # the process's CPU over the run
        self.origin_ns: int | None = None

    def run(
        self,
        stop: StopCondition = None,
        max_cycles: int | None = None,
        start_ns: int | None = None,
    ) -> int:
        """Run until ``stop`` is set/true or grid index ``max_cycles`` is reached.

        ``start_ns`` is the absolute ``perf_counter_ns`` of grid point 0 (default: now).
        A start in the past joins the grid at its next point. Returns cycles run.
        """
        should_stop = _stop_predicate(stop)
        limit = max_cycles if max_cycles is not None else 2**62
        period, spin = self.period_ns, self.spin_ns
        clock, sleep, tick = self.clock, self.sleep, self.tick
        observe, on_overload = self.overload.observe, self.on_overload
        per_buf, step_buf = self._period, self._step
        cap, fold_every = per_buf.shape[0], self.fold_every

        origin, k = self._join_grid(start_ns)
        deadline = origin + k * period
        prev_start = 0
        n = 0
        t_wall, cpu0 = clock(), resource.getrusage(resource.RUSAGE_SELF)
        while k < limit and not should_stop():
            remaining = deadline - clock()
            if remaining > spin:
                sleep((remaining - spin) * 1e-9)
            while clock() < deadline:
                pass
            t0 = clock()
            tick(deadline - origin)
            t1 = clock()
            i = n % cap
            this_period = t0 - prev_start if n else period
            per_buf[i] = this_period
            step_buf[i] = t1 - t0
            prev_start = t0
            n += 1
            self.last_index = k
            k += 1
            deadline += period
            behind = 0
            if t1 > deadline:
                # Missed the next deadline: join the grid again after now, no burst.
                behind = (t1 - deadline) // period + 1
                self.overruns += 1
                self.skipped += behind
                k += behind
                deadline += behind * period
            figures = observe(t1 - t0, this_period, behind, deadline - origin)
            if figures is not None and on_overload is not None:
                on_overload(figures)
            if n % fold_every == 0:
                self._fold(n)
        self._finish(n, t_wall, cpu0)
        return n

    def _join_grid(self, start_ns: int | None) -> tuple[int, int]:
        """Grid point 0 (``origin_ns``: ``start_ns``, or now) and the first index to run
        (``first_index``: the first grid point not before now)."""
        now = self.clock()
        origin = now if start_ns is None else start_ns
        self.origin_ns = origin
        k = 0 if now <= origin else -(-(now - origin) // self.period_ns)
        self.first_index = k
        return origin, k

    def _finish(self, n: int, t_wall: int, cpu0: resource.struct_rusage) -> None:
        """The run's end: the last cycles folded, wall and CPU time, ``cycles`` = ``n``."""
        self._fold(n)
        self.wall_s = (self.clock() - t_wall) * 1e-9
        self.cpu_used = process_cpu(cpu0, self.wall_s)
        self.cycles = n

    def _fold(self, n: int) -> None:
        """Fold cycles ``folded:n`` of the rings into the histograms (late counted exactly)."""
        a = max(self._folded, n - self._period.shape[0])
        if n <= a:
            return
        idx = np.arange(a, n) % self._period.shape[0]
        steps = self._step[idx]
        per = self._period[idx[1:] if a == 0 else idx]  # cycle 0 has no period
        self.step_hist.fold(steps)
        self.period_hist.fold(per)
        self.late += int(np.count_nonzero(per > LATE_PERIODS * self.period_ns))
        self._folded = n

    def timing_summary(self) -> dict[str, Any]:
        """Measured periods (ms), tick durations (us), overruns, over every cycle run.

        ``late``: periods longer than :data:`LATE_PERIODS` nominal periods.
        """
        per, step, late = self.period_hist, self.step_hist, self.late
        step_us = percentiles(step, 1e-3)
        mean_ns = per.mean()
        return {
            "cycles": int(self.cycles),
            "period_ms": percentiles(per, 1e-6),
            "mean_rate_hz": float(1e9 / mean_ns) if mean_ns else None,
            "late": late,
            "late_fraction": late / per.n if per.n else 0.0,
            "step_us": {k: step_us[k] for k in ("p50", "p99", "max")},
            "overruns": int(self.overruns),
            "skipped": int(self.skipped),
            "first_index": int(self.first_index),
            "wall_s": self.wall_s,
            "origin_ns": self.origin_ns,  # grid point 0 on perf_counter_ns (CLOCK_MONOTONIC)
            "cpu": self.cpu_used,
            "os": self.obtained,
            "overload": self.overload_summary(step_us["p99"], late),
        }

    def overload_summary(self, step_p99_us: float | None, late: int) -> dict[str, Any]:
        """Whether the loop kept its period: overloaded seconds and the run's figures."""
        mon = self.overload
        ticks_late = late + int(self.skipped)
        period_ms = self.period_ns * 1e-6
        overloaded = mon.overloaded_windows > 0
        said = None
        if overloaded:
            p99 = "?" if step_p99_us is None else f"{step_p99_us / 1e3:.2f}"
            said = (
                f"overloaded: step p99 {p99} ms of {period_ms:g} ms, {ticks_late} ticks "
                f"late, {mon.overloaded_windows} of {mon.windows} s over budget"
            )
        return {
            "overloaded": overloaded,
            "seconds": mon.overloaded_windows,
            "of_seconds": mon.windows,
            "first_at_s": mon.first_s,
            "worst": mon.worst,
            "ticks_late": ticks_late,
            "said": said,
        }


@functools.cache
def host_clock_id() -> str:
    """Identifies this host's CLOCK_MONOTONIC: the kernel's boot id ('' where unknown).

    Processes that report the same id read the same monotonic clock (network namespaces
    included), so they can share a grid origin exactly instead of through a message.
    """
    try:
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip()[:64]
    except OSError:
        return ""


def process_cpu(since: resource.struct_rusage, wall_s: float) -> dict[str, float]:
    """The whole process's CPU (every thread: the loop's, Zenoh's) since ``since``
    (``resource.getrusage(RUSAGE_SELF)``): user and system seconds, and their sum as a
    share of one core over ``wall_s``."""
    now = resource.getrusage(resource.RUSAGE_SELF)
    user, system = now.ru_utime - since.ru_utime, now.ru_stime - since.ru_stime
    return {
        "user_s": user,
        "system_s": system,
        "core_share": (user + system) / wall_s if wall_s > 0 else 0.0,
    }


def start_origin_ns(announcement: StartAnnouncement, received_ns: int) -> int:
    """Grid point 0 on this process's ``perf_counter_ns``, from a start announcement."""
    if announcement.clock_id and announcement.clock_id == host_clock_id():
        return announcement.origin_ns
    return received_ns + announcement.remaining_ns
