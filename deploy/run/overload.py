"""Saying that a host is too slow for its loops: on stderr within a second, in summaries.

A loop that cannot keep its period stays safe (a late sample is a lost sample: the
stations' playout buffers and the channel drop what is past its time, and the watchdog
holds the slave), but its user must hear of it, and what to do about it. The runner
judges each second (:class:`common.runner.OverloadMonitor`); the channel counts the
samples it dropped as late. This module turns either into words.
"""

from __future__ import annotations

import sys
from typing import Any

REPEAT_EVERY_S = 10.0
"""After the first notice, at most one line per this many seconds of the run."""

HINT = (
    "too little CPU for these loops on this host: run fewer processes here (close the "
    "viewer, no other pair), put the stations on two hosts (deploy/two_hosts.sh), or "
    "use a longer period if the scenario allows one"
)


class OverloadNotice:
    """``on_overload`` of a station's runner: one line on stderr, then one per 10 s."""

    def __init__(self, role: str, period_s: float, quiet: bool = False) -> None:
        self.role = role
        self.period_ms = period_s * 1e3
        self.quiet = quiet
        self.next_s = float("-inf")
        self.seconds = 0

    def __call__(self, figures: dict[str, Any]) -> None:
        """An overloaded second ended at grid time ``figures["t_s"]``."""
        self.seconds += 1
        if self.quiet or figures["t_s"] < self.next_s:
            return
        self.next_s = figures["t_s"] + REPEAT_EVERY_S
        print(
            f"[{self.role}] overloaded at t = {figures['t_s']:.1f} s: "
            f"{figures['slow']} of {figures['ticks']} ticks over "
            f"{0.8 * self.period_ms:g} ms, {figures['late']} late "
            f"({self.seconds} s so far); the loop stays safe, samples past their time "
            "are dropped",
            file=sys.stderr,
            flush=True,
        )


class LateNotice:
    """The channel's housekeeping: a line when a second brought samples dropped as late."""

    def __init__(self, quiet: bool = False) -> None:
        self.quiet = quiet
        self.seen = 0
        self.next_ns = 0
        self.next_say_ns = 0
        self.seconds = 0

    def check(self, now_ns: int, origin_ns: int, late: int) -> None:
        """Called every pass; looks once a second at the late count (``late``: so far)."""
        if now_ns < self.next_ns:
            return
        self.next_ns = now_ns + 1_000_000_000
        new, self.seen = late - self.seen, late
        if new <= 0:
            return
        self.seconds += 1
        if self.quiet or now_ns < self.next_say_ns:
            return
        self.next_say_ns = now_ns + round(REPEAT_EVERY_S * 1e9)
        print(
            f"[channel] overloaded at t = {(now_ns - origin_ns) * 1e-9:.1f} s: {new} samples "
            f"dropped as late in the last second ({late} so far)",
            file=sys.stderr,
            flush=True,
        )


def overloaded_processes(timing: dict[str, Any]) -> dict[str, str]:
    """Role -> what it said, for every process of a run that could not keep up
    (``timing``: each process's timing summary, with its ``overload`` block)."""
    out = {}
    for role, t in timing.items():
        said = ((t or {}).get("overload") or {}).get("said")
        if said:
            out[role] = said
    return out
