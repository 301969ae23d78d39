"""The delivery audit: a station that follows the playout rule passes, any lapse is named.

That a sample never arrived is taken from the channel's relay log (never logged, or
logged with NaN ``t_out_s``: lost by the model), never from the station's own counts.
"""

from __future__ import annotations

import functools
from collections.abc import Iterator

import numpy as np
import pytest

from common.playout import PlayoutBuffer
from deploy.analysis.delivery_audit import (
    LOOKBACK_S,
    audit_delivery,
    audit_delivery_stream,
    due_seq,
    expected_rx_seq,
    relayed_seqs,
)
from deploy.analysis.replay import arrival_rows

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


# Chunked: audit_delivery_stream reads the three logs in chunks, in bounded memory, and
# says exactly what the whole-table audit says.


def _chunks(table: dict, size: int | None) -> Iterator[dict]:
    """``table`` in chunks of ``size`` rows (None: whole), lazily, as iter_log yields."""
    n = len(next(iter(table.values())))
    size = size or max(n, 1)
    for i in range(0, n, size):
        yield {c: v[i : i + size] for c, v in table.items()}


def _stream(run: tuple, sizes: tuple, *args, **kwargs) -> dict:
    sender, receiver, channel = run
    return audit_delivery_stream(
        _chunks(sender, sizes[0]),
        _chunks(receiver, sizes[1]),
        _chunks(channel, sizes[2]),
        PERIOD_NS,
        *args,
        **kwargs,
    )


def _whole_table(run: tuple, td_s: float, max_late_s=None) -> dict:
    """The audit as it was computed before it streamed, on whole tables (an oracle)."""
    sender, receiver, channel = run
    rx = receiver["rx_seq"].astype(np.int64)
    newest = receiver["rx_newest_seq"].astype(np.int64)
    expected = expected_rx_seq(sender, receiver, channel, PERIOD_NS, max_late_s)
    due = due_seq(sender, receiver, channel, PERIOD_NS)
    advance = np.diff(rx[rx >= 0])
    delay = receiver["rx_delay_s"][arrival_rows(rx)]
    wrong = np.flatnonzero(rx != expected)
    return {
        "wrong": (wrong.size, int(wrong[0])) if wrong.size else None,
        "ticks": rx.size,
        "one_sample_share": float(np.mean(advance == 1)) if advance.size else 0.0,
        "no_sample_ticks": int(np.count_nonzero(advance == 0)),
        "late_arrival_ticks": int(np.count_nonzero(newest < due)),
        "not_relayed": len(sender["t"]) - len(relayed_seqs(channel)),
        "lost_by_channel": len(channel["seq"]) - len(relayed_seqs(channel)),
        "delay_at_first_use_ms": [delay.min() * 1e3, np.median(delay) * 1e3, delay.max() * 1e3],
    }


def _same_as_whole_table(audit: dict, oracle: dict) -> None:
    for key in ("ticks", "one_sample_share", "no_sample_ticks", "late_arrival_ticks"):
        assert audit[key] == oracle[key], key
    assert audit["not_relayed"] == oracle["not_relayed"]
    assert audit["lost_by_channel"] == oracle["lost_by_channel"]
    spread = audit["delay_at_first_use_ms"]
    assert [spread["min"], spread["max"]] == oracle["delay_at_first_use_ms"][::2]
    # Quantiles interpolates (np.percentile), np.median averages: the same to an ulp.
    assert spread["p50"] == pytest.approx(oracle["delay_at_first_use_ms"][1], rel=1e-12)
    lapse = [v for v in audit["violations"] if "broke the playout rule" in v]
    if oracle["wrong"] is None:
        assert not lapse
    else:
        n, k = oracle["wrong"]
        assert lapse and lapse[0].startswith(f"{n} ticks broke the playout rule, first at row {k}:")


def _with(receiver: dict, column: str, rows: slice, delta: float) -> dict:
    changed = {**receiver, column: receiver[column].copy()}
    changed[column][rows] += delta
    return changed


