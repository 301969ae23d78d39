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
from typing import Any

import numpy as np

from channel.link import Link
from channel.models import make_delay_model
from common import schemes
from common.config import ScenarioConfig
from common.messages import KIND_MASTER_STATE, KIND_SLAVE_FORCE, ROW_LENGTH, from_row, to_row
from common.playout import PlayoutBuffer, station_playout
from common.side import Side, drive
from deploy.run.child import Parent
from master_station.node import COLUMNS as MASTER_COLUMNS
from master_station.node import MasterNode
from slave_station.node import COLUMNS as SLAVE_COLUMNS
from slave_station.node import SlaveNode

ProgressFn = Callable[[float, float], None]
StopFn = Callable[[tuple[float, ...], tuple[float, ...]], bool]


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
    stopped: bool = False  # ended early by run_lockstep's ``stop``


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
    config: ScenarioConfig,
    progress: ProgressFn | None = None,
    split: bool | None = None,
    stop: StopFn | None = None,
) -> LockstepResult:
    """Run ``config.duration_s`` of simulated time as fast as the CPU allows.

    ``split``: tick the two sides in two processes (default: where :func:`can_split`).
    ``stop(master_row, slave_row)``: an early stop, one process only; it gets each
    side's latest logged row (in ``MASTER_COLUMNS`` and ``SLAVE_COLUMNS`` order) every
    :data:`common.side.STOP_EVERY` ticks and ends the run where it returns True (the
    tables then hold the ticks run, ``stopped`` is set). Without it, nothing changes.
    """
    if stop is not None:
        if split:
            raise ValueError("an early stop runs in one process (split=False)")
        split = False
    if split is None:
        split = can_split(config)
    elif split and not can_split(config):
        raise ValueError("this scenario cannot be split (see can_split)")
    if round(config.duration_s / config.period_s) < 2:
        split = False  # nothing to overlap
    result = _run_split(config, progress) if split else _run_single(config, progress, stop)
    if progress is not None:
        progress(config.duration_s, config.duration_s)
    return result


def _grid(config: ScenarioConfig) -> tuple[int, int]:
    """``(period_ns, n_cycles)`` of a run."""
    return round(config.period_s * 1e9), round(config.duration_s / config.period_s)


def _links(config: ScenarioConfig, n_cycles: int) -> tuple[Link, Link]:
    seed, period_s = config.channel.seed, config.period_s
    return (
        Link(make_delay_model(config.channel.m2s, period_s, seed, "m2s"), n_cycles),
        Link(make_delay_model(config.channel.s2m, period_s, seed, "s2m"), n_cycles),
    )


def _playout(config: ScenarioConfig) -> PlayoutBuffer:
    return station_playout(config.playout.max_extra_s, config.safety.max_lateness_s)


def _on_ticks(progress: ProgressFn | None, config: ScenarioConfig) -> Callable | None:
    """``progress`` in simulated seconds, for :func:`common.side.drive`'s tick counts."""
    if progress is None:
        return None
    return lambda k, _n: progress(k * config.period_s, config.duration_s)


def _run_single(
    config: ScenarioConfig, progress: ProgressFn | None, stop: StopFn | None = None
) -> LockstepResult:
    t_start = time.perf_counter()
    period_ns, n_cycles = _grid(config)
    m2s, s2m = _links(config, n_cycles)
    master = Side(MasterNode(config), MASTER_COLUMNS, n_cycles, s2m, m2s, _playout(config))
    slave = Side(SlaveNode(config), SLAVE_COLUMNS, n_cycles, m2s, s2m, _playout(config))
    on_stop = None
    if stop is not None:
        m_node, s_node = master.node, slave.node
        on_stop = lambda _k: stop(m_node.record, s_node.record)  # noqa: E731
    t_loop = time.perf_counter()
    ran = drive((master, slave), n_cycles, period_ns, _on_ticks(progress, config), on_stop)
    stamps = (t_start, t_loop, time.perf_counter())
    return _result(master.table(), slave, (m2s, s2m), ran, stamps, stopped=ran < n_cycles)


