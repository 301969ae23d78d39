"""Children: one protocol, and one answer to "the parent died", for every child.

Every child this project starts -- the three real-time processes of ``teleop demo``
(:func:`deploy.realtime.spawn`), the master side of a split lockstep run
(:mod:`deploy.lockstep`) and the helper children below -- names its parent by pid and
start time (:class:`Parent`, read by the parent before the child starts) and ends when
that parent is gone: a child that stops cleanly on SIGTERM gets it from the kernel
(:func:`die_with_parent`); one that must finish its work polls :meth:`Parent.alive`.
Their tests are in ``tests/test_children.py`` (the writer's kill tests in
``tests/test_crash_safety.py``).

The helper children of a real-time process (the log writer and the live sender):

A process logs into a :class:`deploy.live.stream.SharedBlock`; its helpers -- the disk log
writer (job ``log_writer``: :class:`deploy.run.log_writer.WriterJob`) and the live sender
(job ``live_sender``: :class:`deploy.live.sender.SenderJob`) -- each run as ``python -m
deploy.run.child JOB CONFIG_JSON``, in their own interpreter, never on the loop's. The
protocol, the same for both:

* start (:meth:`Child.start`): the child inherits the block's descriptor and maps it, not
  its name, so nothing that unlinks the name (the parent, a dying process's resource
  tracker) can fail a slow start; its config names its parent by pid *and* start time
  (:class:`Parent`, read by the parent itself, never ``os.getppid()`` in the child: a
  parent killed before its child got that far was gone by then, and init was taken for
  it);
* ready: once its job is set up (the writer: the block mapped; the sender: its stream
  open), the child sets its ready slot in the header; the parent waits for it, bounded,
  before its loop (:func:`wait_ready`);
* run: the job's pass every ``interval_s``, the stop slot and the parent checked every
  :data:`POLL_S`;
* stop: the parent writes a code into the stop slot (:meth:`Child.signal`), or dies; the
  child finishes its job with that code (0: the parent died), unlinks the block's name
  (whoever ends last does; the first to get there succeeds), prints one
  ``CHILD_SUMMARY {json}`` line and exits; the parent reads that line
  (:meth:`Child.wait`, killing a child that outlasts its bound).

Test hook: :data:`START_DELAY_ENV` in the environment makes every child sleep that many
seconds before it reads its parent or maps the block -- a slow host's start-up, on
purpose (``tests/test_crash_safety.py``); nothing else reads it.
"""

from __future__ import annotations

import ctypes
import importlib
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

if TYPE_CHECKING:
    import numpy as np

    from deploy.live.stream import ArraySpec, SharedBlock

SUMMARY_PREFIX = "CHILD_SUMMARY "
POLL_S = 0.05
"""How often a child looks at its stop slot and its parent (the parent's final wait)."""
START_DELAY_ENV = "TELEOP_CHILD_START_DELAY_S"
"""Test hook: seconds every child sleeps first (a slow start, on purpose)."""
JOBS = {
    "log_writer": "deploy.run.log_writer:WriterJob",
    "live_sender": "deploy.live.sender:SenderJob",
}
"""What a child can run: ``module:class``, built as ``class(cfg, block)``."""
SENDER_STOP_TIMEOUT_S = 5.0
ROOT = Path(__file__).resolve().parents[2]


class Job(Protocol):
    """A child's work: a pass every ``interval_s``, then its end with the stop code."""

    interval_s: float

    def step(self) -> None:
        """One pass (rows appended since the last)."""

    def finish(self, code: int) -> dict[str, Any]:
        """The end (``code``: what the parent said; 0 when it died first); the summary."""
        ...


