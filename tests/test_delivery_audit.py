"""The delivery audit: a station that follows the playout rule passes, any lapse is named."""

from __future__ import annotations

import numpy as np

from common.playout import PlayoutBuffer
from deploy.delivery_audit import audit_delivery

PERIOD_NS = 1_000_000


def _run(n: int, arrive_tick, extra_ns: int = PERIOD_NS) -> tuple[dict, dict, np.ndarray]:
    """Sender and receiver tables of ``n`` ticks through a real PlayoutBuffer.

    ``arrive_tick(seq)``: the receiver tick at which sample ``seq`` arrives (None: lost).
    """

    class Msg:
        def __init__(self, seq: int) -> None:
            self.seq, self.t_send_ns = seq, seq * PERIOD_NS

    arrivals: dict[int, list[int]] = {}
    for seq in range(n):
        k = arrive_tick(seq)
        if k is not None:
            arrivals.setdefault(k, []).append(seq)
    buf: PlayoutBuffer = PlayoutBuffer(extra_ns)
    rx, newest, accepted, hold, delay = [], [], [], [], []
    in_force, count, d = -1, 0, np.nan
    for k in range(n):
        for seq in arrivals.get(k, []):
            count += buf.push(k * PERIOD_NS, Msg(seq))
        newest.append(buf.newest_seq)
        accepted.append(count)
        hold.append(buf.hold_ns * 1e-6)
        got = buf.pop(k * PERIOD_NS)
        if got is not None:
            in_force, d = got.seq, (k - got.seq) * 1e-3
        rx.append(in_force)
        delay.append(d)
    sender = {"t": np.arange(n) * 1e-3}
    receiver = {"t": np.arange(n) * 1e-3, "rx_seq": np.array(rx, float),
                "rx_newest_seq": np.array(newest), "rx_accepted": np.array(accepted),
                "playout_hold_ms": np.array(hold), "rx_delay_s": np.array(delay)}  # fmt: skip
    relayed = np.array(sorted(s for v in arrivals.values() for s in v))
    return sender, receiver, relayed


def test_a_station_that_follows_the_rule_passes_whatever_the_jitter() -> None:
    rng = np.random.default_rng(3)
    jitter = rng.integers(0, 4, size=2000)  # up to 3 ticks late, order kept
    late = np.maximum.accumulate(np.arange(2000) + 2 + jitter)
    audit = audit_delivery(*_run(2000, lambda s: int(late[s])), PERIOD_NS, 0.002)
    assert audit["violations"] == []
    assert audit["late_arrival_ticks"] > 0 and 0 < audit["one_sample_share"] < 1


def test_lost_samples_are_explained_by_the_logs() -> None:
    sender, receiver, relayed = _run(500, lambda s: s + 2)
    # The station never got seqs 100-102 (dropped after the channel): it kept 99 in force.
    sender2, receiver2, _ = _run(500, lambda s: None if 100 <= s <= 102 else s + 2)
    audit = audit_delivery(sender2, receiver2, relayed, PERIOD_NS, 0.002)
    assert audit["violations"] == [] and audit["missing_sample_ticks"] > 0


def test_every_lapse_is_named() -> None:
    sender, receiver, relayed = _run(500, lambda s: s + 2)
    early = {**receiver, "rx_seq": receiver["rx_seq"].copy(), "rx_delay_s": receiver["rx_delay_s"].copy()}
    early["rx_seq"][300:] += 1  # one tick ahead of the rule from row 300
    early["rx_delay_s"][300:] -= 1e-3
    got = audit_delivery(sender, early, relayed, PERIOD_NS, 0.002)["violations"]
    assert any("before its hold" in v for v in got) and any("rule allows" in v for v in got)
    skipped = {**receiver, "rx_seq": receiver["rx_seq"].copy()}
    skipped["rx_seq"][300] -= 1  # no sample on a tick whose due sample had arrived
    got = audit_delivery(sender, skipped, relayed, PERIOD_NS, 0.002)["violations"]
    assert got and "broke the playout rule, first at row 300" in got[0]
    assert audit_delivery(sender, receiver, relayed, PERIOD_NS, 0.0035)["violations"] == [
        "a delay below the configured one"
    ]
