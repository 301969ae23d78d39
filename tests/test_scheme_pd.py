"""``pd``, P+d (common/schemes/pd.py): the damping is its condition (PD-C) for the
channel's delay and the loop's own lag, nothing more (at 0 ms it tracks free motion within
twice the paper's error); it stays bounded at the grid's largest delay (1 s one-way); too
little damping is refused unless ``unsafe_gains``; both port powers are the coupling force
on the arm dotted with that arm's own velocity."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from common import schemes
from common.config import replace_path
from common.errors import ConfigError
from common.schemes import pd
from deploy.analysis.comparison import cell_metrics
from deploy.lockstep import run_lockstep
from deploy.scenarios import resolve, with_overrides
from master_station.node import MasterNode
from slave_station.node import SlaveNode


def _config(td_s: float, duration_s: float = 1.0, **kw):
    return with_overrides(
        resolve("paper-td0"), td_s=td_s, duration_s=duration_s, seed=1, scheme="pd", **kw
    )


def _vec(table: dict, name: str) -> np.ndarray:
    return np.stack([table[f"{name}_{a}"] for a in "xyz"], axis=1)


def test_damping_is_sized_from_the_condition() -> None:
    assert schemes.payload("pd") == schemes.Payload(0, 3)
    for td in (0.0, 0.05, 0.25, 1.0):
        config = _config(td)
        assert schemes.violations(config) == []
        t_m, t_s = pd.delay_bounds(config)
        # the channel's own delay + the playout hold + one tick; no watchdog timeout
        assert t_m == t_s == pytest.approx(td + 0.001 + 0.001)
        k, bm, bs = pd.gains(config)
        margin = config.scheme.pd.damping_margin
        for i in range(3):  # (PD-C) with the margin, exactly
            assert 4 * bm[i] * bs[i] == pytest.approx(margin * k[i] ** 2 * (t_m + t_s) ** 2)
            assert bm[i] <= config.scheme.pd.max_master_damping_n_s_per_m[i] + 1e-12
            assert bs[i] <= config.scheme.pd.max_slave_damping_n_s_per_m[i] + 1e-12
    assert config.scheme.pd.damping_margin == 1.0  # the condition itself, by default
    k0, bm0, bs0 = pd.gains(_config(0.0))
    assert k0 == (300.0, 300.0, 300.0)  # short delay: K as set
    # 0 ms: only the loop's lag (2 ms each way) asks for damping, little but not none
    assert 0.0 < bm0[0] < 0.1 and 0.0 < bs0[0] < 5.0
    assert pd.gains(_config(1.0))[0][0] < 40.0  # 1 s: the caps bind, K comes down


def test_tracks_free_motion_within_twice_the_paper_at_no_delay() -> None:
    """Issue 24's target: at 0 ms, the free-motion tracking RMS (the comparison's
    ``free_rmse_m``) of P+d at its own condition's damping is within 2x of the paper's
    scheme (it was 4.8x with the watchdog's 20 ms in the bound and a margin of 2)."""
    rmse = {}
    for name in ("pd", "paper"):
        config = with_overrides(resolve("paper-td0"), td_s=0.0, scheme=name)
        result = run_lockstep(config, split=False)
        rmse[name] = cell_metrics(result.master, result.slave, config)["free_rmse_m"]
    assert rmse["pd"] < 2.0 * rmse["paper"], rmse


def test_port_powers_use_each_arms_own_velocity() -> None:
    """One definition on both sides (:mod:`common.schemes`): the coupling force the
    channel applies to the arm, dotted with that arm's velocity, negated; at the slave
    its own xd_s, not the reference's velocity xd_ref (which it used to be)."""
    config = _config(0.0)
    kp = config.slave.position_scale
    k = np.asarray(pd.gains(config)[0])
    eye = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))  # any regular J will do
    slave = SlaveNode(config).station
    x_s, xd_s = np.array([0.3, 0.1, 0.2]), (-0.1, 0.2, 0.4)
    x_ref, xd_ref = x_s + np.array([0.01, -0.02, 0.005]), (0.3, 0.1, 0.2)
    q_s = np.asarray(config.slave.q0_rad)
    zero = (0.0, 0.0, 0.0)
    law = slave.controller
    law.step(0.0, q_s, x_s, eye, xd_s, zero, x_ref, xd_ref, zero, zero, 0.001, False, None)
    f_cs = k * (x_ref - x_s)  # eq. (PD-4)
    assert np.allclose(law.iq, f_cs)
    assert law.port_power_w == pytest.approx(-float(f_cs @ np.asarray(xd_s)))
    master = MasterNode(config).station
    x_m, xd_m = np.array([0.1, 0.02, 0.07]), (0.05, -0.02, 0.01)
    peer = SimpleNamespace(aux=tuple(kp * x_m + np.array([0.01, 0.0, -0.01])))
    master.controller.step(np.zeros(3), x_m, eye, xd_m, zero, zero, peer, 1.0, 0.001)
    f_cm = k * (np.asarray(peer.aux) - kp * x_m)  # eq. (PD-1)
    want = -float(f_cm @ (kp * np.asarray(xd_m)))
    assert master.controller.port_power_w == pytest.approx(want)