@functools.cache
def _runs() -> dict[str, tuple[tuple, float, float | None]]:
    """Constructed runs (the tables, ``td_s``, ``max_late_s``), correct and not."""
    rng = np.random.default_rng(11)
    late = np.maximum.accumulate(np.arange(1500) + 2 + rng.integers(0, 4, size=1500))
    jitter = _run(1500, lambda s: int(late[s]))
    plain = _run(500, lambda s: s + 2)
    sender, receiver, channel = plain
    lost = _run(500, lambda s: s + 2, lost_by_channel=range(100, 103))
    reached = ~np.isin(lost[2]["seq"], [100, 101, 102])
    backlog = _run(500, lambda s: s + 2 if s < 100 else s + 62, max_late_ns=20 * PERIOD_NS)
    # Nothing relayed for 1.4 s, longer than any window, and the last sample before the
    # gap arrives 1.3 s late: due all along, it is found past the sender's window.
    late_199 = lambda s: 1500 if s == 199 else s + 2  # noqa: E731
    gap_late = _run(2600, late_199, lost_by_channel=range(200, 1600), max_late_ns=20 * PERIOD_NS)
    gap = _run(2600, late_199, lost_by_channel=range(200, 1600))
    # The delay logged where a sample came into force only: none other is ever read.
    first = arrival_rows(jitter[1]["rx_seq"])
    once = {**jitter[1], "rx_delay_s": np.full(1500, np.nan)}
    once["rx_delay_s"][first] = jitter[1]["rx_delay_s"][first]
    early = _with(
        _with(receiver, "rx_seq", slice(300, None), 1), "rx_delay_s", slice(300, None), -1e-3
    )
    return {
        "jitter": (jitter, 0.002, None),
        "jitter, bounded lateness": (jitter, 0.002, 0.002),
        "delay logged at first use only": ((jitter[0], once, jitter[2]), 0.002, None),
        "lost by the channel": (lost, 0.002, None),
        "never reached the channel": (
            (lost[0], lost[1], {c: v[reached] for c, v in lost[2].items()}),
            0.002,
            None,
        ),
        "lost by the station": (
            _run(500, lambda s: None if 100 <= s <= 102 else s + 2),
            0.002,
            None,
        ),
        "late, bounded": (backlog, 0.002, 0.02),
        "late, the bound left out": (backlog, 0.002, None),
        "a long gap": (gap, 0.002, None),
        "a long gap, bounded lateness": (gap_late, 0.002, 0.02),
        "early": ((sender, early, channel), 0.002, None),
        "skipped at a boundary": (
            (sender, _with(receiver, "rx_seq", slice(300, 301), -1), channel),
            0.002,
            0.02,
        ),
        "skipped inside": (
            (sender, _with(receiver, "rx_seq", slice(306, 307), -1), channel),
            0.002,
            None,
        ),
        "below the configured delay": (plain, 0.0035, None),
        "the hold rose": (
            (sender, _with(receiver, "playout_hold_ms", slice(250, None), 5.0), channel),
            0.002,
            None,
        ),
    }


SIZES = [
    (1, 1, 1),
    (3, 3, 3),
    (17, 17, 17),
    (100, 100, 100),
    (None, None, None),
    (1, 17, 100),
    (100, 1, 17),
    (17, 100, 1),
    (None, 3, 1),
    (3, None, 17),
]


@pytest.mark.parametrize("name", list(_runs()))
def test_the_stream_says_what_the_whole_tables_say_whatever_the_chunks(name: str) -> None:
    run, td_s, max_late_s = _runs()[name]
    whole = audit_delivery(*run, PERIOD_NS, td_s, max_late_s)
    _same_as_whole_table(whole, _whole_table(run, td_s, max_late_s))
    # No lookback: every stamp older than a chunk's ticks need is dropped at once (a hold
    # that rose needs some: see test_what_the_audit_cannot_stand_on_is_said).
    for sizes in SIZES:
        for lookback_s in (LOOKBACK_S,) if name == "the hold rose" else (0.0, LOOKBACK_S):
            got = _stream(run, sizes, td_s, max_late_s, lookback_s=lookback_s)
            assert got == whole, (sizes, lookback_s)


