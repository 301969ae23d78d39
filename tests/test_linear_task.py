"""The linear task of issue 24 (deploy/scenarios/linear-1dof.toml): theory against runs.

Two point masses on gravity-free stages (common/point_mass.py), a spring-damper hand on
a fixed reference, a stiff one-sided wall, all along z. In contact the task is linear,
so position-force's stability under delay is decided by its characteristic equation
1 + L(s) e^{-s T} = 0, with L from the task's parameters and ``pf``'s own gains
(common/schemes/pf.py, PF-1 to PF-4, as configured), and T the loop's round-trip delay:

    L(s) = k_f k_p (K_e + B_e s)(K_s + B_s s) / (D_m(s) D_s(s))
    D_m  = m_m s^2 + (b_m + B_h + B_pf) s + K_h     (device, hand, PF-3's damping)
    D_s  = m_s s^2 + (b_s + B_s + B_e) s + K_s + K_e (stage, PF-1's PD, the wall)

The margin T* = (pi + arg L(j w_c)) / w_c at the crossover |L(j w_c)| = 1 (the smallest
positive over the crossovers) is the loop's: 16.3 ms at w_c = 42.6 rad/s here. The
hand's impedance decides whether there is one: |L(0)| = k_f k_p K_s K_e / ((K_s + K_e)
K_h) = 3.3 with this 300 N/m hand; a hand stiffer than 1000 N/m, damped enough that |L|
has no resonant peak above 1, keeps |L| < 1 at every frequency, and pf is then stable
at any delay. Besides the channel's T1 + T2 the loop
holds each sample in the stations' playout buffers (``max_extra_s`` each way) and each
torque for a period (half a period on average, each side): the channel's own margin is
T* less that fixed latency (3 ms: 13.3 ms), and the runs are placed at 0.6 and 1.6
times it (the channel realises a delay on the 1 ms grid, rounding up). For these
linear laws only T1 + T2 matters: an uneven split gives the same verdicts.

The verdicts are those of ``teleop compare`` (deploy/analysis/comparison.py), through
:func:`deploy.analysis.compare.run_cell`.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.polynomial.polynomial as P
import pytest

from common.arm import ArmWorkspace
from common.config import ScenarioConfig, from_mapping, replace_path, to_toml
from common.errors import ConfigError
from common.schemes import violations
from deploy.analysis.compare import run_cell
from deploy.lockstep import run_lockstep
from deploy.scenarios import resolve, with_overrides
from master_station.models import device_model
from master_station.phantom import PHANTOM_MODEL
from slave_station.catalyst import CATALYST_5
from slave_station.robot import robot_model

Z = 2  # the task's axis
DT = 1e-3


def task(scheme: str, round_trip_s: float = 0.0, split: float = 0.5, **keys) -> ScenarioConfig:
    """The linear task under ``scheme``, T1 = split T and T2 = (1 - split) T."""
    config = with_overrides(resolve("linear-1dof"), scheme=scheme)
    config = replace_path(config, "channel.m2s.delay_s", split * round_trip_s)
    config = replace_path(config, "channel.s2m.delay_s", (1.0 - split) * round_trip_s)
    for key, value in keys.items():
        config = replace_path(config, key, value)
    return config


def pf_polynomials(config: ScenarioConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """N, D_m, D_s of pf's loop along z (module docstring), ascending coefficients."""
    master, slave, pf = config.master.point_mass, config.slave.point_mass, config.scheme.pf
    hand, wall = config.operator, config.environment
    k_h, b_h = hand.hand_stiffness_n_per_m[Z], hand.hand_damping_n_s_per_m[Z]
    k_s, b_s = pf.slave_stiffness_n_per_m[Z], pf.slave_damping_n_s_per_m[Z]
    k_e, b_e = wall.stiffness_n_per_m, wall.damping_n_s_per_m
    b_m = master.friction_n_s_per_m + b_h + pf.master_damping_n_s_per_m[Z]
    d_m = np.array([k_h, b_m, master.mass_kg])
    d_s = np.array([k_s + k_e, slave.friction_n_s_per_m + b_s + b_e, slave.mass_kg])
    gain = config.master.force_scale * config.slave.position_scale
    return gain * P.polymul([k_e, b_e], [k_s, b_s]), d_m, d_s


