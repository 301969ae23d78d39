"""Kinematics and dynamics of both arms (Pinocchio models): structure of the dynamics,
Jacobians against finite differences, inverse kinematics, the 3x3 solver, energy of the
semi-implicit Euler simulator, and the virtual plane.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from common import vec3
from common.arm import ArmSimulator, ArmWorkspace, ik_yaw_pitch_pitch
from common.config import EnvironmentConfig
from common.errors import SingularityError
from master_station.phantom import PHANTOM_PREMIUM_1_0
from slave_station.catalyst import CATALYST_5
from slave_station.environment import VirtualPlane

ARMS = {"phantom": PHANTOM_PREMIUM_1_0, "catalyst": CATALYST_5}


def configs(params, n=6, seed=0):
    """Seeded random joint configurations in the well-conditioned, elbow-up workspace."""
    rng = np.random.default_rng(seed)
    ws = ArmWorkspace(params)
    out = []
    while len(out) < n:
        q = np.array([rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 0.3), rng.uniform(0.5, 2.3)])
        l1, l2 = params.upper_arm_m, params.forearm_m
        reach = l1 * np.cos(q[1]) + l2 * np.cos(q[1] + q[2])
        _, jac = ws.forward(q)
        if reach > 0.2 * l1 and abs(np.linalg.det(jac)) > 0.05 * (l1 * l2 * (l1 + l2)) / 4:
            out.append(q)
    return out


def cases():
    for name, params in ARMS.items():
        for i, q in enumerate(configs(params, seed=len(name))):
            yield pytest.param(params, q, id=f"{name}-{i}")


CASES = list(cases())


def rand_vec(seed, scale=1.0):
    return scale * np.random.default_rng(seed).uniform(-1.0, 1.0, 3)


def no_gravity(ws: ArmWorkspace) -> ArmWorkspace:
    ws.model.gravity = pin.Motion.Zero()
    ws.data = ws.model.createData()
    return ws


@pytest.mark.parametrize("params,q", CASES)
def test_mass_matrix_symmetric_positive_definite(params, q):
    m = ArmWorkspace(params).mass_matrix(q)
    np.testing.assert_allclose(m, m.T, rtol=0, atol=1e-14)
    assert np.linalg.eigvalsh(m).min() > 0


@pytest.mark.parametrize("params,q", CASES)
def test_mdot_minus_2c_is_skew(params, q):
    ws = ArmWorkspace(params)
    qd = rand_vec(11, 1.5)
    h = 1e-6
    mdot = (ws.mass_matrix(q + h * qd) - ws.mass_matrix(q - h * qd)) / (2 * h)
    n = mdot - 2 * ws.coriolis(q, qd)
    scale = np.abs(mdot).max() + 1e-12
    np.testing.assert_allclose(n + n.T, 0.0, atol=1e-6 * scale)
    assert np.abs(n).max() > 1e-3 * scale  # nontrivial: C really depends on qd


@pytest.mark.parametrize("params,q", CASES)
def test_jacobian_matches_finite_differences(params, q):
    ws = ArmWorkspace(params)
    x, jac = ws.forward(q)
    x = x.copy()
    jac = jac.copy()
    h = 1e-6
    fd = np.column_stack(
        [(ws.position(q + h * e) - ws.position(q - h * e)) / (2 * h) for e in np.eye(3)]
    )
    np.testing.assert_allclose(jac, fd, atol=1e-8)
    np.testing.assert_allclose(ws.position(q), x, atol=1e-15)


@pytest.mark.parametrize("params,q", CASES)
def test_jacobian_dot_matches_finite_differences(params, q):
    ws = ArmWorkspace(params)
    qd = rand_vec(5, 2.0)
    h = 1e-6
    jp = ws.forward(q + h * qd)[1].copy()
    jm = ws.forward(q - h * qd)[1].copy()
    jdot = ws.jacobian_dot(q, qd).copy()
    np.testing.assert_allclose(jdot, (jp - jm) / (2 * h), atol=1e-7)


@pytest.mark.parametrize("params,q", CASES)
def test_inverse_dynamics_equals_m_c_g(params, q):
    ws = ArmWorkspace(params)
    qd, qdd = rand_vec(1, 2.0), rand_vec(2, 5.0)
    m = ws.mass_matrix(q).copy()
    c = ws.coriolis(q, qd).copy()
    g = ws.gravity(q).copy()
    tau = ws.inverse_dynamics(q, qd, qdd).copy()
    np.testing.assert_allclose(tau, m @ qdd + c @ qd + g, atol=1e-10 * (1 + np.abs(tau).max()))
    np.testing.assert_allclose(ws.forward_dynamics(q, qd, tau), qdd, atol=1e-8)
    # gravity is the static torque and has the right magnitude scale
    np.testing.assert_allclose(ws.inverse_dynamics(q, np.zeros(3), np.zeros(3)), g, atol=1e-12)
    assert abs(g[0]) < 1e-12  # the waist axis is vertical
    assert np.abs(g).max() > 0


@pytest.mark.parametrize("params,q", CASES)
def test_inverse_kinematics_round_trip_elbow_up(params, q):
    ws = ArmWorkspace(params)
    x = ws.position(q)
    np.testing.assert_allclose(ws.inverse_kinematics(x), q, atol=1e-9)
    q_down = ws.inverse_kinematics(x, elbow_up=False)
    np.testing.assert_allclose(ws.position(q_down), x, atol=1e-9)
    assert q_down[2] < 0 < q[2]


def test_ik_vectorised_matches_single():
    for params in ARMS.values():
        qs = np.array(configs(params, n=5, seed=3))
        ws = ArmWorkspace(params)
        xs = np.array([ws.position(q) for q in qs])
        np.testing.assert_allclose(ik_yaw_pitch_pitch(params, xs), qs, atol=1e-9)


def test_vec3_inverse_matches_numpy_and_raises_on_singular():
    rng = np.random.default_rng(42)
    for _ in range(50):
        a = rng.standard_normal((3, 3))
        b = rng.standard_normal(3)
        inv = np.array(vec3.inv(a.tolist()))
        np.testing.assert_allclose(inv, np.linalg.inv(a), rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(vec3.matvec(inv, b), np.linalg.solve(a, b), rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(vec3.matTvec(a, b), a.T @ b, rtol=1e-12, atol=1e-12)
    sing = [[1.0, 2.0, 3.0], [2.0, 4.0, 6.0], [0.0, 1.0, 1.0]]
    with pytest.raises(SingularityError):
        vec3.inv(sing)
    with pytest.raises(SingularityError):
        vec3.inv([[0.0] * 3] * 3)
    ws = ArmWorkspace(CATALYST_5)
    _, jac = ws.forward(np.array([0.0, -0.5, 0.0]))  # elbow straight: singular
    with pytest.raises(SingularityError):
        vec3.inv(jac.tolist(), ws.min_abs_det)


def simulate_energy(params, q0, qd0, dt, T, gravity):
    """Unforced run of ArmSimulator; returns total energies (KE [+ PE]) and peak KE."""
    sim = ArmSimulator(params, q0, qd0)
    if not gravity:
        no_gravity(sim.arm)
    ws = ArmWorkspace(params)  # separate workspace, for the potential

    def energy():
        ke = sim.arm.kinetic_energy(sim.q, sim.qd)
        return ke, ke + (potential(ws, sim.q) if gravity else 0.0)

    e0 = energy()[1]
    es, kes = [], []
    zero = np.zeros(3)
    for _ in range(int(round(T / dt))):
        _, _, jac = sim.tool_state()
        sim.step(zero, zero, jac, dt)
        ke, e = energy()
        es.append(e)
        kes.append(ke)
    return e0, np.array(es), max(kes)


def potential(ws, q):
    """Sum m_i g z_com_i, computed independently of Pinocchio's energy routine."""
    pin.forwardKinematics(ws.model, ws.data, q)
    pot = 0.0
    for j in range(1, ws.model.njoints):
        inertia = ws.model.inertias[j]
        com = ws.data.oMi[j].act(inertia.lever)
        pot += inertia.mass * 9.81 * com[2]
    return pot


