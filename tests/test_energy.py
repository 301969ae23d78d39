"""The terminal energy (deploy/analysis/energy.py) on cases with a known answer."""

from __future__ import annotations

import numpy as np
import pytest

from common.telemetry import vector_columns
from deploy.analysis.energy import port_work, terminal_energy

DT = 1e-3
N = 4000
K_P, K_F = 2.7, 1.5


def _put(table: dict, name: str, value: np.ndarray) -> None:
    for i, col in enumerate(vector_columns(name)):
        table[col] = np.ascontiguousarray(value[:, i], dtype=float)


def tables(f_h, xd_m, f_e, xd_s, t_m=None, t_s=None) -> tuple[dict, dict]:
    t = np.arange(N) * DT
    master = {"t": t if t_m is None else t_m}
    slave = {"t": t if t_s is None else t_s}
    _put(master, "f_h", f_h)
    _put(master, "xd_true_m", xd_m)
    _put(slave, "f_e", f_e)
    _put(slave, "xd_true_s", xd_s)
    return master, slave


def motion() -> tuple[np.ndarray, np.ndarray]:
    """A master velocity along all three axes (a few sines) and a force of its own."""
    t = np.arange(N) * DT
    v = np.stack([0.05 * np.sin(3 * t), 0.02 * np.cos(5 * t), -0.03 * np.sin(2 * t + 1)], 1)
    f = np.stack([1.0 + np.sin(7 * t), -0.5 * np.cos(t), 2.0 * np.sin(4 * t)], 1)
    return v, f


def test_an_ideal_transparent_teleoperator_is_lossless():
    # x_s = k_p x_m and F_h = k_f F_e at every instant: E(t) = 0 throughout.
    v_m, f_e = motion()
    master, slave = tables(K_F * f_e, v_m, f_e, K_P * v_m)
    e = terminal_energy(master, slave, position_scale=K_P, force_scale=K_F)
    assert np.max(np.abs(e.energy_j)) < 1e-12
    assert e.min_j > -1e-12
    assert e.hand_j == pytest.approx(e.environment_j, abs=1e-12) and abs(e.hand_j) > 1e-3


def test_a_damper_at_the_hand_takes_b_times_the_integral_of_v_squared():
    t = np.arange(N) * DT
    omega = 2 * np.pi  # 4 whole periods in 4 s
    v = np.zeros((N, 3))
    v[:, 1] = 0.1 * np.sin(omega * t)
    b = 7.0
    master, slave = tables(b * v, v, np.zeros((N, 3)), np.zeros((N, 3)))
    e = terminal_energy(master, slave, position_scale=K_P, force_scale=K_F)
    # b * integral of (0.1 sin)^2 over 4 s = b * 0.01 * 2
    assert e.energy_j[-1] == pytest.approx(b * 0.01 * 2.0, rel=2e-3)
    assert e.min_j == 0.0


def test_a_slave_that_does_work_on_the_environment_unasked_gives_negative_energy():
    # The hand still; the slave presses down on the plane (F_e < 0 on z) moving down:
    # 2 N x 0.01 m/s = 0.02 W into the environment, the teleoperator's own making.
    f_e = np.tile([0.0, 0.0, -2.0], (N, 1))
    xd_s = np.tile([0.0, 0.0, -0.01], (N, 1))
    master, slave = tables(np.zeros((N, 3)), np.zeros((N, 3)), f_e, xd_s)
    e = terminal_energy(master, slave, position_scale=K_P, force_scale=K_F)
    expected = -(K_F / K_P) * 0.02 * (N - 1) * DT
    assert e.min_j == pytest.approx(expected, rel=1e-9)
    assert e.t_min_s == pytest.approx((N - 1) * DT)
    assert e.environment_j == pytest.approx(-expected, rel=1e-9)


def test_each_side_is_integrated_on_its_own_clock():
    # The slave logged on a clock 0.4 ms behind the master's, with one tick stalled
    # (5 ms): its work at the master's times is the same as on a shared clock.
    f_e = np.tile([0.0, 0.0, -2.0], (N, 1))
    xd_s = np.tile([0.0, 0.0, -0.01], (N, 1))
    t_s = np.arange(N) * DT - 0.0004
    t_s[2000:] += 0.004
    master, slave = tables(np.zeros((N, 3)), np.zeros((N, 3)), f_e, xd_s, t_s=t_s)
    e = terminal_energy(master, slave, position_scale=1.0, force_scale=1.0)
    t_m = master["t"]
    expected = -0.02 * np.clip(t_m - t_s[0], 0.0, t_s[-1] - t_s[0])
    assert np.allclose(e.energy_j, expected, atol=1e-12)


def test_port_work_is_the_held_force_times_the_velocity_the_step_ends_with():
    t = np.array([0.0, 0.001, 0.002, 0.004])
    force = np.array([[1.0, 0, 0], [2.0, 0, 0], [3.0, 0, 0], [4.0, 0, 0]])
    velocity = np.array([[9.0, 0, 0], [1.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]])
    # 1 x 1 x 1 ms, 2 x 1 x 1 ms, 3 x 2 x 2 ms; the last force and first velocity unused
    assert np.allclose(port_work(t, force, velocity), [0.0, 0.001, 0.003, 0.015])
