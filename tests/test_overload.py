"""Overloaded on purpose: the three real-time processes on one core, under CPU hogs, and a
channel starved of its CPU in bursts. Whatever the host does, checked on the run's logs:

- no ENGAGED tick used a peer sample older than the playout hold plus max_lateness;
- no FAULT;
- in HOLD the slave comes to rest as its impedance brings it (within its stopping
  distance from its speed at the HOLD, plus 1 mm), never driven on;
- every cycle is logged;
- a process whose summary says it was overloaded said so on stderr as it ran.

The starved channel makes the backlog certain (a SCHED_FIFO hog above it, root only): the
samples that queued while it could not run must be dropped as late, and the slave HOLD.
How much the overloaded runs hold, and their sample ages, are measured by
``benchmarks/overload.py``.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from conftest import check_station_run

from common.config import SafetyConfig, SlaveConfig
from common.safety import Mode
from deploy.realtime import gather, launch, terminate
from deploy.run.overload import HINT
from deploy.run.tables import read_table
from tests.test_realtime import check_relayed_count

pytestmark = pytest.mark.slow

DURATION_S = 5.0
PEER_TIMEOUT_S = 30.0
MAX_LATE_S = SafetyConfig().peer_timeout_periods * 1e-3
"""The documented default of ``[safety] max_lateness_s``: the watchdog's 20 periods."""
ROOT = Path(__file__).resolve().parents[1]
HOLD_MARGIN_M = 1e-3
"""What a HOLD may move the slave beyond the stopping distance of its impedance: the
estimator's and the contact's share (tests/test_faults.py: 0.57 mm held at rest)."""
_SLAVE = SlaveConfig()
STOP_TIME_S = max(m / b for m, b in zip(_SLAVE.mass_kg, _SLAVE.damping_n_s_per_m, strict=True))
"""The slowest axis's time constant Ms / Bs of the held impedance (16): an arm that
enters HOLD at speed v comes to rest within about v Ms / Bs (67 ms on y)."""
TWO_CPUS = len(os.sched_getaffinity(0)) >= 2 and {0, 1} <= os.sched_getaffinity(0)
OWN_CPU = 0 if 0 in os.sched_getaffinity(0) else min(os.sched_getaffinity(0))
"""The CPU the overload tests load: CPU 0 where this process may run on it (the other is
left to whatever else the host runs), else the first this process may use."""
IS_ROOT = os.geteuid() == 0
STALL_S, STALL_EVERY_S = 0.03, 0.2
"""The SCHED_FIFO hog on the stations' CPU: 30 ms of every 200 off their loops. Each
stall skips 30 grid points, three times the 1 % of a second that makes it overloaded
(common.runner.OVERLOAD_FRACTION), so every second of the run is."""

_HOG = """
import os, sys, time
burst_s, every_s, fifo = float(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3])
if fifo:
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo))
end = time.monotonic() + 120.0  # never outlives a test that forgot it
while time.monotonic() < end:
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < burst_s:
        pass
    if every_s > burst_s:
        time.sleep(every_s - burst_s)
"""


@contextmanager
def hogs(
    cpus: list[int], burst_s: float = 1.0, every_s: float = 1.0, fifo: int = 0
) -> Iterator[None]:
    """Busy loops pinned to ``cpus``: ``burst_s`` of spinning every ``every_s`` (the same:
    always busy), SCHED_FIFO at ``fifo`` when not 0."""
    procs = [
        subprocess.Popen(
            [
                "taskset",
                "-c",
                str(c),
                sys.executable,
                "-c",
                _HOG,
                str(burst_s),
                str(every_s),
                str(fifo),
            ]
        )
        for c in cpus
    ]
    try:
        yield
    finally:
        for p in procs:
            p.kill()
            p.wait()