def _result(
    master: dict,
    slave: Side,
    links: tuple[Link, Link],
    cycles: int,
    stamps: tuple[float, float, float],
    **extra: Any,
) -> LockstepResult:
    """A run's result: the master's table, the slave side's, the ``(m2s, s2m)`` links,
    and the start-up and loop times from the ``perf_counter`` stamps ``(start, loop
    start, loop end)``; ``extra``: the other :class:`LockstepResult` fields."""
    t_start, t_loop, t_end = stamps
    m2s, s2m = links
    return LockstepResult(
        master=master,
        slave=slave.table(),
        m2s=m2s,
        s2m=s2m,
        cycles=cycles,
        startup_s=t_loop - t_start,
        wall_s=t_end - t_loop,
        **extra,
    )


# ----------------------------------------------------------------- two processes

_RING = 4  # slots per direction; a side is never more than one tick ahead of the other
_MASTER, _SLAVE, _FAILED = 0, 1, 2  # cells of the shared progress counters


def _shared(shape: tuple[int, ...], order: str = "C", dtype: type = np.float64) -> np.ndarray:
    """A zeroed array in anonymous shared memory, inherited by a forked child."""
    size = int(np.prod(shape)) * np.dtype(dtype).itemsize
    return np.ndarray(shape, dtype=dtype, buffer=mmap.mmap(-1, max(size, 1)), order=order)


class _RingOut:
    """Outbound end of a split side: the sample of tick k into ring slot k, then k done."""

    def __init__(self, ring: np.ndarray, done: np.ndarray, side: int) -> None:
        self.ring, self.done, self.side = ring, done, side
        self.k = 0

    def send(self, t_ns: int, msg: Any) -> None:
        """Publish ``msg`` to the other process (the slot first, then the counter)."""
        self.ring[self.k % _RING] = to_row(msg)
        self.done[self.side] = self.k  # x86-64 stores reach the other core in this order
        self.k += 1


