"""Delivery audit: the rules a real-time run's own logs satisfy, whatever the scheduler did.

A VM stall changes *which* sample a station uses on a tick, never the rule by which it
chose: the playout buffer hands over the newest sample that has arrived and whose send
stamp is at least ``hold`` old (none, where that one is older than the hold plus the
station's ``max_lateness``). The station logs, every tick, the seq in force
(``rx_seq``), the newest seq it had accepted (``rx_newest_seq``) and the hold in force
(``playout_hold_ms``); the sender logs the stamp of every seq it sent (row n is seq n, at
its ``t``); the channel logs every sample it took in (``seq``, ``t_in_s``, ``t_out_s``:
NaN when its model lost it). From these the expected seq of every tick follows. A tick
that got no sample is explained by the logs (the due sample had not arrived yet, or the
station's own tick came late); that a sample never arrived is the channel's word (never
relayed, or lost by its model), never the station's own, so a station that loses
samples the channel relayed to it is caught.

A run of any length is audited in bounded memory (:func:`audit_delivery_stream`, the
logs read in chunks): a receiver tick needs the sender's stamps only from its own
``t - hold`` less ``max_lateness`` (anything older is past its time) to its ``t - hold``,
and of the relayed seqs older than that only the newest (still due while nothing newer
is). The channel must relay in order (it does unless its link model reorders).

One loss the logs cannot tell from a station's: a sample Zenoh dropped after the
channel's put (the control publishers drop when congested, by design). Every session
queues 16 control samples, the most Zenoh allows (:data:`common.transport.TX_QUEUE_BATCHES`;
Zenoh's default of 2 dropped them whenever its I/O thread was off the CPU for 2 ms, and
the audit then named a lapse no station made), so it now takes that thread kept off the
CPU for 16 ms, or not draining a burst of over 16 the channel puts after a long stall.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from common.bounded import Quantiles
from deploy.analysis.replay import arrival_rows

LOOKBACK_S = 1.0
"""Seconds of the sender's stamps :func:`audit_delivery_stream` keeps below the oldest
its current receiver chunk needs: a station whose hold rose (or whose clock went back)
by less than this is still audited exactly, chunked; by more, the stream cannot."""


def relayed_seqs(channel_log: Any) -> np.ndarray:
    """The seqs the channel published, in log order, from its relay log of one direction
    (a table with ``seq`` and ``t_out_s``; a row with NaN ``t_out_s`` was not relayed:
    lost by the model or dropped late; a sample the sender's Zenoh dropped never reached
    the log at all). A bare array is taken as the seqs relayed."""
    if isinstance(channel_log, Mapping):
        seq = np.asarray(channel_log["seq"])
        return seq[np.isfinite(np.asarray(channel_log["t_out_s"]))].astype(np.int64)
    return np.asarray(channel_log).astype(np.int64)


def _ns(t_s: np.ndarray, period_ns: int) -> np.ndarray:
    """Grid times in integer ns (the stamps are grid points: multiples of the period)."""
    return np.round(np.asarray(t_s) * 1e9 / period_ns).astype(np.int64) * period_ns


def due_seq(sender: dict, receiver: dict, relayed: Any, period_ns: int) -> np.ndarray:
    """Newest relayed seq sent at least ``hold`` before each receiver tick (-1: none).

    ``relayed``: the channel's relay log of this direction (:func:`relayed_seqs`). A
    sample the sender's Zenoh dropped under congestion (the control publishers drop, by
    design) never reached the channel, one its model lost never left it: neither is due
    anywhere.
    """
    relayed = relayed_seqs(relayed)
    t_send = _ns(np.asarray(sender["t"])[relayed], period_ns)
    t_rx = _ns(receiver["t"], period_ns)
    hold = np.round(np.asarray(receiver["playout_hold_ms"]) * 1e6).astype(np.int64)
    newest = np.asarray(receiver["rx_newest_seq"]).astype(np.int64)
    # Newest seq whose stamp is at least ``hold`` old at this tick (stamps increase).
    i = np.searchsorted(t_send, t_rx - hold, side="right") - 1
    due = np.where(i >= 0, relayed[np.maximum(i, 0)], -1)
    # Nothing arrived yet: hold is meaningless and nothing is due.
    return np.where(newest >= 0, due, -1)


def expected_rx_seq(
    sender: dict, receiver: dict, relayed: Any, period_ns: int, max_late_s: float | None = None
) -> np.ndarray:
    """Seq the playout rule puts in force at each of the receiver's ticks (-1: none yet).

    ``max_late_s``: the station's ``[safety] max_lateness_s`` (None: no bound); the newest
    due sample, when older than the hold plus that, is not used.
    """
    newest = np.asarray(receiver["rx_newest_seq"]).astype(np.int64)
    due = due_seq(sender, receiver, relayed, period_ns)
    take = np.minimum(newest, due)
    if max_late_s is not None:
        t_send = _ns(np.asarray(sender["t"])[np.maximum(take, 0)], period_ns)
        hold = np.round(np.asarray(receiver["playout_hold_ms"]) * 1e6).astype(np.int64)
        age = _ns(receiver["t"], period_ns) - hold - t_send
        take = np.where(age > round(max_late_s * 1e9), -1, take)
    return np.maximum.accumulate(take)


def audit_delivery(
    sender: dict,
    receiver: dict,
    channel_log: Any,
    period_ns: int,
    td_s: float,
    max_late_s: float | None = None,
) -> dict:
    """The playout rule on every tick of ``receiver``: what broke it, and what the run showed.

    ``channel_log``: the channel's relay log of the direction into ``receiver``
    (``channel_<direction>.parquet``: ``seq``, ``t_in_s``, ``t_out_s``): what it never
    relayed is not due; a bare array is taken as the seqs relayed. ``max_late_s``: the
    receiver's ``[safety] max_lateness_s``. Whole tables: :func:`audit_delivery_stream`
    of one chunk each.

    ``violations`` lists each broken guarantee (empty for a correct station):

    - never early: every sample is first used at least ``hold`` after it was sent, and
      never sooner than the configured delay ``td_s``; the hold only ever decreases;
    - never ahead of arrivals, never backwards;
    - exactly the sample the rule names, among those the channel relayed (a sample it
      never got or its model lost is not due): one it relayed and the station never
      used in its turn is a lapse of the station, whatever the station's own counts say.

    The rest are figures of the run (they depend on the scheduler: benchmarks print them).
    """
    if not isinstance(channel_log, Mapping):
        seq = np.asarray(channel_log)
        channel_log = {"seq": seq, "t_out_s": np.zeros(seq.shape)}
    return audit_delivery_stream(
        [sender], [receiver], [channel_log], period_ns, td_s, max_late_s, lookback_s=0.0
    )


def audit_delivery_stream(
    sender_chunks: Iterable[Mapping[str, np.ndarray]],
    receiver_chunks: Iterable[Mapping[str, np.ndarray]],
    channel_chunks: Iterable[Mapping[str, np.ndarray]],
    period_ns: int,
    td_s: float,
    max_late_s: float | None = None,
    *,
    lookback_s: float = LOOKBACK_S,
    held: dict[str, int] | None = None,
) -> dict:
    """:func:`audit_delivery` of a run of any length, its logs read in chunks.

    Each iterable yields the chunks of one log in row order, of any sizes (e.g.
    ``deploy.run.parts.iter_log``): the sender's ``t``; the receiver's ``t``, ``rx_seq``,
    ``rx_newest_seq``, ``playout_hold_ms``, ``rx_delay_s``; the channel's ``seq`` and
    ``t_out_s``. They are read lazily: the receiver a chunk at a time, the sender and
    the channel as far as that chunk's ticks need. What is held is a receiver chunk,
    the sender's stamps from the oldest that chunk may use (its smallest ``t - hold``,
    less ``max_late_s`` and ``lookback_s``) to its newest (plus the sender chunk read
    past it), the relayed seqs among them (plus a channel chunk), and the newest
    relayed seq older than that: never more for a longer run. ``held``, when given, is
    filled with the most sender stamps (``sender``) and relayed seqs (``relayed``) held
    at once. The result is :func:`audit_delivery`'s, to the bit.

    Raises ValueError where the logs break what the audit stands on: the channel
    relayed a seq lower than one before (a reordering link: the audit's rule assumes
    the link keeps order), or one the sender never sent; the sender's ``t`` went back;
    a tick needs stamps older than ``lookback_s`` below an earlier chunk's oldest (its
    hold rose that much: audit it with a larger ``lookback_s``).
    """
    sender = _SenderStamps(sender_chunks, period_ns)
    relayed = _RelayedSeqs(channel_chunks)
    checks = _Checks(td_s)
    late_ns = None if max_late_s is None else round(max_late_s * 1e9)
    lookback_ns = round(lookback_s * 1e9)
    for chunk in receiver_chunks:
        if len(chunk["t"]):
            due, take = _due_and_take(chunk, sender, relayed, late_ns, lookback_ns, checks.rows)
            checks.add(chunk, due, take)
    sender.drain()
    relayed.drain()
    if relayed.last is not None and relayed.last >= sender.rows:
        raise ValueError(
            f"the channel relayed seq {relayed.last}; the sender logged {sender.rows} rows"
        )
    if held is not None:
        held.update(sender=sender.peak, relayed=relayed.peak)
    return {
        "violations": checks.violations(),
        "ticks": checks.rows,
        "one_sample_share": checks.one / checks.advances if checks.advances else 0.0,
        "no_sample_ticks": checks.zero,
        "late_arrival_ticks": checks.late,
        "not_relayed": sender.rows - relayed.relayed,
        "lost_by_channel": relayed.rows - relayed.relayed,
        "delay_at_first_use_ms": checks.spread_ms(),
    }


class _SenderStamps:
    """The sender's stamps (grid ns) of seqs ``start`` to ``end - 1`` (row n is seq n),
    read from its chunks on demand; those below ``floor`` are dropped as they come."""

    def __init__(self, chunks: Iterable[Mapping[str, np.ndarray]], period_ns: int) -> None:
        self._chunks = iter(chunks)
        self.period_ns = period_ns
        self.start = 0
        self.stamps = np.empty(0, np.int64)
        self.rows = 0  # rows read so far
        self.floor: int | None = None
        self.first_ns: int | None = None  # stamp of seq 0
        self.last_ns: int | None = None  # stamp of the last row read
        self.done = False
        self.peak = 0

    @property
    def end(self) -> int:
        """One past the newest seq held (all rows read so far)."""
        return self.start + self.stamps.size

    def read_past(self, t_ns: float) -> None:
        """Read on until a row stamped after ``t_ns`` (or the log's end) is held."""
        while not self.done and (self.last_ns is None or self.last_ns <= t_ns):
            chunk = next(self._chunks, None)
            if chunk is None:
                self.done = True
            elif len(chunk["t"]):
                self._take(_ns(chunk["t"], self.period_ns))

    def _take(self, t: np.ndarray) -> None:
        back = np.diff(t) < 0
        if (self.last_ns is not None and t[0] < self.last_ns) or back.any():
            row = self.rows + (int(np.argmax(back)) + 1 if back.any() else 0)
            raise ValueError(f"the sender's t goes back at row {row}")
        if self.first_ns is None:
            self.first_ns = int(t[0])
        self.last_ns = int(t[-1])
        self.rows += t.size
        self.stamps = np.concatenate((self.stamps, t))
        self.peak = max(self.peak, self.stamps.size)
        self.trim(self.floor)

    def trim(self, floor_ns: int | None) -> None:
        """Drop the stamps below ``floor_ns`` (the floor only rises)."""
        if floor_ns is None:
            return
        self.floor = floor_ns if self.floor is None else max(self.floor, floor_ns)
        k = int(np.searchsorted(self.stamps, self.floor, side="left"))
        if k:
            self.start += k
            self.stamps = self.stamps[k:].copy()

    def last_seq_at(self, t_ns: int) -> int:
        """Newest seq stamped at or before ``t_ns`` (those below the floor all are)."""
        return self.start + int(np.searchsorted(self.stamps, t_ns, side="right")) - 1

    def drain(self) -> None:
        """Count the rows left unread, holding none."""
        for chunk in self._chunks:
            self.rows += len(chunk["t"])
        self.done = True


class _RelayedSeqs:
    """The seqs the channel relayed, ascending, read from its log's chunks on demand;
    those below the sender's window are dropped, the newest of them kept (``carry``)."""

    def __init__(self, chunks: Iterable[Mapping[str, np.ndarray]]) -> None:
        self._chunks = iter(chunks)
        self.seqs = np.empty(0, np.int64)
        self.carry = -1
        self.rows = 0  # channel rows read
        self.relayed = 0  # relayed among them
        self.last: int | None = None  # last relayed seq read
        self.done = False
        self.peak = 0

    def read_past(self, seq: int) -> None:
        """Read on until a relayed seq above ``seq`` (or the log's end) is held."""
        while not self.done and (self.last is None or self.last <= seq):
            self._read(keep=True)

    def drain(self) -> None:
        """Read the rest of the log for its counts, holding none."""
        while not self.done:
            self._read(keep=False)

    def _read(self, keep: bool) -> None:
        chunk = next(self._chunks, None)
        if chunk is None:
            self.done = True
            return
        got = relayed_seqs(chunk)
        rows = self.rows + np.flatnonzero(np.isfinite(np.asarray(chunk["t_out_s"])))
        self.rows += len(chunk["seq"])
        if not got.size:
            return
        back = np.flatnonzero(np.diff(got) < 0) + 1
        if self.last is not None and got[0] < self.last:
            back = np.concatenate(([0], back))
        if back.size:
            raise ValueError(
                f"the channel relayed seq {got[back[0]]} after a higher one (its row "
                f"{rows[back[0]]}): the audit's rule assumes a link that keeps order"
            )
        self.last = int(got[-1])
        self.relayed += got.size
        if keep:
            self.seqs = np.concatenate((self.seqs, got))
            self.peak = max(self.peak, self.seqs.size)

    def trim(self, start: int) -> None:
        """Drop the seqs below ``start``, keeping the newest of them as ``carry``."""
        k = int(np.searchsorted(self.seqs, start, side="left"))
        if k:
            self.carry = int(self.seqs[k - 1])
            self.seqs = self.seqs[k:].copy()

    def due(self, thr: np.ndarray, sender: _SenderStamps) -> np.ndarray:
        """Newest relayed seq stamped at or before each of ``thr`` (-1: none).

        Exact for every ``thr`` at or above the sender's floor, once every relayed seq
        stamped at or before the largest ``thr`` has been read.
        """
        held = self.seqs[: int(np.searchsorted(self.seqs, sender.end, side="left"))]
        if not held.size:
            return np.full(thr.shape, self.carry, np.int64)
        j = np.searchsorted(sender.stamps[held - sender.start], thr, side="right") - 1
        return np.where(j >= 0, held[np.maximum(j, 0)], self.carry)


def _due_and_take(
    chunk: Mapping[str, np.ndarray],
    sender: _SenderStamps,
    relayed: _RelayedSeqs,
    late_ns: int | None,
    lookback_ns: int,
    row0: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Due seq and the seq the rule takes (before the running maximum) on each tick of
    a receiver chunk whose first row is ``row0``; the sender and channel read as far
    as its ticks need, and dropped below what they can still need."""
    newest = np.asarray(chunk["rx_newest_seq"]).astype(np.int64)
    hold = np.round(np.asarray(chunk["playout_hold_ms"]) * 1e6).astype(np.int64)
    thr = _ns(chunk["t"], sender.period_ns) - hold
    settled = newest >= 0  # nothing arrived yet: nothing is due
    due = np.full(newest.shape, -1, np.int64)
    if settled.any():
        lo, hi = int(thr[settled].min()), int(thr[settled].max())
        old = lo - (late_ns or 0)
        if sender.floor is not None and old < sender.floor:
            k = row0 + int(np.argmax(settled & (thr - (late_ns or 0) < sender.floor)))
            raise ValueError(
                f"receiver row {k} needs the sender's stamps from {old * 1e-9:.6f} s, "
                f"past the audit's lookback (its hold rose): audit with a larger lookback_s"
            )
        sender.trim(old - lookback_ns)
        sender.read_past(hi)
        relayed.read_past(sender.last_seq_at(hi))
        relayed.trim(sender.start)
        due = np.where(settled, relayed.due(thr, sender), -1)
    take = np.minimum(newest, due)
    if late_ns is not None:
        take = _not_late(take, thr, sender, late_ns)
    return due, take


def _not_late(take: np.ndarray, thr: np.ndarray, sender: _SenderStamps, late_ns: int) -> np.ndarray:
    """``take``, -1 wherever its stamp is older than ``thr`` less ``late_ns``.

    A seq below the sender's window is (its stamp is below the floor, at least
    ``late_ns`` below every ``thr`` of the chunk); a negative one is weighed, as the
    whole-table rule does, by the stamp of seq 0.
    """
    sender.read_past(-np.inf)  # the stamp of seq 0
    late = take >= 0  # below the window unless found inside
    inside = take >= sender.start
    late[inside] = thr[inside] - sender.stamps[take[inside] - sender.start] > late_ns
    if sender.first_ns is not None:
        neg = take < 0
        late[neg] = thr[neg] - sender.first_ns > late_ns
    return np.where(late, -1, take)


_MESSAGES = {
    "backwards": "the sample in force went backwards",
    "ahead": "a sample in force before it arrived",
    "hold": "a sample used before its hold",
    "td": "a delay below the configured one",
    "rose": "the hold rose: it is the smallest delay seen plus the extra",
    "allows": "a sample in force before the rule allows",
}
"""The guarantees :func:`audit_delivery` checks, in the order it names them."""


class _Checks:
    """The receiver's side of the audit, fed a chunk at a time: the checks of
    :func:`audit_delivery` and the run's figures, with what each carries across chunks
    (the last rx, the last settled hold, the last sample used, the running maximum)."""

    def __init__(self, td_s: float) -> None:
        self.td_s = td_s
        self.rows = 0
        self.broken: set[str] = set()
        self.prev_rx: int | None = None
        self.last_hold: float | None = None  # last hold in force once a sample arrived
        self.last_used: int | None = None  # last non-negative rx
        self.advances = self.one = self.zero = self.late = 0
        self.top: int | None = None  # running maximum of the rule's take
        self.wrong = 0
        self.first_wrong: tuple[int, int, int] | None = None
        self.delays = Quantiles()
        self.delay_nan = False

    def add(self, chunk: Mapping[str, np.ndarray], due: np.ndarray, take: np.ndarray) -> None:
        """Check the next chunk of the receiver's log against the rule's ``due`` and
        ``take`` (:func:`_due_and_take`)."""
        rx = np.asarray(chunk["rx_seq"]).astype(np.int64)
        newest = np.asarray(chunk["rx_newest_seq"]).astype(np.int64)
        hold_ms = np.asarray(chunk["playout_hold_ms"])
        prev = -1 if self.prev_rx is None else self.prev_rx
        first_use = arrival_rows(np.concatenate(([prev], rx)))  # carried across chunks
        first_use = first_use[first_use > 0] - 1
        self._first_uses(hold_ms[first_use], np.asarray(chunk["rx_delay_s"])[first_use])
        before = [] if self.prev_rx is None else [self.prev_rx]
        self._check("backwards", np.all(np.diff(np.concatenate((before, rx))) >= 0))
        self._check("ahead", np.all(rx <= newest))
        self._settled(hold_ms[newest >= 0])
        self._advance(rx[rx >= 0])
        self.late += int(np.count_nonzero(newest < due))
        self._rule(rx, take)
        self.prev_rx = int(rx[-1])
        self.rows += rx.size

    def _check(self, ok: Any, name: str) -> None:
        if not ok:
            self.broken.add(name)

    def _first_uses(self, hold_ms: np.ndarray, delay_s: np.ndarray) -> None:
        """Delays of the samples that came into force: never below the hold, nor ``td_s``."""
        self._check(np.all(delay_s >= hold_ms * 1e-3 - 1e-9), "hold")
        self._check(np.all(delay_s >= self.td_s - 1e-9), "td")
        self.delay_nan |= bool(np.isnan(delay_s).any())
        self.delays.add(delay_s)

    def _settled(self, hold_ms: np.ndarray) -> None:
        """The holds in force once a sample had arrived: never rising."""
        if hold_ms.size:
            before = [] if self.last_hold is None else [self.last_hold]
            self._check(np.all(np.diff(np.concatenate((before, hold_ms))) <= 0), "rose")
            self.last_hold = float(hold_ms[-1])

    def _advance(self, used: np.ndarray) -> None:
        """Count the advances of the sample in force between ticks that had one."""
        if used.size:
            before = [] if self.last_used is None else [self.last_used]
            advance = np.diff(np.concatenate((before, used)).astype(np.int64))
            self.advances += advance.size
            self.one += int(np.count_nonzero(advance == 1))
            self.zero += int(np.count_nonzero(advance == 0))
            self.last_used = int(used[-1])

    def _rule(self, rx: np.ndarray, take: np.ndarray) -> None:
        """The seq in force against the rule's: its running maximum of ``take``."""
        if self.top is not None:
            take = np.concatenate(([self.top], take))
        expected = np.maximum.accumulate(take)[-rx.size :]
        self.top = int(expected[-1])
        self._check(np.all(rx <= expected), "allows")
        wrong = np.flatnonzero(rx != expected)
        if wrong.size and self.first_wrong is None:
            k = int(wrong[0])
            self.first_wrong = (self.rows + k, int(rx[k]), int(expected[k]))
        self.wrong += wrong.size

    def violations(self) -> list[str]:
        """Each broken guarantee, in :data:`_MESSAGES`'s order, then the rule's lapses."""
        broken = self.broken | ({"rose"} if self.last_hold is None else set())
        got = [what for name, what in _MESSAGES.items() if name in broken]
        if self.first_wrong is not None:
            k, rx, expected = self.first_wrong
            got.append(
                f"{self.wrong} ticks broke the playout rule, first at row {k}: "
                f"rx_seq {rx}, rule says {expected}"
            )
        return got

    def spread_ms(self) -> dict[str, float | None]:
        """Min, median and max of the delays at first use, in ms (None each where there
        are none, NaN each where one was NaN)."""
        if self.delay_nan:
            return {"min": np.nan, "p50": np.nan, "max": np.nan}
        q = self.delays
        if not q.n:
            return {"min": None, "p50": None, "max": None}
        return {"min": q.min * 1e3, "p50": q.percentile(50.0) * 1e3, "max": q.max * 1e3}


def _on_grid(table: dict, names: list[str], period_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Grid indices of a table's rows and the named columns stacked."""
    k = np.round(table["t"] / period_s).astype(np.int64)
    return k, np.stack([table[n] for n in names], axis=1)


def position_lag_s(
    master: dict,
    slave: dict,
    kp: float,
    period_s: float,
    max_lag_s: float = 0.3,
    skip_s: float = 0.5,
) -> float:
    """Lag (s) that best maps k_p x_m onto the slave's x_ref: least squares over lags.

    What an observer recovers of an unknown delay from the stations' positions alone.
    """
    km, xm = _on_grid(master, ["x_m_x", "x_m_y", "x_m_z"], period_s)
    ks, xr = _on_grid(slave, ["x_ref_x", "x_ref_y", "x_ref_z"], period_s)
    n = int(max(km.max(), ks.max())) + 1
    gm = np.full((n, 3), np.nan)
    gs = np.full((n, 3), np.nan)
    gm[km] = kp * xm
    gs[ks] = xr
    start = round((max_lag_s + skip_s) / period_s)
    best, best_lag = np.inf, -1
    for lag in range(round(max_lag_s / period_s) + 1):
        a = gs[start:]
        b = gm[start - lag : n - lag]
        ok = np.all(np.isfinite(a) & np.isfinite(b), axis=1)
        d = a[ok] - b[ok]
        err = float(np.mean(np.sum((d - d.mean(axis=0)) ** 2, axis=1)))
        if err < best:
            best, best_lag = err, lag
    return best_lag * period_s
