"""``pf`` (common/schemes/pf.py): position-force tracks at no delay, and goes unstable
past its delay margin on a stiff contact (the loop gain k_f k_p K_e over the hand's
stiffness above 1), which the safety layer and the metrics see."""

from __future__ import annotations

import numpy as np
import pytest

from common import schemes
from common.config import replace_path
from deploy.lockstep import run_lockstep
from deploy.scenarios import resolve, with_overrides

PRESS_N = 2.5  # the operator's target force, OperatorConfig.press_force_n


def _run(td_s: float, duration_s: float, env_stiffness: float | None = None):
    config = with_overrides(
        resolve("paper-td0"), td_s=td_s, duration_s=duration_s, seed=1, scheme="pf"
    )
    if env_stiffness is not None:
        config = replace_path(config, "environment.stiffness_n_per_m", env_stiffness, "test")
    result = run_lockstep(config, split=False)
    return config, result.master, result.slave


def _vec(table: dict, name: str) -> np.ndarray:
    return np.stack([table[f"{name}_{a}"] for a in "xyz"], axis=1)


def _saturated(config, master: dict) -> np.ndarray:
    """Cycles where some master joint torque sits at the actuator's limit."""
    tau = np.stack([master[f"tau_m_{i}"] for i in range(1, 4)], axis=1)
    return (np.abs(tau) >= 0.999 * np.asarray(config.safety.master_torque_limit_nm)).any(axis=1)


def _contacts(slave: dict) -> int:
    """How many times the tool comes into contact with the plane."""
    touching = (slave["f_e_z"] != 0.0).astype(int)
    return int(np.count_nonzero(np.diff(touching) == 1))


def test_check_has_no_condition() -> None:
    config = with_overrides(resolve("paper-td0"), td_s=1.0, scheme="pf")
    assert schemes.violations(config) == []
    assert schemes.payload("pf") == schemes.Payload(0, 0)


def test_tracks_and_renders_the_contact_at_zero_delay() -> None:
    config, master, slave = _run(0.0, 8.0)
    t = slave["t"]
    err = np.linalg.norm(_vec(slave, "x_s") - _vec(slave, "x_ref"), axis=1)
    free = (slave["f_e_z"] == 0.0) & (t > 1.0)
    assert free.sum() > 2000
    assert np.sqrt(np.mean(err[free] ** 2)) < 5e-4  # m: the PD's free-motion lag
    contact = master["f_e_delayed_z"] != 0.0
    assert contact.sum() > 2000  # the operator reached the plane and pressed
    kf = config.master.force_scale
    gap = master["f_h_z"][contact] - kf * master["f_e_delayed_z"][contact]
    assert np.sqrt(np.mean(gap**2)) < 0.05  # N: F_h = k_f F_e, the force is rendered
    settled = contact & (master["t"] > 5.0)
    assert abs(np.mean(slave["f_e_z"][settled]) + PRESS_N) < 0.3  # presses at the target
    assert not _saturated(config, master).any()
    assert (slave["mode"][1:] == 0).all() and (master["mode"][2:] == 0).all()


@pytest.mark.parametrize("td_s", [0.25])
def test_goes_unstable_past_its_delay_margin(td_s: float) -> None:
    """On a stiff plane (2000 N/m: k_f k_p K_eff = 2.7 kN/m against the hand's 1.5 kN/m)
    the contact is steady with no delay and a growing bounce with delay: the force peaks
    at many times the operator's, the master's torques saturate again and again, and
    the observed channel energy goes negative (the channel makes energy)."""
    config, master, slave = _run(0.0, 10.0, env_stiffness=2000.0)
    assert _contacts(slave) == 1
    assert np.abs(slave["f_e_z"]).max() < 1.5 * PRESS_N
    assert not _saturated(config, master).any()
    energy = np.cumsum(master["p_port_w"] + slave["p_port_w"]) * config.period_s
    assert energy.min() > -0.01

    config, master, slave = _run(td_s, 10.0, env_stiffness=2000.0)
    assert _contacts(slave) >= 3  # bounces off the plane while the operator presses
    assert np.abs(slave["f_e_z"]).max() > 4.0 * PRESS_N
    sat = _saturated(config, master)
    assert sat.mean() > 0.02
    assert np.count_nonzero(np.diff(sat.astype(int)) == 1) >= 3  # saturates repeatedly
    energy = np.cumsum(master["p_port_w"] + slave["p_port_w"]) * config.period_s
    assert energy.min() < -0.5  # J
