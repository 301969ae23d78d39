"""Delay and loss models, the scheduler and the lockstep Link and relay that share it."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from channel.link import DelayScheduler, Link
from channel.models import make_delay_model
from common.config import ChannelConfig, LinkConfig, LossConfig, ScenarioConfig
from common.errors import ConfigError
from common.messages import MasterState, decode_master_state, encode
from tests.tools.delay_line import DelayLine

PERIOD_S = 0.001
PERIOD_NS = 1_000_000


@dataclass(frozen=True)
class Msg:
    """Stand-in for a wire message: only ``seq`` matters to a link."""

    seq: int


def _delays(cfg: LinkConfig, n: int, seed: int = 0, direction: str = "m2s") -> list[int | None]:
    model = make_delay_model(cfg, PERIOD_S, seed, direction)
    return [model.next_delay_ns() for _ in range(n)]


def _burst_lengths(lost: np.ndarray) -> np.ndarray:
    """Lengths of the runs of True in a boolean sequence."""
    padded = np.concatenate(([False], lost, [False])).astype(np.int8)
    edges = np.diff(padded)
    return np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)


# --------------------------------------------------------------------------- delay models


@pytest.mark.parametrize("delay_s", [0.0, 0.001, 0.05, 0.3333])
def test_constant_is_exact(delay_s: float) -> None:
    cfg = LinkConfig(model="constant", delay_s=delay_s)
    model = make_delay_model(cfg, PERIOD_S, 3, "m2s")
    expected_ns = round(delay_s * 1e9)
    assert all(model.next_delay_ns() == expected_ns for _ in range(2000))
    assert model.nominal_delay_s == delay_s
    assert model.drawn_delay_s is None
    assert model.nominal_delay_samples == pytest.approx(delay_s / PERIOD_S)


def test_unknown_is_drawn_in_range_and_constant() -> None:
    cfg = LinkConfig(model="unknown", range_s=(0.02, 0.2))
    for seed in range(20):
        model = make_delay_model(cfg, PERIOD_S, seed, "m2s")
        drawn = model.drawn_delay_s
        assert drawn is not None and 0.02 <= drawn <= 0.2
        assert model.nominal_delay_s == drawn
        assert {model.next_delay_ns() for _ in range(500)} == {round(drawn * 1e9)}


def test_unknown_reproducible_and_seed_dependent() -> None:
    cfg = LinkConfig(model="unknown", range_s=(0.0, 1.0))

    def draw(seed: int, direction: str) -> float:
        drawn = make_delay_model(cfg, PERIOD_S, seed, direction).drawn_delay_s
        assert drawn is not None
        return drawn

    assert draw(7, "m2s") == draw(7, "m2s")
    assert len({draw(seed, "m2s") for seed in range(10)}) == 10
    assert draw(7, "m2s") != draw(7, "s2m")  # directions are independent streams
    # Uniform on [0, 1): the mean of 200 draws lies within 5 standard errors of 0.5.
    draws = np.array([draw(seed, "m2s") for seed in range(200)])
    assert abs(draws.mean() - 0.5) < 5 * math.sqrt(1 / 12 / 200)


def test_unknown_degenerate_and_inverted_range() -> None:
    model = make_delay_model(LinkConfig(model="unknown", range_s=(0.04, 0.04)), PERIOD_S, 1, "s2m")
    assert model.drawn_delay_s == 0.04
    with pytest.raises(ConfigError) as info:
        make_delay_model(LinkConfig(model="unknown", range_s=(0.2, 0.1)), PERIOD_S, 1, "m2s")
    assert "range_s" in info.value.key


def test_varying_within_jitter_bounds_and_uniform() -> None:
    delay_s, jitter_s, n = 0.01, 0.004, 20_000
    cfg = LinkConfig(model="varying", delay_s=delay_s, jitter_s=jitter_s)
    d = np.array(_delays(cfg, n, seed=5))
    lo_ns, hi_ns = round(delay_s * 1e9), round((delay_s + jitter_s) * 1e9)
    assert d.min() >= lo_ns and d.max() <= hi_ns
    # The whole range is used, not a sliver of it.
    assert d.min() < lo_ns + 0.01 * jitter_s * 1e9 and d.max() > hi_ns - 0.01 * jitter_s * 1e9
    mean_s = d.mean() / 1e9
    assert abs(mean_s - (delay_s + jitter_s / 2)) < 5 * jitter_s / math.sqrt(12 * n)
    assert len(np.unique(d)) > n // 2


def test_same_seed_same_sequence_other_seed_or_direction_differs() -> None:
    cfg = LinkConfig(
        model="varying",
        delay_s=0.005,
        jitter_s=0.01,
        loss=LossConfig(model="random", probability=0.2),
    )
    a = _delays(cfg, 3000, seed=11, direction="m2s")
    assert a == _delays(cfg, 3000, seed=11, direction="m2s")
    assert a != _delays(cfg, 3000, seed=12, direction="m2s")
    assert a != _delays(cfg, 3000, seed=11, direction="s2m")


def test_loss_does_not_change_jitter_of_survivors() -> None:
    base = LinkConfig(model="varying", delay_s=0.002, jitter_s=0.003)
    lossy = LinkConfig(
        model="varying",
        delay_s=0.002,
        jitter_s=0.003,
        loss=LossConfig(model="bursty", probability=0.3, mean_burst=4.0),
    )
    clean = _delays(base, 5000, seed=2)
    with_loss = _delays(lossy, 5000, seed=2)
    assert any(d is None for d in with_loss)
    assert all(w == c for w, c in zip(with_loss, clean, strict=True) if w is not None)


# --------------------------------------------------------------------------- loss models


@pytest.mark.parametrize("p", [0.01, 0.1, 0.5])
def test_random_loss_rate_binomial(p: float) -> None:
    n = 20_000
    d = _delays(LinkConfig(loss=LossConfig(model="random", probability=p)), n, seed=21)
    lost = sum(x is None for x in d)
    assert abs(lost - n * p) <= 4 * math.sqrt(n * p * (1 - p))


@pytest.mark.parametrize("model", ["random", "bursty"])
def test_loss_extremes(model: str) -> None:
    never = _delays(LinkConfig(loss=LossConfig(model=model, probability=0.0)), 3000)
    always = _delays(LinkConfig(loss=LossConfig(model=model, probability=1.0)), 3000)
    assert None not in never
    assert all(x is None for x in always)


@pytest.mark.parametrize(("p", "mean_burst"), [(0.2, 5.0), (0.05, 3.0), (0.5, 10.0)])
def test_bursty_rate_and_mean_burst(p: float, mean_burst: float) -> None:
    n = 200_000
    cfg = LinkConfig(loss=LossConfig(model="bursty", probability=p, mean_burst=mean_burst))
    lost = np.array([x is None for x in _delays(cfg, n, seed=8)])
    # A two-state chain's sample mean has variance p(1-p)/n * (1+lam)/(1-lam), with lam
    # its second eigenvalue 1 - p_leave - p_enter.
    p_leave = 1 / mean_burst
    lam = 1 - p_leave - p * p_leave / (1 - p)
    sd_rate = math.sqrt(p * (1 - p) / n * (1 + lam) / (1 - lam))
    assert abs(lost.mean() - p) < 5 * sd_rate
    bursts = _burst_lengths(lost)
    # Geometric lengths: sd sqrt(1 - p_leave) / p_leave per burst.
    sd_burst = math.sqrt(1 - p_leave) / p_leave / math.sqrt(len(bursts))
    assert abs(bursts.mean() - mean_burst) < 5 * sd_burst


def test_random_loss_is_not_bursty() -> None:
    # The contrast the bursty model exists for: with p = 0.2, independent drops come in
    # runs of mean 1/(1-p) = 1.25, far from the 5 asked of the bursty model.
    n = 50_000
    cfg = LinkConfig(loss=LossConfig(model="random", probability=0.2))
    lost = np.array([x is None for x in _delays(cfg, n)])
    assert abs(_burst_lengths(lost).mean() - 1.25) < 0.05


@pytest.mark.parametrize(
    ("p", "mean_burst", "bad_key"), [(0.9, 2.0, "probability"), (0.1, 0.5, "mean_burst")]
)
def test_bursty_rejects_unreachable(p: float, mean_burst: float, bad_key: str) -> None:
    cfg = LinkConfig(loss=LossConfig(model="bursty", probability=p, mean_burst=mean_burst))
    with pytest.raises(ConfigError) as info:
        make_delay_model(cfg, PERIOD_S, 0, "m2s")
    assert info.value.key.endswith(bad_key)


def test_rejects_bad_period_and_seed() -> None:
    with pytest.raises(ConfigError):
        make_delay_model(LinkConfig(), 0.0, 0, "m2s")
    with pytest.raises(ConfigError):
        make_delay_model(LinkConfig(), PERIOD_S, -1, "m2s")


# --------------------------------------------------------------------------- link


def _run_lockstep(link: Link, n: int, initial: Msg) -> list[Msg]:
    """Send then receive at every tick; a station holds the last message it received."""
    held = initial
    out = []
    for k in range(n):
        link.send(k * PERIOD_NS, Msg(k))
        got = link.receive(k * PERIOD_NS)
        if got is not None:
            held = got
        out.append(held)
    return out


@pytest.mark.parametrize("n_samples", [0, 1, 5, 37])
def test_link_constant_equals_delay_line(n_samples: int) -> None:
    cfg = LinkConfig(model="constant", delay_s=n_samples * PERIOD_S)
    link = Link(make_delay_model(cfg, PERIOD_S, 0, "m2s"))
    initial = Msg(-1)
    line = DelayLine(n_samples, initial)
    n = 500
    assert _run_lockstep(link, n, initial) == [line.push(Msg(k)) for k in range(n)]
    assert link.sent == n and link.lost == 0 and link.superseded == 0
    assert link.delivered == n - n_samples and link.pending == n_samples


def test_link_varying_keeps_order_unless_reorder() -> None:
    # Jitter of 20 periods makes overtaking certain if the link let it happen.
    def run(reorder: bool) -> tuple[Link, list[int]]:
        cfg = LinkConfig(model="varying", delay_s=0.005, jitter_s=0.02, reorder=reorder)
        link = Link(make_delay_model(cfg, PERIOD_S, 4, "s2m"))
        seqs = [m.seq for m in _run_lockstep(link, 3000, Msg(-1))]
        return link, seqs

    ordered, seqs = run(False)
    assert all(b >= a for a, b in zip(seqs, seqs[1:]))
    assert ordered.reordered == 0 and ordered.superseded > 0
    reordered, seqs = run(True)
    assert reordered.reordered > 0
    assert any(b < a for a, b in zip(seqs, seqs[1:]))


def test_link_ordered_delays_never_below_model() -> None:
    cfg = LinkConfig(model="varying", delay_s=0.003, jitter_s=0.004)
    link = Link(make_delay_model(cfg, PERIOD_S, 9, "m2s"))
    release: dict[int, int] = {}
    for k in range(2000):
        t = k * PERIOD_NS
        link.send(t, Msg(k))
        got = link.receive(t)
        if got is not None:
            release[got.seq] = t
    seq, t_send, delay = link.log_arrays()
    for s, ts, d in zip(seq, t_send, delay):
        if s in release:  # held back by order, never released early
            assert release[s] >= ts + d


def test_link_newest_only_and_counters() -> None:
    link = Link(make_delay_model(LinkConfig(), PERIOD_S, 0, "m2s"))
    assert link.receive(0) is None
    for k in range(3):
        link.send(0, Msg(k))
    assert link.receive(0) == Msg(2)
    assert link.receive(0) is None  # nothing new since the last call
    assert (link.sent, link.delivered, link.superseded) == (3, 1, 2)


def test_link_loss_log_and_conservation() -> None:
    cfg = LinkConfig(
        model="varying",
        delay_s=0.002,
        jitter_s=0.002,
        loss=LossConfig(model="random", probability=0.25),
    )
    link = Link(make_delay_model(cfg, PERIOD_S, 13, "m2s"), log_capacity=10_000)
    _run_lockstep(link, 4000, Msg(-1))
    seq, t_send, delay = link.log_arrays()
    assert len(seq) == 4000 and np.array_equal(seq, np.arange(4000))
    assert np.array_equal(t_send, np.arange(4000) * PERIOD_NS)
    assert link.lost == int((delay == -1).sum()) > 0
    kept = delay[delay >= 0]
    assert kept.min() >= 2_000_000 and kept.max() <= 4_000_000
    assert link.sent == link.lost + link.delivered + link.superseded + link.pending


def test_link_log_is_bounded() -> None:
    link = Link(make_delay_model(LinkConfig(), PERIOD_S, 0, "m2s"), log_capacity=10)
    for k in range(25):
        link.send(k, Msg(k))
    seq, _, _ = link.log_arrays()
    assert list(seq) == list(range(10))
    assert link.log_dropped == 15
    assert link.sent == 25


# --------------------------------------------------------------------------- scheduler


def test_scheduler_pop_due_and_drain_agree() -> None:
    # The lockstep and the live-clock forms of one release rule: same items, same count.
    cfg = LinkConfig(
        model="varying",
        delay_s=0.001,
        jitter_s=0.01,
        reorder=True,
        loss=LossConfig(model="random", probability=0.1),
    )
    a = DelayScheduler(make_delay_model(cfg, PERIOD_S, 6, "m2s"))
    b = DelayScheduler(make_delay_model(cfg, PERIOD_S, 6, "m2s"))
    for k in range(3000):
        t = k * PERIOD_NS
        assert a.schedule(t, k, k) == b.schedule(t, k, k)
        assert a.next_release_ns() == b.next_release_ns()
        assert list(a.pop_due(t)) == [item for _, _, item in b.drain(lambda t=t: t)]
    assert (a.sent, a.lost, a.reordered, len(a)) == (b.sent, b.lost, b.reordered, len(b))
    assert a.reordered > 0 and a.lost > 0


def test_scheduler_ties_in_send_order_and_fifo_clamp() -> None:
    cfg = LinkConfig(model="varying", delay_s=0.0, jitter_s=0.05)
    sched = DelayScheduler(make_delay_model(cfg, PERIOD_S, 1, "s2m"))
    for k in range(200):
        sched.schedule(0, k, k)
    assert list(sched.pop_due(10**12)) == list(range(200))  # clamped: never overtakes
    assert sched.reordered == 0 and sched.next_release_ns() is None


class _FakePub:
    """Stands in for a Zenoh publisher: records what is put, and when."""

    def __init__(self, clock: _FakeClock) -> None:
        self.clock = clock
        self.out: list[tuple[int, int]] = []

    def put(self, buf: bytes) -> None:
        self.out.append((decode_master_state(buf).seq, self.clock.now))


class _FakeClock:
    """``perf_counter_ns`` stand-in: ``now``, advanced by ``step`` at every read."""

    def __init__(self, step: int = 0) -> None:
        self.now = 0
        self.step = step

    def __call__(self) -> int:
        self.now += self.step
        return self.now


def _fake_direction(config: ScenarioConfig, capacity: int):
    """A relay's m2s direction on a fake clock, publishing to a fake publisher."""
    from channel.relay import Direction

    clock = _FakeClock()
    direction = Direction("m2s", config, decode_master_state, capacity)
    direction.clock = clock
    direction.pub = _FakePub(clock)
    return direction, clock


