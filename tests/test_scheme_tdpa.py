"""``tdpa``: the observed energy never goes negative after the PC acts (unit level, and in
a lockstep run at a delay where the PC-less law goes unstable), and the guards hold."""

from __future__ import annotations

import dataclasses
import random

import numpy as np
import pytest

from common.schemes import tdpa
from common.schemes.tdpa import Port
from deploy import scenarios
from deploy.lockstep import run_lockstep

DT = 0.001
EPS = 1e-12


def _network(delay: int, steps: int, seed: int, on: bool = True, cap: float = 5e7):
    """Drive a master (impedance) and a slave (admittance) port with random port signals,
    each fed the other's input energy ``delay`` ticks late; yield (W_m, W_s, leak_m,
    leak_s, alpha, beta) per tick."""
    rng = random.Random(seed)
    m = Port(True, 1e-6, cap, on)
    s = Port(False, 1e-3, 1e3, on)
    to_s: list[tuple] = [(0.0, 0.0, 0.0)] * delay
    to_m: list[tuple] = [(0.0, 0.0, 0.0)] * delay
    f_m = [0.0, 0.0, 0.0]
    v_m = [0.0, 0.0, 0.0]
    f_s = [0.0, 0.0, 0.0]
    v_s = [0.0, 0.0, 0.0]
    for _ in range(steps):
        for i in range(3):  # random walks with sign changes, and some exact zeros
            f_m[i] = 0.98 * f_m[i] + rng.gauss(0.0, 1.0)
            v_m[i] = 0.95 * v_m[i] + rng.gauss(0.0, 0.01)
            f_s[i] = 0.98 * f_s[i] + rng.gauss(0.0, 1.0)
            v_s[i] = 0.95 * v_s[i] + rng.gauss(0.0, 0.01)
            if rng.random() < 0.01:
                v_m[i] = 0.0
        to_s.append(tuple(m.e_in))
        to_m.append(tuple(s.e_in))
        m.step(f_m, v_m, m.peer_energy(to_m.pop(0)), DT)
        s.step(f_s, v_s, s.peer_energy(to_s.pop(0)), DT)
        yield m.w, s.w, m.leak, s.leak, m.gain, s.gain


@pytest.mark.parametrize("delay", [0, 1, 7, 50, 333])
def test_observer_never_negative_after_pc(delay):
    worst = 0.0
    for w_m, w_s, leak_m, leak_s, _, _ in _network(delay, 4000, seed=delay):
        for i in range(3):
            # below the floors the PC may not act: what leaks is counted, and tiny
            assert w_m[i] >= -leak_m[i] - EPS, (w_m, leak_m)
            assert w_s[i] >= -leak_s[i] - EPS, (w_s, leak_s)
            worst = min(worst, w_m[i], w_s[i])
        assert max(leak_m) < 1e-6 and max(leak_s) < 1e-6
    assert worst >= -1e-6


def test_observer_goes_negative_without_pc():
    """The property is not vacuous: the same signals with the PC off make energy."""
    worst = min(min(*w_m, *w_s) for w_m, w_s, *_ in _network(50, 4000, seed=50, on=False))
    assert worst < -0.01


def test_damping_never_exceeds_cap():
    """A cap that binds (so check refuses it) still bounds the damping."""
    cap = 5.0
    hit = 0.0
    for *_, alpha, _ in _network(7, 4000, seed=3, cap=cap):
        assert max(alpha) <= cap
        hit = max(hit, max(alpha))
    assert hit == cap  # it did bind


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


def test_check_guards():
    cfg = _config(0.0, 1.0)
    assert list(tdpa.check(cfg)) == []
    assert len(list(tdpa.check(_config(0.0, 1.0, max_damping_n_s_per_m=200.0)))) == 1
    assert len(list(tdpa.check(_config(0.0, 1.0, max_admittance_m_per_n_s=1.0)))) == 1
    assert len(list(tdpa.check(_config(0.0, 1.0, velocity_floor_m_per_s=0.0)))) == 1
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


def test_long_delay_run_bounded_and_observer_nonnegative():
    td, duration = 0.5, 10.0
    on = _summary(_config(td, duration))
    off = _summary(_config(td, duration, passivity_control=False))  # plain position-force
    # without its PC the law bounces on the plane and the channel makes energy
    assert off["observer_min"] < -0.1 and off["peak_force"] > 10.0
    try:  # the other engineer's plain position-force, where it is there
        pf_cfg = scenarios.with_overrides(
            scenarios.resolve("paper-td0"),
            td_s=td,
            duration_s=duration,
            scheme="pf",
            unsafe_gains=True,
        )
        pf = _summary(pf_cfg)
    except ImportError:
        pf = None
    if pf is not None:
        assert pf["peak_force"] > 10.0
    # with it: bounded, and the logged observers stay >= 0 (up to the floors' leak)
    assert on["finite"]
    assert on["peak_force"] < 5.0
    assert on["observer_min"] >= -1e-6
    assert on["beta_max"] <= 1e3 and on["alpha_max"] <= 5e7