def pf_loop(config: ScenarioConfig, w_rad_s: np.ndarray) -> np.ndarray:
    """L(j w) of pf on this task, along z, without the delay (module docstring)."""
    s = 1j * np.asarray(w_rad_s, dtype=float)
    num, d_m, d_s = pf_polynomials(config)
    return P.polyval(s, num) / (P.polyval(s, d_m) * P.polyval(s, d_s))


def delay_margin_s(loop, w_max_rad_s: float = 1e4) -> float:
    """The smallest T > 0 with 1 + L(j w) e^{-j w T} = 0: at each crossover |L| = 1,
    T = (pi + arg L) / w (arg taken in (-pi, pi], the phase left to lose, mod 2 pi);
    infinite when |L| < 1 at every frequency."""
    w = np.geomspace(1e-3, w_max_rad_s, 200_001)
    excess = np.abs(loop(w)) - 1.0
    margins = [math.inf]
    for i in np.flatnonzero(np.sign(excess[:-1]) != np.sign(excess[1:])):
        lo, hi = w[i], w[i + 1]
        for _ in range(60):  # bisection on |L| = 1
            mid = 0.5 * (lo + hi)
            if (abs(loop(mid)) > 1.0) == (excess[i] > 0.0):
                lo = mid
            else:
                hi = mid
        w_c = 0.5 * (lo + hi)
        margins.append(((math.pi + np.angle(loop(w_c))) % (2.0 * math.pi)) / w_c)
    return min(margins)


def station_latency_s(config: ScenarioConfig) -> float:
    """The loop's delay beyond the channel's: both playout holds, and both torques held
    a period (half of one on average, each)."""
    return 2.0 * config.playout.max_extra_s + config.period_s


def pf_channel_margin_s(config: ScenarioConfig) -> float:
    """The round trip T1 + T2 past which pf loses stability on this task."""
    return delay_margin_s(lambda w: pf_loop(config, w)) - station_latency_s(config)


# --------------------------------------------------------------------------- the models


@pytest.mark.parametrize("side", ["master", "slave"])
def test_the_point_masses_are_linear_and_decoupled(side: str):
    """H = m I everywhere, C = 0, g = 0, x = q, J = I; a force f gives f / m; the plant
    loses b v / m of its speed a second to friction."""
    config = resolve("linear-1dof")
    if side == "master":
        model, table = device_model(config.master).kinematics, config.master.point_mass
    else:
        model, table = robot_model(config.slave), config.slave.point_mass
    arm, m, b = ArmWorkspace(model), table.mass_kg, table.friction_n_s_per_m
    rng = np.random.default_rng(24)
    for _ in range(50):
        q, qd, f = rng.uniform(-0.4, 0.4, 3), rng.normal(0, 2, 3), rng.normal(0, 5, 3)
        assert np.array_equal(arm.mass_matrix(q), m * np.eye(3))
        assert np.array_equal(arm.coriolis(q, qd), np.zeros((3, 3)))
        assert np.array_equal(arm.gravity(q), np.zeros(3))
        x, jac = arm.forward(q)
        assert np.array_equal(x, q) and np.array_equal(jac, np.eye(3))
        assert np.allclose(arm.forward_dynamics(q, qd, f), f / m, rtol=0, atol=1e-12)
        assert np.array_equal(arm.inverse_kinematics(x), q)
    plant = model.simulator(np.zeros(3))
    plant.qd[:] = (0.3, -0.2, 0.1)
    v, tau = plant.qd.copy(), np.array([1.0, 0.0, -2.0])
    plant.step(tau, (0.0, 0.0, 0.5), np.eye(3), DT)
    expected = v + DT * (tau + np.array([0.0, 0.0, 0.5]) - b * v) / m
    assert np.allclose(plant.qd, expected, rtol=0, atol=1e-15)


