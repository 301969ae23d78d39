"""The real-time relay: holds every sample for its model delay, then publishes it.

No Python runs on Zenoh's threads: each direction's subscriber is a Zenoh ring
(``RingChannel``, :data:`RING_DEPTH` samples, the oldest dropped when full) that Zenoh
fills in Rust without the GIL, so the sockets are read at the network's pace however
busy the interpreter is. The channel's own timer (:class:`RelayLoop`) drains both rings
every pass, at least every ``poll_us``: each sample is admitted (a token bucket, before
its payload is copied), stamped (``perf_counter_ns``), validated (bad ones are counted,
never forwarded) and handed to the same :class:`~channel.link.DelayScheduler` as
lockstep, on the wall clock: it draws the delay from the
:class:`~channel.models.DelayModel` and holds the sample until ``t_in + delay`` (order
kept unless the link reorders); the loop then publishes it unchanged to the other
station's incoming key, spinning the last ``spin_us`` before a due release.

A late sample is a lost sample. Each sample's lag from its sender's stamp to the
channel (``t_in - t_send``, on the shared grid) is measured against the smallest seen,
which absorbs the network's own delay and the grids' offset between hosts; a sample
whose extra lag on arrival, plus its lateness at release, exceeds ``late_ns`` (the
scenario's ``[safety] max_lateness_s``) is dropped and counted (``late``), never relayed
late. Every sample's ``(seq, t_in, t_out)`` is logged (NaN ``t_out``: not relayed). The
process around it (keys, start announcement, output) is :mod:`deploy.channel_process`.
"""

from __future__ import annotations

import resource
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np

from channel.link import DelayScheduler
from channel.models import make_delay_model
from common.bounded import LogHistogram, fold_ring, percentiles
from common.config import ScenarioConfig
from common.errors import DecodeError
from common.runner import process_cpu

LOG_COLUMNS = ("seq", "t_in_s", "t_out_s", "delay_s")
"""Per-sample log of one direction: times relative to the grid origin, NaN t_out = lost.

Rows come in the order of their events: a relayed sample is logged at its release, a
dropped one when it is dropped, so one dropped late on arrival comes ahead of earlier
samples still held. Relayed rows are in ``seq`` order (unless the link reorders)."""


RING_DEPTH = 128
"""Samples Zenoh's ring holds for one direction between two drains (the oldest go
first): 128 ms of one station's stream, so a stalled channel loses none until it is
past its time anyway."""
QUEUE_DEPTH = 256
"""Admitted arrivals one direction holds between two service passes; the oldest go first."""
PER_PASS = 64
"""Arrivals one direction admits per service pass: a flood never makes a pass long."""
RATE_PER_PERIOD = 2.0
"""Samples a direction admits, sustained, per loop period: twice the stations' rate."""
BURST = 100
"""Tokens saved: the backlog of a 100 ms transport stall at the loop rate passes whole."""
MAX_SEQ_JUMP = 1000
"""A seq this far ahead of the last one forwarded is suspicious until confirmed."""
ADOPT_AFTER = 10
"""Samples in sequence that confirm a jump ahead (a peer back after a long loss)."""


class Admission:
    """What a direction lets in: a token bucket on arrivals, and a watch on seq jumps.

    ``admit(t_in)`` spends a token (``rate_hz`` a second, at most ``burst`` saved): a flood
    is cut before it is even decoded. ``in_sequence(seq)`` refuses a seq more than
    :data:`MAX_SEQ_JUMP` ahead of the last one forwarded, until :data:`ADOPT_AFTER`
    samples in sequence confirm the new numbering, so that a stream stamped far ahead
    cannot make the stations drop the real one as stale. Going back (a restarted peer,
    or reordering) is left to the stations' playout buffers.
    """

    __slots__ = ("rate_per_ns", "burst", "tokens", "t_last", "last_seq", "candidate", "confirmed")

    def __init__(self, rate_hz: float, burst: int) -> None:
        self.rate_per_ns = rate_hz * 1e-9
        self.burst = float(burst)
        self.tokens = float(burst)
        self.t_last: int | None = None
        self.last_seq = -1
        self.candidate = -1
        self.confirmed = 0

    def admit(self, t_in: int) -> bool:
        """Whether an arrival at ``t_in`` (ns) gets a token."""
        if self.t_last is not None:
            self.tokens = min(self.burst, self.tokens + (t_in - self.t_last) * self.rate_per_ns)
        self.t_last = t_in
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False

    def in_sequence(self, seq: int) -> bool:
        """Whether a decoded sample numbered ``seq`` may be forwarded."""
        if self.last_seq < 0 or seq <= self.last_seq + MAX_SEQ_JUMP:
            self.last_seq = max(self.last_seq, seq)
            return True
        if 0 < seq - self.candidate <= ADOPT_AFTER:
            self.confirmed += 1
        else:
            self.confirmed = 1
        self.candidate = seq
        if self.confirmed >= ADOPT_AFTER:
            self.last_seq = seq
            return True
        return False