def test_bounded_at_one_second_delay() -> None:
    config = _config(1.0, duration_s=12.0)
    result = run_lockstep(config, split=False)
    master, slave = result.master, result.slave
    assert (slave["mode"] != 2).all() and (master["mode"] != 2).all()  # no FAULT
    assert slave["rx_invalid"][-1] == 0 and master["rx_invalid"][-1] == 0
    x_s, x_m = _vec(slave, "x_s"), _vec(master, "x_m")
    assert np.isfinite(x_s).all() and np.isfinite(x_m).all()
    assert np.abs(x_s - x_s[0]).max() < 0.15  # m: the task's own extent, no runaway
    assert np.abs(_vec(slave, "xd_hat_s")).max() < 0.1  # m/s
    tau = np.stack([slave[f"tau_{i}"] for i in range(1, 4)], axis=1)
    lim = np.asarray(config.safety.slave_torque_limit_nm)
    assert (np.abs(tau) < 0.999 * lim).all()  # never saturates
    # the slave follows k_p x_m(t - T1), with the lag of a soft spring and heavy damping
    err = np.linalg.norm(x_s - _vec(slave, "x_ref"), axis=1)
    assert err.max() < 0.15  # m: bounded; the lag B_s / K of the soft coupling is long
    energy = np.cumsum(master["p_port_w"] + slave["p_port_w"]) * config.period_s
    assert np.abs(energy).max() < 0.5  # J: the observed channel energy stays bounded


def test_refuses_too_little_damping() -> None:
    config = _config(1.0)
    for field, value in (
        ("master_damping_n_s_per_m", (0.5, 0.5, 0.5)),
        ("slave_damping_n_s_per_m", (10.0, 10.0, 10.0)),
    ):
        config = replace_path(config, f"scheme.pd.{field}", value, "test")
    bad = schemes.violations(config)
    assert len(bad) == 3 and all("4 B_m B_s" in b for b in bad)
    with pytest.raises(ConfigError, match="stability condition"):
        schemes.check_gains(config)
    with pytest.raises(ConfigError, match="stability condition"):
        with_overrides(config)
    unsafe = with_overrides(config, unsafe_gains=True)  # --unsafe-gains runs them
    result = run_lockstep(unsafe, split=False)
    assert result.cycles == 1000
    # the condition holds with enough damping, and a delay past the bound is refused
    ok = replace_path(config, "scheme.pd.master_damping_n_s_per_m", (5.0,) * 3, "test")
    ok = replace_path(ok, "scheme.pd.slave_damping_n_s_per_m", (300.0,) * 3, "test")
    ok = replace_path(ok, "scheme.pd.coupling_stiffness_n_per_m", (20.0,) * 3, "test")
    assert schemes.violations(ok) == []
    bounded = replace_path(config, "scheme.pd.delay_bound_s", 0.5, "test")
    assert any("exceeds pd.delay_bound_s" in b for b in schemes.violations(bounded))
    assert any(
        "damping_margin" in b
        for b in schemes.violations(
            replace_path(_config(0.0), "scheme.pd.damping_margin", 0.5, "test")
        )
    )