class _Sample:
    def __init__(self, buf: bytes) -> None:
        self.payload = self
        self._buf = buf

    def to_bytes(self) -> bytes:
        return self._buf


def _wire(seq: int, t_send_ns: int = 0) -> bytes:
    z = (0.0, 0.0, 0.0)
    return encode(MasterState(seq, t_send_ns, z, z, z))


@pytest.mark.parametrize("reorder", [False, True])
def test_relay_direction_releases_as_lockstep_link(reorder: bool) -> None:
    loss = LossConfig(model="bursty", probability=0.15, mean_burst=3.0)
    link_cfg = LinkConfig(
        model="varying", delay_s=0.002, jitter_s=0.015, reorder=reorder, loss=loss
    )
    seed, n = 17, 4000
    config = ScenarioConfig(period_s=PERIOD_S, channel=ChannelConfig(m2s=link_cfg, seed=seed))
    direction, clock = _fake_direction(config, n + 10)
    link: Link = Link(make_delay_model(link_cfg, PERIOD_S, seed, "m2s"), n + 10)
    from_link: list[tuple[int, int]] = []
    for k in range(n):
        t_send = k * PERIOD_NS + (k % 7) * 37_000  # off the grid: ties and near-ties
        clock.now = t_send
        direction.on_sample(_Sample(_wire(k, t_send)))
        if k % 50 == 0:  # rejected: counted, never scheduled, no model draw
            direction.on_sample(_Sample(b"\xc1 not msgpack"))
        link.send(t_send, Msg(k))
        if k % 3 == 2:  # the relay services in bursts; the link is read at the same times
            t = t_send + 250_000
            clock.now = t
            direction.service(0)
            from_link += [(m.seq, t) for m in link.release(t)]
    for t in range(t_send + PERIOD_NS, t_send + 100 * PERIOD_NS, PERIOD_NS):  # the tail
        clock.now = t
        direction.service(0)
        from_link += [(m.seq, t) for m in link.release(t)]

    assert direction.pub.out == from_link  # same samples, same order, same release ticks
    c = direction.counts
    assert list(c) == [
        "received",
        "overflowed",
        "rate_limited",
        "rejected",
        "suspicious",
        "future",
        "late",
        "lost",
        "relayed",
        "reordered",
        "log_dropped",
    ]
    assert c["overflowed"] == c["rate_limited"] == c["suspicious"] == c["late"] == 0
    assert c["received"] - c["rejected"] == link.sent == n
    assert c["rejected"] == n // 50
    assert (c["lost"], c["relayed"], c["reordered"]) == (link.lost, link.delivered, link.reordered)
    assert c["lost"] > 0 and (c["reordered"] > 0) == reorder
    assert c["log_dropped"] == link.log_dropped == 0
    # The relay's log (in release order for the relayed, at arrival for the lost) holds the
    # link's sends; a lost sample is NaN t_out in one and delay -1 in the other.
    seq, t_send_ns, delay_ns = link.log_arrays()
    rows = direction.log[: direction.n_log]
    order = np.argsort(rows[:, 0], kind="stable")
    assert np.array_equal(rows[order, 0], seq)
    assert np.allclose(rows[order, 1], t_send_ns * 1e-9, rtol=0, atol=1e-12)
    assert np.array_equal(np.isnan(rows[order, 2]), delay_ns == -1)


