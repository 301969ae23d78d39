"""Jitter (playout) buffer: a peer's samples delivered at a constant delay.

Over a real network the one-way delay varies by a period or more from sample to sample,
so a station that uses each sample on arrival sees some ticks with no new sample and
some with two. The paper's analysis assumes a constant delay, and the scheme is sensitive
to such irregular delivery: the master's acceleration estimate carries a period-2
component (the differentiator's discrete-time chattering) that the slave subtracts from
its own in x~''; a skipped or doubled sample flips their relative phase and so changes
what sign(I_q) integrates to (README, numerics). This buffer restores a constant delay,
the "virtual time delay" of Kosuge et al. (1996):

- every arrival measures its delay d = t_arrival - t_send on the shared tick grid;
- a sample is due ``hold`` after it was sent, hold = the smallest d seen plus
  ``max_extra_ns``; a sample later than that is due on arrival;
- each tick takes the newest due sample (older due ones are counted as superseded);
- a sample not sent after the last one pushed (reordered by the network, duplicated, or
  replayed by someone) is stale: dropped and counted, the newer one stays in force;
  the send time decides, so that a stream numbered ahead cannot push the real one out;
  a seq that goes back while the send time goes on, or a jump back by more than
  ``RESTART_SEQS``, means the peer restarted, and the buffer starts afresh;
- a sample stamped after it arrived (a clock or a sender that lies) is rejected and
  counted (``future``): it never lowers the hold;
- a sample older than the hold plus ``max_late_ns`` when it falls due is not used
  (counted ``late``): a backlog somewhere upstream (a socket, a starved channel) makes
  a station miss samples, exactly as a lost peer does, so that its watchdog sees
  it, instead of acting on commands seconds old while the stream looks steady.

While the jitter stays within ``max_extra_ns``, exactly one sample is due per tick, from
the first on. (A hold that instead grew to the largest delay seen would change once a
late sample came, and that one change of the slave's delivery phase, mid-run, moves its
free-motion tracking by tens of percent.) The stations still never know the channel's
delay: they measure what arrives. Pure and deterministic, like the station cycles; the
deque is bounded.
"""

from __future__ import annotations

from collections import deque
from typing import Generic, Protocol, TypeVar


class Stamped(Protocol):
    """What the buffer needs of a message."""

    seq: int
    t_send_ns: int


M = TypeVar("M", bound=Stamped)

RESTART_SEQS = 10_000


class PlayoutBuffer(Generic[M]):
    """Holds a peer's samples until they are due; one owner, one direction."""

    __slots__ = (
        "max_extra_ns",
        "hold_ns",
        "accepted",
        "future",
        "stale",
        "superseded",
        "overflowed",
        "late",
        "max_late_ns",
        "_last_seq",
        "_last_t_send_ns",
        "_min",
        "_q",
    )

    def __init__(
        self, max_extra_ns: int, capacity: int = 256, max_late_ns: int | None = None
    ) -> None:
        if max_extra_ns < 0:
            raise ValueError(f"max_extra_ns must be >= 0, got {max_extra_ns!r}")
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity!r}")
        if max_late_ns is not None and max_late_ns < 0:
            raise ValueError(f"max_late_ns must be >= 0 or None, got {max_late_ns!r}")
        self.max_extra_ns = max_extra_ns
        # None: no freshness bound (a test oracle); the stations always set one.
        self.max_late_ns = max_late_ns
        self._q: deque[M] = deque(maxlen=capacity)
        self.reset()

    def reset(self) -> None:
        """Forget every sample and every delay seen, and zero the counters."""
        self._forget()
        self.accepted = 0
        self.future = 0
        self.stale = 0
        self.superseded = 0
        self.overflowed = 0
        self.late = 0

    def push(self, t_ns: int, msg: M) -> bool:
        """A sample arrived at tick ``t_ns``; False if it was dropped (stale or future)."""
        d = t_ns - msg.t_send_ns
        if d < 0:
            self.future += 1
            return False
        if msg.t_send_ns > self._last_t_send_ns:  # later than any so far: fresh
            if msg.seq <= self._last_seq:  # numbered from the start again: a restart
                self._forget()
        elif msg.t_send_ns == self._last_t_send_ns and msg.seq > self._last_seq:
            pass  # sent in the same instant, numbered after: fresh
        elif msg.seq <= self._last_seq - RESTART_SEQS:  # restarted on another grid
            self._forget()
        else:  # not sent after the last one: reordered, duplicated, or replayed
            self.stale += 1
            return False
        self._last_seq = msg.seq
        self._last_t_send_ns = msg.t_send_ns
        self.accepted += 1
        if self._min is None or d < self._min:
            self._min = d
            self.hold_ns = d + self.max_extra_ns
        q = self._q
        if len(q) == q.maxlen:
            self.overflowed += 1
        q.append(msg)
        return True

    def pop(self, t_ns: int) -> M | None:
        """Newest sample due at ``t_ns`` and not yet taken, or ``None``.

        ``None`` too when the newest due sample is older than the hold plus
        ``max_late_ns`` (counted in ``late``): it is past its time, and a newer one is
        not due yet.
        """
        q = self._q
        due_before = t_ns - self.hold_ns
        newest = None
        while q and q[0].t_send_ns <= due_before:
            if newest is not None:
                self.superseded += 1
            newest = q.popleft()
        if newest is not None and self.max_late_ns is not None:
            if due_before - newest.t_send_ns > self.max_late_ns:
                self.late += 1
                return None
        return newest

    @property
    def newest_seq(self) -> int:
        """Seq of the newest sample accepted since the last restart; -1 before the first."""
        return self._last_seq

    def _forget(self) -> None:
        self._q.clear()
        self._last_seq = -1
        self._last_t_send_ns = -(2**63)
        self._min: int | None = None
        self.hold_ns = 0

    def __len__(self) -> int:
        return len(self._q)


def station_playout(max_extra_s: float, max_lateness_s: float) -> PlayoutBuffer:
    """The playout buffer every station uses: ``[playout] max_extra_s`` of jitter
    absorbed, samples older than the hold plus ``[safety] max_lateness_s`` not used."""
    return PlayoutBuffer(round(max_extra_s * 1e9), max_late_ns=round(max_lateness_s * 1e9))


class PassThrough(Generic[M]):
    """Hands each sample out on the tick it arrives: delivery was decided upstream.

    Replay's playout: the recorded run's buffer already chose the tick of every sample.
    """

    __slots__ = ("newest_seq", "hold_ns", "accepted", "_msg")

    def __init__(self) -> None:
        self.newest_seq = -1
        self.hold_ns = 0
        self.accepted = 0
        self._msg: M | None = None

    def push(self, t_ns: int, msg: M) -> bool:
        """Take ``msg``; it is handed out by the next :meth:`pop`."""
        self.newest_seq = msg.seq
        self.accepted += 1
        self._msg = msg
        return True

    def pop(self, t_ns: int) -> M | None:
        """The sample pushed since the last pop, or ``None``."""
        msg, self._msg = self._msg, None
        return msg
