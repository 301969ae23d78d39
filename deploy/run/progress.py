"""Progress shown on long work."""

from __future__ import annotations

import math
import sys
import time

OPEN_EVERY_S = 60.0
"""In logs, how often a run with no end prints its progress."""


class Progress:
    """A one-line progress bar on stderr: time done, share done, speed against real time.

    On a terminal the line redraws in place; in logs and CI it prints once per 10 %.
    """

    def __init__(self, label: str, unit: str = "simulated", stream=sys.stderr) -> None:
        self.label = label
        self.unit = unit
        self.stream = stream
        self.tty = stream.isatty()
        self.t0 = time.perf_counter()
        self._last_decile = -1

    def __call__(self, done_s: float, total_s: float) -> None:
        """Report ``done_s`` of ``total_s`` seconds (inf: a run until stopped)."""
        if math.isinf(total_s):
            self._open(done_s)
            return
        share = done_s / total_s if total_s > 0 else 1.0
        wall = max(time.perf_counter() - self.t0, 1e-9)
        line = (
            f"{self.label} [{'#' * int(30 * share):<30}] {done_s:7.1f}/{total_s:.1f} s "
            f"{self.unit}, {done_s / wall:5.1f}x real time"
        )
        if self.tty:
            self.stream.write("\r" + line + ("\n" if share >= 1.0 else ""))
            self.stream.flush()
        elif int(share * 10) != self._last_decile:  # logs and CI: one line per 10 %
            self._last_decile = int(share * 10)
            self.stream.write(line + "\n")

    def _open(self, done_s: float) -> None:
        """A run with no end: time done, on a terminal in place, in logs once a minute."""
        line = f"{self.label} {done_s:9.1f} s {self.unit} (until Ctrl-C or SIGTERM)"
        if self.tty:
            self.stream.write("\r" + line)
            self.stream.flush()
        elif int(done_s // OPEN_EVERY_S) != self._last_decile:
            self._last_decile = int(done_s // OPEN_EVERY_S)
            self.stream.write(line + "\n")
