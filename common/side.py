"""One station side, stepped once per tick by every driver: the tick written once.

A :class:`Side` owns what lies between a station's link ends: the playout buffer, the
node (station cycle + device) and the cycle log. Per tick it takes what its inbound link
end delivered, pushes it into the playout buffer, ticks the node with the sample due,
hands the node's sample to its outbound link end and logs the cycle. Lockstep (one
process or split), replay and the real-time station processes all call :meth:`Side.step`;
they differ only in their link ends and in who owns time (docs/ARCHITECTURE.md).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from typing import Any, Protocol

import numpy as np

from common.telemetry import CycleLog


class Inbound(Protocol):
    """A link end that delivers the peer's samples."""

    def arrivals(self, t_ns: int) -> Iterable[tuple[int, Any]]:
        """``(arrival_ns, message)`` for every sample that came since the last call."""
        ...


class Outbound(Protocol):
    """A link end that carries this side's samples to the peer."""

    def send(self, t_ns: int, msg: Any) -> None:
        """Hand over ``msg``, produced by the tick at ``t_ns``; never blocks."""
        ...


class Node(Protocol):
    """A station cycle with its device: ``tick`` once per period, ``record`` its row."""

    record: tuple[float, ...]

    def tick(self, t_ns: int, inbox: Any) -> Any:
        """One period at ``t_ns`` with the peer sample due (or None); the outgoing sample."""
        ...


class Playout(Protocol):
    """What a side needs of a playout buffer (:mod:`common.playout`)."""

    newest_seq: int
    hold_ns: int
    accepted: int

    def push(self, t_ns: int, msg: Any) -> bool:
        """Accept a sample that arrived at ``t_ns``; False when it is dropped."""
        ...

    def pop(self, t_ns: int) -> Any:
        """The sample due at ``t_ns``, or None."""
        ...


class Discard:
    """An outbound end that drops everything (replay: the peer is replayed from its log)."""

    def send(self, t_ns: int, msg: Any) -> None:
        """Drop ``msg``."""


class Side:
    """A station's node between its two link ends, with its playout buffer and logs.

    ``log_buffer``: optional float64 ``(n_cycles, len(columns))`` array to log into (shared
    memory, read by the live sender); ``committed_cell``: an int64 cell that gets the
    log's committed row count after each tick, for that reader; ``audit``: also log what
    the playout buffer knew at each tick (:meth:`delivery_table`), into ``audit_buffer``
    when given (int64 ``(n_cycles, 3)``, filled with -1, e.g. shared with the log writer).
    """

    def __init__(
        self,
        node: Node,
        columns: Sequence[str],
        n_cycles: int,
        inbound: Inbound,
        outbound: Outbound,
        playout: Playout,
        *,
        log_buffer: np.ndarray | None = None,
        committed_cell: np.ndarray | None = None,
        audit: bool = False,
        audit_buffer: np.ndarray | None = None,
        ring: bool = False,
    ) -> None:
        self.node = node
        self.inbound = inbound
        self.outbound = outbound
        self.playout = playout
        # ``ring``: the log and the audit are rings of ``n_cycles`` rows that a reader
        # drains (real time, any length); else the run's whole log (lockstep, replay).
        self.log = CycleLog(columns, n_cycles, buffer=log_buffer, ring=ring)
        self.committed_cell = committed_cell
        # Per tick (rows as the log's): newest seq accepted, count accepted, hold (ns).
        # Preallocated and faulted in now, not in the loop; only where asked for.
        self._audit: np.ndarray | None = None
        if audit:
            self._audit = (
                np.full((n_cycles, 3), -1, dtype=np.int64) if audit_buffer is None else audit_buffer
            )
            if self._audit.shape != (n_cycles, 3) or self._audit.dtype != np.int64:
                raise ValueError(f"audit_buffer must be int64 {(n_cycles, 3)}")

    def step(self, t_ns: int) -> Any:
        """One tick at ``t_ns``: receive, choose the due sample, tick, send, log."""
        playout = self.playout
        push = playout.push
        for arrival_ns, msg in self.inbound.arrivals(t_ns):
            push(arrival_ns, msg)
        log = self.log
        audit = self._audit
        if audit is not None:
            i = log.size % audit.shape[0] if log.ring else log.size
            if i < audit.shape[0]:
                audit[i] = (playout.newest_seq, playout.accepted, playout.hold_ns)
        node = self.node
        out = node.tick(t_ns, playout.pop(t_ns))
        self.outbound.send(t_ns, out)
        log.append(node.record)
        if self.committed_cell is not None:
            self.committed_cell[0] = log.committed
        return out

    def flush(self) -> None:
        """Commit the staged rows (a reader of ``log_buffer`` then sees every cycle)."""
        self.log.flush()
        if self.committed_cell is not None:
            self.committed_cell[0] = self.log.committed

    def table(self) -> dict[str, np.ndarray]:
        """The node's columns, one row per tick so far (views, no copy)."""
        return self.log.table()

    def delivery_table(self) -> dict[str, np.ndarray]:
        """Per tick, before choosing: newest seq accepted, count accepted, hold (ms).

        Only for a side made with ``audit=True``.
        """
        if self._audit is None:
            raise ValueError("this side keeps no delivery audit (audit=False)")
        rows = self._audit[: self.log.size]
        return {
            "rx_newest_seq": rows[:, 0].copy(),
            "rx_accepted": rows[:, 1].copy(),
            "playout_hold_ms": rows[:, 2] * 1e-6,
        }


STOP_EVERY = 100
"""Ticks between two calls of :func:`drive`'s ``stop``."""


def drive(
    sides: Sequence[Side],
    n_cycles: int,
    period_ns: int,
    progress: Any = None,
    stop: Callable[[int], bool] | None = None,
) -> int:
    """Step ``sides`` in order on ticks ``0 .. n_cycles - 1`` of a simulated clock.

    ``progress(k, n_cycles)``, when given, is called about 200 times over the run.
    ``stop(k)``, when given, is called after tick ``k`` every :data:`STOP_EVERY` ticks
    (every side has logged its row of tick ``k``); True ends the run there. Returns the
    number of ticks run (``n_cycles`` unless stopped).
    """
    every = max(1, n_cycles // 200)
    for k in range(n_cycles):
        t_ns = k * period_ns
        for side in sides:
            side.step(t_ns)
        if progress is not None and k % every == 0:
            progress(k, n_cycles)
        if stop is not None and k % STOP_EVERY == STOP_EVERY - 1 and stop(k):
            return k + 1
    return n_cycles
