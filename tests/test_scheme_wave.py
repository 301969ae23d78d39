"""``wave``'s defining properties (common/schemes/wave.py).

(a) the wave channel (the module's own port transforms and receiver, a pure delay line)
is passive for any constant delay under random power input, and an un-normalised
transform is not; (b) in lockstep it tracks at no delay and stays bounded, with a
channel energy >= 0, at a long one; (c) the transmitted wave integral corrects the
drift that lost samples leave; (d) across lost samples the receiver takes in no more
wave energy than was sent and arrived, for either ``lost_wave`` choice.
"""

from __future__ import annotations

import math
import random
from collections import deque

import numpy as np
import pytest

from common.config import replace_path
from common.schemes import violations, wave
from deploy.lockstep import run_lockstep
from deploy.scenarios import resolve, with_overrides

B = 25.0
DT = 0.001
STEPS = 3000


def _receive(rx, sample: tuple[int, float, float]) -> float:
    """The wave a side uses, from the last sample it got (seq, wave, integral), on x."""
    seq, w, integral = sample
    return rx.step((w, 0.0, 0.0, integral, 0.0, 0.0), seq, DT)[0]


def _channel_energy(
    m2s: int,
    s2m: int,
    seed: int,
    s2b_master: float | None = None,
    receivers: bool = False,
    lost_wave: str = "zero",
) -> np.ndarray:
    """E(t) = sum (F_m xd_m - F_s xd_s) dt of a wave channel with pure delays of ``m2s`` and
    ``s2m`` samples, the master's velocity and the slave's force random (seeded).

    ``s2b_master``: the master's normalisation (sqrt(2b) unless broken); ``receivers``: each
    side's received wave through the law's receiver (filter, correction, guard) with 5 %
    of the samples lost (held)."""
    rng = random.Random(seed)
    s2b = wave.norm(B)
    s2b_m = s2b if s2b_master is None else s2b_master
    # each line holds (seq, wave, integral) as sent; a side reads what was sent N ticks ago
    to_s = deque([(-1, 0.0, 0.0)] * m2s)
    to_m = deque([(-1, 0.0, 0.0)] * s2m)
    rx_m, rx_s = wave._Receiver(20.0, 5.0, lost_wave), wave._Receiver(20.0, 5.0, lost_wave)
    last_m = last_s = (-1, 0.0, 0.0)
    u_int = v_int = 0.0
    v_sent = (-1, 0.0, 0.0)  # the slave's sample of the previous tick (s2m = 0 reads it)
    energy = np.empty(STEPS)
    e = 0.0
    for k in range(STEPS):
        xd_m = rng.uniform(-1.0, 1.0) * rng.choice((0.01, 0.3, 3.0))
        f_s = rng.uniform(-1.0, 1.0) * rng.choice((0.1, 10.0, 100.0))
        # master: reads the slave's wave sent s2m ticks ago
        if s2m:
            got = to_m.popleft()
        else:
            got = v_sent
        if not receivers or rng.random() > 0.05:
            last_m = got
        v_m = _receive(rx_m, last_m) if receivers else got[1]
        f_m, u_m = wave.master_port(B, s2b_m, xd_m, v_m)
        u_int += u_m * DT
        sent_u = (k, u_m, u_int)
        to_s.append(sent_u)
        got = to_s.popleft()
        if not receivers or rng.random() > 0.05:
            last_s = got
        u_s = _receive(rx_s, last_s) if receivers else got[1]
        xd_s, v_s = wave.slave_port(B, s2b, u_s, f_s)
        v_int += v_s * DT
        v_sent = (k, v_s, v_int)
        if s2m:
            to_m.append(v_sent)
        e += (f_m * xd_m - f_s * xd_s) * DT  # power into the channel at both ports
        energy[k] = e
        if s2b_master is None:  # the module's own port power is the same number (W2)
            p_waves = wave.power_in(u_m, v_m) + wave.power_in(v_s, u_s)
            assert math.isclose(p_waves, f_m * xd_m - f_s * xd_s, rel_tol=1e-9, abs_tol=1e-9)
    return energy


DELAYS = [(0, 1), (1, 0), (1, 1), (10, 10), (100, 100), (1000, 1000), (3, 250)]


@pytest.mark.parametrize(("m2s", "s2m"), DELAYS)
def test_the_wave_channel_is_passive_for_any_constant_delay(m2s: int, s2m: int) -> None:
    """E(t) >= 0 (to round-off) for random power input, for every delay (samples each
    way; 0 both ways is an algebraic loop, so 0 goes with 1 the other way), with plain
    waves and through the law's receivers with loss."""
    for seed in (1, 2):
        for receivers, lost in ((False, "zero"), (True, "zero"), (True, "passive-hold")):
            e = _channel_energy(m2s, s2m, seed, receivers=receivers, lost_wave=lost)
            scale = 1.0 + float(np.max(np.abs(e)))
            assert e.min() >= -1e-9 * scale, (m2s, s2m, seed, receivers, lost, e.min())


@pytest.mark.parametrize(("m2s", "s2m"), [(0, 1), (1, 1)])
def test_an_un_normalised_transform_makes_energy(m2s: int, s2m: int) -> None:
    """The same channel with the master's waves scaled by 2 sqrt(b), not sqrt(2b), so that
    u^2 - v^2 is no longer 2 F xd: the channel gives out energy it never took in. (The
    deficit grows with time; at long delays the energy stored in the line hides it for
    longer than this run, so the break is shown at short ones.)"""
    e = _channel_energy(m2s, s2m, 1, s2b_master=2.0 * math.sqrt(B))
    assert e.min() < -1.0