class _RingIn:
    """Inbound end of a split side: this process's copy of the link, fed from the ring.

    On tick k the peer's sample of tick k - 1 enters the link at t_(k-1), as it did in
    one process, and the link releases what is due at t_k. ``release_at_send``: the
    slave's side also releases at t_(k-1) right after the send, as one process did
    before the slave's tick k - 1: a tick late, which changes nothing, because the
    playout buffer never hands a sample out on its own tick (:func:`can_split`).
    """

    def __init__(
        self,
        link: Link,
        ring: np.ndarray,
        done: np.ndarray,
        peer: int,
        kind: int,
        period_ns: int,
        peer_alive: Callable[[], bool],
        release_at_send: bool,
    ) -> None:
        self.link, self.ring, self.done, self.peer, self.kind = link, ring, done, peer, kind
        self.period_ns, self.peer_alive, self.release_at_send = (
            period_ns,
            peer_alive,
            release_at_send,
        )

    def _hand_over(self, j: int) -> list:
        """Send the peer's sample of tick ``j`` into the link at t_j (waiting for it)."""
        done, spins = self.done, 0
        while done[self.peer] < j:
            spins += 1
            if spins & 1023 == 0:
                if done[_FAILED] or not self.peer_alive():
                    raise ChildProcessError("the other side of the split lockstep run stopped")
                os.sched_yield()
        t_j = j * self.period_ns
        self.link.send(t_j, from_row(self.kind, self.ring[j % _RING].tolist()))
        return list(self.link.arrivals(t_j)) if self.release_at_send else []

    def arrivals(self, t_ns: int) -> list:
        """The peer's samples the link releases to this side by ``t_ns``."""
        got = self._hand_over(t_ns // self.period_ns - 1) if t_ns else []
        got.extend(self.link.arrivals(t_ns))
        return got

    def finish(self, n_cycles: int) -> None:
        """The peer's last sample enters the link too, as in one process (never used)."""
        self._hand_over(n_cycles - 1)


def _master_side(
    config: ScenarioConfig,
    rows: np.ndarray,
    m2s_ring: np.ndarray,
    s2m_ring: np.ndarray,
    done: np.ndarray,
    conn: Any,
    parent: Parent,
) -> None:
    """Child process: the master's side, with its copy of the slave-to-master link; it
    stops when ``parent`` (named before the fork, :class:`deploy.run.child.Parent`) dies."""
    try:
        period_ns, n_cycles = _grid(config)
        _, s2m = _links(config, n_cycles)
        inbound = _RingIn(
            s2m,
            s2m_ring,
            done,
            _SLAVE,
            KIND_SLAVE_FORCE,
            period_ns,
            parent.alive,
            release_at_send=False,
        )
        side = Side(
            MasterNode(config),
            MASTER_COLUMNS,
            n_cycles,
            inbound,
            _RingOut(m2s_ring, done, _MASTER),
            _playout(config),
            log_buffer=rows,
        )
        conn.send(("ready", None))
        drive((side,), n_cycles, period_ns)
        inbound.finish(n_cycles)
        side.flush()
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


def _split_buffers(
    config: ScenarioConfig, n_cycles: int
) -> tuple[np.ndarray, dict[int, np.ndarray], np.ndarray]:
    """The memory the two processes share: the master's log rows (column-major), a ring
    per message kind (a slot holds a row and the scheme's payload) and the progress
    counters (``_MASTER``, ``_SLAVE``: last tick handed over, -1 none; ``_FAILED``)."""
    master_rows = _shared((n_cycles, len(MASTER_COLUMNS)), order="F")
    master_rows.fill(0.0)  # faulted in now, in both processes' page tables as needed
    aux = schemes.payload(config.scheme.name)
    rings = {
        KIND_MASTER_STATE: _shared((_RING, ROW_LENGTH[KIND_MASTER_STATE] + aux.m2s)),
        KIND_SLAVE_FORCE: _shared((_RING, ROW_LENGTH[KIND_SLAVE_FORCE] + aux.s2m)),
    }
    done = _shared((3,), dtype=np.int64)
    done[:2] = -1
    return master_rows, rings, done


def _slave_side(
    config: ScenarioConfig,
    rings: dict[int, np.ndarray],
    done: np.ndarray,
    child_alive: Callable[[], bool],
) -> tuple[Side, _RingIn]:
    """The slave's side, here, with its copy of the master-to-slave link (``inbound``)."""
    period_ns, n_cycles = _grid(config)
    m2s, _ = _links(config, n_cycles)
    inbound = _RingIn(
        m2s,
        rings[KIND_MASTER_STATE],
        done,
        _MASTER,
        KIND_MASTER_STATE,
        period_ns,
        child_alive,
        release_at_send=True,
    )
    slave = Side(
        SlaveNode(config),
        SLAVE_COLUMNS,
        n_cycles,
        inbound,
        _RingOut(rings[KIND_SLAVE_FORCE], done, _SLAVE),
        _playout(config),
    )
    return slave, inbound


def _run_split(config: ScenarioConfig, progress: ProgressFn | None) -> LockstepResult:
    t_start = time.perf_counter()
    period_ns, n_cycles = _grid(config)
    master_rows, rings, done = _split_buffers(config, n_cycles)
    ctx = multiprocessing.get_context("fork")
    here, there = ctx.Pipe(duplex=False)
    child = ctx.Process(
        target=_master_side,
        args=(config, master_rows, rings[KIND_MASTER_STATE], rings[KIND_SLAVE_FORCE])
        + (done, there, Parent.me()),
        name="lockstep-master",
        daemon=True,
    )
    child.start()
    there.close()
    try:
        slave, inbound = _slave_side(config, rings, done, child.is_alive)
        status, payload = here.recv()  # the child built its node: the loop starts now
        if status != "ready":
            raise payload
        t_loop = time.perf_counter()
        drive((slave,), n_cycles, period_ns, _on_ticks(progress, config))
        inbound.finish(n_cycles)
        status, payload = here.recv()
        t_end = time.perf_counter()
        if status != "done":
            raise payload
        s2m, child_rss_mb = payload
    except BaseException as exc:
        _raise_first_failure(exc, done, here, child)
    finally:
        child.join(5.0)
        if child.is_alive():
            child.kill()
        here.close()
    master = {name: master_rows[:, i] for i, name in enumerate(MASTER_COLUMNS)}
    links = (inbound.link, s2m)
    stamps = (t_start, t_loop, t_end)
    return _result(master, slave, links, n_cycles, stamps, split_peak_rss_mb=child_rss_mb)


def _raise_first_failure(exc: BaseException, done: np.ndarray, here: Any, child: Any) -> None:
    """Re-raise the error of whichever side failed first.

    If we stopped because the child did (ChildProcessError), its message is on the way:
    wait for it. If the child stopped because we did, its ChildProcessError says less
    than ours.
    """
    done[_FAILED] = 1
    if here.poll(5.0 if isinstance(exc, ChildProcessError) else 0.0):
        status, payload = here.recv()
        if status == "failed" and not isinstance(payload, ChildProcessError):
            child.join(1.0)
            raise payload from None
    raise exc
