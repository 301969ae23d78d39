"""In-process, one-direction channel for lockstep runs, driven by a :class:`DelayModel`.

``send`` schedules each sample at ``t_send + delay``; ``release`` hands back every sample
released since the last call, as a station draining its subscriber each cycle gets
them; ``receive`` only the newest, as a newest-only subscriber (``RingChannel(1)``)
would. With the constant model of N periods, sending and then receiving at every tick
``k * period`` reproduces :class:`~common.delay_line.DelayLine` of N samples exactly.
"""

from __future__ import annotations

import heapq
from typing import Any, Generic, TypeVar

import numpy as np

from channel.models import DelayModel

T = TypeVar("T")


class Link(Generic[T]):
    """Delayed, lossy link from one station to the other, read in full or newest-only.

    Counters: ``sent``, ``lost``, ``delivered`` (released to the reader),
    ``superseded`` (released but overwritten by a newer one before :meth:`receive`),
    ``reordered`` (arrived with a lower seq than an earlier arrival) and
    ``log_dropped`` (samples past the log capacity, not logged).
    """

    def __init__(self, model: DelayModel, log_capacity: int = 1_000_000) -> None:
        if log_capacity < 0:
            raise ValueError(f"log_capacity must be >= 0, got {log_capacity!r}")
        self.model = model
        self.sent = 0
        self.lost = 0
        self.delivered = 0
        self.superseded = 0
        self.reordered = 0
        self.log_dropped = 0
        # Entries are (release_ns, send_index, seq, msg): the send index breaks ties so
        # equal release times come out in send order and messages are never compared.
        self._heap: list[tuple[int, int, int, Any]] = []
        self._last_release_ns = -(2**63)
        self._max_seq_arrived = -1
        # Filled now so that every page is faulted in at start-up, not in the loop.
        self._log_seq = np.full(log_capacity, -1, dtype=np.int64)
        self._log_t_send_ns = np.full(log_capacity, -1, dtype=np.int64)
        self._log_delay_ns = np.full(log_capacity, -1, dtype=np.int64)
        self._log_n = 0

    @property
    def pending(self) -> int:
        """Samples scheduled but not yet released."""
        return len(self._heap)

    def send(self, t_ns: int, msg: T, seq: int | None = None) -> None:
        """Hand ``msg`` to the link at time ``t_ns``; ``seq`` defaults to ``msg.seq``."""
        if seq is None:
            seq = msg.seq  # type: ignore[attr-defined]
        delay_ns = self.model.next_delay_ns()
        n = self._log_n
        if n < self._log_seq.shape[0]:
            self._log_seq[n] = seq
            self._log_t_send_ns[n] = t_ns
            self._log_delay_ns[n] = -1 if delay_ns is None else delay_ns
            self._log_n = n + 1
        else:
            self.log_dropped += 1
        index = self.sent
        self.sent = index + 1
        if delay_ns is None:
            self.lost += 1
            return
        release_ns = t_ns + delay_ns
        if not self.model.reorder:
            # A FIFO network: a sample never overtakes the one sent before it.
            if release_ns < self._last_release_ns:
                release_ns = self._last_release_ns
            self._last_release_ns = release_ns
        heapq.heappush(self._heap, (release_ns, index, seq, msg))

    def receive(self, t_ns: int) -> T | None:
        """Newest message released at or before ``t_ns``, or ``None`` if none since last call.

        What a newest-only subscriber (``RingChannel(1)``) holds; the older ones released
        since the last call are counted as superseded.
        """
        released = self._pop_released(t_ns)
        if not released:
            return None
        self.delivered += 1
        self.superseded += len(released) - 1
        return released[-1]

    def release(self, t_ns: int) -> list[T] | tuple[()]:
        """Every message released at or before ``t_ns`` since the last call, in release order.

        What a loop draining a deep ``RingChannel`` every cycle receives.
        """
        released = self._pop_released(t_ns)
        self.delivered += len(released)
        return released

    def _pop_released(self, t_ns: int) -> list[T] | tuple[()]:
        heap = self._heap
        if not heap or heap[0][0] > t_ns:
            return ()
        out: list[Any] = []
        while heap and heap[0][0] <= t_ns:
            _, _, seq, msg = heapq.heappop(heap)
            out.append(msg)
            if seq < self._max_seq_arrived:
                self.reordered += 1
            else:
                self._max_seq_arrived = seq
        return out

    def log_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Copies of the per-sample log: ``(seq, t_send_ns, delay_ns)``, -1 delay = lost."""
        n = self._log_n
        return (
            self._log_seq[:n].copy(),
            self._log_t_send_ns[:n].copy(),
            self._log_delay_ns[:n].copy(),
        )
