"""The delivery audit: a station that follows the playout rule passes, any lapse is named.

That a sample never arrived is taken from the channel's relay log (never logged, or
logged with NaN ``t_out_s``: lost by the model), never from the station's own counts.
"""

from __future__ import annotations

import numpy as np

from common.playout import PlayoutBuffer
from deploy.analysis.delivery_audit import audit_delivery

PERIOD_NS = 1_000_000


def _run(
    n: int, arrive_tick, extra_ns: int = PERIOD_NS, lost_by_channel=(), max_late_ns=None
) -> tuple[dict, dict, dict]:
    """Sender and receiver tables of ``n`` ticks through a real PlayoutBuffer, and the
    channel's relay log (``seq``, ``t_in_s``, ``t_out_s``) of what it took in.

    ``arrive_tick(seq)``: the receiver tick at which sample ``seq`` arrives (None: it
    never does); ``lost_by_channel``: seqs the channel's model lost (NaN ``t_out_s``,
    and they never arrive). Every other seq is relayed: one that ``arrive_tick`` says
    never arrives was lost after the channel, at or on the way to the station.
    ``max_late_ns``: the buffer's lateness bound (None: none).
    """

    class Msg:
        def __init__(self, seq: int) -> None:
            self.seq, self.t_send_ns = seq, seq * PERIOD_NS

    lost = set(lost_by_channel)
    arrivals: dict[int, list[int]] = {}
    for seq in range(n):
        k = None if seq in lost else arrive_tick(seq)
        if k is not None:
            arrivals.setdefault(k, []).append(seq)
    buf: PlayoutBuffer = PlayoutBuffer(extra_ns, max_late_ns=max_late_ns)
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
    receiver = {
        "t": np.arange(n) * 1e-3,
        "rx_seq": np.array(rx, float),
        "rx_newest_seq": np.array(newest),
        "rx_accepted": np.array(accepted),
        "playout_hold_ms": np.array(hold),
        "rx_delay_s": np.array(delay),
    }
    seqs = np.arange(n)
    t_in = seqs * 1e-3 + 1e-4
    t_out = np.where(np.isin(seqs, list(lost)), np.nan, t_in + 1e-3)
    channel = {"seq": seqs.astype(float), "t_in_s": t_in, "t_out_s": t_out}
    return sender, receiver, channel


def test_a_station_that_follows_the_rule_passes_whatever_the_jitter() -> None:
    rng = np.random.default_rng(3)
    jitter = rng.integers(0, 4, size=2000)  # up to 3 ticks late, order kept
    late = np.maximum.accumulate(np.arange(2000) + 2 + jitter)
    audit = audit_delivery(*_run(2000, lambda s: int(late[s])), PERIOD_NS, 0.002)
    assert audit["violations"] == []
    assert audit["late_arrival_ticks"] > 0 and 0 < audit["one_sample_share"] < 1


def test_samples_the_channel_lost_are_not_due() -> None:
    # The channel's model lost seqs 100-102 (NaN t_out in its log): the station kept 99
    # in force until 103 was due, and that is the rule.
    run = _run(500, lambda s: s + 2, lost_by_channel=range(100, 103))
    audit = audit_delivery(*run, PERIOD_NS, 0.002)
    assert audit["violations"] == [] and audit["lost_by_channel"] == 3
    # So are samples that never reached the channel (not in its log at all).
    sender, receiver, channel = run
    reached = ~np.isin(channel["seq"], [100, 101, 102])
    gone = {c: v[reached] for c, v in channel.items()}
    audit = audit_delivery(sender, receiver, gone, PERIOD_NS, 0.002)
    assert audit["violations"] == [] and audit["not_relayed"] == 3


def test_a_station_that_loses_relayed_samples_is_caught() -> None:
    # Same ticks at the station as above, but the channel relayed 100-102: the station
    # lost them itself. Its own counts (rx_accepted) agree with what it used; the
    # channel's log does not, and that is what the audit believes.
    audit = audit_delivery(
        *_run(500, lambda s: None if 100 <= s <= 102 else s + 2), PERIOD_NS, 0.002
    )
    assert audit["lost_by_channel"] == 0
    assert any(
        "broke the playout rule, first at row 105: rx_seq 99, rule says 102" in v
        for v in audit["violations"]
    ), audit["violations"]


def test_a_sample_past_the_stations_lateness_bound_is_not_due() -> None:
    # From seq 100 on every sample comes 60 ms later than the first ones did (a backlog
    # upstream, order kept): each is older than the hold plus 20 ms when it could be
    # used, so the station uses none of them and keeps 99 in force.
    run = _run(500, lambda s: s + 2 if s < 100 else s + 62, max_late_ns=20 * PERIOD_NS)
    assert audit_delivery(*run, PERIOD_NS, 0.002, max_late_s=0.02)["violations"] == []
    got = audit_delivery(*run, PERIOD_NS, 0.002)["violations"]  # the bound left out
    assert got and "broke the playout rule, first at row 162: rx_seq 99, rule says 100" in got[0]


def test_every_lapse_is_named() -> None:
    sender, receiver, relayed = _run(500, lambda s: s + 2)
    early = {
        **receiver,
        "rx_seq": receiver["rx_seq"].copy(),
        "rx_delay_s": receiver["rx_delay_s"].copy(),
    }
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
