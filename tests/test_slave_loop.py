"""Slave closed loop: Catalyst-5 plant + SOSM impedance law (16)-(25).

The plant is ArmSimulator (semi-implicit Euler, 1 ms, gravity on); the plane reacts with
-F_e. Unless stated, the controller gets the TRUE tool velocity and acceleration; the
acceleration is J qdd + Jd qd with the simulator's qdd of the previous step (the current
step's qdd depends on the torque being computed), so it lags one period.

Reference: a minimum-jerk move of a few cm starting at t = 0.2 s (known x, xd, xdd).
Measured with true signals: |x_s - x_ref| <= 2e-5 m, |I_q| <= 0.025 N, |Omega| <= 3.3e-4 m/s;
contact steady state within 8e-6 m of (Ks z_ref + K_ez z_e)/(Ks + K_ez); with the
differentiator (20, 35, 120): |x_s - x_ref| <= 1.6e-3 m (3.1e-4 m in the last 0.5 s).
"""

from __future__ import annotations

import numpy as np
import pytest

from common.arm import ArmSimulator, ArmWorkspace
from common.config import DifferentiatorConfig, EnvironmentConfig, SlaveConfig
from common.differentiator import LevantDifferentiator
from deploy.analysis.metrics import torque_chatter
from slave_station.catalyst import CATALYST_5
from slave_station.controller import SosmImpedanceController
from slave_station.environment import VirtualPlane

DT = 1e-3
CFG = SlaveConfig()
Q0 = np.array(CFG.q0_rad)
X0 = ArmWorkspace(CATALYST_5).position(Q0)
MOVE = np.array([0.03, -0.02, -0.04])


def min_jerk(d, start=0.2, length=1.5, offset=np.zeros(3)):
    def ref(t):
        u = min(max((t - start) / length, 0.0), 1.0)
        moving = 0.0 < u < 1.0
        s = 10 * u**3 - 15 * u**4 + 6 * u**5
        sd = (30 * u**2 - 60 * u**3 + 30 * u**4) / length if moving else 0.0
        sdd = (60 * u - 180 * u**2 + 120 * u**3) / length**2 if moving else 0.0
        return X0 + offset + d * s, d * sd, d * sdd

    return ref


def simulate(ref, duration, plane=None, est=None):
    sim = ArmSimulator(CATALYST_5, Q0)
    ctrl = SosmImpedanceController(CFG, ArmWorkspace(CATALYST_5))
    diff = LevantDifferentiator(est) if est is not None else None
    log = {k: [] for k in ("x", "x_ref", "iq", "omega", "tau", "f_e")}
    for k in range(int(round(duration / DT))):
        t = k * DT
        x, v, jac = sim.tool_state()
        a = jac @ sim.qdd + sim.arm.jacobian_dot(sim.q, sim.qd) @ sim.qd
        if diff is not None:
            _, w1, w2 = diff.step(x, DT)
            v, a = np.array(w1), np.array(w2)
        x_ref, xd_ref, xdd_ref = ref(t)
        f_e = plane.force(x) if plane is not None else np.zeros(3)
        tau = ctrl.step(t, sim.q, x, jac, v, a, x_ref, xd_ref, xdd_ref, f_e, DT)
        sim.step(tau, -f_e, jac, DT)
        for key, val in zip(log, (x, x_ref, ctrl.iq, ctrl.omega, tau, f_e)):
            log[key].append(np.array(val, dtype=float))
    return {k: np.array(v) for k, v in log.items()}


@pytest.fixture(scope="module")
def free_run():
    return simulate(min_jerk(MOVE), 3.0)


@pytest.fixture(scope="module")
def contact_run():
    plane = VirtualPlane(EnvironmentConfig())
    d = np.array([0.0, 0.0, plane.z_e - 0.02 - X0[2]])  # reference 2 cm below the plane
    return simulate(min_jerk(d), 3.5, plane=plane), plane


def test_free_motion_sliding_and_tracking(free_run):
    r = free_run
    np.testing.assert_array_equal(r["iq"][0], np.zeros(3))  # I_q(t0) = F_e(t0) = 0 exactly
    assert np.abs(r["iq"]).max() < 0.1  # N; stays on the sliding surface (measured 0.025)
    assert np.abs(r["omega"]).max() < 1e-3  # m/s, peak ref speed 0.05 (measured 3.3e-4)
    err = np.abs(r["x"] - r["x_ref"])
    assert np.ptp(r["x_ref"], axis=0).min() > 0.015  # the reference really moves
    assert err.max() < 1e-4  # m (measured 2e-5)