def test_the_constructed_runs_break_what_they_are_built_to_break() -> None:
    runs = _runs()

    def violations(name: str) -> list[str]:
        run, td_s, max_late_s = runs[name]
        return audit_delivery(*run, PERIOD_NS, td_s, max_late_s)["violations"]

    correct = ["jitter", "delay logged at first use only", "lost by the channel"]
    correct += ["never reached the channel", "late, bounded", "a long gap"]
    for name in correct + ["a long gap, bounded lateness"]:
        assert violations(name) == [], name
    assert "first at row 105: rx_seq 99, rule says 102" in violations("lost by the station")[0]
    assert "first at row 162: rx_seq 99, rule says 100" in violations("late, the bound left out")[0]
    assert "first at row 300: rx_seq 296, rule says 297" in violations("skipped at a boundary")[0]
    assert "first at row 306: rx_seq 302, rule says 303" in violations("skipped inside")[0]
    assert any("before its hold" in v for v in violations("early"))
    assert violations("below the configured delay") == ["a delay below the configured one"]
    assert any(v.startswith("the hold rose") for v in violations("the hold rose"))
    gap = audit_delivery(*runs["a long gap"][0], PERIOD_NS, 0.002)
    assert gap["lost_by_channel"] == 1400 and gap["late_arrival_ticks"] == 1298
    assert gap["delay_at_first_use_ms"]["max"] == pytest.approx(1301.0)


def _long_run(n: int, lost: slice) -> tuple[dict, dict, dict]:
    """``n`` ticks of a correct station, built without a buffer: every sample arrives 2
    ticks after it was sent (hold 3 ms), except those the channel lost (``lost``)."""
    k = np.arange(n)
    relayed = np.ones(n, bool)
    relayed[lost] = False
    newest = np.where(relayed, k, -1)
    newest = np.maximum.accumulate(np.concatenate(([-1, -1], newest[:-2])))
    # The seq in force: the newest relayed one stamped at least 3 ms ago.
    due = np.maximum.accumulate(np.where(relayed, k, -1))
    rx = np.concatenate(([-1, -1, -1], due[:-3]))
    sent = rx >= 0
    receiver = {
        "t": k * 1e-3,
        "rx_seq": rx.astype(float),
        "rx_newest_seq": newest,
        "playout_hold_ms": np.where(newest >= 0, 3.0, 0.0),
        "rx_delay_s": np.where(sent, (k - rx) * 1e-3, np.nan),
    }
    t_out = np.where(relayed, k * 1e-3 + 2e-3, np.nan)
    return {"t": k * 1e-3}, receiver, {"seq": k.astype(float), "t_out_s": t_out}


def test_what_the_stream_holds_is_bounded_by_the_chunks_and_the_lookback() -> None:
    n, chunk = 300_000, 1000
    run = _long_run(n, slice(100_000, 103_000))  # a gap 3 s long, past any window
    for max_late_s in (None, 0.02):
        held: dict[str, int] = {}
        audit = _stream(run, (chunk, chunk, chunk), 0.002, max_late_s, held=held)
        assert audit["violations"] == [] and audit["ticks"] == n
        assert audit["lost_by_channel"] == 3000 and audit["no_sample_ticks"] == 3000
        # A receiver chunk spans 1 s of ticks, the sender's read ahead a chunk more; the
        # lookback and the lateness bound are 1 s and 20 ms of stamps on top.
        bound = 2 * chunk + round((LOOKBACK_S + (max_late_s or 0)) / 1e-3) + 8
        assert 0 < held["sender"] <= bound and 0 < held["relayed"] <= bound + chunk, held
    whole: dict[str, int] = {}
    _stream(run, (None, None, None), 0.002, held=whole)
    assert whole == {"sender": n, "relayed": n - 3000}


def test_what_the_audit_cannot_stand_on_is_said() -> None:
    sender, receiver, channel = _run(500, lambda s: s + 2)
    # A link that reorders: the rule assumes one that keeps order.
    swapped = {c: v.copy() for c, v in channel.items()}
    swapped["seq"][[200, 201]] = swapped["seq"][[201, 200]]
    with pytest.raises(ValueError, match="relayed seq 200 after a higher one .its row 201"):
        audit_delivery(sender, receiver, swapped, PERIOD_NS, 0.002)
    # A seq the sender never sent.
    with pytest.raises(ValueError, match="relayed seq 499; the sender logged 400 rows"):
        audit_delivery({"t": sender["t"][:400]}, receiver, channel, PERIOD_NS, 0.002)
    # A hold that rose past the lookback: chunked, the stamps it needs are gone.
    rose = _with(receiver, "playout_hold_ms", slice(250, None), 5.0)
    run = (sender, rose, channel)
    with pytest.raises(ValueError, match="receiver row 250 needs .* larger lookback_s"):
        _stream(run, (1, 1, 1), 0.002, lookback_s=0.002)
    whole = audit_delivery(*run, PERIOD_NS, 0.002)
    assert _stream(run, (1, 1, 1), 0.002, lookback_s=0.005) == whole
