"""``tdpa``: the passivity controllers of Ryu, Kwon and Hannaford (2004) dissipate exactly
the observed deficit, with no velocity or force floor and no cap; the observed energy never
goes negative after the PC acts (unit level, and in a lockstep run at a delay where the
PC-less law goes unstable); tiny or zero velocities keep every output finite."""

from __future__ import annotations

import dataclasses
import math
import random

import numpy as np
import pytest

from common.schemes import tdpa
from common.schemes.tdpa import Port
from deploy import scenarios
from deploy.lockstep import run_lockstep

DT = 0.001
BOUND_M = 50.0  # the master port's bound: safety.max_force_n
BOUND_S = 1.0  # the slave port's: 2 max_reference_velocity_m_per_s


def _network(delay: int, steps: int, seed: int, on: bool = True):
    """Drive a master (impedance) and a slave (admittance) port with random port signals,
    each fed the other's input energy ``delay`` ticks late; yield (W_m, W_s, alpha, beta)
    per tick."""
    rng = random.Random(seed)
    m = Port(True, BOUND_M, on)
    s = Port(False, BOUND_S, on)
    to_s: list[tuple] = [(0.0, 0.0, 0.0)] * delay
    to_m: list[tuple] = [(0.0, 0.0, 0.0)] * delay
    f_m = [0.0, 0.0, 0.0]
    v_m = [0.0, 0.0, 0.0]
    f_s = [0.0, 0.0, 0.0]
    v_s = [0.0, 0.0, 0.0]
    for _ in range(steps):
        for i in range(3):  # random walks with sign changes, exact zeros and tiny values
            f_m[i] = 0.98 * f_m[i] + rng.gauss(0.0, 1.0)
            v_m[i] = 0.95 * v_m[i] + rng.gauss(0.0, 0.01)
            f_s[i] = 0.98 * f_s[i] + rng.gauss(0.0, 1.0)
            v_s[i] = 0.95 * v_s[i] + rng.gauss(0.0, 0.01)
            if rng.random() < 0.01:
                v_m[i] = 0.0
            if rng.random() < 0.01:
                v_m[i] *= 1e-9  # below the old velocity floor (1e-6 m/s)
            if rng.random() < 0.01:
                f_s[i] *= 1e-6  # below the old force floor (1e-3 N)
        to_s.append(tuple(m.e_in))
        to_m.append(tuple(s.e_in))
        m.step(f_m, v_m, m.peer_energy(to_m.pop(0)), DT)
        s.step(f_s, v_s, s.peer_energy(to_s.pop(0)), DT)
        yield m.w, s.w, m.gain, s.gain


@pytest.mark.parametrize("delay", [0, 1, 7, 50, 333])
def test_observer_never_negative_after_pc(delay: int) -> None:
    """W >= 0 exactly, every tick, every axis: no floor lets an outflow through, and the
    PC leaves no rounding residue (it sets E_out to the peer's E_in)."""
    acted = 0
    for w_m, w_s, alpha, beta in _network(delay, 4000, seed=delay):
        assert min(w_m) >= 0.0 and min(w_s) >= 0.0, (w_m, w_s)
        acted += sum(a > 0.0 for a in alpha) + sum(b > 0.0 for b in beta)
    assert acted > 100  # the PC did act, often


def test_observer_goes_negative_without_pc() -> None:
    """The property is not vacuous: the same signals with the PC off make energy."""
    worst = min(min(*w_m, *w_s) for w_m, w_s, *_ in _network(50, 4000, seed=50, on=False))
    assert worst < -0.01


@pytest.mark.parametrize(
    ("peer_j", "f_n", "v_m_per_s"),
    [(0.0, 1.0, -0.5), (2e-4, 1.0, -0.5), (0.0, -3.0, 0.02), (1e-12, 2.0, -1e-8)],
)
def test_impedance_pc_dissipates_exactly_the_deficit(
    peer_j: float, f_n: float, v_m_per_s: float
) -> None:
    """(T4)-(T5): alpha = -W / (dt v^2) on the deficit W this tick's outflow makes,
    F' = F + alpha v, and W is back at exactly 0; no more damping than that, at a
    velocity below the old floor too (the last case; the old code left W < 0 there)."""
    port = Port(True, BOUND_M)
    deficit = peer_j - (-f_n * v_m_per_s) * DT  # W after the raw outflow
    assert deficit < 0.0
    (f_out, _, _) = port.step((f_n, 0.0, 0.0), (v_m_per_s, 0.0, 0.0), (peer_j, 0.0, 0.0), DT)
    alpha = -deficit / (DT * v_m_per_s**2)
    assert port.gain[0] == pytest.approx(min(alpha, 1e6), rel=1e-9)
    assert f_out == pytest.approx(f_n + alpha * v_m_per_s, rel=1e-9, abs=1e-12)
    assert port.w[0] == 0.0
    assert abs(f_out) <= abs(f_n) + 1e-12  # it stops the outflow at most, never reverses


