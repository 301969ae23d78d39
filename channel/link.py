"""The channel's scheduler, and the in-process, one-direction link for lockstep runs.

:class:`DelayScheduler` is the one place where a sample's fate is decided: it draws the
sample's delay from a :class:`DelayModel`, keeps the link FIFO unless the model
reorders, holds the sample until its release time and counts what it sent, lost and
released out of order. The lockstep :class:`Link` drives it on simulated time, the
real-time relay (:class:`channel.relay.Direction`) on the wall clock, so that a seed
gives the same releases in both.

``Link.send`` schedules each sample at ``t_send + delay``; ``release`` hands back every
sample released since the last call, as a station draining its subscriber each cycle
gets them (``arrivals``: the same, as a station side's inbound end); ``receive`` only the
newest, as a newest-only subscriber (``RingChannel(1)``)
would. With the constant model of N periods, sending and then receiving at every tick
``k * period`` reproduces :class:`~tests.tools.delay_line.DelayLine` of N samples exactly.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from heapq import heappop, heappush
from typing import Any, Generic, TypeVar

import numpy as np

from channel.models import DelayModel

T = TypeVar("T")


class DelayScheduler(Generic[T]):
    """Holds each sample for its model delay and releases the due ones in order.

    :meth:`schedule` draws the sample's delay (``None``: lost) and, unless
    ``model.reorder``, clamps its release to no earlier than the previous sample's (a
    FIFO network: a sample never overtakes the one sent before it). :meth:`pop_due`
    (at one time: lockstep) and :meth:`drain` (against a live clock: the relay) release
    the held samples whose release time has come, earliest first, equal times in send
    order.

    Counters: ``sent`` (scheduled, lost ones included), ``lost`` and ``reordered``
    (released with a lower seq than one released before it).
    """

    __slots__ = ("model", "sent", "lost", "reordered", "_heap", "_last_release_ns", "_max_seq")

    def __init__(self, model: DelayModel) -> None:
        self.model = model
        self.sent = 0
        self.lost = 0
        self.reordered = 0
        # Entries are (release_ns, send_index, seq, item): the send index breaks ties so
        # equal release times come out in send order and items are never compared.
        self._heap: list[tuple[int, int, int, Any]] = []
        self._last_release_ns = -(2**63)
        self._max_seq = -1

    def __len__(self) -> int:
        """Samples scheduled but not yet released."""
        return len(self._heap)

    def schedule(self, t_ns: int, seq: int, item: T) -> int | None:
        """Take ``item`` (number ``seq``) at ``t_ns``; returns its delay, ``None`` = lost."""
        model = self.model
        delay_ns = model.next_delay_ns()
        index = self.sent
        self.sent = index + 1
        if delay_ns is None:
            self.lost += 1
            return None
        release_ns = t_ns + delay_ns
        if not model.reorder:
            if release_ns < self._last_release_ns:
                release_ns = self._last_release_ns
            self._last_release_ns = release_ns
        heappush(self._heap, (release_ns, index, seq, item))
        return delay_ns

    def next_release_ns(self) -> int | None:
        """Release time of the earliest held sample, if any."""
        heap = self._heap
        return heap[0][0] if heap else None

    def pop_due(self, t_ns: int) -> list[T] | tuple[()]:
        """Every held item due at or before ``t_ns``, in release order (``()`` if none)."""
        heap = self._heap
        if not heap or heap[0][0] > t_ns:
            return ()
        out: list[Any] = []
        while heap and heap[0][0] <= t_ns:
            _, _, seq, item = heappop(heap)
            out.append(item)
            if seq < self._max_seq:
                self.reordered += 1
            else:
                self._max_seq = seq
        return out

    def drain(self, clock: Callable[[], int]) -> Iterator[tuple[int, int, T]]:
        """Yield ``(release_ns, now_ns, item)`` one by one while the earliest is due at
        ``now_ns = clock()``.

        The clock is read again before each item, after the caller has handled the one
        before, so an item that falls due meanwhile leaves in the same pass; it is not
        read at all while nothing is held. Counts as :meth:`pop_due`, of which this is
        the live-clock form; the release time and the reading tell the caller how late
        the item is.
        """
        heap = self._heap
        while heap:
            now_ns = clock()
            if heap[0][0] > now_ns:
                return
            release_ns, _, seq, item = heappop(heap)
            if seq < self._max_seq:
                self.reordered += 1
            else:
                self._max_seq = seq
            yield release_ns, now_ns, item


class Link(Generic[T]):
    """Delayed, lossy link from one station to the other, read in full or newest-only.

    Its :class:`DelayScheduler` (``scheduler``) decides each sample's release. Counters:
    ``sent``, ``lost``, ``delivered`` (released to the reader), ``superseded`` (released
    but overwritten by a newer one before :meth:`receive`), ``reordered`` (arrived with a
    lower seq than an earlier arrival) and ``log_dropped`` (samples past the log
    capacity, not logged).
    """

    def __init__(self, model: DelayModel, log_capacity: int = 1_000_000) -> None:
        if log_capacity < 0:
            raise ValueError(f"log_capacity must be >= 0, got {log_capacity!r}")
        self.model = model
        self.scheduler: DelayScheduler[T] = DelayScheduler(model)
        # Bound once: send and release run every tick of the lockstep loop.
        self._schedule = self.scheduler.schedule
        self._pop_due = self.scheduler.pop_due
        self.delivered = 0
        self.superseded = 0
        self.log_dropped = 0
        # Filled now so that every page is faulted in at start-up, not in the loop.
        self._log_seq = np.full(log_capacity, -1, dtype=np.int64)
        self._log_t_send_ns = np.full(log_capacity, -1, dtype=np.int64)
        self._log_delay_ns = np.full(log_capacity, -1, dtype=np.int64)
        self._log_capacity = log_capacity
        self._log_n = 0

    @property
    def sent(self) -> int:
        """Samples handed to the link, lost ones included."""
        return self.scheduler.sent

    @property
    def lost(self) -> int:
        """Samples the model dropped."""
        return self.scheduler.lost

    @property
    def reordered(self) -> int:
        """Samples released with a lower seq than one released before."""
        return self.scheduler.reordered

    @property
    def pending(self) -> int:
        """Samples scheduled but not yet released."""
        return len(self.scheduler)

    def send(self, t_ns: int, msg: T, seq: int | None = None) -> None:
        """Hand ``msg`` to the link at time ``t_ns``; ``seq`` defaults to ``msg.seq``."""
        if seq is None:
            seq = msg.seq  # type: ignore[attr-defined]
        delay_ns = self._schedule(t_ns, seq, msg)
        n = self._log_n
        if n < self._log_capacity:
            self._log_seq[n] = seq
            self._log_t_send_ns[n] = t_ns
            self._log_delay_ns[n] = -1 if delay_ns is None else delay_ns
            self._log_n = n + 1
        else:
            self.log_dropped += 1

    def receive(self, t_ns: int) -> T | None:
        """Newest message released at or before ``t_ns``, or ``None`` if none since last call.

        What a newest-only subscriber (``RingChannel(1)``) holds; the older ones released
        since the last call are counted as superseded.
        """
        released = self._pop_due(t_ns)
        if not released:
            return None
        self.delivered += 1
        self.superseded += len(released) - 1
        return released[-1]

    def release(self, t_ns: int) -> list[T] | tuple[()]:
        """Every message released at or before ``t_ns`` since the last call, in release order.

        What a loop draining a deep ``RingChannel`` every cycle receives.
        """
        released = self._pop_due(t_ns)
        self.delivered += len(released)
        return released

    def arrivals(self, t_ns: int) -> list[tuple[int, T]] | tuple[tuple[int, T], ...]:
        """:meth:`release` as a station side's inbound end sees it: ``(t_ns, message)``.

        Each sample arrives on the tick that drains it (:class:`common.side.Inbound`).
        """
        released = self._pop_due(t_ns)
        if not released:
            return ()
        self.delivered += len(released)
        if len(released) == 1:  # the usual tick: no list to build
            return ((t_ns, released[0]),)
        return [(t_ns, msg) for msg in released]

    def log_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Copies of the per-sample log: ``(seq, t_send_ns, delay_ns)``, -1 delay = lost."""
        n = self._log_n
        return (
            self._log_seq[:n].copy(),
            self._log_t_send_ns[:n].copy(),
            self._log_delay_ns[:n].copy(),
        )
