"""One station side, stepped by every driver: the order of one tick, and its link ends."""

from __future__ import annotations

from dataclasses import dataclass

import msgpack
import numpy as np

from channel.link import Link
from channel.models import make_delay_model
from common.config import LinkConfig
from common.messages import SlaveForce, decode_slave_force, encode
from common.playout import PassThrough, PlayoutBuffer
from common.side import Discard, Side, drive
from common.transport import ZenohInbound

PERIOD_NS = 1_000_000


@dataclass(frozen=True)
class Msg:
    seq: int
    t_send_ns: int


class EchoNode:
    """Records what it was given; sends its own tick count."""

    def __init__(self) -> None:
        self.inboxes: list[Msg | None] = []
        self.record = (0.0, 0.0)

    def tick(self, t_ns: int, inbox: Msg | None) -> Msg:
        self.inboxes.append(inbox)
        self.record = (t_ns * 1e-9, -1.0 if inbox is None else float(inbox.seq))
        return Msg(len(self.inboxes) - 1, t_ns)


class ListIn:
    def __init__(self, per_tick: dict[int, list[tuple[int, Msg]]]) -> None:
        self.per_tick = per_tick

    def arrivals(self, t_ns: int):
        return self.per_tick.get(t_ns // PERIOD_NS, [])


class Collect:
    def __init__(self) -> None:
        self.sent: list[tuple[int, Msg]] = []

    def send(self, t_ns: int, msg: Msg) -> None:
        self.sent.append((t_ns, msg))


def test_a_tick_receives_chooses_ticks_sends_and_logs_in_that_order():
    # Samples 0..2 sent at ticks 0..2 arrive one tick later; sample 1 also a second time
    # (stale); the buffer holds each a period: due two ticks after it was sent.
    arrivals = {k + 1: [(PERIOD_NS * (k + 1), Msg(k, k * PERIOD_NS))] for k in range(3)}
    arrivals[3].append((3 * PERIOD_NS, Msg(1, PERIOD_NS)))
    node, out = EchoNode(), Collect()
    cell = np.zeros(1, dtype=np.int64)
    side = Side(
        node,
        ("t", "got"),
        6,
        ListIn(arrivals),
        out,
        PlayoutBuffer(PERIOD_NS),
        committed_cell=cell,
        audit=True,
    )
    drive((side,), 6, PERIOD_NS)
    assert [m.seq if m else None for m in node.inboxes] == [None, None, 0, 1, 2, None]
    assert [(t, m.seq) for t, m in out.sent] == [(k * PERIOD_NS, k) for k in range(6)]
    table, delivery = side.table(), side.delivery_table()
    assert list(table["got"]) == [-1, -1, 0, 1, 2, -1]
    # What the buffer knew when it chose: after tick k's arrivals, before its pop.
    assert list(delivery["rx_newest_seq"]) == [-1, 0, 1, 2, 2, 2]
    assert list(delivery["rx_accepted"]) == [0, 1, 2, 3, 3, 3]  # the stale copy is not
    assert list(delivery["playout_hold_ms"]) == [0.0] + [2.0] * 5
    assert side.playout.stale == 1
    side.flush()
    assert cell[0] == 6 == side.log.committed


def test_the_lockstep_link_is_an_inbound_end():
    link = Link(make_delay_model(LinkConfig(model="constant", delay_s=0.002), 1e-3, 0, "m2s"))
    node = EchoNode()
    side = Side(node, ("t", "got"), 8, link, Discard(), PassThrough())
    for k in range(8):
        link.send(k * PERIOD_NS, Msg(k, k * PERIOD_NS))
        side.step(k * PERIOD_NS)
    # Sent at k, released at k + 2, handed out on arrival by the pass-through.
    assert [m.seq if m else None for m in node.inboxes] == [None, None, *range(6)]
    assert link.delivered == 6 and link.pending == 2


class FakeRing:
    """The subscriber's ring: payloads to take, and a clock that advances per take."""

    def __init__(self, payloads: list[bytes], clock: list[int], step_ns: int) -> None:
        self.payloads, self.clock, self.step_ns = list(payloads), clock, step_ns

    def try_take(self) -> bytes | None:
        if not self.payloads:
            return None
        self.clock[0] += self.step_ns
        return self.payloads.pop(0)


def test_zenoh_inbound_stamps_late_samples_by_when_they_were_taken():
    now = [10_000_000_000]
    good = [encode(SlaveForce(s, 0, (0.0, 0.0, 0.0))) for s in range(3)]
    bad = [b"\xc1", msgpack.packb([1, 2, 0, 0, float("nan"), 0.0, 0.0])]
    ring = FakeRing([good[0], bad[0], good[1], bad[1], good[2]], now, step_ns=300_000)
    inbound = ZenohInbound(ring, decode_slave_force, PERIOD_NS, clock=lambda: now[0])
    inbound.origin_ns = now[0]  # tick 0 is now; each take costs 0.3 ms
    got = list(inbound.arrivals(0))
    # Taken 0.3, 0.9 and 1.5 ms after the grid point: on time (stamped 0), then late
    # (stamped when taken), so that a stalled drain never passes for an early arrival.
    assert [(t, m.seq) for t, m in got] == [(0, 0), (900_000, 1), (1_500_000, 2)]
    assert inbound.received == 5 and inbound.rejected == 2
    assert sum(inbound.reasons.values()) == 2 and len(inbound.reasons) == 2