Q0 = {"phantom": np.array([0.1, -0.3, 1.2]), "catalyst": np.array([0.193, -0.799, 1.85])}
QD0 = {"phantom": np.array([1.0, -0.8, 1.5]), "catalyst": np.array([0.6, -0.5, 0.8])}


@pytest.mark.parametrize("name", ["phantom", "catalyst"])
def test_energy_conserved_without_gravity_and_converges_with_dt(name):
    """No torque, no gravity, 2 s from a nonzero velocity: drift < 1 %, shrinking with dt."""
    params = ARMS[name]
    drifts = []
    for dt in (1e-3, 2.5e-4):
        e0, es, _ = simulate_energy(params, Q0[name], QD0[name], dt, 2.0, gravity=False)
        assert np.all(np.isfinite(es))
        drifts.append(np.abs(es - e0).max() / e0)
    assert drifts[0] < 0.01, drifts
    assert drifts[1] < 0.5 * drifts[0], drifts
    assert drifts[0] > 0  # the integrator is not exact: the bound is meaningful


@pytest.mark.parametrize("name", ["phantom", "catalyst"])
def test_total_energy_conserved_with_gravity(name):
    """KE + PE of a free swing under gravity: the spread stays below 10 % of the peak KE at
    1 ms (measured ~3 % phantom, ~5 % catalyst) and shrinks when dt is divided by 4
    (semi-implicit Euler: bounded O(dt) energy error, no secular drift).
    """
    params = ARMS[name]
    spreads = []
    for dt in (1e-3, 2.5e-4):
        _, es, ke_peak = simulate_energy(params, Q0[name], QD0[name], dt, 2.0, gravity=True)
        assert ke_peak > 2 * ArmWorkspace(params).kinetic_energy(Q0[name], QD0[name])  # it falls
        spreads.append(np.ptp(es) / ke_peak)
    assert spreads[0] < 0.10, spreads
    assert spreads[1] < 0.5 * spreads[0], spreads


def test_plane_force():
    plane = VirtualPlane(EnvironmentConfig(plane_z_m=0.1, stiffness_n_per_m=360.0))
    np.testing.assert_array_equal(plane.force(np.array([0.3, 0.1, 0.2])), np.zeros(3))
    np.testing.assert_array_equal(plane.force(np.array([0.3, 0.1, 0.1])), np.zeros(3))
    f = plane.force(np.array([0.3, -0.1, 0.09]))
    np.testing.assert_allclose(f, [0.0, 0.0, 360.0 * (0.09 - 0.1)], atol=1e-12)
    assert f[2] < 0
    f2 = plane.force(np.array([0.0, 0.0, 0.07]))
    np.testing.assert_allclose(f2[2], 3 * f[2], rtol=1e-12)
