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

One loss the logs cannot tell from a station's: a sample Zenoh dropped after the
channel's put (the control publishers drop when congested, by design). Every session
queues 16 control samples, the most Zenoh allows (:data:`common.transport.TX_QUEUE_BATCHES`;
Zenoh's default of 2 dropped them whenever its I/O thread was off the CPU for 2 ms, and
the audit then named a lapse no station made), so it now takes that thread kept off the
CPU for 16 ms, or not draining a burst of over 16 the channel puts after a long stall.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from deploy.analysis.replay import arrival_rows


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
    relayed is not due. ``max_late_s``: the receiver's ``[safety] max_lateness_s``.

    ``violations`` lists each broken guarantee (empty for a correct station):

    - never early: every sample is first used at least ``hold`` after it was sent, and
      never sooner than the configured delay ``td_s``; the hold only ever decreases;
    - never ahead of arrivals, never backwards;
    - exactly the sample the rule names, among those the channel relayed (a sample it
      never got or its model lost is not due): one it relayed and the station never
      used in its turn is a lapse of the station, whatever the station's own counts say.

    The rest are figures of the run (they depend on the scheduler: benchmarks print them).
    """
    rx = np.asarray(receiver["rx_seq"]).astype(np.int64)
    newest = np.asarray(receiver["rx_newest_seq"]).astype(np.int64)
    first_use = arrival_rows(rx)
    delay_at_first_use = np.asarray(receiver["rx_delay_s"])[first_use]
    log = channel_log if isinstance(channel_log, Mapping) else {"seq": channel_log}
    relayed = relayed_seqs(channel_log)
    expected = expected_rx_seq(sender, receiver, relayed, period_ns, max_late_s)
    due = due_seq(sender, receiver, relayed, period_ns)
    hold_ms = np.asarray(receiver["playout_hold_ms"])
    violations = _violations(rx, newest, hold_ms, first_use, delay_at_first_use, td_s, expected)
    advance = np.diff(rx[rx >= 0])
    return {
        "violations": violations,
        "ticks": int(rx.size),
        "one_sample_share": float(np.mean(advance == 1)) if advance.size else 0.0,
        "no_sample_ticks": int(np.count_nonzero(advance == 0)),
        "late_arrival_ticks": int(np.count_nonzero(newest < due)),
        "not_relayed": int(len(sender["t"]) - len(relayed)),
        "lost_by_channel": int(len(log["seq"]) - len(relayed)),
        "delay_at_first_use_ms": _spread_ms(delay_at_first_use),
    }


def _violations(
    rx: np.ndarray,
    newest: np.ndarray,
    hold_ms: np.ndarray,
    first_use: np.ndarray,
    delay_at_first_use: np.ndarray,
    td_s: float,
    expected: np.ndarray,
) -> list[str]:
    """The guarantees of :func:`audit_delivery` that the receiver's log breaks, in order:
    never backwards, never ahead of arrivals, never early, the sample the rule names."""
    violations: list[str] = []

    def check(ok: bool, what: str) -> None:
        if not ok:
            violations.append(what)

    check(bool(np.all(np.diff(rx) >= 0)), "the sample in force went backwards")
    check(bool(np.all(rx <= newest)), "a sample in force before it arrived")
    check(
        bool(np.all(delay_at_first_use >= hold_ms[first_use] * 1e-3 - 1e-9)),
        "a sample used before its hold",
    )
    check(bool(np.all(delay_at_first_use >= td_s - 1e-9)), "a delay below the configured one")
    settled = hold_ms[newest >= 0]
    check(
        bool(settled.size) and bool(np.all(np.diff(settled) <= 0)),
        "the hold rose: it is the smallest delay seen plus the extra",
    )
    check(bool(np.all(rx <= expected)), "a sample in force before the rule allows")
    wrong = np.flatnonzero(rx != expected)
    if wrong.size:
        k = int(wrong[0])
        violations.append(
            f"{wrong.size} ticks broke the playout rule, first at row {k}: "
            f"rx_seq {rx[k]}, rule says {expected[k]}"
        )
    return violations


def _spread_ms(delay_s: np.ndarray) -> dict[str, float | None]:
    """Min, median and max of some delays (s), in ms; None each where there are none."""
    if not delay_s.size:
        return {"min": None, "p50": None, "max": None}
    return {
        "min": float(delay_s.min() * 1e3),
        "p50": float(np.median(delay_s) * 1e3),
        "max": float(delay_s.max() * 1e3),
    }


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
