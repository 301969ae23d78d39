"""Lockstep driver: master, channel and slave on one simulated clock.

Every period k (t = k * period): what the slave-to-master link has released by t goes
into the master's playout buffer and the master ticks with the sample due, its own
sample enters the master-to-slave link; then likewise for the slave. The stations' code
and the playout buffer are the ones the real-time processes run; only the clock differs.
Deterministic for a seed.

Split in two processes (:func:`can_split`), the master side ticks in a forked child and
the slave side here, each on its own core, one tick apart at most: the slave's tick k
needs the master's samples up to k - 1 only, because the playout buffer holds every
sample at least one period (``[playout] max_extra_s`` of a period or more), and the
master's tick k needs the slave's up to k - 1 anyway. Each side hands its samples over
through a small shared ring and replays the link calls in the order the single-process
loop makes them, so both ways give the same tables, bit for bit (tested).
"""

from __future__ import annotations

import mmap
import multiprocessing
import os
import platform
import resource
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from channel.link import Link
from channel.models import make_delay_model
from common.config import ScenarioConfig
from common.messages import MasterState, SlaveForce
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
    split_peak_rss_mb: float | None = None  # the master side's process, when split


def can_split(config: ScenarioConfig) -> bool:
    """Whether the two sides may tick in two processes and give the same tables.

    It needs a playout hold of at least one period (no sample is used on the tick it was
    sent), no link whose delay may fall under one period while varying (a sample on time
    within its own tick could lower the hold the other way round), two cores, and a
    machine whose stores reach the other core in program order (x86-64), which the
    shared ring relies on. The master side is forked, so the caller must be able to have
    children (not a daemon) and have no other thread that a fork would leave half-way.
    """
    if config.playout.max_extra_s < config.period_s * (1.0 - 1e-9):
        return False
    for link in (config.channel.m2s, config.channel.s2m):
        if link.model == "varying" and link.delay_s < config.period_s:
            return False
    return (
        (os.cpu_count() or 1) >= 2
        and platform.machine() in ("x86_64", "AMD64")
        and not multiprocessing.current_process().daemon
        and threading.active_count() == 1
    )


def run_lockstep(
    config: ScenarioConfig, progress: ProgressFn | None = None, split: bool | None = None
) -> LockstepResult:
    """Run ``config.duration_s`` of simulated time as fast as the CPU allows.

    ``split``: tick the two sides in two processes (default: where :func:`can_split`).
    """
    if split is None:
        split = can_split(config)
    elif split and not can_split(config):
        raise ValueError("this scenario cannot be split (see can_split)")
    if round(config.duration_s / config.period_s) < 2:
        split = False  # nothing to overlap
    result = (_run_split if split else _run_single)(config, progress)
    if progress is not None:
        progress(config.duration_s, config.duration_s)
    return result


def _links(config: ScenarioConfig, n_cycles: int) -> tuple[Link, Link]:
    seed, period_s = config.channel.seed, config.period_s
    return (
        Link(make_delay_model(config.channel.m2s, period_s, seed, "m2s"), n_cycles),
        Link(make_delay_model(config.channel.s2m, period_s, seed, "s2m"), n_cycles),
    )


def _run_single(config: ScenarioConfig, progress: ProgressFn | None) -> LockstepResult:
    t_start = time.perf_counter()
    period_ns = round(config.period_s * 1e9)
    n_cycles = round(config.duration_s / config.period_s)
    master = MasterNode(config)
    slave = SlaveNode(config)
    m2s, s2m = _links(config, n_cycles)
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
    return LockstepResult(
        master=master_log.table(),
        slave=slave_log.table(),
        m2s=m2s,
        s2m=s2m,
        cycles=n_cycles,
        startup_s=t_loop - t_start,
        wall_s=t_end - t_loop,
    )


# ----------------------------------------------------------------- two processes

_RING = 4  # slots per direction; a side is never more than one tick ahead of the other
_MASTER, _SLAVE, _FAILED = 0, 1, 2  # cells of the shared progress counters
_M2S_FIELDS, _S2M_FIELDS = 11, 5  # seq, t_send_ns, then x_m xd_m xdd_m | f_e


def _shared(shape: tuple[int, ...], order: str = "C", dtype: type = np.float64) -> np.ndarray:
    """A zeroed array in anonymous shared memory, inherited by a forked child."""
    size = int(np.prod(shape)) * np.dtype(dtype).itemsize
    return np.ndarray(shape, dtype=dtype, buffer=mmap.mmap(-1, max(size, 1)), order=order)


def _slave_force(ring: np.ndarray, k: int) -> SlaveForce:
    """The slave's sample of tick ``k`` from its ring slot (floats, not numpy scalars)."""
    f = ring[k % _RING].tolist()
    return SlaveForce(int(f[0]), int(f[1]), (f[2], f[3], f[4]))


def _master_state(ring: np.ndarray, k: int) -> MasterState:
    """The master's sample of tick ``k`` from its ring slot."""
    r = ring[k % _RING].tolist()
    return MasterState(int(r[0]), int(r[1]), (r[2], r[3], r[4]), (r[5], r[6], r[7]),
                       (r[8], r[9], r[10]))  # fmt: skip


def _wait_for(done: np.ndarray, side: int, k: int, peer_alive: Callable[[], bool]) -> None:
    """Spin until ``done[side]`` reaches ``k``; raise if the other side failed or died."""
    spins = 0
    while done[side] < k:
        spins += 1
        if spins & 1023 == 0:
            if done[_FAILED] or not peer_alive():
                raise ChildProcessError("the other side of the split lockstep run stopped")
            os.sched_yield()