@pytest.mark.parametrize("lost_wave", ["zero", "passive-hold"])
def test_a_lost_sample_brings_no_energy_the_sender_did_not_deliver(lost_wave: str) -> None:
    """(W13)-(W14): a receiver fed random waves (with their integrals), 30 % of them lost
    in bursts of 1-5 ticks (the last good sample stays in force), never takes in more
    wave energy, sum 1/2 y^2 dt, than the samples that arrived carried, at every tick, and
    so never more than was sent. With "zero" a lost tick feeds 0 to the filter; with
    "passive-hold" the held wave."""
    rng = random.Random(7)
    rx = wave._Receiver(50.0, 2.0, lost_wave)
    sent_j = arrived_j = used_j = 0.0
    integral = 0.0
    last = (-1, 0.0, 0.0)
    lost_left = 0
    for k in range(5000):
        w = rng.gauss(0.0, 3.0) + 5.0 * math.sin(0.01 * k)
        integral += w * DT
        sent_j += 0.5 * w * w * DT
        if lost_left == 0 and rng.random() < 0.1:
            lost_left = rng.randint(1, 5)
        if lost_left:
            lost_left -= 1
        else:
            last = (k, w, integral)
            arrived_j += 0.5 * w * w * DT
        y_before = rx.y[0]
        used = _receive(rx, last)
        used_j += 0.5 * used * used * DT
        assert used_j <= arrived_j * (1.0 + 1e-12) + 1e-15, (k, used_j, arrived_j)
        if last[0] != k:  # a lost tick: what the filter was fed
            a = wave.filter_coefficient(50.0, DT)
            fed = last[1] if lost_wave == "passive-hold" else 0.0
            assert rx.y[0] == pytest.approx(y_before + a * (fed - y_before))
    assert arrived_j < sent_j and used_j > 0.5 * arrived_j  # lossy, and not just silent


def test_check_refuses_a_fast_filter_and_a_mismatched_slave() -> None:
    base = with_overrides(resolve("paper-td0"), scheme="wave")
    assert violations(base) == []
    assert base.scheme.wave.lost_wave == "zero"  # Hirche & Buss's passive choice
    fast = replace_path(base, "scheme.wave.filter_hz", 600.0)
    assert any("Nyquist" in v for v in violations(fast))
    bad = replace_path(base, "scheme.wave.slave_damping_n_s_per_m", (25.0, 200.0, 25.0))
    assert any("B[1]" in v for v in violations(bad))


def _run(td_s: float, duration_s: float, **over):
    config = with_overrides(
        resolve("paper-td0"), td_s=td_s, duration_s=duration_s, scheme="wave", seed=1
    )
    for key, value in over.items():
        config = replace_path(config, key, value)
    return config, run_lockstep(config, split=False)


def _tables(result):
    m, s = result.master, result.slave
    xm = np.stack([np.asarray(m[f"x_m_{a}"]) for a in "xyz"], 1)
    xs = np.stack([np.asarray(s[f"x_s_{a}"]) for a in "xyz"], 1)
    energy = np.cumsum(np.asarray(m["p_port_w"]) + np.asarray(s["p_port_w"])) * DT
    modes = np.concatenate([np.asarray(m["mode"]), np.asarray(s["mode"])])
    return xm, xs, energy, modes


def test_lockstep_tracks_at_no_delay_and_stays_bounded_at_one_second() -> None:
    config, r = _run(0.0, 4.0)
    kp = config.slave.position_scale
    xm, xs, energy, modes = _tables(r)
    assert not np.any(modes == 2)  # no FAULT
    assert np.all(np.asarray(r.slave["mode"])[10:] == 0)  # engaged throughout
    err = np.linalg.norm(xs - kp * xm, axis=1)
    assert np.sqrt(np.mean(err**2)) < 0.006 and err.max() < 0.015
    assert energy.min() >= -1e-9

    config, r = _run(1.0, 8.0)
    xm, xs, energy, modes = _tables(r)
    assert not np.any(modes == 2)
    assert np.all(np.isfinite(xs)) and np.all(np.abs(xs) < 0.6)
    assert np.all(np.isfinite(energy)) and energy.min() >= -1e-9
    fe = np.asarray(r.slave["f_e_z"])
    assert np.abs(fe).max() < 20.0


def test_the_wave_integral_corrects_drift_from_lost_samples() -> None:
    """5 % of the master's samples lost: the final |x_s - k_p x_m(t - T)| is smaller with
    the drift correction than without."""
    drift = {}
    for gain in (0.0, 2.0):
        config, r = _run(
            0.1,
            6.0,
            **{
                "channel.m2s.loss.model": "random",
                "channel.m2s.loss.probability": 0.05,
                "scheme.wave.drift_gain_per_s": gain,
            },
        )
        kp, n = config.slave.position_scale, 100
        xm, xs, _, modes = _tables(r)
        assert not np.any(modes == 2)
        drift[gain] = float(np.linalg.norm(xs[-1] - kp * xm[-1 - n]))
    assert drift[2.0] < drift[0.0], drift
