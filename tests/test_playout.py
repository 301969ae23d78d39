"""The stations' playout buffer, driven by real channel links and delay models."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from channel.link import Link
from channel.models import make_delay_model
from common.config import LinkConfig
from common.playout import RESTART_SEQS, PlayoutBuffer

PERIOD_S = 0.001
PERIOD_NS = 1_000_000


@dataclass(frozen=True)
class Msg:
    """Stand-in for a wire message: what the buffer reads of one."""

    seq: int
    t_send_ns: int


def _delivered(link_cfg: LinkConfig, extra_ns: int, n: int = 3000, seed: int = 5) -> np.ndarray:
    """Seq each tick gets from a link drained into a buffer every tick (-1: nothing)."""
    link: Link = Link(make_delay_model(link_cfg, PERIOD_S, seed, "m2s"))
    buf: PlayoutBuffer = PlayoutBuffer(extra_ns)
    got = np.full(n, -1)
    for k in range(n):
        t = k * PERIOD_NS
        link.send(t, Msg(k, t))
        for msg in link.release(t):
            buf.push(t, msg)
        out = buf.pop(t)
        if out is not None:
            got[k] = out.seq
    return got


@pytest.mark.parametrize("extra_ticks", [0, 1, 3])
def test_constant_delay_is_delivered_at_the_delay_plus_the_extra_hold(extra_ticks: int) -> None:
    got = _delivered(LinkConfig(model="constant", delay_s=0.02), extra_ticks * PERIOD_NS)
    lag = 20 + extra_ticks
    k = np.arange(len(got))
    assert np.all(got[:lag] == -1)
    assert np.array_equal(got[lag:], k[lag:] - lag)


def test_jitter_within_the_extra_hold_reaches_the_station_as_a_constant_delay() -> None:
    # 0-3 ms of jitter on 10 ms, order kept: on arrival, ticks get 0, 1 or more samples.
    cfg = LinkConfig(model="varying", delay_s=0.01, jitter_s=0.003)
    on_arrival = _delivered(cfg, 0)
    ticks_with_new = np.diff(np.maximum.accumulate(on_arrival))
    assert (ticks_with_new[100:] == 0).sum() > 100 and (ticks_with_new[100:] > 1).sum() > 100
    # With a hold covering the jitter, once a sample has come at the smallest delay (the
    # first few ticks), every tick gets the next one, at that delay plus the hold. The
    # smallest delay seen is 11 ticks: 10 ms and a little, waiting for the next tick.
    got = _delivered(cfg, 3 * PERIOD_NS)
    k = np.arange(len(got))
    assert np.array_equal(got[50:], k[50:] - 14)


def test_samples_later_than_the_hold_are_delivered_on_arrival_in_order() -> None:
    got = _delivered(LinkConfig(model="varying", delay_s=0.01, jitter_s=0.005), PERIOD_NS)
    seqs = got[got >= 0]
    assert np.all(np.diff(seqs) > 0)  # never backwards
    k = np.flatnonzero(got >= 0)
    assert np.all(k - got[k] >= 11)  # never before the hold
    assert np.any(k - got[k] > 11)  # the late ones came through, later


def test_stale_samples_are_dropped_and_a_restart_is_accepted() -> None:
    buf: PlayoutBuffer = PlayoutBuffer(0)
    assert buf.push(10, Msg(5, 10))
    assert not buf.push(10, Msg(4, 9))  # reordered by the network: the newer stays
    assert not buf.push(10, Msg(5, 10))  # duplicate
    assert buf.stale == 2
    assert buf.pop(10) == Msg(5, 10)
    restarted = Msg(5, 10 + 7 * PERIOD_NS)  # the peer started again from seq 0
    assert buf.push(20_000 * PERIOD_NS, Msg(RESTART_SEQS + 100, 19_000 * PERIOD_NS))
    assert buf.push(20_001 * PERIOD_NS, restarted)
    assert buf.stale == 2 and buf.pop(20_001 * PERIOD_NS) == restarted


def test_newest_due_supersedes_older_and_capacity_is_bounded() -> None:
    buf: PlayoutBuffer = PlayoutBuffer(0, capacity=4)
    for seq in range(6):
        buf.push(100, Msg(seq, 100))
    assert len(buf) == 4 and buf.overflowed == 2
    assert buf.pop(100) == Msg(5, 100)
    assert buf.superseded == 3 and buf.pop(100) is None


@pytest.mark.parametrize("kwargs", [{"max_extra_ns": -1}, {"max_extra_ns": 0, "capacity": 0}])
def test_bad_arguments_are_refused(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        PlayoutBuffer(**kwargs)


def test_a_sample_past_the_hold_plus_max_late_is_not_used_and_counted() -> None:
    """Samples that queued upstream come at a steady rate but ever older: once one is
    older than the hold plus ``max_late_ns`` when due, the tick gets nothing."""
    late_ns, n = 5 * PERIOD_NS, 40
    sent = [k * PERIOD_NS - (2 + k // 2) * PERIOD_NS for k in range(n)]  # ages grow
    hold = 2 * PERIOD_NS + PERIOD_NS  # the smallest delay seen, plus the extra

    def deliver(buf: PlayoutBuffer) -> list[int]:
        ages = []  # age of the sample handed out at each tick (-1: none)
        for k in range(n):
            buf.push(k * PERIOD_NS, Msg(k, sent[k]))
            out = buf.pop(k * PERIOD_NS)
            ages.append(-1 if out is None else k * PERIOD_NS - out.t_send_ns)
        return ages

    bounded: PlayoutBuffer = PlayoutBuffer(PERIOD_NS, max_late_ns=late_ns)
    ages = deliver(bounded)
    used = [a for a in ages if a >= 0]
    assert used and max(used) <= hold + late_ns
    assert bounded.late > 0 and ages[-10:] == [-1] * 10
    # Without the bound the same stream is used to the end, ever older.
    plain: PlayoutBuffer = PlayoutBuffer(PERIOD_NS)
    ages = deliver(plain)
    assert plain.late == 0 and ages[-1] > hold + late_ns


def test_max_late_must_be_nonnegative() -> None:
    with pytest.raises(ValueError, match="max_late_ns"):
        PlayoutBuffer(0, max_late_ns=-1)
