"""The real-time runner on a fake clock: deadlines, overruns, resync and skip counting.

The runner reads time only through the ``clock`` and ``sleep`` it is given, so these
tests drive it deterministically: ``sleep`` advances the fake time by what was asked,
each ``clock`` read by 1 us (the spin), and a tick may take as long as a test says.
"""

from __future__ import annotations

import pytest

from common.runner import RealtimeRunner

PERIOD_NS = 1_000_000


class FakeTime:
    """A monotonic ns clock that moves only when read (1 us a read) or slept on."""

    def __init__(self, start_ns: int = 10_000_000_000) -> None:
        self.now = start_ns
        self.slept_s: list[float] = []

    def clock(self) -> int:
        self.now += 1_000
        return self.now

    def sleep(self, seconds: float) -> None:
        assert seconds >= 0.0
        self.slept_s.append(seconds)
        self.now += round(seconds * 1e9)


def make(durations_ns: dict[int, int] | None = None, **kw):
    """A runner whose tick k takes ``durations_ns.get(k, 50 us)``; returns runner, log, time."""
    fake = FakeTime()
    ticks: list[tuple[int, int]] = []  # (t_ns given, fake time when called)

    def tick(t_ns: int) -> None:
        ticks.append((t_ns, fake.now))
        fake.now += (durations_ns or {}).get(len(ticks) - 1, 50_000)

    runner = RealtimeRunner(PERIOD_NS * 1e-9, tick, clock=fake.clock, sleep=fake.sleep, **kw)
    return runner, ticks, fake


def test_ticks_on_the_absolute_grid_never_before_their_deadline():
    runner, ticks, fake = make()
    origin = fake.now + 5 * PERIOD_NS
    assert runner.run(max_cycles=100, start_ns=origin) == 100
    assert [t for t, _ in ticks] == [k * PERIOD_NS for k in range(100)]
    for t_ns, called in ticks:
        assert origin + t_ns <= called < origin + t_ns + 50_000  # on time, never early
    # it slept most of each period and spun only the last ~200 us
    assert len(fake.slept_s) == 100 and min(fake.slept_s) > 0.7e-3
    assert runner.overruns == 0 and runner.skipped == 0 and runner.first_index == 0


def test_an_overrun_resyncs_to_the_grid_without_a_burst():
    runner, ticks, _ = make({10: 3_500_000})  # tick 10 takes 3.5 periods
    runner.run(max_cycles=30, start_ns=None)
    t = [t for t, _ in ticks]
    # after tick 10 the loop resumes at the first grid point after now: 14, not 11, 12, 13
    assert t[:11] == [k * PERIOD_NS for k in range(11)]
    assert t[11] == 14 * PERIOD_NS and t[12] == 15 * PERIOD_NS
    assert runner.overruns == 1 and runner.skipped == 3
    assert runner.cycles == len(t) == 30 - 3
    assert runner.first_index + runner.cycles + runner.skipped == 30
    # every call but the one after the overrun waited for its deadline
    gaps = [b - a for (a, _), (b, _) in zip(ticks, ticks[1:])]
    assert gaps.count(PERIOD_NS) == len(gaps) - 1


def test_a_start_in_the_past_joins_the_grid_at_its_next_point():
    runner, ticks, fake = make()
    origin = fake.now - 7_300_000  # 7.3 periods ago
    runner.run(max_cycles=12, start_ns=origin)
    assert runner.first_index == 8 and ticks[0][0] == 8 * PERIOD_NS
    assert [t for t, _ in ticks] == [k * PERIOD_NS for k in range(8, 12)]


def test_stop_condition_and_periods_are_recorded():
    runner, ticks, _ = make({5: 1_400_000})  # misses the next deadline: it is skipped
    runner.run(stop=lambda: len(ticks) >= 20, max_cycles=1000)
    assert runner.cycles == 20 and runner.skipped == 1 and runner.overruns == 1
    summary = runner.timing_summary()
    assert summary["cycles"] == 20 and summary["over_2ms"] == 0
    # one period of two grid steps (5 -> 7), the others one: measured, not assumed
    assert summary["period_ms"]["max"] == pytest.approx(2.0, abs=0.01)
    assert summary["period_ms"]["p50"] == pytest.approx(1.0, abs=0.01)
    assert runner.wall_s == pytest.approx(0.021, abs=0.001)


def test_bad_period_is_refused():
    with pytest.raises(ValueError, match="period_s"):
        RealtimeRunner(0.0, lambda t: None)


_EXITING_CHILD = """
import signal, sys, threading, time
from common.runner import exit_ignoring_late_signals
stop = threading.Event()
signal.signal(signal.SIGINT, lambda *_: stop.set())
print("ready", flush=True)
time.sleep(0.05)
exit_ignoring_late_signals(3)
"""


@pytest.mark.slow
def test_a_late_signal_never_turns_a_clean_exit_into_a_death_by_signal():
    """SIGINTs every 2 ms while a process ends: it still exits with its own code.

    With a plain ``sys.exit`` (the stop handler still installed) the same child died of
    SIGINT (-2) 80 times out of 80, with one SIGINT every 5 ms.
    """
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    codes = []
    for _ in range(5):
        child = subprocess.Popen([sys.executable, "-c", _EXITING_CHILD], cwd=root,
                                 stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)  # fmt: skip
        assert child.stdout.readline().strip() == b"ready"
        deadline = time.monotonic() + 30.0
        while child.poll() is None and time.monotonic() < deadline:
            try:
                child.send_signal(signal.SIGINT)
            except ProcessLookupError:
                break
            time.sleep(0.002)
        codes.append(child.wait(10))
    assert codes == [3] * 5
