"""Every scheme behind the one seam: same stations, same safety, same drivers.

Each scheme's defining property has its own test file (test_scheme_<name>.py); this one
checks what the seam promises for all of them: the paper's runs unchanged, the payload
each scheme declares is what it sends, every command within the safety layer's limits
(with laws that ask for more, so that a broken limit fails), and the same three
real-time processes running any scheme.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

from common import schemes
from common.config import replace_path, to_toml
from common.messages import SCHEMA_VERSION, SCHEMA_VERSION_AUX, encode
from common.safety import Mode
from deploy.lockstep import run_lockstep
from deploy.realtime import launch, terminate
from deploy.run.tables import read_table
from deploy.scenarios import resolve, with_overrides
from master_station.node import MasterNode
from slave_station.node import SlaveNode

ROOT = Path(__file__).resolve().parents[1]


def _config(scheme: str, duration_s: float = 2.0, td_s: float = 0.0):
    return with_overrides(resolve("paper-td0"), duration_s=duration_s, td_s=td_s, scheme=scheme)


def test_paper_is_the_default_and_its_runs_are_unchanged_by_naming_it() -> None:
    """``[scheme] name = "paper"`` is the default, and naming it changes no bit."""
    base = resolve("paper-td0")
    assert base.scheme.name == "paper"
    short = with_overrides(base, duration_s=1.5)
    a = run_lockstep(short, split=False)
    b = run_lockstep(_config("paper", 1.5), split=False)
    for side in ("master", "slave"):
        ta, tb = getattr(a, side), getattr(b, side)
        assert set(ta) == set(tb)
        for name in ta:
            assert np.array_equal(ta[name], tb[name], equal_nan=True), (side, name)


def _back_to_back(master: MasterNode, slave: SlaveNode, period_s: float, ticks: int):
    """Both nodes ticked back to back (no channel): each tick's two messages, each node
    given the other's message of the tick before."""
    to_slave = to_master = None
    period_ns = round(period_s * 1e9)
    for k in range(ticks):
        t_ns = k * period_ns
        m_msg = master.tick(t_ns, to_master)
        s_msg = slave.tick(t_ns, to_slave)
        to_slave, to_master = m_msg, s_msg
        yield m_msg, s_msg


@pytest.mark.parametrize("name", schemes.NAMES)
def test_each_scheme_sends_its_payload_and_stays_engaged(name: str) -> None:
    """Both nodes ticked back to back (no channel): the payload is the declared length
    (the paper's messages stay version 1), and both stations engage and stay engaged.
    (The torque limits: :func:`test_every_applied_torque_is_within_the_limits`.)"""
    config = _config(name)
    want = schemes.payload(name)
    master, slave = MasterNode(config), SlaveNode(config)
    for m_msg, s_msg in _back_to_back(master, slave, config.period_s, 1500):
        assert len(m_msg.aux) == want.m2s and len(s_msg.aux) == want.s2m
    assert master.station.mode is Mode.ENGAGED and slave.station.mode is Mode.ENGAGED
    assert all(math.isfinite(v) for v in m_msg.aux + s_msg.aux)
    for msg in (m_msg, s_msg):  # a payload travels as version 2, none (the paper's) as 1
        version = msgpack.unpackb(encode(msg))[0]
        assert version == (SCHEMA_VERSION_AUX if msg.aux else SCHEMA_VERSION)
    if name == "paper":
        assert want == schemes.Payload(0, 0)


class _Greedy:
    """A law that asks for ``factor`` times its torques from tick ``start`` on (and for
    NaN, inf, -inf on one tick): everything else is the wrapped law's."""

    def __init__(self, law: object, factor: float, start: int = 200, bad: int = 150) -> None:
        self._law, self._factor, self._start, self._bad = law, factor, start, bad
        self.ticks = 0
        self.wanted: list[list[float]] = []

    def __getattr__(self, name: str) -> object:
        return getattr(self._law, name)

    def step(self, *args: object, **kw: object) -> list[float]:
        tau = list(self._law.step(*args, **kw))
        self.ticks += 1
        if self.ticks == self._bad:
            tau = [math.nan, math.inf, -math.inf]
        elif self.ticks >= self._start:
            tau = [self._factor * t for t in tau]
        self.wanted.append(tau)
        return tau


def _check_applied(
    applied: list[list[float]], wanted: list[list[float]], limit: tuple, step: tuple
) -> None:
    """Every applied torque finite, within +-limit and within step of the previous one;
    and the law did ask for more than the limit (else the check proves nothing)."""
    tau = np.asarray(applied, dtype=float)
    lim, stp = np.asarray(limit), np.asarray(step)
    assert np.all(np.isfinite(tau))
    assert np.all(np.abs(tau) <= lim + 1e-12), np.abs(tau).max(axis=0)
    assert np.all(np.abs(np.diff(tau, axis=0)) <= stp + 1e-12)
    asked = np.asarray(wanted, dtype=float)
    assert np.any(np.where(np.isfinite(asked), np.abs(asked), 0.0) > lim)
    assert np.any(~np.isfinite(asked))


