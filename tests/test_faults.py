"""The fault matrix in lockstep (tests/tools/faults.py): lost peers, outages, absurd samples,
restarts, and a fuzz of the decoders and station cycles.

paper-td0, faults about 7 s in, while the slave presses on the plane along the circle
(F_e about -2.5 N).
"""

from __future__ import annotations

import dataclasses
import random

import msgpack
import numpy as np
import pytest

from common.config import replace_path
from common.errors import DecodeError
from common.messages import MasterState, SlaveForce, decode_master_state, decode_slave_force, encode
from common.playout import PlayoutBuffer
from common.safety import Mode
from common.side import Discard, Side
from deploy.scenarios import resolve
from master_station.node import COLUMNS as MASTER_COLUMNS
from master_station.node import MasterNode
from slave_station.node import COLUMNS as SLAVE_COLUMNS
from slave_station.node import SlaveNode
from tests.tools.faults import first_after, joints, ns, rewrite_first, vec
from tests.tools.faults import run as fault_run

PERIOD_NS = 1_000_000
FAULT_S = 7.0
CONFIG = replace_path(resolve("paper-td0"), "duration_s", 25.0)
SAFETY = CONFIG.safety
TIMEOUT_NS = SAFETY.peer_timeout_periods * PERIOD_NS
_ns = ns


def run(end_s: float, **faults):
    """Both sides of paper-td0 for ``end_s`` with the faults (tests.tools.faults.run)."""
    r = fault_run(CONFIG, end_s, **faults)
    return r.master, r.slave, r.master_playout, r.slave_playout


@pytest.fixture(scope="module")
def clean():
    return run(13.0)


def assert_commands_safe(master, slave, master_restart: int | None = None) -> None:
    """Every torque command finite, within the limits, stepping within the bound.

    ``master_restart``: the row where a new master process took over; its first command
    does not step from the old process's last one.
    """
    tables = [(slave, "tau", SAFETY.slave_torque_limit_nm, SAFETY.slave_torque_step_nm)]
    cut = master_restart or len(master["t"])
    for part in ({k: c[:cut] for k, c in master.items()}, {k: c[cut:] for k, c in master.items()}):
        tables.append((part, "tau_m", SAFETY.master_torque_limit_nm, SAFETY.master_torque_step_nm))
    for table, name, limit, step in tables:
        tau = joints(table, name)
        assert np.isfinite(tau).all()
        assert (np.abs(tau) <= np.array(limit) + 1e-12).all()
        assert (np.abs(np.diff(tau, axis=0)) <= np.array(step) + 1e-12).all()


def rejoin_step_bound(master) -> float:
    """Largest reference step a tick may take: the rejoin speed plus k_p x_m's own."""
    own = np.linalg.norm(np.diff(vec(master, "x_m"), axis=0), axis=1).max()
    return (SAFETY.rejoin_speed_m_per_s * 1e-3 + CONFIG.slave.position_scale * own) * (1 + 1e-9)


def first(mask: np.ndarray) -> int:
    idx = np.flatnonzero(mask)
    assert idx.size, "never"
    return int(idx[0])


def test_the_clean_run_is_engaged_throughout_and_in_contact_at_the_fault_time(clean):
    master, slave, _, _ = clean
    k = round(FAULT_S * 1e3)
    assert (slave["mode"][1:] == Mode.ENGAGED).all() and (master["mode"][2:] == Mode.ENGAGED).all()
    assert slave["f_e_z"][k] < -2.0
    assert_commands_safe(master, slave)


@pytest.mark.parametrize("lost", ["master", "channel"])
def test_peer_lost_in_contact_the_slave_holds_where_it_is(lost):
    window = [(_ns(FAULT_S), _ns(99.0))]
    master, slave, _, _ = run(10.0, m2s_drop=window, s2m_drop=window if lost == "channel" else ())
    k_last = int(slave["rx_seq"].max())  # the master's last sample that got through
    arrived = first(slave["rx_seq"] == k_last)
    hold = arrived + first(slave["mode"][arrived:] == Mode.HOLD)
    # HOLD within the timeout plus two periods of the last sample.
    assert (hold - arrived) * PERIOD_NS <= TIMEOUT_NS + 2 * PERIOD_NS
    assert (slave["mode"][hold:] == Mode.HOLD).all()
    # From then on: the contact force grows by at most 0.2 N, the arm moves at most 2 mm.
    f = np.abs(slave["f_e_z"][hold:])
    assert f[0] > 2.0 and f.max() - f[0] <= 0.2
    x = vec(slave, "x_s")
    assert np.linalg.norm(x[hold:] - x[hold], axis=1).max() <= 2e-3
    assert (np.abs(vec(slave, "xd_ref")[hold:]) == 0.0).all()
    assert_commands_safe(master, slave)


def engaged_on_stale(slave: dict, hold_ns: int, max_late_s: float) -> int:
    """ENGAGED ticks whose master sample was older than the hold plus ``max_late_s``."""
    engaged = slave["mode"] == Mode.ENGAGED
    return int(np.count_nonzero(engaged & (slave["rx_delay_s"] > hold_ns * 1e-9 + max_late_s)))