def run(work: Path, prefix: dict[str, list[str]] | None = None) -> dict[str, int]:
    """The three processes for :data:`DURATION_S`; their exit codes."""
    procs = launch(
        "paper-td0",
        work,
        duration_s=DURATION_S,
        teleop_id=f"ovl{os.getpid()}",
        peer_timeout_s=PEER_TIMEOUT_S,
        prefix=prefix,
    )
    deadline = time.monotonic() + DURATION_S + 2 * PEER_TIMEOUT_S + 30.0
    try:
        while any(p.poll() is None for p in procs.values()) and time.monotonic() < deadline:
            time.sleep(0.1)
    finally:
        codes = terminate(procs)
    return codes


def stale_engaged_ticks(table: dict) -> int:
    """ENGAGED ticks whose peer sample, when it was taken, was older than the playout hold
    of the tick that took it plus max_lateness: what the playout buffer guarantees.
    ``rx_delay_s`` is the sample's age when taken and stays until the next; the hold
    (logged per tick) only settles lower as smaller delays are seen, so each tick is
    judged by the hold its sample was taken under, never a later one."""
    engaged = np.asarray(table["mode"]) == Mode.ENGAGED
    age, hold_s = np.asarray(table["rx_delay_s"]), np.asarray(table["playout_hold_ms"]) * 1e-3
    seq = np.asarray(table["rx_seq"])
    taken = np.flatnonzero(np.concatenate(([True], np.diff(seq) != 0)))
    at = np.zeros(len(seq), dtype=np.int64)
    at[taken] = taken
    at = np.maximum.accumulate(at)  # the tick that took each tick's sample
    used = engaged & (seq >= 0)
    return int(np.count_nonzero(used & (age > hold_s[at] + MAX_LATE_S + 1e-9)))


def test_the_staleness_check_judges_a_sample_by_the_hold_it_was_taken_under() -> None:
    """It can fail: a sample older than hold + max_lateness counts on every ENGAGED tick
    it is used; one taken in time does not count when the hold settles lower later."""
    n = 10
    hold_ms = np.array([2.0] * 5 + [1.0] * 5)  # settles from 2 ms to 1 ms at tick 5
    seq = np.array([0, 1, 2, 3, 3, 3, 3, 4, 5, 6], dtype=float)
    ok = 2e-3 + MAX_LATE_S - 1e-4  # in time for a 2 ms hold, not for a 1 ms one
    age = np.array([1e-3, 1e-3, 1e-3, ok, ok, ok, ok, 1e-3, 1e-3, 1e-3])
    table = {
        "mode": np.full(n, float(Mode.ENGAGED)),
        "rx_delay_s": age,
        "playout_hold_ms": hold_ms,
        "rx_seq": seq,
    }
    assert stale_engaged_ticks(table) == 0
    stale = dict(table, rx_delay_s=np.where(seq == 3, 2e-3 + MAX_LATE_S + 1e-4, age))
    assert stale_engaged_ticks(stale) == 4  # taken late at tick 3, used on ticks 3-6


def hold_overshoot_m(slave: dict) -> float:
    """How far the slave went within a HOLD stretch beyond what its impedance allows: the
    largest excursion from where the stretch started, less the stopping distance from
    its speed there, over every stretch.

    The stopping distance is |v| Ms / Bs (:data:`STOP_TIME_S`), plus |v| times the grid
    time the slave's own loop skipped while it stopped (gaps in ``t``): a loop kept off
    the CPU holds its last torque, and the arm coasts on it until the next tick."""
    mode = np.asarray(slave["mode"])
    t = np.asarray(slave["t"])
    x = np.stack([slave[f"x_s_{a}"] for a in "xyz"], axis=1)
    v = np.stack([slave[f"xd_true_s_{a}"] for a in "xyz"], axis=1)
    period = float(np.median(np.diff(t)))
    skipped = np.concatenate(([0.0], np.maximum(np.diff(t) - period, 0.0)))
    held = np.concatenate(([0], (mode == Mode.HOLD).astype(np.int8), [0]))
    edges = np.flatnonzero(np.diff(held))
    worst = -np.inf
    for start, end in zip(edges[::2], edges[1::2], strict=True):
        if start == 0:  # before the first engagement: the start pose, never driven
            continue
        moved = float(np.linalg.norm(x[start:end] - x[start], axis=1).max())
        # Gaps that began while it stopped (after the HOLD's first tick, within Ms / Bs).
        gaps = skipped[start + 1 : end]
        coast_s = float(gaps[t[start : end - 1] <= t[start] + STOP_TIME_S].sum())
        stop = float(np.linalg.norm(v[start])) * (STOP_TIME_S + coast_s)
        worst = max(worst, moved - stop)
    return max(worst, 0.0)


