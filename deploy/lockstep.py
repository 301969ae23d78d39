"""Lockstep driver: master, channel and slave on one simulated clock, in one process.

Every period k (t = k * period): what the slave-to-master link has released by t goes
into the master's playout buffer and the master ticks with the sample due, its own
sample enters the master-to-slave link; then likewise for the slave. The stations' code
and the playout buffer are the ones the real-time processes run; only the clock differs.
Deterministic for a seed.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

from channel.link import Link
from channel.models import make_delay_model
from common.config import ScenarioConfig
from common.playout import PlayoutBuffer
from common.telemetry import CycleLog
from master_station.node import COLUMNS as MASTER_COLUMNS
from master_station.node import MasterNode
from slave_station.node import COLUMNS as SLAVE_COLUMNS
from slave_station.node import SlaveNode

ProgressFn = Callable[[float, float], None]


@dataclass
class LockstepResult:
    """Everything a lockstep run produced, before it is written to a run directory."""

    master: dict
    slave: dict
    m2s: Link
    s2m: Link
    cycles: int
    startup_s: float
    wall_s: float


def run_lockstep(config: ScenarioConfig, progress: ProgressFn | None = None) -> LockstepResult:
    """Run ``config.duration_s`` of simulated time as fast as the CPU allows."""
    t_start = time.perf_counter()
    period_ns = round(config.period_s * 1e9)
    n_cycles = round(config.duration_s / config.period_s)
    master = MasterNode(config)
    slave = SlaveNode(config)
    seed = config.channel.seed
    m2s: Link = Link(make_delay_model(config.channel.m2s, config.period_s, seed, "m2s"), n_cycles)
    s2m: Link = Link(make_delay_model(config.channel.s2m, config.period_s, seed, "s2m"), n_cycles)
    extra_ns = round(config.playout.max_extra_s * 1e9)
    master_inbox: PlayoutBuffer = PlayoutBuffer(extra_ns)
    slave_inbox: PlayoutBuffer = PlayoutBuffer(extra_ns)
    master_log = CycleLog(MASTER_COLUMNS, n_cycles)
    slave_log = CycleLog(SLAVE_COLUMNS, n_cycles)
    report_every = max(1, n_cycles // 200)
    t_loop = time.perf_counter()

    for k in range(n_cycles):
        t_ns = k * period_ns
        for msg in s2m.release(t_ns):
            master_inbox.push(t_ns, msg)
        m2s.send(t_ns, master.tick(t_ns, master_inbox.pop(t_ns)))
        for msg in m2s.release(t_ns):
            slave_inbox.push(t_ns, msg)
        s2m.send(t_ns, slave.tick(t_ns, slave_inbox.pop(t_ns)))
        master_log.append(master.record)
        slave_log.append(slave.record)
        if progress is not None and k % report_every == 0:
            progress(k * config.period_s, config.duration_s)

    t_end = time.perf_counter()
    if progress is not None:
        progress(config.duration_s, config.duration_s)
    return LockstepResult(
        master=master_log.table(),
        slave=slave_log.table(),
        m2s=m2s,
        s2m=s2m,
        cycles=n_cycles,
        startup_s=t_loop - t_start,
        wall_s=t_end - t_loop,
    )