def test_engagement_off_the_reference_is_bumpless_and_follows_the_impedance():
    """Reference 1 cm off the start pose at engagement: I_q(t0) = 0 by the vanishing term
    and Omega(t0) = 0 by the integration constant of int F, so no reaching phase: I_q
    stays near zero throughout (with int F(t0) = 0, Omega(t0) = Bs e(t0)/Ms = 0.5 m/s and
    |I_q| reached ~90 N), and the error decays as the target impedance (16) prescribes,
    Ms e'' + Bs e' + Ks e = D(t) = Ks e(t0) exp(-kappa t) from e(t0) = -offset, e'(t0) = 0
    (the vanishing term D carries the initial I_ep(t0) = Ks e(t0) away).
    """
    off = np.array([0.01, -0.01, 0.01])
    r = simulate(min_jerk(MOVE, offset=off), 3.0)
    np.testing.assert_array_equal(r["iq"][0], np.zeros(3))
    np.testing.assert_allclose(r["omega"][0], np.zeros(3), atol=1e-12)
    assert np.abs(r["iq"]).max() < 0.5  # N (measured: 0.03)
    ms, bs, ks = (
        np.array(getattr(CFG, n)) for n in ("mass_kg", "damping_n_s_per_m", "stiffness_n_per_m")
    )
    err = r["x"] - r["x_ref"]
    e, ed, h = -off.copy(), np.zeros(3), 1e-4  # the model, RK4 at 0.1 ms

    def f(t, e, ed):
        return ed, (ks * (-off) * np.exp(-CFG.kappa_per_s * t) - bs * ed - ks * e) / ms

    model = [e.copy()]
    for k in range(len(err) * 10 - 10):
        t = k * h
        k1 = f(t, e, ed)
        k2 = f(t + h / 2, e + h / 2 * k1[0], ed + h / 2 * k1[1])
        k3 = f(t + h / 2, e + h / 2 * k2[0], ed + h / 2 * k2[1])
        k4 = f(t + h, e + h * k3[0], ed + h * k3[1])
        e = e + h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        ed = ed + h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        if k % 10 == 9:
            model.append(e.copy())
    dev = np.abs(err - np.array(model)).max(axis=0)
    assert np.all(dev < 2e-4), dev  # m, on a 1 cm decay
    assert np.linalg.norm(err[-1]) < np.linalg.norm(err[0])


def test_contact_steady_state_is_the_impedance_balance(contact_run):
    r, plane = contact_run
    ks = CFG.stiffness_n_per_m[2]
    z_ref = r["x_ref"][-1, 2]
    z_pred = (ks * z_ref + plane.k_ez * plane.z_e) / (ks + plane.k_ez)
    late = slice(-300, None)
    z_s = r["x"][late, 2]
    assert z_ref < plane.z_e - 0.019 and np.all(z_s < plane.z_e)  # in contact
    assert np.abs(z_s - z_pred).max() < 1e-4  # m (measured 8e-6)
    # Ks (z_s - z_ref) = -F_e
    f_e = r["f_e"][late, 2]
    np.testing.assert_allclose(ks * (z_s - z_ref), -f_e, atol=0.05)  # N (|F_e| ~ 3.3 N)
    assert np.abs(r["x"][late, :2] - r["x_ref"][late, :2]).max() < 1e-4
    np.testing.assert_array_equal(r["iq"][0], np.zeros(3))


def test_no_chattering(free_run, contact_run):
    """torque_chatter: content above ~50 Hz. Load-bearing joints (2, 3): hf_ratio < 1 %;
    all joints: hf_rms below 0.2 % of the largest joint RMS torque. (The waist carries
    almost no torque in the contact run -- RMS ~4e-4 N m -- so its own ratio is ~1 and
    meaningless there; measured hf_rms <= 1.1e-3 N m for a 4 N m shoulder.)
    """
    for r in (free_run, contact_run[0]):
        c = torque_chatter(r["tau"], DT)
        rms = np.sqrt(np.mean(r["tau"] ** 2, axis=0))
        assert max(c["hf_ratio"][1], c["hf_ratio"][2]) < 0.01, c
        assert max(c["hf_rms_nm"]) < 2e-3 * rms.max(), (c, rms)
    c = torque_chatter(free_run["tau"], DT)
    assert c["hf_ratio"][0] < 0.1  # waist moves in free motion (measured 0.036)


def test_with_differentiator_in_the_loop():
    est = DifferentiatorConfig((20.0,) * 3, (35.0,) * 3, (120.0,) * 3)
    r = simulate(min_jerk(MOVE), 3.0, est=est)
    assert np.all(np.isfinite(r["tau"])) and np.abs(r["tau"]).max() < 100.0
    err = np.abs(r["x"] - r["x_ref"])
    assert err.max() < 5e-3  # m (measured 1.6e-3)
    assert err[-500:].max() < 1e-3  # m (measured 3.1e-4)
    np.testing.assert_array_equal(r["iq"][0], np.zeros(3))


def test_implicit_sign_is_the_set_valued_step_of_the_sliding_dynamics():
    """sign = "implicit": s = I_q / (h Ki) clipped to [-1, 1], the backward step of
    I_q' = -Ki s; s(0) = 0 keeps I_q(t0) = 0 exact; far from zero it is the sign.
    """
    from common.arm import ArmWorkspace
    from common.config import SlaveConfig
    from slave_station.catalyst import CATALYST_5
    from slave_station.controller import SosmImpedanceController

    arm = ArmWorkspace(CATALYST_5)
    implicit = SosmImpedanceController(SlaveConfig(sign="implicit"), arm)
    explicit = SosmImpedanceController(SlaveConfig(), arm)
    h, ki = 1e-3, SlaveConfig().ki
    iq = (0.5 * h * ki[0], -2.0, 0.0)
    assert implicit._sign(iq, h) == pytest.approx((0.5, -1.0, 0.0))
    assert explicit._sign(iq, h) == (1.0, -1.0, 0.0)
    # A backward step from I_q lands on zero instead of overshooting it.
    s = implicit._sign(iq, h)
    assert iq[0] - h * ki[0] * s[0] == pytest.approx(0.0, abs=1e-15)
    assert abs(iq[0] - h * ki[0] * explicit._sign(iq, h)[0]) == pytest.approx(0.5 * h * ki[0])