def test_the_hold_check_catches_an_arm_driven_on_in_hold() -> None:
    """The check above can fail: an arm that enters HOLD at 54 mm/s and stops as its
    impedance does passes, one that keeps going at that speed for 0.2 s does not."""
    n, dt, v = 400, 1e-3, 0.054
    t = np.arange(n) * dt
    mode = np.where(t >= 0.1, float(Mode.HOLD), float(Mode.ENGAGED))
    held = t - 0.1
    stop = np.where(held > 0, v * STOP_TIME_S * (1 - np.exp(-held / STOP_TIME_S)), 0.0)
    speed = np.where(held > 0, v * np.exp(-held / STOP_TIME_S), v)
    x = np.where(held > 0, 0.2 + stop, 0.2 + v * held)
    slave = {"t": t, "mode": mode, "x_s_y": x, "xd_true_s_y": speed}
    for a in "xz":
        slave[f"x_s_{a}"] = slave[f"xd_true_s_{a}"] = np.zeros(n)
    assert hold_overshoot_m(slave) <= HOLD_MARGIN_M
    driven = dict(slave, x_s_y=0.2 + v * held)
    assert hold_overshoot_m(driven) > 5 * HOLD_MARGIN_M
    # A slave loop kept off the CPU for 90 ms as the HOLD began: the arm coasted on its
    # last torque, then stopped. That passes; driven on for 0.2 s after it, it does not.
    kept = ~((t > 0.1) & (t < 0.19))  # all but the ticks it skipped
    after = np.maximum(held - 0.09, 0.0)
    coasted = (
        0.2 + v * np.clip(held, 0.0, 0.09) + v * STOP_TIME_S * (1 - np.exp(-after / STOP_TIME_S))
    )
    stalled = {k: a[kept] for k, a in dict(slave, x_s_y=np.where(held > 0, coasted, x)).items()}
    assert hold_overshoot_m(stalled) <= HOLD_MARGIN_M
    assert hold_overshoot_m({k: a[kept] for k, a in driven.items()}) > 5 * HOLD_MARGIN_M


def check_safe_and_complete(work: Path) -> dict[str, dict]:
    """The checks of the module docstring, on one run's files; the stations' summaries."""
    infos = {}
    for role in ("master", "slave"):
        info = check_station_run(work, role, DURATION_S)
        assert info["telemetry_dropped"] == 0
        table = read_table(work / f"{role}.parquet")
        mode = np.asarray(table["mode"])
        assert not np.any(mode == Mode.FAULT), f"{role} in FAULT"
        assert np.any(mode == Mode.ENGAGED), f"{role} never engaged"
        assert stale_engaged_ticks(table) == 0, f"{role} acted on a stale sample"
        said = info["timing"]["overload"]["said"]
        log = (work / "logs" / f"{role}.log").read_text(errors="replace")
        assert (f"[{role}] overloaded at t = " in log) == bool(said), (role, said)
        infos[role] = info
    # A HOLD brings the arm to rest as its impedance does, and never drives it on.
    assert hold_overshoot_m(read_table(work / "slave.parquet")) <= HOLD_MARGIN_M
    chan = json.loads((work / "channel.json").read_text())
    for d, sender in (("m2s", "master"), ("s2m", "slave")):
        log = read_table(work / f"channel_{d}.parquet")
        check_relayed_count(chan["link"][d], infos[sender]["link"]["published"], log)
    infos["channel"] = chan
    return infos