def test_a_growing_backlog_holds_the_slave_as_a_lost_peer():
    """From 7 s the master's samples queue (one out every two ticks): seconds-old samples
    at a steady rate, the case of an overloaded host. The slave must treat them as a
    silent peer: HOLD where it is, never act on one past its time."""
    master, slave, _, playout = run(10.0, m2s_backlog_s=FAULT_S)
    assert playout.late > 0
    assert engaged_on_stale(slave, playout.hold_ns, SAFETY.max_lateness_s) == 0
    k0 = round(FAULT_S * 1e3)
    hold = first_after(slave["mode"] == Mode.HOLD, k0)
    # The age grows half a period a tick: past max_lateness after 40 ticks, then the
    # watchdog's timeout.
    late_ticks = round(2 * SAFETY.max_lateness_s * 1e3)
    assert hold - k0 <= late_ticks + SAFETY.peer_timeout_periods + 2
    assert (slave["mode"][hold:] == Mode.HOLD).all()
    f, x = np.abs(slave["f_e_z"][hold:]), vec(slave, "x_s")
    assert f[0] > 2.0 and f.max() - f[0] <= 0.2
    assert np.linalg.norm(x[hold:] - x[hold], axis=1).max() <= 2e-3
    assert_commands_safe(master, slave)


def test_without_the_freshness_bound_the_backlog_would_drive_the_arm():
    """The check above can fail: with max_lateness out of reach the slave stays ENGAGED
    on samples seconds old, as it did before the bound."""
    config = replace_path(CONFIG, "safety.max_lateness_s", 1e3)
    r = fault_run(config, 10.0, m2s_backlog_s=FAULT_S)
    assert r.slave_playout.late == 0
    assert (r.slave["mode"][round(FAULT_S * 1e3) :] == Mode.ENGAGED).all()
    assert engaged_on_stale(r.slave, r.slave_playout.hold_ns, SAFETY.max_lateness_s) > 1000
    assert r.slave["rx_delay_s"][-1] > 1.0


@pytest.mark.parametrize("lost", ["slave", "channel"])
def test_peer_lost_the_master_fades_the_rendered_force_to_zero(lost):
    window = [(_ns(FAULT_S), _ns(99.0))]
    master, slave, _, _ = run(8.0, s2m_drop=window, m2s_drop=window if lost == "channel" else ())
    arrived = first(master["rx_seq"] == int(master["rx_seq"].max()))
    hold = first_after(master["mode"] == Mode.HOLD, arrived)
    assert (hold - arrived) * PERIOD_NS <= TIMEOUT_NS + 2 * PERIOD_NS
    rendered = np.abs(vec(master, "f_e_delayed")).max(axis=1)
    assert rendered[hold - 1] > 2.0
    ramp = round(SAFETY.fade_s * 1e3)
    assert (rendered[hold + ramp + 2 :] == 0.0).all()
    assert (np.diff(rendered[hold:]) <= 1e-12).all()  # a fade, never a step up
    assert_commands_safe(master, slave)


def test_reengagement_after_a_three_second_outage_is_bumpless():
    master, slave, _, _ = run(13.0, m2s_drop=[(_ns(FAULT_S), _ns(FAULT_S + 3.0))])
    mode = slave["mode"]
    hold = first_after(mode == Mode.HOLD, round(FAULT_S * 1e3))
    back = first_after(mode == Mode.ENGAGED, hold)
    assert (back - hold) * PERIOD_NS >= 2.9e9  # held for the outage
    # The reference is never stepped: from the held pose it moves at most at the rejoin
    # speed faster than the master's own (scaled) motion.
    x_ref = vec(slave, "x_ref")
    steps = np.linalg.norm(np.diff(x_ref[back - 1 :], axis=0), axis=1)
    assert steps.max() <= rejoin_step_bound(master)
    # It catches up with k_p x_m and tracks it again.
    assert np.allclose(x_ref[-1], CONFIG.slave.position_scale * vec(master, "x_m")[-2], atol=2e-3)
    # Contact kept: the force never leaves the plane's range, and changes smoothly.
    f = slave["f_e_z"][back:]
    assert (f < 0).all() and np.abs(np.diff(f)).max() <= 0.05
    assert_commands_safe(master, slave)


ABSURD = {
    "x_m = 10 m": dict(
        m2s_rewrite=rewrite_first(
            FAULT_S, 5, lambda a, m: dataclasses.replace(m, x_m=(10.0, 10.0, 10.0))
        )
    ),
    "NaN state": dict(
        m2s_rewrite=rewrite_first(
            FAULT_S, 5, lambda a, m: dataclasses.replace(m, xd_m=(float("nan"),) * 3)
        )
    ),
    "F_e = 1e4 N": dict(
        s2m_rewrite=rewrite_first(
            FAULT_S, 5, lambda a, m: dataclasses.replace(m, f_e=(0.0, 0.0, 1e4))
        )
    ),
    "stamped in the future": dict(
        m2s_rewrite=rewrite_first(
            FAULT_S, 5, lambda a, m: dataclasses.replace(m, t_send_ns=a + 10**9)
        )
    ),
}


