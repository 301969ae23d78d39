"""The one answer to "the parent died" (:mod:`deploy.run.child`), for every kind of child.

A child names its parent by pid *and* start time (:class:`deploy.run.child.Parent`, read by
the parent before it starts the child), so a recycled pid is never taken for it; then

* a helper child (the log writer, the live sender) polls :meth:`Parent.alive` and
  finishes its job when the parent is gone (its kill tests: ``test_crash_safety.py``);
* the master side of a split lockstep run polls the same :meth:`Parent.alive` while it
  waits for the slave's samples, and stops;
* a real-time process started by the launcher gets SIGTERM from the kernel when the
  launcher dies (:func:`deploy.run.child.die_with_parent`, ``PR_SET_PDEATHSIG``), which
  stops its loop as Ctrl-C does.

Real processes: each test kills a real parent with SIGKILL and watches its child end.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from deploy.run.child import Parent
from tests.tools.procs import stat

ROOT = Path(__file__).resolve().parents[1]


def _ends_within(pid: int, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        got = stat(pid)
        if got is None or got[1] in ("Z", "X"):
            return True
        time.sleep(0.05)
    return False


def _killed_parent(script: str, timeout_s: float = 60.0) -> int:
    """Start ``python -c script`` (it prints its child's pid, then waits), SIGKILL it
    once the child runs; the child's pid."""
    parent = subprocess.Popen(
        [sys.executable, "-c", script], cwd=ROOT, stdout=subprocess.PIPE, text=True
    )
    try:
        line = parent.stdout.readline() if parent.stdout else ""
        assert line.strip().isdigit(), line
        child = int(line)
        assert stat(child) is not None
    finally:
        parent.send_signal(signal.SIGKILL)
        parent.wait(timeout_s)
    return child


def test_a_dead_or_recycled_parent_is_seen_as_gone() -> None:
    me = Parent.me()
    assert me.alive() and not Parent(me.pid, (me.start or 0) + 1).alive()  # a recycled pid
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    first = stat(child.pid)
    assert first is not None
    deadline = time.monotonic() + 30.0
    while (stat(child.pid) or (0, "Z"))[1] != "Z" and time.monotonic() < deadline:
        time.sleep(0.01)
    try:
        assert not Parent(child.pid, first[2]).alive()  # a zombie has ended
    finally:
        child.wait()
    assert not Parent(child.pid, first[2]).alive()


SPAWNING_PARENT = """
import functools, signal, subprocess, sys, time
from deploy.run.child import Parent, die_with_parent
# A launcher that itself ignores and blocks SIGTERM (both inherited across exec): the
# child must still get it when the launcher dies.
signal.signal(signal.SIGTERM, signal.SIG_IGN)
signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM})
p = subprocess.Popen(["sleep", "120"], preexec_fn=functools.partial(die_with_parent, Parent.me()))
print(p.pid, flush=True)
time.sleep(120)
"""


def test_a_launched_process_gets_sigterm_when_its_launcher_dies() -> None:
    child = _killed_parent(SPAWNING_PARENT)
    try:
        assert _ends_within(child, 10.0), "the child outlived its launcher"
    finally:
        if stat(child):
            os.kill(child, signal.SIGKILL)


FORKING_PARENT = """
import os
from deploy import lockstep
from deploy.scenarios import resolve, with_overrides
print(os.getpid(), flush=True)
lockstep.run_lockstep(with_overrides(resolve("paper-td0"), duration_s=120.0), split=True)
"""


def _forked_child(parent: int, timeout_s: float) -> int:
    """The first child of ``parent`` seen in /proc within ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for path in Path("/proc").glob("[0-9]*/stat"):
            got = stat(int(path.parent.name))
            if got is not None and got[0] == parent:
                return int(path.parent.name)
        time.sleep(0.05)
    raise AssertionError(f"process {parent} forked no child in {timeout_s:g} s")


def test_the_split_lockstep_child_stops_when_its_parent_dies() -> None:
    parent = subprocess.Popen(
        [sys.executable, "-c", FORKING_PARENT], cwd=ROOT, stdout=subprocess.PIPE, text=True
    )
    child = None
    try:
        pid = int(parent.stdout.readline()) if parent.stdout else 0
        child = _forked_child(pid, 60.0)
        time.sleep(1.0)  # both sides are ticking
        assert stat(child) is not None and parent.poll() is None
    finally:
        parent.send_signal(signal.SIGKILL)
        parent.wait(60)
    try:
        assert _ends_within(child, 20.0), "the lockstep master side outlived its parent"
    finally:
        if stat(child):
            os.kill(child, signal.SIGKILL)