def test_relay_direction_reads_the_clock_per_sample() -> None:
    # Each release is decided and each publish time logged on a fresh clock reading.
    link_cfg = LinkConfig(model="constant", delay_s=0.0)
    config = ScenarioConfig(period_s=PERIOD_S, channel=ChannelConfig(m2s=link_cfg))
    direction, clock = _fake_direction(config, 100)
    for k in range(5):
        direction.on_sample(_Sample(_wire(k)))
    clock.step = 1_000
    direction.service(0)
    t_out = direction.log[:5, 2] * 1e9
    assert [s for s, _ in direction.pub.out] == list(range(5))
    assert np.allclose(np.diff(t_out), 2_000, rtol=0, atol=1e-3)  # release check + t_out read


def test_a_flood_is_cut_in_the_callback_and_never_makes_a_pass_long() -> None:
    """100k valid-looking samples in 0.1 s: cut before a copy, bounded passes, all counted."""
    from channel import relay

    direction, clock = _fake_direction(ScenarioConfig(period_s=PERIOD_S), 1000)
    passes = 0
    for k in range(100_000):
        clock.now = k * 1_000  # 1 us apart: a thousand times the loop rate
        direction.on_sample(_Sample(_wire(k, clock.now)))
        if k % 100 == 99:  # the relay loop wakes now and then, as under load
            while direction.service(0):
                passes += 1
            passes += 1
    c = direction.counts
    assert c["received"] == 100_000
    admitted = c["received"] - c["rate_limited"]
    # Admitted at the configured rate (twice the loop rate) plus the burst, never more.
    assert admitted <= relay.RATE_PER_PERIOD * 100 + relay.BURST + 1
    assert c["relayed"] == admitted and c["reordered"] == c["overflowed"] == 0
    assert passes <= 100_000 // relay.PER_PASS + 1000