DROPPED = ("overflowed", "rate_limited", "rejected", "suspicious", "future", "late", "lost")
"""The :attr:`Direction.counts` of samples taken and not relayed: with ``relayed``, they
add up to ``received``."""


class Direction:
    """One direction of the relay: arrival queue, validation, publishing, log and counters.

    When a sample leaves is its :class:`~channel.link.DelayScheduler`'s business
    (``scheduler``), run on ``clock`` (``time.perf_counter_ns`` unless injected; it
    stamps the arrivals too); what comes in, its :class:`Admission`'s. Counters
    (``counts``): ``received`` (arrivals), ``overflowed`` (dropped from a full queue),
    ``rate_limited`` (over the admission rate), ``rejected`` (failed validation),
    ``suspicious`` (a seq jump not confirmed), ``future`` (stamped after it arrived by
    more than ``late_ns``), ``late`` (past its time: see the module docstring), ``lost``
    (dropped by the model), ``relayed`` (published), ``reordered`` (published with a
    lower seq than one before) and ``log_dropped`` (samples past the log capacity, not
    logged). Only relayed samples are published. ``source``: the Zenoh subscriber (a
    ring) that :meth:`drain` empties, once the process has declared it.
    """

    def __init__(
        self, name: str, config: ScenarioConfig, decode: Any, capacity: int, ring: bool = False
    ) -> None:
        link = getattr(config.channel, name)
        self.name = name
        self.period_s = config.period_s
        self.model = make_delay_model(link, config.period_s, config.channel.seed, name)
        # Items held: (seq, t_in, buf, lag beyond the smallest on arrival).
        self.scheduler: DelayScheduler[tuple[int, int, bytes, int]] = DelayScheduler(self.model)
        self.decode = decode
        self.clock: Callable[[], int] = time.perf_counter_ns
        self.arrivals: deque[tuple[int, bytes]] = deque(maxlen=QUEUE_DEPTH)
        self.admission = Admission(RATE_PER_PERIOD / config.period_s, BURST)
        self.late_ns = round(config.safety.max_lateness_s * 1e9)
        self.lag_floor_ns: int | None = None  # smallest t_in - t_send seen (grid ns)
        self.overflowed = 0
        self.rate_limited = 0
        self.suspicious = 0
        self.future = 0
        self.late = 0
        self.log = np.full((capacity, 4), np.nan)
        # ``ring``: the log is a ring that the log writer drains (real time, any length);
        # the measured delays are then folded into a histogram as the ring fills.
        self.ring = ring
        self.delay_hist = LogHistogram()
        self._folded = 0
        self.n_log = 0
        self.n_log_cell: np.ndarray | None = None  # shared copy of n_log (live telemetry)
        self.received = 0
        self.rejected = 0
        self.relayed = 0
        self.log_dropped = 0
        self.pub: Any = None
        self.source: Any = None

    @property
    def counts(self) -> dict[str, int]:
        """The counters, in summary order (see the class docstring)."""
        sched = self.scheduler
        return {
            "received": self.received,
            "overflowed": self.overflowed,
            "rate_limited": self.rate_limited,
            "rejected": self.rejected,
            "suspicious": self.suspicious,
            "future": self.future,
            "late": self.late,
            "lost": sched.lost,
            "relayed": self.relayed,
            "reordered": sched.reordered,
            "log_dropped": self.log_dropped,
        }

    def drain(self) -> int:
        """Take every sample waiting in the subscriber's ring (:meth:`on_sample` each).

        At most twice the ring's depth a pass: a flood refilling the ring as fast as it is
        read never keeps the loop here. Returns the number taken.
        """
        source, n = self.source, 0
        if source is None:
            return 0
        take = source.try_recv
        while n < 2 * RING_DEPTH:
            sample = take()
            if sample is None:
                break
            self.on_sample(sample)
            n += 1
        return n

    def on_sample(self, sample: Any) -> None:
        """A sample taken from the ring: admit, stamp and queue it; never blocks.

        The rate limit is applied here, before the payload is even copied: a flood costs
        the channel a clock read and a counter per sample.
        """
        self.received += 1
        t_in = self.clock()
        if not self.admission.admit(t_in):
            self.rate_limited += 1
            return
        arrivals = self.arrivals
        if len(arrivals) == QUEUE_DEPTH:
            self.overflowed += 1  # the append below pushes the oldest out
        arrivals.append((t_in, sample.payload.to_bytes()))

    def share_log(self, log: np.ndarray, n_log_cell: np.ndarray) -> None:
        """Log into ``log`` (same shape, NaN-filled, e.g. shared) and mirror ``n_log``."""
        if log.shape != self.log.shape or self.n_log:
            raise ValueError("share_log: shape mismatch or log already in use")
        self.log = log
        self.n_log_cell = n_log_cell

    def next_release_ns(self) -> int | None:
        """Release time of the earliest held sample, if any."""
        return self.scheduler.next_release_ns()

    def _log(self, seq: int, t_in: int, t_out: int | None, origin: int) -> None:
        n, cap = self.n_log, self.log.shape[0]
        if n >= cap and not self.ring:
            self.log_dropped += 1
            return
        row = self.log[n % cap]
        row[0] = seq
        row[1] = (t_in - origin) * 1e-9
        if t_out is not None:
            row[2] = (t_out - origin) * 1e-9
            row[3] = (t_out - t_in) * 1e-9
        elif self.ring:
            row[2] = row[3] = np.nan  # the slot held an older row
        self.n_log = n + 1
        if self.ring and self.n_log - self._folded >= cap // 2:
            self._fold()
        if self.n_log_cell is not None:
            self.n_log_cell[0] = n + 1

    def service(self, origin: int) -> bool:
        """Take up to :data:`PER_PASS` admitted arrivals, publish every sample that is due.

        Returns whether arrivals are still waiting (the loop then comes back at once).
        """
        arrivals, sched, decode = self.arrivals, self.scheduler, self.decode
        admission, late_ns = self.admission, self.late_ns
        for _ in range(min(len(arrivals), PER_PASS)):
            t_in, buf = arrivals.popleft()
            try:
                msg = decode(buf)
            except DecodeError:
                self.rejected += 1
                continue
            seq = msg.seq
            if not admission.in_sequence(seq):
                self.suspicious += 1
                continue
            lag = t_in - origin - msg.t_send_ns
            if lag < -late_ns:  # stamped after it came: a lying clock must not set the floor
                self.future += 1
                continue
            floor = self.lag_floor_ns
            if floor is None or lag < floor:
                self.lag_floor_ns = floor = lag
            extra = lag - floor  # queued on its way here: a socket, a starved channel
            if extra > late_ns:
                self.late += 1
                self._log(seq, t_in, None, origin)
                continue
            if sched.schedule(t_in, seq, (seq, t_in, buf, extra)) is None:
                self._log(seq, t_in, None, origin)
        if len(sched):
            self._publish_due(origin)
        return bool(arrivals)

    def _publish_due(self, origin: int) -> None:
        """Publish every held sample whose release time has come, logging each; drop
        (``late``) one whose lag on arrival plus its lateness now exceeds ``late_ns``."""
        clock, pub, sched, late_ns = self.clock, self.pub, self.scheduler, self.late_ns
        # The clock is read per sample: before each release (in drain) and after its put.
        for release_ns, now, (seq, t_in, buf, extra) in sched.drain(clock):
            if extra + now - release_ns > late_ns:
                self.late += 1
                self._log(seq, t_in, None, origin)
                continue
            pub.put(buf)
            t_out = clock()
            self.relayed += 1
            self._log(seq, t_in, t_out, origin)

    def _fold(self) -> None:
        """The delays logged since the last fold, into the histogram (s)."""
        self._folded = fold_ring(self.delay_hist, self.log[:, 3], self._folded, self.n_log)

    def summary(self) -> dict[str, Any]:
        """Measured added delay (ms) against the configured one, plus counters."""
        meas: dict[str, Any] = {"p50": None, "p99": None, "max": None, "min": None}
        if self.ring:
            self._fold()
            h = self.delay_hist
            if h.n:
                got = percentiles(h, 1e3)
                meas = {"p50": got["p50"], "p99": got["p99"], "max": got["max"], "min": h.min * 1e3}
            d = np.zeros(0)
        else:
            d = self.log[: self.n_log, 3]
            d = d[np.isfinite(d)] * 1e3
        if d.size:
            p = np.percentile(d, [50, 99])
            meas = {
                "p50": float(p[0]),
                "p99": float(p[1]),
                "max": float(d.max()),
                "min": float(d.min()),
            }
        return {
            "model": self.model.kind,
            "configured_delay_ms": self.model.nominal_delay_s * 1e3,
            "configured_jitter_ms": self.model.jitter_s * 1e3,
            "drawn_delay_ms": None
            if self.model.drawn_delay_s is None
            else self.model.drawn_delay_s * 1e3,
            "measured_delay_ms": meas,
            **self.counts,
        }


