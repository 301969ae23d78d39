"""Delivery audit: the rules a real-time run's own logs satisfy, whatever the scheduler did.

A VM stall changes *which* sample a station uses on a tick, never the rule by which it
chose: the playout buffer hands over the newest sample that has arrived and whose send
stamp is at least ``hold`` old. The station logs, every tick, the seq in force
(``rx_seq``), the newest seq it had accepted (``rx_newest_seq``) and the hold in force
(``playout_hold_ms``); the sender logs the stamp of every seq it sent (row n is seq n, at
its ``t``). From these the expected seq of every tick follows, and a tick that got no
sample is explained by the logs themselves (the due sample had not arrived yet, or the
station's own tick came late), instead of by a share of ticks that a stall can break.
"""

from __future__ import annotations

import numpy as np

from deploy.replay import arrival_rows



def _ns(t_s: np.ndarray, period_ns: int) -> np.ndarray:
    """Grid times in integer ns (the stamps are grid points: multiples of the period)."""
    return np.round(np.asarray(t_s) * 1e9 / period_ns).astype(np.int64) * period_ns


def due_seq(sender: dict, receiver: dict, relayed: np.ndarray, period_ns: int) -> np.ndarray:
    """Newest relayed seq sent at least ``hold`` before each receiver tick (-1: none).

    ``relayed``: the seqs the channel passed on (its own log), in order. A sample the
    sender's Zenoh dropped under congestion (the control publishers drop, by design)
    never reached the channel and is not due anywhere.
    """
    relayed = np.asarray(relayed).astype(np.int64)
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
    sender: dict, receiver: dict, relayed: np.ndarray, period_ns: int
) -> np.ndarray:
    """Seq the playout rule puts in force at each of the receiver's ticks (-1: none yet)."""
    newest = np.asarray(receiver["rx_newest_seq"]).astype(np.int64)
    due = due_seq(sender, receiver, relayed, period_ns)
    return np.maximum.accumulate(np.minimum(newest, due))


def holes(receiver: dict, relayed: np.ndarray) -> np.ndarray:
    """Mask over seqs that were relayed to the receiver but may never have reached it.

    A relayed sample can still be lost after the channel: its Zenoh publisher drops
    under congestion, and the station's subscriber ring keeps ``INBOX_DEPTH`` samples
    between two ticks (``common.runner.INBOX_DEPTH``). The station logs the newest seq and the count it accepted by each
    tick; where the count falls short of the relayed seqs up to the newest, the missing
    sample is one of those that arrived since the previous tick.
    """
    relayed = np.asarray(relayed).astype(np.int64)
    newest = np.asarray(receiver["rx_newest_seq"]).astype(np.int64)
    missing = np.searchsorted(relayed, newest, side="right") - np.asarray(
        receiver["rx_accepted"]
    ).astype(np.int64)
    mask = np.zeros(int(max(newest.max(), relayed.max(initial=0))) + 2, dtype=bool)
    prev_newest = np.concatenate([[-1], newest[:-1]])
    prev_missing = np.concatenate([[0], missing[:-1]])
    for lo, hi in zip(prev_newest[missing > prev_missing], newest[missing > prev_missing]):
        mask[lo + 1 : hi + 1] = True
    return mask


def audit_delivery(
    sender: dict, receiver: dict, relayed: np.ndarray, period_ns: int, td_s: float
) -> dict:
    """The playout rule on every tick of ``receiver``: what broke it, and what the run showed.

    ``violations`` lists each broken guarantee (empty for a correct station):

    - never early: every sample is first used at least ``hold`` after it was sent, and
      never sooner than the configured delay ``td_s``; the hold only ever decreases;
    - never ahead of arrivals, never backwards;
    - exactly the sample the rule names, unless the logs show that sample missing
      (relayed by the channel, never accepted by the station): then an older one.

    The rest are figures of the run (they depend on the scheduler: benchmarks print them).
    """
    rx = np.asarray(receiver["rx_seq"]).astype(np.int64)
    newest = np.asarray(receiver["rx_newest_seq"]).astype(np.int64)
    hold_ms = np.asarray(receiver["playout_hold_ms"])
    violations: list[str] = []

    def check(ok: bool, what: str) -> None:
        if not ok:
            violations.append(what)

    check(bool(np.all(np.diff(rx) >= 0)), "the sample in force went backwards")
    check(bool(np.all(rx <= newest)), "a sample in force before it arrived")
    first_use = arrival_rows(rx)
    delay_at_first_use = np.asarray(receiver["rx_delay_s"])[first_use]
    check(bool(np.all(delay_at_first_use >= hold_ms[first_use] * 1e-3 - 1e-9)),
          "a sample used before its hold")  # fmt: skip
    check(bool(np.all(delay_at_first_use >= td_s - 1e-9)), "a delay below the configured one")
    settled = hold_ms[newest >= 0]
    check(bool(settled.size) and bool(np.all(np.diff(settled) <= 0)),
          "the hold rose: it is the smallest delay seen plus the extra")  # fmt: skip
    expected = expected_rx_seq(sender, receiver, relayed, period_ns)
    due = due_seq(sender, receiver, relayed, period_ns)
    check(bool(np.all(rx <= expected)), "a sample in force before the rule allows")
    missing = holes(receiver, relayed)
    wrong = np.flatnonzero(rx != expected)
    unexplained = [int(k) for k in wrong if not missing[expected[k]]]
    if unexplained:
        k = unexplained[0]
        violations.append(f"{len(unexplained)} ticks broke the playout rule, first at row {k}: "
                          f"rx_seq {rx[k]}, rule says {expected[k]}")  # fmt: skip
    advance = np.diff(rx[rx >= 0])
    return {
        "violations": violations,
        "ticks": int(rx.size),
        "one_sample_share": float(np.mean(advance == 1)) if advance.size else 0.0,
        "no_sample_ticks": int(np.count_nonzero(advance == 0)),
        "late_arrival_ticks": int(np.count_nonzero(newest < due)),
        "missing_sample_ticks": len(wrong),
        "not_relayed": int(len(sender["t"]) - len(relayed)),
        "delay_at_first_use_ms": {
            "min": float(delay_at_first_use.min() * 1e3) if first_use.size else None,
            "p50": float(np.median(delay_at_first_use) * 1e3) if first_use.size else None,
            "max": float(delay_at_first_use.max() * 1e3) if first_use.size else None,
        },
    }


def _on_grid(table: dict, names: list[str], period_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Grid indices of a table's rows and the named columns stacked."""
    k = np.round(table["t"] / period_s).astype(np.int64)
    return k, np.stack([table[n] for n in names], axis=1)


def position_lag_s(master: dict, slave: dict, kp: float, period_s: float,
                   max_lag_s: float = 0.3, skip_s: float = 0.5) -> float:  # fmt: skip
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
