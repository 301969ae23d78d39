"""The real-time runner on a fake clock: deadlines, overruns, resync and skip counting.

The runner reads time only through the ``clock`` and ``sleep`` it is given, so these
tests drive it deterministically: ``sleep`` advances the fake time by what was asked,
each ``clock`` read by 1 us (the spin), and a tick may take as long as a test says.
"""

from __future__ import annotations

import time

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
    assert summary["cycles"] == 20 and summary["late"] == 0
    # one period of two grid steps (5 -> 7), the others one: measured, not assumed
    assert summary["period_ms"]["max"] == pytest.approx(2.0, abs=0.01)
    assert summary["period_ms"]["p50"] == pytest.approx(1.0, abs=0.01)
    assert runner.wall_s == pytest.approx(0.021, abs=0.001)


def test_the_process_cpu_of_the_run_is_reported():
    burned = [0.0]

    def tick(_t_ns: int) -> None:  # 5 ms of this thread's CPU a tick
        t0 = time.thread_time()
        while time.thread_time() - t0 < 5e-3:
            pass
        burned[0] += time.thread_time() - t0

    fake = FakeTime()
    runner = RealtimeRunner(PERIOD_NS * 1e-9, tick, clock=fake.clock, sleep=fake.sleep)
    runner.run(max_cycles=20)
    cpu = runner.timing_summary()["cpu"]
    # the whole process's CPU: at least what the loop's thread burned
    assert cpu["user_s"] + cpu["system_s"] >= burned[0] >= 0.1
    assert cpu["core_share"] == pytest.approx((cpu["user_s"] + cpu["system_s"]) / runner.wall_s)


def test_bad_period_is_refused():
    with pytest.raises(ValueError, match="period_s"):
        RealtimeRunner(0.0, lambda t: None)


def test_late_periods_are_counted_against_the_nominal_period():
    # At 0.5 ms a tick of 1.2 ms makes one period of 1.5 ms: three nominal periods, late
    # (a fixed 2 ms threshold would not see it); one of exactly two periods is not.
    fake = FakeTime()
    n = [0]

    def tick(_t_ns: int) -> None:
        n[0] += 1
        fake.now += {5: 1_200_000, 12: 700_000}.get(n[0] - 1, 20_000)

    runner = RealtimeRunner(0.5e-3, tick, clock=fake.clock, sleep=fake.sleep, spin_us=50.0)
    runner.run(max_cycles=40)
    summary = runner.timing_summary()
    assert runner.skipped == 3  # 2 after tick 5, 1 after tick 12
    assert summary["late"] == 1
    assert summary["period_ms"]["max"] == pytest.approx(1.5, abs=0.01)


_REALTIME_CHILD = """
import ctypes, json, os, zenoh
from deploy.run.realtime_os import acquire_realtime, release_realtime
from common.transport import session_config
libc = ctypes.CDLL(None)
import time
from deploy.run.realtime_os import _io_thread_ids
session = zenoh.open(session_config(None, [], []))  # Zenoh's runtime threads start
deadline = time.monotonic() + 30.0  # they are spawned, then named, in their own time
while not _io_thread_ids() and time.monotonic() < deadline:
    time.sleep(0.01)
got = acquire_realtime(17, 0)
io = {t: [os.sched_getscheduler(t), os.sched_getparam(t).sched_priority]
      for t in got["io_threads"]}
names = sorted({open(f"/proc/self/task/{t}/comm").read().strip().split("-")[0] for t in io})
during = {"policy": os.sched_getscheduler(0), "cpus": sorted(os.sched_getaffinity(0)),
          "slack_ns": libc.prctl(30, 0, 0, 0, 0), "io": list(io.values()), "names": names}
release_realtime(got)
after = {"policy": os.sched_getscheduler(0), "nice": os.nice(0),
         "io": sorted({os.sched_getscheduler(t) for t in io})}
session.close()
print(json.dumps({"got": got, "during": during, "after": after}))
"""


def _in_child(code: str) -> dict:
    """Run ``code`` in a child interpreter (the test runner keeps its own scheduler and
    affinity) from the project root; the JSON it printed."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        cwd=Path(__file__).resolve().parents[1],
        check=True,
    )
    return json.loads(out.stdout)


_CAN_CHILD = """
import json, os
out = {}
try:
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(17))
    out["fifo"] = None
except OSError as exc:
    out["fifo"] = f"{exc.__class__.__name__}: {exc}"
try:
    os.sched_setaffinity(0, {0})
    out["cpu0"] = None
except (OSError, ValueError) as exc:
    out["cpu0"] = f"{exc.__class__.__name__}: {exc}"