def _stat(pid: int) -> tuple[str, int] | None:
    """State and start time (clock ticks since boot) of ``pid`` from ``/proc``, or None."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2 :].split()  # fields from 3 on (the name may hold spaces)
    return fields[0], int(fields[19])


@dataclass(frozen=True)
class Parent:
    """A process named by pid and start time: a recycled pid is never taken for it."""

    pid: int
    start: int | None  # None where there is no /proc: then only the pid is compared

    @classmethod
    def me(cls) -> Parent:
        """The calling process (the parent reads itself before it starts a child)."""
        got = _stat(os.getpid())
        return cls(os.getpid(), got[1] if got else None)

    def alive(self) -> bool:
        """Whether it still runs (a zombie has ended: killed, not yet reaped)."""
        if self.start is None:
            return os.getppid() == self.pid
        got = _stat(self.pid)
        return got is not None and got[0] not in ("Z", "X", "x") and got[1] == self.start


PR_SET_PDEATHSIG = 1
SIG_DFL = 0  # <signal.h>: the default action, for libc's signal()


def _libc() -> Any:
    try:
        return ctypes.CDLL(None, use_errno=True) if sys.platform.startswith("linux") else None
    except OSError:
        return None


_LIBC = _libc()  # loaded before any fork: a preexec function does only simple work


def die_with_parent(parent: Parent, sig: int = signal.SIGTERM) -> None:
    """In a child just forked (a ``preexec_fn``, before exec): the kernel sends ``sig``
    when ``parent`` dies, kill -9 too (``PR_SET_PDEATHSIG``); a parent already gone ends
    the child at once. For a child whose ``sig`` handler stops it cleanly (the real-time
    processes: SIGTERM ends their loop and writes their outputs); a helper child, which
    must finish its job when its parent dies, polls :meth:`Parent.alive` instead.

    ``sig`` is unblocked and set to its default action first: an ignored or blocked
    signal is inherited across exec, and the parent's death would then go unseen until
    the child sets its own handler (or for ever, where it never does)."""
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {sig})
    if _LIBC is not None:
        _LIBC.signal(sig, SIG_DFL)
        _LIBC.prctl(PR_SET_PDEATHSIG, sig, 0, 0, 0)
    if os.getppid() != parent.pid:
        os._exit(1)


class Child:
    """Parent side of one helper child over ``block``; nothing here blocks the loop.

    ``slots``: the header slots (ready, stop) this child uses; ``what``: its name in
    errors; ``nice``: how far below the loops it runs once ready.
    """

    def __init__(
        self,
        job: str,
        what: str,
        block: SharedBlock,
        slots: tuple[int, int],
        cfg: dict[str, Any],
        stop_timeout_s: float,
        nice: int = 0,
    ) -> None:
        self.job = job
        self.what = what
        self.block = block
        self.ready_slot, self.stop_slot = slots
        self.stop_timeout_s = stop_timeout_s
        self.cfg = {
            **cfg,
            "shm": block.name,
            "fd": block.fd,
            "arrays": block.spec,
            "ready_slot": self.ready_slot,
            "stop_slot": self.stop_slot,
            "nice": nice,
        }
        self.proc: subprocess.Popen[str] | None = None

    def start(self) -> Child:
        """Start the child (before the loop: its start-up is not on the grid)."""
        me = Parent.me()
        cfg = {**self.cfg, "parent": {"pid": me.pid, "start": me.start}}
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "deploy.run.child", self.job, json.dumps(cfg)],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            text=True,
            env=env,
            cwd=ROOT,
            pass_fds=(self.block.fd,),
        )
        return self

    def ready(self) -> bool:
        """Whether the child said it is ready."""
        return bool(self.block.header[self.ready_slot])

    def exited(self) -> bool:
        """Whether the child has ended (or never started)."""
        return self.proc is None or self.proc.poll() is not None

    def wait_ready(self, timeout_s: float) -> bool:
        """Wait until it is ready, it exited, or ``timeout_s``; whether it is ready."""
        return not wait_ready([self], timeout_s)

    def signal(self, code: int) -> None:
        """Tell the child to end with ``code`` (the first code given stands)."""
        if not self.block.header[self.stop_slot]:
            self.block.header[self.stop_slot] = code

    def wait(self) -> tuple[dict[str, Any] | None, list[str]]:
        """Wait for the child (killed after its bound); its summary, and what went wrong."""
        out, errors = "", []
        if self.proc is not None:
            try:
                out, _ = self.proc.communicate(timeout=self.stop_timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                out, _ = self.proc.communicate()
                errors.append(f"{self.what} killed after {self.stop_timeout_s:g} s")
        got = read_summary(out)
        if got is None:
            rc = None if self.proc is None else self.proc.returncode
            errors.append(f"no summary from the {self.what} (exit {rc})")
        return got, errors


def wait_ready(
    children: Sequence[Child], timeout_s: float, stop: Callable[[], bool] | None = None
) -> list[Child]:
    """Wait, until one deadline or ``stop()``, for every child to be ready or to have
    exited; the children not ready (called before the loop starts: their start-up,
    seconds of CPU on a 2-core host, then never competes with the loops)."""
    deadline = time.monotonic() + timeout_s
    while True:
        late = [c for c in children if not c.ready()]
        if not late or all(c.exited() for c in late) or time.monotonic() > deadline:
            return late
        if stop is not None and stop():
            return late
        time.sleep(0.01)


def read_summary(out: str | None) -> dict[str, Any] | None:
    """The last ``SUMMARY_PREFIX {json}`` line a child printed, or None."""
    for line in reversed((out or "").splitlines()):
        if line.startswith(SUMMARY_PREFIX):
            return json.loads(line[len(SUMMARY_PREFIX) :])
    return None


class LiveSender(Child):
    """Parent side of the live sender (job ``live_sender``).

    ``feed`` describes the child's feed (``{"kind": "station", "columns": [...], "kp": ..,
    "plane_z_m": ..}`` or ``{"kind": "channel", "directions": ["m2s", "s2m"]}``); ``arrays``
    the shared arrays (station: ``rows``, ``period_ns``; channel: ``log_<direction>``) to
    create and own, or an existing :class:`~deploy.live.stream.SharedBlock` holding them (shared
    with the log writer; its creator unlinks it). At the default priority, not nice 10:
    a browser on the same machine (Chromium's GPU process runs at nice -8) starved a
    lower-priority sender for the whole run; a decimated stream costs about 3 % of a core.
    """

    def __init__(
        self,
        role: str,
        url: str,
        recording_id: str,
        feed: dict[str, Any],
        arrays: dict[str, ArraySpec] | SharedBlock,
        interval_s: float = 0.1,
    ) -> None:
        from deploy.live.stream import DONE, LIVE_READY, SharedBlock

        self.url = url
        self.recording_id = recording_id
        self.owns_block = not isinstance(arrays, SharedBlock)
        block = arrays if isinstance(arrays, SharedBlock) else SharedBlock(arrays)
        super().__init__(
            "live_sender",
            "sender",
            block,
            (LIVE_READY, DONE),
            {
                "role": role,
                "url": url,
                "recording_id": recording_id,
                "interval_s": interval_s,
                "feed": feed,
            },
            SENDER_STOP_TIMEOUT_S,
        )
        self.result: dict[str, Any] | None = None

    def array(self, key: str) -> np.ndarray:
        """A shared array (the loop writes into it)."""
        return self.block.arrays[key]

    def stop(self) -> dict[str, Any]:
        """Tell the child to finish, wait (5 s, then kill), unlink an own block; its summary."""
        if self.result is not None:
            return self.result
        from deploy.live.stream import MAX_LOGS

        self.signal(1)
        got, errors = self.wait()
        if got is None:
            unsent = int(self.block.header[1 : 1 + MAX_LOGS].sum())
            got = {
                "url": self.url,
                "recording_id": self.recording_id,
                "sent_rows": 0,
                "dropped_rows": unsent,
                "batches": 0,
                "busy_s": 0.0,
                "errors": [],
            }
        got["errors"] = list(got.get("errors", [])) + errors
        if self.owns_block:
            self.block.release()
        self.result = got
        return got


def _job(name: str, cfg: dict[str, Any], block: SharedBlock) -> Job:
    module, cls = JOBS[name].split(":")
    return getattr(importlib.import_module(module), cls)(cfg, block)  # type: ignore[no-any-return]


def serve(
    job: Job, block: SharedBlock, parent: Parent, ready_slot: int, stop_slot: int
) -> dict[str, Any]:
    """Say ready, run the job's passes until the stop code or the parent's death; the
    job's summary after its end with that code (0: the parent died)."""
    header = block.header
    header[ready_slot] = 1
    next_pass = time.monotonic() + job.interval_s
    while not header[stop_slot] and parent.alive():
        time.sleep(min(POLL_S, job.interval_s))  # polled often: the parent's final wait is short
        if time.monotonic() >= next_pass:
            job.step()
            next_pass = time.monotonic() + job.interval_s
    return job.finish(int(header[stop_slot]))


def main(argv: list[str] | None = None) -> int:
    """``python -m deploy.run.child JOB CONFIG_JSON``: the child's side of the protocol."""
    name, text = (sys.argv[1:] if argv is None else argv)[:2]
    delay_s = float(os.environ.get(START_DELAY_ENV) or 0.0)
    if delay_s > 0:  # the test hook: before anything is read or mapped
        time.sleep(delay_s)
    cfg = json.loads(text)
    parent = Parent(**cfg["parent"])
    from deploy.live.stream import SharedBlock

    block = SharedBlock(cfg["arrays"], fd=int(cfg["fd"]), name=cfg["shm"])
    try:
        job = _job(name, cfg, block)
        # Lowered only now: the parent waits for this start-up before its loop, and a nice
        # 10 process weighs a tenth of a nice 0 one (CFS): on a loaded host, seconds late.
        if cfg.get("nice"):  # the writer: below the loops and their Zenoh threads
            try:
                os.nice(int(cfg["nice"]))
            except OSError:
                pass
        summary = serve(job, block, parent, int(cfg["ready_slot"]), int(cfg["stop_slot"]))
    finally:
        block.release()  # the name, if still there: after a kill -9 nobody else will
    try:
        print(SUMMARY_PREFIX + json.dumps(summary), flush=True)
    except BrokenPipeError:  # the parent is gone (killed): nobody reads it
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no error at exit
    return 0


if __name__ == "__main__":
    sys.exit(main())