class RelayLoop:
    """The channel's own timer: drains the rings, releases what is due, sleeps between.

    Every pass drains both directions' rings and services them; it then sleeps until
    the next due release or ``poll_us``, whichever comes first, and spins the last
    ``spin_us`` before a due release, so that a sample leaves within a few tens of
    microseconds of its release time. A sample waits at most ``poll_us`` in its ring
    (plus what the host's scheduler adds). ``housekeeping`` (the start announcements,
    the overload notice) runs every pass.
    """

    def __init__(
        self,
        directions: tuple[Direction, ...],
        origin_ns: int,
        *,
        spin_us: float = 60.0,
        poll_us: float = 250.0,
        housekeeping: Any = None,
        capacity: int = 16_384,
    ) -> None:
        if not poll_us > 0:
            raise ValueError(f"poll_us must be > 0, got {poll_us!r}")
        self.directions = directions
        self.origin_ns = origin_ns
        self.spin_ns = round(spin_us * 1e3)
        self.poll_ns = round(poll_us * 1e3)
        self.housekeeping = housekeeping
        # A ring of the last passes' durations, folded into a histogram as it fills.
        self._step = np.zeros(capacity, dtype=np.int64)
        self.step_hist = LogHistogram()
        self._folded = 0
        self.cycles = 0
        self.wall_s = 0.0
        self.cpu: dict[str, float] | None = None  # the process's CPU over the run

    def run(self, should_stop: Any) -> int:
        """Relay until ``should_stop()``; returns the number of service passes."""
        clock, sleep, spin, poll = time.perf_counter_ns, time.sleep, self.spin_ns, self.poll_ns
        steps, cap, n = self._step, self._step.shape[0], 0
        dirs, origin = self.directions, self.origin_ns
        t_wall, cpu0 = time.perf_counter(), resource.getrusage(resource.RUSAGE_SELF)
        while not should_stop():
            t0 = clock()
            if self.housekeeping is not None:
                self.housekeeping()
            pending = False
            for d in dirs:
                d.drain()
                pending = d.service(origin) or pending
            steps[n % cap] = clock() - t0
            n += 1
            if n - self._folded >= cap // 2:
                self._folded = fold_ring(self.step_hist, steps, self._folded, n)
            if pending:  # a burst is being admitted a slice at a time: no wait in between
                continue
            due = [t for t in (d.next_release_ns() for d in dirs) if t is not None]
            now = clock()
            target = min([now + poll, *due])
            if target - now > spin:
                sleep((target - now - spin) * 1e-9)
            if due and target == min(due):
                while clock() < target:
                    pass
        self.cycles = n
        self._folded = fold_ring(self.step_hist, steps, self._folded, n)
        self.wall_s = time.perf_counter() - t_wall
        self.cpu = process_cpu(cpu0, self.wall_s)
        return n

    def timing_summary(self) -> dict[str, Any]:
        """Service passes and their duration (us), and whether the channel kept up: a
        sample it dropped as late means it (or the host) could not."""
        p = percentiles(self.step_hist, 1e-3)
        late = sum(d.late for d in self.directions)
        said = f"overloaded: {late} samples dropped as late" if late else None
        return {
            "cycles": self.cycles,
            "wall_s": self.wall_s,
            "cpu": self.cpu,
            "mode": "polled",
            "poll_us": self.poll_ns * 1e-3,
            "step_us": {"p50": p["p50"], "p99": p["p99"], "max": p["max"]},
            "overload": {"overloaded": bool(late), "late": late, "said": said},
        }