def test_a_full_queue_drops_the_oldest_admitted_and_counts_them() -> None:
    from channel import relay

    direction, clock = _fake_direction(ScenarioConfig(period_s=PERIOD_S), 1000)
    n = relay.QUEUE_DEPTH + 40
    for k in range(n):  # at the loop rate (all admitted), while the relay loop is stalled
        clock.now = k * round(PERIOD_S * 1e9)
        direction.on_sample(_Sample(_wire(k, clock.now)))
    while direction.service(0):
        pass
    c = direction.counts
    assert c["received"] == n and c["rate_limited"] == 0 and c["overflowed"] == 40
    # Of the newest kept, what is past its time when the loop comes back is dropped as
    # late, never relayed late; the rest goes out in order.
    fresh = round(ScenarioConfig().safety.max_lateness_s / PERIOD_S) + 1
    assert [s for s, _ in direction.pub.out] == list(range(n - fresh, n))
    assert c["late"] == n - 40 - fresh and c["relayed"] == fresh


def test_a_seq_jump_ahead_is_held_until_confirmed_and_cannot_lock_out_the_real_stream() -> None:
    from channel.relay import ADOPT_AFTER, MAX_SEQ_JUMP, Admission

    adm = Admission(rate_hz=1e9, burst=10)
    assert all(adm.in_sequence(s) for s in range(100))
    forged = 100 + 10 * MAX_SEQ_JUMP
    assert not adm.in_sequence(forged)  # one far ahead: suspicious
    assert all(adm.in_sequence(s) for s in range(100, 110))  # the real stream goes on
    assert not adm.in_sequence(forged + 7)  # scattered forgeries never confirm
    assert adm.in_sequence(5)  # going back (a restarted peer) is the playout's call
    # A real jump (the peer back after a long loss) is adopted once it holds up.
    back = [110 + 2 * MAX_SEQ_JUMP + i for i in range(ADOPT_AFTER)]
    got = [adm.in_sequence(s) for s in back]
    assert got == [False] * (ADOPT_AFTER - 1) + [True]
    assert adm.in_sequence(back[-1] + 1)


