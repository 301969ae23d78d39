"""The verdict of a run (deploy/analysis/stability.py): constructed signals, real runs."""

from __future__ import annotations

import numpy as np
import pytest

from common.config import ScenarioConfig, to_toml
from common.telemetry import vector_columns
from deploy.analysis import compare, stability
from deploy.analysis.stability import classify

DT = 1e-3
N = 20000  # 20 s
T = np.arange(N) * DT


def _put(table: dict, name: str, value: np.ndarray) -> None:
    for i, col in enumerate(vector_columns(name)):
        table[col] = np.ascontiguousarray(value[:, i], dtype=float)


def run_tables() -> tuple[dict, dict]:
    """A quiet engaged run: the operator moves the master along a slow circle, the
    slave follows it exactly, pressing 2.5 N on the plane from 2 s on."""
    circle = np.stack([0.1 + 0.009 * np.cos(0.8 * T), 0.009 * np.sin(0.8 * T), 0.05 + 0 * T], 1)
    velocity = np.gradient(circle, DT, axis=0)
    zero = np.zeros((N, 3))
    f_e = zero.copy()
    f_e[T >= 2.0, 2] = -2.5
    mode = np.r_[1.0, np.zeros(N - 1)]
    master = {"t": T, "mode": mode, "rx_invalid": np.zeros(N), "rx_seq": np.arange(N) - 1.0}
    slave = {"t": T, "mode": mode.copy(), "rx_invalid": np.zeros(N), "rx_seq": np.arange(N) - 1.0}
    for name, value in (("x_m", circle), ("x_d", circle), ("xd_true_m", velocity)):
        _put(master, name, value)
    _put(master, "f_h", -f_e)
    for name in ("xd_hat_m", "xdd_hat_m"):
        _put(master, name, zero)
    for name, value in (("x_s", circle), ("x_ref", circle), ("xd_ref", velocity)):
        _put(slave, name, value)
    _put(slave, "f_e", f_e)
    return master, slave


def verdict(master, slave, bounds=()):
    return classify(master, slave, ScenarioConfig(), list(bounds))


def test_a_quiet_run_with_contact_made_and_broken_is_stable():
    master, slave = run_tables()
    slave["f_e_z"] = np.where((T > 9.0) & (T < 10.0), 0.0, slave["f_e_z"])  # lifted once
    assert verdict(master, slave).kind == "stable"


def ring(amplitude: float, hz: float, growth_per_s: float = 0.0, start_s: float = 3.0):
    envelope = amplitude * np.exp(growth_per_s * (T - start_s))
    return np.where(T >= start_s, envelope * np.sin(2 * np.pi * hz * (T - start_s)), 0.0)


def test_a_sustained_force_ring_is_oscillating_with_its_amplitude_and_frequency():
    master, slave = run_tables()
    slave["f_e_z"] = slave["f_e_z"] + ring(3.0, 2.0)
    v = verdict(master, slave)
    assert v.kind == "oscillating" and not v.stable, v
    assert v.oscillation.signal == "f_e_z"
    assert v.oscillation.frequency_hz == pytest.approx(2.0, rel=0.02)
    assert v.oscillation.amplitude == pytest.approx(3.0, rel=0.1)


def test_a_ring_that_decays_has_converged():
    master, slave = run_tables()
    slave["f_e_z"] = slave["f_e_z"] + ring(3.0, 2.0, growth_per_s=-1.5)
    assert verdict(master, slave).kind == "stable"


def test_a_ring_below_the_threshold_is_not_an_oscillation():
    master, slave = run_tables()
    slave["f_e_z"] = slave["f_e_z"] + ring(0.8 * stability.OSCILLATION_FORCE_N, 2.0)
    assert verdict(master, slave).kind == "stable"


def test_a_growing_ring_is_diverging():
    master, slave = run_tables()
    slave["f_e_z"] = slave["f_e_z"] + ring(0.6, 1.0, growth_per_s=0.15)
    v = verdict(master, slave)
    assert v.kind == "diverging" and v.oscillation.growing, v


def test_a_slave_shaking_while_the_operator_holds_is_oscillating():
    master, slave = run_tables()
    shake = ring(0.004, 3.0)  # 4 mm at 3 Hz on y, and the master dragged along
    slave["x_s_y"] = slave["x_s_y"] + shake
    master["x_m_y"] = master["x_m_y"] + shake / 2.7
    v = verdict(master, slave)
    assert v.kind == "oscillating" and v.oscillation.signal == "x_err_y", v
    # The same motion where the operator means it (a 3 Hz tremor of the intended path):
    # the task, not a limit cycle.
    master["x_d_y"] = master["x_m_y"].copy()
    assert verdict(master, slave).kind == "stable"


def test_a_soft_law_lagging_the_operators_circle_is_not_an_oscillation():
    # The slave lags its reference by 0.3 s along the circle: a 2 mm periodic error at
    # the task's own rhythm, which the operator's intended path has too.
    master, slave = run_tables()
    lag = round(0.3 / DT)
    for axis in "xy":
        x = slave[f"x_ref_{axis}"]
        slave[f"x_s_{axis}"] = np.r_[np.full(lag, x[0]), x[:-lag]]
    assert verdict(master, slave).kind == "stable"


def test_the_safety_layer_stopping_the_run_is_held_with_its_rule():
    master, slave = run_tables()
    slave["mode"] = slave["mode"].copy()
    slave["mode"][15000:] = 2
    v = verdict(master, slave)
    assert v.kind == "held" and "slave FAULT at 15 s" in v.reason

    # A HOLD on samples the slave rejected: the master's reference was too fast.
    master, slave = run_tables()
    slave["mode"] = slave["mode"].copy()
    slave["mode"][8000:] = 1
    slave["rx_invalid"] = np.where(T >= 7.99, 5.0, 0.0)
    slave["rx_seq"] = np.where(T >= 7.98, 7979.0, slave["rx_seq"])
    master["xd_hat_m_x"] = np.where(T >= 7.98, 5.0, 0.0)
    v = verdict(master, slave)
    assert v.kind == "held" and "max_reference_velocity_m_per_s" in v.reason, v
    # The same HOLD with nothing rejected is the channel's losses: not a verdict.
    slave["rx_invalid"] = np.zeros(N)
    assert verdict(master, slave).kind == "stable"


def test_bounds_crossed_and_non_finite_states_are_diverging():
    master, slave = run_tables()
    v = verdict(master, slave, ["|F_e| 60 N > 50 N"])
    assert v.kind == "diverging" and "|F_e|" in v.reason
    assert classify(master, slave, ScenarioConfig(), [], finite=False).kind == "diverging"


def test_position_force_past_its_limit_on_the_paper_task_is_not_stable():
    # pf at 500 ms each way: contact made and broken every few seconds at 17 N peaks for
    # a 2.5 N press, which the bounds of a box (50 N, 0.2 m) called stable.
    config = compare.cell_config(compare.resolve_task("paper-td0"), "pf", 0.5, 0.0, 0.0)
    row = compare.run_cell(to_toml(config))
    assert row["error"] == "", row["error"]
    assert row["verdict"] == "oscillating" and not row["stable"], row
    assert row["osc_signal"] == "f_e_z" and row["osc_amplitude"] > 10.0
    # At 10 ms the same law is stable.
    config = compare.cell_config(compare.resolve_task("paper-td0"), "pf", 0.01, 0.0, 0.0)
    row = compare.run_cell(to_toml(config))
    assert row["verdict"] == "stable", row
