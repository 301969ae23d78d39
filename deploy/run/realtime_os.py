"""What a real-time loop asks of the OS: SCHED_FIFO, CPU affinity, 1 ns timer slack.

Kept out of :mod:`common.runner` (the loop's timing logic, pure): this module is the one
place that changes a process's scheduling. Each request is skipped quietly where the
OS refuses; :func:`acquire_realtime` returns what was granted, for the start-up report,
and :func:`release_realtime` undoes it for the work after the loop.
"""

from __future__ import annotations

import ctypes
import os
from pathlib import Path
from typing import Any

PR_SET_TIMERSLACK = 29
IO_THREAD_PREFIXES = ("app-", "net-", "acc-", "rx-", "tx-")
"""Name prefixes of Zenoh's runtime threads (``/proc/self/task/*/comm``)."""
IO_PRIORITY_BELOW = 10
"""How far below the loop's SCHED_FIFO priority the I/O threads run."""


def acquire_realtime(fifo_priority: int | None, cpu: int | None) -> dict[str, Any]:
    """Ask for 1 ns timer slack, SCHED_FIFO and CPU affinity for the calling thread.

    Where SCHED_FIFO is granted, the process's Zenoh threads get it too, at
    :data:`IO_PRIORITY_BELOW` below the loop (:func:`raise_io_threads`). Each is skipped
    quietly where the OS refuses; the returned dict says what was granted (an int, or
    the I/O threads raised) or refused (a string), for the start-up report.
    """
    got: dict[str, Any] = {"timerslack_ns": None, "sched_fifo": None, "cpu": None, "io_threads": []}
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(1), 0, 0, 0) == 0:
            got["timerslack_ns"] = 1
    except (OSError, AttributeError):
        pass
    if fifo_priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo_priority))
            got["sched_fifo"] = fifo_priority
        except (OSError, AttributeError) as exc:
            got["sched_fifo"] = f"refused: {exc.__class__.__name__}"
        else:
            got["io_threads"] = raise_io_threads(max(1, fifo_priority - IO_PRIORITY_BELOW))
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
            got["cpu"] = cpu
        except (OSError, AttributeError, ValueError) as exc:
            got["cpu"] = f"refused: {exc.__class__.__name__}"
    return got


def raise_io_threads(priority: int) -> list[int]:
    """SCHED_FIFO at ``priority`` for this process's Zenoh threads; their thread ids.

    Why: a Zenoh callback runs Python, so its thread holds the GIL. Left best-effort, it
    can be preempted by any CPU hog while it holds it, and the real-time loop then waits
    for the GIL behind the hog: a priority inversion of several ms. Below the loop's
    priority, the I/O threads still yield to it, but no best-effort work can stall them.
    Threads Zenoh starts later are left as they are.
    """
    raised = []
    for tid in _io_thread_ids():
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
            raised.append(tid)
        except OSError:
            pass  # the thread ended meanwhile, or the OS refused: it stays as it was
    return raised


def _io_thread_ids() -> list[int]:
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return []
    found = []
    for tid in tids:
        try:
            name = Path(f"/proc/self/task/{tid}/comm").read_text().strip()
        except OSError:
            continue
        if name.startswith(IO_THREAD_PREFIXES):
            found.append(tid)
    return found


def release_realtime(obtained: dict[str, Any]) -> None:
    """Undo SCHED_FIFO (if granted, the I/O threads' too) and lower the priority, for the
    work after a loop.

    A process that keeps SCHED_FIFO while it writes its output would starve the other
    processes' threads on a small machine (the channel relaying its last samples).
    """
    if isinstance(obtained.get("sched_fifo"), int):
        for tid in (0, *obtained.get("io_threads", ())):
            try:
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
            except OSError:
                pass
    try:
        os.nice(10)
    except OSError:
        pass