print(json.dumps(out))
"""


def _os_refuses() -> dict[str, str | None]:
    """What the OS refuses a fresh process, asked directly (not through the code under
    test): ``fifo`` (SCHED_FIFO at 17) and ``cpu0`` (affinity to CPU 0), each ``None``
    where granted, else the error. A refusal is a reason to skip, never to pass."""
    return _in_child(_CAN_CHILD)


def test_realtime_setup_is_granted_and_undone():
    """In a child process (the test runner keeps its scheduler): SCHED_FIFO, the Zenoh
    threads below it, 1 ns timer slack and the CPU pin are granted where the OS allows
    them, and hold; after the loop the process is back to the normal scheduler."""
    import os

    refused = _os_refuses()
    if refused["fifo"] or refused["cpu0"]:
        pytest.skip(f"the OS refuses SCHED_FIFO or CPU 0 to this user: {refused}")
    r = _in_child(_REALTIME_CHILD)
    got, during, after = r["got"], r["during"], r["after"]
    assert got["sched_fifo"] == 17 and during["policy"] == os.SCHED_FIFO
    # Zenoh's threads run SCHED_FIFO too, below the loop (no GIL holder preemptible
    # by best-effort work), and go back with it.
    assert during["io"] and all(io == [os.SCHED_FIFO, 7] for io in during["io"])
    assert set(during["names"]) <= {"app", "net", "acc", "rx", "tx"}
    assert after["io"] == [os.SCHED_OTHER]
    assert got["timerslack_ns"] == 1  # (a SCHED_FIFO thread gets 0 from recent kernels)
    assert during["slack_ns"] <= 1  # down from the default 50 us
    assert got["cpu"] == 0 and during["cpus"] == [0]
    # After the loop: back to the normal scheduler, at a lower priority.
    assert after["policy"] == os.SCHED_OTHER and after["nice"] >= 10


def test_a_refused_scheduler_is_reported_and_never_undone(monkeypatch):
    from deploy.run import realtime_os as R

    calls = []

    def refuse(*_a):
        calls.append("set")
        raise PermissionError

    monkeypatch.setattr(R.os, "sched_setscheduler", refuse)
    monkeypatch.setattr(R.os, "sched_setaffinity", refuse)
    monkeypatch.setattr(R.os, "nice", lambda _n: 0)
    got = R.acquire_realtime(50, 1)
    assert got["sched_fifo"] == "refused: PermissionError" == got["cpu"]
    R.release_realtime(got)
    assert calls == ["set", "set"]  # nothing to undo: release did not call it again


def test_an_overloaded_second_is_said_at_its_end_and_in_the_summary():
    # Second 0: 5 slow ticks (0.5 %: within the budget). Second 1: 20 ticks of 0.9 ms
    # (2 % over 0.8 ms: the step p99 is above it). Second 2: one stall of 30 periods.
    slow = {k: 900_000 for k in range(1000, 1020)} | {k: 900_000 for k in range(5)}
    slow[2100] = 30 * PERIOD_NS
    said = []
    runner, _, _ = make(slow, on_overload=said.append)
    runner.run(max_cycles=3100)  # the stall skips 30 grid points: three whole seconds
    assert [round(f["t_s"]) for f in said] == [2, 3]
    assert said[0]["slow"] == 20 and said[0]["late"] == 0 and said[0]["ticks"] == 1000
    assert said[1]["late"] >= 30  # the grid points the stall skipped
    o = runner.timing_summary()["overload"]
    assert o["overloaded"] and o["seconds"] == 2 and o["first_at_s"] == said[0]["t_s"]
    assert o["said"].startswith("overloaded: step p99 ") and "of 1 ms" in o["said"]


def test_a_loop_within_its_budget_says_nothing():
    said = []
    runner, _, _ = make({k: 900_000 for k in range(0, 3000, 200)}, on_overload=said.append)
    runner.run(max_cycles=3000)  # 5 slow ticks a second: 0.5 %
    assert said == [] and runner.timing_summary()["overload"]["said"] is None


_RUNNER_CPU_CHILD = """
import json, os
from common.runner import RealtimeRunner
from deploy.run.realtime_os import acquire_realtime
runner = RealtimeRunner(1e-3, lambda t: None)
runner.obtained = got = acquire_realtime(None, 0)
pinned = sorted(os.sched_getaffinity(0))
runner.run(max_cycles=20)
print(json.dumps({"got": got, "pinned": pinned, "used": runner.timing_summary()["cpu"]}))
"""


def test_the_cpu_asked_of_the_runner_is_the_cpu_it_runs_on():
    """The CPU asked for is the CPU the loop runs on (it was once overwritten by the
    runner's CPU accounting)."""
    refused = _os_refuses()["cpu0"]
    if refused:
        pytest.skip(f"the OS refuses CPU 0 to this process (a container without it): {refused}")
    r = _in_child(_RUNNER_CPU_CHILD)
    assert r["got"]["cpu"] == 0 and r["pinned"] == [0]
    assert set(r["used"]) == {"user_s", "system_s", "core_share"}


@pytest.mark.parametrize(
    ("module", "argv"),
    [
        ("channel_process", ["--poll-us", "0"]),
        ("channel_process", ["--spin-us", "-1"]),
        ("station", ["--spin-us", "nan"]),
    ],
)
def test_a_loop_timing_option_out_of_range_is_refused_by_name(module, argv, capsys):
    import importlib

    mod = importlib.import_module(f"deploy.{module}")
    parser = mod.build_parser() if module == "channel_process" else mod.build_parser("slave")
    with pytest.raises(SystemExit) as exc:
        parser.parse_args(argv)
    assert exc.value.code == 2 and argv[0] in capsys.readouterr().err
