"""Master closed loop: Phantom plant + impedance law (14)-(15) realises eq. (12),

    Mm xdd + Bm xd + Km x = F_h - k_f F_e^Td,

compared with a fine RK4 solution of that linear ODE (4th order at dt/10, so its own
error is negligible) driven by the same F_h(t). Plant: ArmSimulator (semi-implicit
Euler at dt, torque and hand force held over the step, gravity on), so even with the
true velocity the loop matches (12) only up to an O(dt) discretisation error; the tests
check that it shrinks with dt.

Measured (dt = 1 ms, 3 s, sines of 0.05-0.08 N, peak speed ~0.08 m/s, range ~2.5 cm):
true velocity: |dx| 6.5e-5 m, |dv| 1.1e-4 m/s; Levant (9.3, 15, 110): 1.3e-4 m, 1.2e-3 m/s;
paper gains (45, 35, 120): 1.7e-3 m, 3.5e-3 m/s.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from common.arm import ArmSimulator, ArmWorkspace
from common.config import DifferentiatorConfig, MasterConfig
from common.differentiator import LevantDifferentiator
from master_station.controller import MasterImpedanceController
from master_station.phantom import PHANTOM_PREMIUM_1_0

X0 = np.array([0.105, 0.025, 0.075])  # the operator's start point (master frame)
AMP = np.array([0.08, 0.06, 0.05])  # N
FREQ = np.array([1.0, 1.5, 0.7])  # Hz
T = 3.0


def f_hand(t):
    return AMP * np.sin(2 * np.pi * FREQ * t)


def f_zero(t):
    return np.zeros(3)


def simulate(cfg, duration, dt=1e-3, est=None, f_e=f_zero):
    q0 = ArmWorkspace(PHANTOM_PREMIUM_1_0).inverse_kinematics(X0)
    sim = ArmSimulator(PHANTOM_PREMIUM_1_0, q0)
    ctrl = MasterImpedanceController(cfg, ArmWorkspace(PHANTOM_PREMIUM_1_0), 2.7)
    diff = LevantDifferentiator(est) if est is not None else None
    n = int(round(duration / dt))
    xs, vs = np.zeros((n + 1, 3)), np.zeros((n + 1, 3))
    x, v, jac = sim.tool_state()
    xs[0], vs[0] = x, v
    for k in range(n):
        t = k * dt
        x, v, jac = sim.tool_state()
        v_hat = np.array(diff.step(x, dt)[1]) if diff is not None else v
        fh = f_hand(t)
        tau = ctrl.step(sim.q, x, jac, v_hat, fh, f_e(t))
        sim.step(tau, fh, jac, dt)
        x, v, _ = sim.tool_state()
        xs[k + 1], vs[k + 1] = x, v
    return xs, vs


def reference(cfg, duration, dt=1e-3, f_e=f_zero, sub=10):
    """RK4 of (12) from rest at X0, sampled every dt. Km acts on x (the base-frame position)."""
    m = np.array(cfg.mass_kg)
    b = np.array(cfg.damping_n_s_per_m)
    k_s = np.array(cfg.stiffness_n_per_m)
    kf = cfg.force_scale

    def rhs(t, s):
        x, v = s[:3], s[3:]
        return np.concatenate([v, (f_hand(t) - kf * f_e(t) - b * v - k_s * x) / m])

    s = np.concatenate([X0, np.zeros(3)])
    h = dt / sub
    out = [s.copy()]
    for k in range(int(round(duration / dt))):
        for j in range(sub):
            t = k * dt + j * h
            k1 = rhs(t, s)
            k2 = rhs(t + h / 2, s + h / 2 * k1)
            k3 = rhs(t + h / 2, s + h / 2 * k2)
            k4 = rhs(t + h, s + h * k3)
            s = s + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        out.append(s.copy())
    out = np.array(out)
    return out[:, :3], out[:, 3:]


@pytest.fixture(scope="module")
def paper_reference():
    return reference(MasterConfig(), T)


def test_rk4_reference_matches_closed_form():
    """Sanity of the reference: with Km = 0 and a constant force the velocity is
    F/B (1 - exp(-t B/M)) -- first order with time constant M/B = 10 ms.
    """
    cfg = MasterConfig()
    global f_hand
    saved = f_hand
    try:
        f_hand = lambda t: np.array([0.1, -0.05, 0.02])  # noqa: E731
        x, v = reference(cfg, 0.1)
    finally:
        f_hand = saved
    t = np.arange(len(v)) * 1e-3
    tc = 0.01
    f = np.array([0.1, -0.05, 0.02])
    v_exact = f[None, :] * (1 - np.exp(-t[:, None] / tc))
    x_exact = X0 + f * (t[:, None] - tc * (1 - np.exp(-t[:, None] / tc)))
    np.testing.assert_allclose(v, v_exact, atol=1e-9)
    np.testing.assert_allclose(x, x_exact, atol=1e-9)


def test_true_velocity_realises_impedance(paper_reference):
    xr, vr = paper_reference
    xs, vs = simulate(MasterConfig(), T)
    assert np.ptp(xr, axis=0).min() > 0.01 and np.abs(vr).max() > 0.05  # a real motion
    assert np.abs(xs - xr).max() < 2e-4  # m  (measured 6.5e-5)
    assert np.abs(vs - vr).max() < 5e-4  # m/s (measured 1.1e-4, peak 0.08)


def test_true_velocity_error_is_discretisation_error():
    """Halving dt roughly halves the deviation from (12): it is the O(dt) plant/ZOH error."""
    cfg = MasterConfig()
    errs = []
    for dt in (1e-3, 5e-4):
        xr, vr = reference(cfg, 1.0, dt=dt, sub=4)
        xs, vs = simulate(cfg, 1.0, dt=dt)
        errs.append(np.abs(vs - vr).max())
    assert 1.5 < errs[0] / errs[1] < 3.0, errs


@pytest.mark.parametrize(
    "gains,x_tol,v_tol",
    [
        ((9.3, 15.0, 110.0), 5e-4, 3e-3),  # measured 1.3e-4 m, 1.2e-3 m/s
        ((45.0, 35.0, 120.0), 5e-3, 1e-2),  # paper gains; measured 1.7e-3 m, 3.5e-3 m/s
    ],
)
def test_estimated_velocity_realises_impedance(paper_reference, gains, x_tol, v_tol):
    xr, vr = paper_reference
    est = DifferentiatorConfig((gains[0],) * 3, (gains[1],) * 3, (gains[2],) * 3)
    xs, vs = simulate(MasterConfig(), T, est=est)
    assert np.all(np.isfinite(xs))
    assert np.abs(xs - xr).max() < x_tol
    assert np.abs(vs - vr).max() < v_tol


def test_delayed_environment_force_is_scaled_by_kf():
    """Nonzero F_e^Td with k_f = 2: still (12). (Km stays 0, as in the paper: the
    controller's Km acts on the absolute base-frame x_m, whose origin is the device's
    shoulder, so a Km > 0 pulls the tool into the singular base point.)
    """
    cfg = dataclasses.replace(MasterConfig(), force_scale=2.0)

    def f_e(t):
        return np.array([0.0, 0.01, 0.03]) * 0.5 * (1 + np.tanh((t - 0.5) / 0.05)) + 0.01 * np.sin(
            3.0 * t
        ) * np.ones(3)

    duration = 2.0
    xr, vr = reference(cfg, duration, f_e=f_e)
    xs, vs = simulate(cfg, duration, f_e=f_e)
    assert np.abs(xs - xr).max() < 2e-4
    assert np.abs(vs - vr).max() < 5e-4
    # the force term matters: a reference with k_f = 1 is clearly further away
    xr1, _ = reference(dataclasses.replace(cfg, force_scale=1.0), duration, f_e=f_e)
    assert np.abs(xs - xr1).max() > 5 * np.abs(xs - xr).max()


def test_stalls_never_make_the_simulated_plants_diverge():
    """Ticks late by up to 40 periods (a VM stall) are integrated in nominal sub-steps,
    the hand and the plane re-evaluated at each: the same seeded schedule that made the
    stiff hand on the light Phantom diverge in one long step (SingularityError within
    seconds) now leaves both plants where an on-time run leaves them, within a few mm.
    """
    from deploy.scenarios import resolve
    from master_station.node import MasterNode
    from slave_station.node import SlaveNode

    config = resolve("paper-td0")
    rng = np.random.default_rng(0)
    for node_cls in (MasterNode, SlaveNode):
        stalled, on_time = node_cls(config), node_cls(config)
        t_ns = 0
        for _ in range(3000):
            t_ns += (int(rng.integers(2, 40)) if rng.random() < 0.02 else 1) * 1_000_000
            stalled.tick(t_ns, None)
        for k in range(1, t_ns // 1_000_000 + 1):
            on_time.tick(k * 1_000_000, None)
        plant = (
            (lambda n: n.device.true_tool()[0])
            if node_cls is MasterNode
            else (lambda n: n.robot.plant.tool_state()[0])
        )
        assert np.all(np.isfinite(plant(stalled)))
        assert np.linalg.norm(plant(stalled) - plant(on_time)) < 5e-3, node_cls.__name__


def test_the_hand_follows_the_plan_without_velocity_steps():
    """The plan starts moving at the approach speed at once (a velocity step); the hand,
    through its 20 rad/s critically damped lag, starts from rest, never steps in velocity,
    and then moves with the plan, a constant lag behind. With no lag it is the plan.
    """
    from common.config import OperatorConfig
    from master_station.operator import Operator

    dt, x_m, xd_m = 1e-3, (0.105, 0.025, 0.075), (0.0, 0.0, 0.0)
    lagged, direct = (
        Operator(OperatorConfig()),
        Operator(OperatorConfig(intent_bandwidth_rad_s=0.0)),
    )
    speeds, plan_speeds = [], []
    for _ in range(600):
        for op in (lagged, direct):
            op.step(op.hand_force(x_m, xd_m), dt)
        speeds.append(np.linalg.norm(lagged.xd_hand))
        plan_speeds.append(np.linalg.norm(lagged.xd_d))
        assert direct.x_hand == list(direct.x_d) and list(direct.xd_hand) == list(direct.xd_d)
    v = OperatorConfig().approach_speed_m_per_s
    assert plan_speeds[0] == pytest.approx(v)  # the plan's step
    assert speeds[0] < 0.05 * v and max(np.abs(np.diff(speeds))) < 0.02 * v  # smooth start
    assert speeds[-1] == pytest.approx(v, rel=0.01)  # then with the plan