def test_the_models_come_from_the_config_and_default_to_the_paper_arms():
    default = ScenarioConfig()
    assert device_model(default.master) is PHANTOM_MODEL
    assert robot_model(default.slave) is CATALYST_5
    for key in ("master", "slave"):
        with pytest.raises(ConfigError, match=rf"{key}\.model.*point-mass.*got 'cube'"):
            from_mapping(ScenarioConfig, {key: {"model": "cube"}}, "<test>")


# --------------------------------------------------------------------------- pf's margin


def test_pf_has_a_finite_margin_that_solves_its_characteristic_equation():
    """The loop is stable without delay (roots of D_m D_s + N in the left half-plane),
    and at T* the characteristic equation has a root on the imaginary axis."""
    config = task("pf")
    loop = lambda w: pf_loop(config, w)  # noqa: E731
    t_star = delay_margin_s(loop)
    assert 0.005 < t_star < 0.05  # 16.3 ms with the scenario's parameters
    w = np.geomspace(1, 1e3, 100_001)
    on_axis = np.abs(1.0 + loop(w) * np.exp(-1j * w * t_star))
    assert on_axis.min() < 1e-3
    num, d_m, d_s = pf_polynomials(config)
    assert np.all(P.polyroots(P.polyadd(P.polymul(d_m, d_s), num)).real < 0)


@pytest.mark.parametrize("split", [0.5, 0.3], ids=["even", "T1=0.3T"])
@pytest.mark.parametrize(
    ("factor", "verdicts"), [(0.6, {"stable"}), (1.6, {"oscillating", "diverging"})]
)
def test_pf_loses_stability_past_its_delay_margin(split: float, factor: float, verdicts: set):
    margin = pf_channel_margin_s(task("pf"))
    row = run_cell(to_toml(task("pf", factor * margin, split)))
    assert row["error"] == ""
    assert row["verdict"] in verdicts, (factor * margin, row["verdict"], row["verdict_reason"])


def test_pf_presses_on_the_wall_as_its_statics_say():
    """Free motion, then contact: at rest F_e = K_h K (r - z_e) / (K_h + K), K the PD and
    the wall in series (4.6 N of the hand's 6 N against a rigid wall), F_h = k_f F_e."""
    config = task("pf")
    row_free, row_end = 400, -1  # before the reference moves; the end of the hold
    result = run_lockstep(config, split=False)
    k_h = config.operator.hand_stiffness_n_per_m[Z]
    k_s, k_e = config.scheme.pf.slave_stiffness_n_per_m[Z], config.environment.stiffness_n_per_m
    series = k_s * k_e / (k_s + k_e)
    gap = config.operator.reference.target_m[Z] - config.environment.plane_z_m
    expected = k_h * series * gap / (k_h + series)
    assert result.slave["f_e_z"][row_free] == 0.0
    assert result.slave["f_e_z"][row_end] == pytest.approx(expected, rel=1e-3)
    assert result.master["f_h_z"][row_end] == pytest.approx(expected, rel=1e-3)


# --------------------------------------------------------------------------- the others


def test_wave_variables_stay_stable_at_half_a_second_each_way():
    """Passive at any constant delay; the reflections ring down over some ten seconds."""
    row = run_cell(to_toml(task("wave", 1.0, duration_s=20.0)))
    assert row["error"] == ""
    assert row["verdict"] == "stable", row["verdict_reason"]
    # Passive seen from the terminals: it never gave out more than the hand put in.
    assert row["energy_min_j"] > -1e-9, row["energy_min_j"]


def test_p_plus_d_with_its_condition_met_stays_stable():
    config = task("pd", 0.5)
    assert violations(config) == []
    row = run_cell(to_toml(config))
    assert row["error"] == ""
    assert row["verdict"] == "stable", row["verdict_reason"]
    assert row["energy_min_j"] > -1e-9, row["energy_min_j"]