def test_samples_that_queued_before_the_channel_are_dropped_as_late_never_relayed() -> None:
    """A socket backlog: the master's samples reach the channel ever later after their
    send stamps (half a period more each). The lag is measured from the smallest seen
    (here 3 ms: the network and the grids' offset), and a sample more than
    max_lateness beyond it is dropped and counted, never relayed."""
    direction, clock = _fake_direction(ScenarioConfig(period_s=PERIOD_S), 1000)
    late_ns = direction.late_ns
    for k in range(200):
        t_send = k * PERIOD_NS
        clock.now = t_send + 3 * PERIOD_NS + (k // 2) * PERIOD_NS
        direction.on_sample(_Sample(_wire(k, t_send)))
        direction.service(0)
    out = [s for s, _ in direction.pub.out]
    assert direction.lag_floor_ns == 3 * PERIOD_NS
    extra = [(k // 2) * PERIOD_NS for k in range(200)]
    assert out == [k for k in range(200) if extra[k] <= late_ns]
    assert direction.late == 200 - len(out) > 0
    rows = direction.log[: direction.n_log]
    assert np.isnan(rows[rows[:, 0] >= len(out), 2]).all()  # logged, not relayed


def test_a_sample_stamped_in_the_future_is_refused_and_cannot_lower_the_floor() -> None:
    direction, clock = _fake_direction(ScenarioConfig(period_s=PERIOD_S), 100)
    clock.now = 10 * PERIOD_NS
    direction.on_sample(_Sample(_wire(0, 10 * PERIOD_NS - 100_000)))
    direction.on_sample(_Sample(_wire(1, 10 * PERIOD_NS + 10**9)))  # a second ahead
    direction.service(0)
    assert direction.future == 1 and direction.lag_floor_ns == 100_000
    assert [s for s, _ in direction.pub.out] == [0]


def test_a_late_arrival_is_logged_ahead_of_held_samples_and_the_relayed_stay_in_order() -> None:
    """What CI met at Td = 0.2 s: a stall makes one sample late on arrival while earlier
    ones are held. Its row comes first (rows follow events); the relayed go out in order."""
    link_cfg = LinkConfig(model="constant", delay_s=0.2)
    config = ScenarioConfig(period_s=PERIOD_S, channel=ChannelConfig(m2s=link_cfg))
    direction, clock = _fake_direction(config, 1000)
    stall = 5  # seq 5 reaches the channel past max_lateness after its stamp
    for k in range(10):
        t_send = k * PERIOD_NS
        clock.now = t_send + (direction.late_ns + PERIOD_NS if k == stall else 0)
        direction.on_sample(_Sample(_wire(k, t_send)))
        direction.service(0)
    for t in range(clock.now, clock.now + round(0.2e9) + PERIOD_NS, PERIOD_NS // 4):
        clock.now = t  # the relay loop, on time, releases the held ones
        direction.service(0)
    rows = direction.log[: direction.n_log]
    relayed = np.isfinite(rows[:, 2])
    assert direction.late == 1 and rows[~relayed, 0].tolist() == [stall]
    assert rows[0, 0] == stall  # logged on arrival, before the held 0-4 went out
    assert rows[relayed, 0].tolist() == [k for k in range(10) if k != stall]