def _master_side(
    config: ScenarioConfig,
    rows: np.ndarray,
    m2s_ring: np.ndarray,
    s2m_ring: np.ndarray,
    done: np.ndarray,
    conn,
) -> None:
    """Child process: the master node, the slave-to-master link, the master's buffer."""
    parent = os.getppid()
    try:
        period_ns = round(config.period_s * 1e9)
        n_cycles = rows.shape[0]
        master = MasterNode(config)
        _, s2m = _links(config, n_cycles)
        inbox: PlayoutBuffer = PlayoutBuffer(round(config.playout.max_extra_s * 1e9))
        log = CycleLog(MASTER_COLUMNS, n_cycles, buffer=rows)
        conn.send(("ready", None))
        for k in range(n_cycles):
            t_ns = k * period_ns
            if k:
                # The slave's sample of tick k - 1, sent after the master's tick k - 1
                # and so released to the master from tick k on, as in one process.
                _wait_for(done, _SLAVE, k - 1, lambda: os.getppid() == parent)
                s2m.send(t_ns - period_ns, _slave_force(s2m_ring, k - 1))
            for msg in s2m.release(t_ns):
                inbox.push(t_ns, msg)
            out = master.tick(t_ns, inbox.pop(t_ns))
            m2s_ring[k % _RING] = (out.seq, out.t_send_ns, *out.x_m, *out.xd_m, *out.xdd_m)
            log.append(master.record)
            done[_MASTER] = k
        # The slave's last sample entered the link in one process too (never released).
        _wait_for(done, _SLAVE, n_cycles - 1, lambda: os.getppid() == parent)
        s2m.send((n_cycles - 1) * period_ns, _slave_force(s2m_ring, n_cycles - 1))
        log.flush()
        usage = resource.getrusage(resource.RUSAGE_SELF)
        conn.send(("done", (s2m, usage.ru_maxrss / 1024.0)))
    except BaseException as exc:  # noqa: BLE001 - everything goes back to the parent
        done[_FAILED] = 1
        try:
            conn.send(("failed", exc))
        except Exception:  # unpicklable: send its text
            conn.send(("failed", RuntimeError("".join(traceback.format_exception(exc)))))
    finally:
        conn.close()


def _run_split(config: ScenarioConfig, progress: ProgressFn | None) -> LockstepResult:
    t_start = time.perf_counter()
    period_ns = round(config.period_s * 1e9)
    n_cycles = round(config.duration_s / config.period_s)
    master_rows = _shared((n_cycles, len(MASTER_COLUMNS)), order="F")
    master_rows.fill(0.0)  # faulted in now, in both processes' page tables as needed
    m2s_ring = _shared((_RING, _M2S_FIELDS))
    s2m_ring = _shared((_RING, _S2M_FIELDS))
    done = _shared((3,), dtype=np.int64)
    done[:2] = -1
    ctx = multiprocessing.get_context("fork")
    here, there = ctx.Pipe(duplex=False)
    child = ctx.Process(
        target=_master_side,
        args=(config, master_rows, m2s_ring, s2m_ring, done, there),
        name="lockstep-master",
        daemon=True,
    )
    child.start()
    there.close()
    try:
        slave = SlaveNode(config)
        m2s, _ = _links(config, n_cycles)
        inbox: PlayoutBuffer = PlayoutBuffer(round(config.playout.max_extra_s * 1e9))
        slave_log = CycleLog(SLAVE_COLUMNS, n_cycles)
        report_every = max(1, n_cycles // 200)

        def handover(j: int) -> None:
            _wait_for(done, _MASTER, j, child.is_alive)
            t_j = j * period_ns
            m2s.send(t_j, _master_state(m2s_ring, j))
            for msg in m2s.release(t_j):
                inbox.push(t_j, msg)

        status, payload = here.recv()  # the child built its node: the loop starts now
        if status != "ready":
            raise payload
        t_loop = time.perf_counter()
        for k in range(n_cycles):
            t_ns = k * period_ns
            if k:
                # The master's sample of tick k - 1: in one process it entered the link
                # before the slave's tick k - 1 and what it released then was pushed at
                # t_(k-1). Replayed here in that order, a tick late, which changes
                # nothing since the buffer never hands a sample out on its own tick.
                handover(k - 1)
            for msg in m2s.release(t_ns):
                inbox.push(t_ns, msg)
            out = slave.tick(t_ns, inbox.pop(t_ns))
            s2m_ring[k % _RING] = (out.seq, out.t_send_ns, *out.f_e)
            slave_log.append(slave.record)
            done[_SLAVE] = k
            if progress is not None and k % report_every == 0:
                progress(k * config.period_s, config.duration_s)
        handover(n_cycles - 1)  # the master's last sample, as in one process
        status, payload = here.recv()
        t_end = time.perf_counter()
        if status != "done":
            raise payload
        s2m, child_rss_mb = payload
    except BaseException as exc:
        done[_FAILED] = 1
        # Whichever side failed first reports its own error. If we stopped because the
        # child did (ChildProcessError), its message is on the way: wait for it. If the
        # child stopped because we did, its ChildProcessError says less than ours.
        if here.poll(5.0 if isinstance(exc, ChildProcessError) else 0.0):
            status, payload = here.recv()
            if status == "failed" and not isinstance(payload, ChildProcessError):
                child.join(1.0)
                raise payload from None
        raise
    finally:
        child.join(5.0)
        if child.is_alive():
            child.kill()
        here.close()
    return LockstepResult(
        master={name: master_rows[:, i] for i, name in enumerate(MASTER_COLUMNS)},
        slave=slave_log.table(),
        m2s=m2s,
        s2m=s2m,
        cycles=n_cycles,
        startup_s=t_loop - t_start,
        wall_s=t_end - t_loop,
        split_peak_rss_mb=child_rss_mb,
    )