def test_all_three_processes_on_one_core_stay_safe(tmp_path: Path) -> None:
    pin = ["taskset", "-c", str(OWN_CPU)]
    codes = run(tmp_path, {r: pin for r in ("master", "slave", "channel")})
    assert codes == {"channel": 0, "master": 0, "slave": 0}
    check_safe_and_complete(tmp_path)


FIRST_NOTICE = r"\[{role}\] overloaded at t = ([0-9.]+) s: \d+ of 1000 ticks over 0.8 ms"


@pytest.mark.skipif(not IS_ROOT, reason="needs root: a SCHED_FIFO hog above the stations' loops")
def test_a_hog_on_the_stations_cpu_overloads_them_they_say_so_and_stay_safe(
    tmp_path: Path,
) -> None:
    """The three processes pinned to one CPU, with a SCHED_FIFO hog pinned there too,
    above their loops: each station is kept off the CPU for :data:`STALL_S` in every
    :data:`STALL_EVERY_S`, whatever else the host does. Both must be overloaded, say so
    on stderr in their first overloaded second, name it in their summaries and in the
    run's metrics, and stay safe."""
    pin = ["taskset", "-c", str(OWN_CPU)]
    with hogs([OWN_CPU], burst_s=STALL_S, every_s=STALL_EVERY_S, fifo=90):
        codes = run(tmp_path, {r: pin for r in ("master", "slave", "channel")})
    assert codes == {"channel": 0, "master": 0, "slave": 0}
    infos = check_safe_and_complete(tmp_path)
    for role in ("master", "slave"):
        overload = infos[role]["timing"]["overload"]
        assert overload["overloaded"] and overload["said"], (role, overload)
        assert overload["seconds"] == overload["of_seconds"] >= 3, (role, overload)
        log = (tmp_path / "logs" / f"{role}.log").read_text(errors="replace")
        first = re.search(FIRST_NOTICE.format(role=role), log)
        assert first, log[-2000:]
        assert float(first.group(1)) == pytest.approx(overload["first_at_s"], abs=0.051)
    metrics = gather(tmp_path)["metrics"]
    said = {r: infos[r]["timing"]["overload"]["said"] for r in ("master", "slave", "channel")}
    assert metrics["overloaded"] == {r: s for r, s in said.items() if s}
    assert metrics["overload_hint"] == HINT


@pytest.mark.skipif(
    os.geteuid() != 0 or not TWO_CPUS, reason="needs root (SCHED_FIFO hog) and CPUs 0 and 1"
)
def test_a_starved_channel_backlog_is_dropped_as_late_and_holds_the_slave(tmp_path: Path) -> None:
    """The channel alone on CPU 0, where a SCHED_FIFO hog above it takes 60 ms in every
    250: the stations on CPU 1 go on sending, their samples queue for 60 ms at a time."""
    pins = {
        "master": ["taskset", "-c", "1"],
        "slave": ["taskset", "-c", "1"],
        "channel": ["taskset", "-c", "0"],
    }
    with hogs([0], burst_s=0.06, every_s=0.25, fifo=90):
        codes = run(tmp_path, pins)
    assert codes == {"channel": 0, "master": 0, "slave": 0}
    infos = check_safe_and_complete(tmp_path)
    chan = infos["channel"]
    assert sum(chan["link"][d]["late"] for d in ("m2s", "s2m")) > 0
    assert chan["timing"]["overload"]["overloaded"]
    log = (tmp_path / "logs" / "channel.log").read_text()
    so_far = [
        int(n) for n in re.findall(r"dropped as late in the last second \((\d+) so far\)", log)
    ]
    late = sum(chan["link"][d]["late"] for d in ("m2s", "s2m"))
    assert so_far and so_far == sorted(so_far) and so_far[-1] <= late, (so_far, late)
    assert (
        gather(tmp_path)["metrics"]["overloaded"]["channel"] == chan["timing"]["overload"]["said"]
    )
    slave = read_table(tmp_path / "slave.parquet")
    assert np.count_nonzero(np.asarray(slave["mode"]) == Mode.HOLD) > 0