def test_admittance_pc_dissipates_exactly_the_deficit() -> None:
    """(T7)-(T8) at the slave: beta = -W / (dt F^2), v' = v - beta F, W back at 0."""
    port = Port(False, BOUND_S)
    f_n, v_m_per_s, peer_j = 2.0, 0.1, 5e-5  # -F v = -0.2 W: outflow 2e-4 J, W = -1.5e-4
    (v_out, _, _) = port.step((f_n, 0.0, 0.0), (v_m_per_s, 0.0, 0.0), (peer_j, 0.0, 0.0), DT)
    beta = 1.5e-4 / (DT * f_n**2)
    assert port.gain[0] == pytest.approx(beta, rel=1e-9)
    assert v_out == pytest.approx(v_m_per_s - beta * f_n, rel=1e-9)
    assert port.w[0] == 0.0


@pytest.mark.parametrize("v_m_per_s", [1e-12, 1e-170, 5e-324, -5e-324, 0.0, math.nan])
def test_tiny_velocity_keeps_everything_finite(v_m_per_s: float) -> None:
    """A deficit left over (a restarted peer, here a hand-made one) at a velocity that
    is tiny, subnormal, zero or NaN: no exception, the force finite and within the port's
    bound, alpha finite; zero and NaN velocities leave the PC idle."""
    port = Port(True, BOUND_M)
    port.e_out[0] = 1.0  # W = -1 J before the tick
    f, *_ = port.step((2.0, 0.0, 0.0), (v_m_per_s, 0.0, 0.0), (0.0, 0.0, 0.0), DT)
    assert math.isfinite(f) and abs(f - 2.0) <= BOUND_M
    assert math.isfinite(port.gain[0]) and math.isfinite(port.e_out[0])
    if v_m_per_s == 0.0 or math.isnan(v_m_per_s):
        assert f == 2.0 and port.gain[0] == 0.0
    else:
        assert abs(f - 2.0) == pytest.approx(BOUND_M)  # the guard bound, the rest in W
        assert -1.0 <= port.w[0] < 0.0


def _config(td: float, duration: float, **tdpa_fields):
    cfg = scenarios.with_overrides(
        scenarios.resolve("paper-td0"),
        td_s=td,
        duration_s=duration,
        scheme="tdpa",
        unsafe_gains=bool(tdpa_fields),
    )
    if tdpa_fields:
        sc = cfg.scheme
        cfg = dataclasses.replace(
            cfg, scheme=dataclasses.replace(sc, tdpa=dataclasses.replace(sc.tdpa, **tdpa_fields))
        )
    return cfg


def test_check_only_asks_for_the_pc() -> None:
    """No floors and caps to tune: the PC on is the whole condition."""
    assert list(tdpa.check(_config(0.0, 1.0))) == []
    assert len(list(tdpa.check(_config(0.0, 1.0, passivity_control=False)))) == 1


def _summary(cfg):
    r = run_lockstep(cfg, split=False)
    s = r.slave
    fe = np.stack([np.asarray(s[f"f_e_{a}"]) for a in "xyz"], 1)
    iq = np.stack([np.asarray(s[f"iq_{a}"]) for a in "xyz"], 1)
    w_m = np.asarray(s["omega_x"])
    xs = np.stack([np.asarray(s[f"x_s_{a}"]) for a in "xyz"], 1)
    return {
        "peak_force": float(np.abs(fe).max()),
        "observer_min": float(min(iq.min(), w_m.min())),
        "finite": bool(np.isfinite(xs).all() and np.isfinite(fe).all()),
        "alpha_max": float(np.asarray(s["omega_y"]).max()),
        "beta_max": float(np.asarray(s["omega_z"]).max()),
    }


def test_long_delay_run_bounded_and_observer_nonnegative() -> None:
    td, duration = 0.5, 10.0
    on = _summary(_config(td, duration))
    off = _summary(_config(td, duration, passivity_control=False))  # plain position-force
    # without its PC the law bounces on the plane and the channel makes energy
    assert off["observer_min"] < -0.1 and off["peak_force"] > 10.0
    # Plain position-force, a registered scheme: it must import and run (a broken
    # module fails this test, never shortens it), and it bounces as the PC's off does.
    pf_cfg = scenarios.with_overrides(
        scenarios.resolve("paper-td0"),
        td_s=td,
        duration_s=duration,
        scheme="pf",
        unsafe_gains=True,
    )
    assert _summary(pf_cfg)["peak_force"] > 10.0
    # with it: bounded, and the logged observers stay >= 0, exactly
    assert on["finite"]
    assert on["peak_force"] < 5.0
    assert on["observer_min"] >= 0.0
    assert math.isfinite(on["alpha_max"]) and math.isfinite(on["beta_max"])