@pytest.mark.parametrize("name", schemes.NAMES)
def test_every_applied_torque_is_within_the_limits(name: str) -> None:
    """Each scheme's laws, made to ask for 1000 times their torques (and once for NaN and
    inf), through both stations: every torque the master's device and the slave's robot
    are commanded is finite, within the guard's limit and step, whatever the law wanted.
    The torques are taken where they reach the actuators, not from the guard."""
    config = _config(name)
    master, slave = MasterNode(config), SlaveNode(config)
    laws = (_Greedy(master.station.controller, 1e3), _Greedy(slave.station.controller, 1e3))
    master.station.controller, slave.station.controller = laws
    sent_m: list[list[float]] = []
    sent_s: list[list[float]] = []
    send, actuate = master.device.send_joint_torques, slave.robot.actuate
    master.device.send_joint_torques = lambda tau: (sent_m.append(list(tau)), send(tau))[1]
    slave.robot.actuate = lambda tau, *a, **kw: (sent_s.append(list(tau)), actuate(tau, *a, **kw))[
        1
    ]
    for _ in _back_to_back(master, slave, config.period_s, 800):
        pass
    safety = config.safety
    _check_applied(
        sent_m, laws[0].wanted, safety.master_torque_limit_nm, safety.master_torque_step_nm
    )
    _check_applied(
        sent_s, laws[1].wanted, safety.slave_torque_limit_nm, safety.slave_torque_step_nm
    )


def test_an_unknown_scheme_is_refused_before_anything_runs(tmp_path: Path) -> None:
    """The command line refuses it by name (exit 2), the loader names the key."""
    run = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "sim", "--scheme", "nope", "--out", str(tmp_path)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert run.returncode == 2 and "nope" in run.stderr
    assert not any(tmp_path.iterdir())
    with pytest.raises(Exception, match="scheme.name"):
        replace_path(resolve("paper-td0"), "scheme.name", "nope")


@pytest.mark.slow
@pytest.mark.parametrize("name", [n for n in schemes.NAMES if n != "paper"])
def test_each_scheme_runs_as_three_real_time_processes(tmp_path: Path, name: str) -> None:
    """``--scheme`` reaches both stations through the launcher: the three processes end
    cleanly, each station ran the scheme (its summary says so), the slave engages on the
    master's samples, nothing FAULTs, and every logged torque is within the guard's
    limits, set tight enough (master 0.01 N m, slave elbow 0.6 N m) that the laws ask for
    more and the guard must clip. How long a scheme stays engaged in real time depends on the scheduler (wave's
    master chatters when samples come late, and the slave's checks then hold it: README,
    "How the schemes compare"), so it is not asserted here."""
    # limits the laws pass (the master's joints, the slave's elbow under gravity), so that
    # the guard must act for the check below to hold
    tight = replace_path(resolve("paper-td0"), "safety.master_torque_limit_nm", (0.01,) * 3)
    tight = replace_path(tight, "safety.slave_torque_limit_nm", (15.0, 30.0, 0.6))
    scenario = tmp_path / "tight.toml"
    scenario.write_text(to_toml(tight))
    procs = launch(str(scenario), tmp_path, td_s=0.01, duration_s=3.0, teleop_id="sch", scheme=name)
    try:
        deadline = time.monotonic() + 60
        codes = {r: p.wait(max(0.1, deadline - time.monotonic())) for r, p in procs.items()}
    finally:
        terminate(procs)
    assert codes == {"channel": 0, "slave": 0, "master": 0}
    master = read_table(tmp_path / "master.parquet")
    slave = read_table(tmp_path / "slave.parquet")
    for role in ("master", "slave"):
        assert json.loads((tmp_path / f"{role}.json").read_text())["scheme"] == name, role
    engaged = slave["mode"] == float(Mode.ENGAGED)
    assert np.any(engaged) and not np.any(slave["mode"] == float(Mode.FAULT))
    assert not np.any(master["mode"] == float(Mode.FAULT))
    assert np.all(slave["rx_seq"][engaged] >= 0)
    for table, prefix, limit in (
        (master, "tau_m", tight.safety.master_torque_limit_nm),
        (slave, "tau", tight.safety.slave_torque_limit_nm),
    ):
        tau = np.stack([table[f"{prefix}_{j}"] for j in (1, 2, 3)], axis=1)
        assert np.all(np.isfinite(tau)) and np.all(np.abs(tau) <= np.asarray(limit) + 1e-12)
        # the laws asked for more: some joint sat on its limit (the guard clipped it)
        assert np.any(np.isclose(np.abs(tau), np.asarray(limit), rtol=0.0, atol=1e-12))
        assert np.all(np.isfinite(table["p_port_w"]))


@pytest.mark.parametrize("brake", [True, False])
def test_a_faulted_slave_brakes_an_arm_that_was_moving(brake: bool) -> None:
    """FAULT commands gravity compensation and the joint brake: an arm spinning at
    3 rad/s when the fault latches comes to rest within 0.3 s (without the brake it keeps
    turning, as gravity compensation alone lets it: the property broken, shown)."""
    config = _config("pf")
    if not brake:
        config = replace_path(config, "safety.fault_brake_nm_s_per_rad", (0.0, 0.0, 0.0))
    node = SlaveNode(config)
    period_ns = round(config.period_s * 1e9)
    node.tick(0, None)
    node.robot.plant.qd[:] = (3.0, -3.0, 3.0)
    node.station.mode = Mode.FAULT  # as a non-finite reading or a singular arm latches it
    for k in range(1, 301):
        node.tick(k * period_ns, None)
    speed = float(np.abs(node.robot.plant.qd).max())
    assert node.station.mode is Mode.FAULT
    if brake:
        assert speed < 0.05, speed
    else:
        assert speed > 1.0, speed


@pytest.mark.parametrize("name", schemes.NAMES)
def test_a_singular_arm_is_a_fault_for_every_scheme(name: str) -> None:
    """At the stretched-out elbow (q3 = 0: det J = 0) every scheme's law refuses to map a
    task-space force, and the station latches FAULT, as the paper's does."""
    config = replace_path(_config(name), "slave.q0_rad", (0.2, -0.8, 0.0))
    node = SlaveNode(config)
    node.tick(0, None)
    assert node.station.mode is Mode.FAULT