@pytest.mark.parametrize("case", ABSURD)
def test_absurd_samples_are_counted_and_never_move_the_arm(case, clean):
    master, slave, m_play, s_play = run(13.0, **ABSURD[case])
    assert_commands_safe(master, slave)
    if case == "stamped in the future":
        assert s_play.future == 5 and slave["rx_invalid"].max() == 0
        # the hold is what the clean run settled on: the future samples never moved it
        assert s_play.hold_ns == clean[3].hold_ns
    else:
        table = master if case.startswith("F_e") else slave
        assert table["rx_invalid"].max() == 5
    # The arm goes where the clean run went, within a millimetre or two.
    dev = np.linalg.norm(vec(slave, "x_s") - vec(clean[1], "x_s"), axis=1)
    assert dev.max() <= 2e-3, dev.max()


def test_a_restarted_master_is_rejoined_without_a_jump():
    # The new master starts from its start pose, 7 s into the task: far from the slave.
    master, slave, _, s_play = run(12.0, restart_master_s=FAULT_S)
    assert master["rx_seq"].max() > 0
    mode = slave["mode"]
    hold = first_after(mode == Mode.HOLD, round(FAULT_S * 1e3))
    back = first_after(mode == Mode.ENGAGED, hold)
    steps = np.linalg.norm(np.diff(vec(slave, "x_ref")[back - 1 :], axis=0), axis=1)
    assert steps.max() <= rejoin_step_bound(master)
    assert mode[-1] == Mode.ENGAGED and s_play.stale < 10
    assert_commands_safe(master, slave, master_restart=round(FAULT_S * 1e3))


# ------------------------------------------------------------------------------- fuzz

N_FUZZ = 100_000
PER_TICK = 10


def _adversarial(rng: random.Random, valid: list[bytes]) -> bytes:
    """One message: random bytes, a mutated valid one, or a well-formed extreme one."""
    kind = rng.randrange(5)
    if kind == 0:
        return rng.randbytes(rng.randrange(0, 80))
    if kind == 1:
        b = bytearray(rng.choice(valid))
        for _ in range(rng.randrange(1, 4)):
            b[rng.randrange(len(b))] = rng.randrange(256)
        return bytes(b)
    extremes = [0.0, -0.0, 1e-300, 9.99, -9.99, 10.0, -10.0, 99.9, 1e4, -1e4, 1e5, 3.0, 0.3]
    msg_kind = rng.choice([1, 2])
    n = 9 if msg_kind == 1 else 3
    floats = [
        rng.choice(extremes) if rng.random() < 0.5 else rng.uniform(-10, 10) for _ in range(n)
    ]
    seq = rng.choice([0, 1, rng.randrange(2**63), 2**63 - 1, rng.randrange(1000)])
    t_send = rng.choice([0, rng.randrange(2**40), 2**63 - 1, rng.randrange(10**10)])
    if kind == 3:  # wrong length, wrong kind or wrong version now and then
        floats = floats[: rng.randrange(n + 1)]
        return msgpack.packb([rng.choice([1, 2, 0]), rng.choice([1, 2, 3]), seq, t_send, *floats])
    return msgpack.packb([1, msg_kind, seq, t_send, *floats])


def test_fuzzed_messages_never_crash_a_station_or_reach_an_actuator_unchecked():
    """10^5 random and adversarial messages through the real decoders into both sides."""
    rng = random.Random(1234)
    valid = [
        encode(MasterState(3, 4, (0.1, 0.0, 0.05), (0.0,) * 3, (0.0,) * 3)),
        encode(SlaveForce(3, 4, (0.0, 0.0, -1.0))),
    ]
    n_ticks = N_FUZZ // PER_TICK

    class Fuzzed:
        def __init__(self, decode):
            self.decode, self.decoded, self.rejected = decode, 0, 0

        def arrivals(self, t_ns):
            out = []
            for _ in range(PER_TICK):
                try:
                    out.append((t_ns, self.decode(_adversarial(rng, valid))))
                    self.decoded += 1
                except DecodeError:
                    self.rejected += 1
            return out

    ins = Fuzzed(decode_master_state), Fuzzed(decode_slave_force)
    sides = (
        Side(SlaveNode(CONFIG), SLAVE_COLUMNS, n_ticks, ins[0], Discard(), PlayoutBuffer(0)),
        Side(MasterNode(CONFIG), MASTER_COLUMNS, n_ticks, ins[1], Discard(), PlayoutBuffer(0)),
    )
    for k in range(n_ticks):
        for side in sides:
            side.step(k * PERIOD_NS)
    slave, master = sides[0].table(), sides[1].table()
    assert sum(i.decoded + i.rejected for i in ins) == 2 * N_FUZZ
    assert all(i.decoded > 1000 for i in ins)  # many got through the decoder
    assert_commands_safe(master, slave)
