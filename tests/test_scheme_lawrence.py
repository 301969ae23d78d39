"""``lawrence``, the 4-channel architecture (common/schemes/lawrence.py): transparent at
zero delay (the slave sits where the scaled master is, in contact too, and the operator
feels k_f F_e), and, under delay, the round trip in its position channel C4 that the
operator feels as a drag, takes for the plane, and pushes on the slave through C3."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from common import schemes
from common.config import replace_path
from common.errors import ConfigError
from deploy.analysis.comparison import cell_metrics
from deploy.lockstep import run_lockstep
from deploy.scenarios import resolve, with_overrides
from master_station.operator import Phase

PRESS_N = 2.5  # the operator's target force, OperatorConfig.press_force_n


def _config(td_s: float, duration_s: float, scheme: str = "lawrence", **kw):
    return with_overrides(
        resolve("paper-td0"), td_s=td_s, duration_s=duration_s, seed=1, scheme=scheme, **kw
    )


def _run(td_s: float, duration_s: float, scheme: str = "lawrence"):
    config = _config(td_s, duration_s, scheme)
    result = run_lockstep(config, split=False)
    return config, result.master, result.slave


def _vec(table: dict, name: str) -> np.ndarray:
    return np.stack([table[f"{name}_{a}"] for a in "xyz"], axis=1)


def _rms(v: np.ndarray) -> float:
    return float(np.sqrt(np.mean(v * v)))


def _contact_tracking(slave: dict) -> tuple[float, float]:
    """RMS of |x_s - x_ref| (m) in free motion (after 1 s) and in contact."""
    err = np.linalg.norm(_vec(slave, "x_s") - _vec(slave, "x_ref"), axis=1)
    contact = slave["f_e_z"] != 0.0
    free = ~contact & (slave["t"] > 1.0)
    assert free.sum() > 2000 and contact.sum() > 5000
    return _rms(err[free]), _rms(err[contact])


def test_transparent_at_zero_delay() -> None:
    """Free motion tracked to 0.1 mm; in contact the slave stays at k_p x_m (the (L-T)
    statics: e = 0 for C2 C3 = 1 - c6) where position-force sits F_e / K_s = 1.25 mm
    off it, and the operator feels k_f F_e to 1 % of the press (pf, which renders only
    k_f F_e on a light master, is closer still on that: about 0.002 N against 0.03 N)."""
    config, master, slave = _run(0.0, 10.0)
    free, in_contact = _contact_tracking(slave)
    assert free < 2e-4  # m (measured 0.057 mm)
    contact = master["f_e_delayed_z"] != 0.0
    kf = config.master.force_scale
    gap = np.linalg.norm(_vec(master, "f_h") - kf * _vec(master, "f_e_delayed"), axis=1)
    gap_rms = _rms(gap[contact])
    assert gap_rms < 0.06  # N (measured 0.030): F_h = k_f F_e
    settled = (slave["f_e_z"] != 0.0) & (slave["t"] > 7.0)
    assert abs(np.mean(slave["f_e_z"][settled]) + PRESS_N) < 0.1  # presses at the target
    assert (slave["mode"][1:] == 0).all() and (master["mode"][2:] == 0).all()
    energy = np.cumsum(master["p_port_w"] + slave["p_port_w"]) * config.period_s
    assert np.abs(energy).max() < 0.005  # J: the two ports cancel with no delay

    _, pf_master, pf_slave = _run(0.0, 10.0, "pf")
    pf_free, pf_contact = _contact_tracking(pf_slave)
    assert pf_contact > 1e-3  # m: pf's compliance under the press (1.21 mm)
    assert in_contact < pf_contact / 10.0  # 4-channel: 0.043 mm, 28 times closer
    assert free < 1.2 * pf_free  # and no worse in free motion (0.057 vs 0.059 mm)


def test_round_trip_in_the_position_channel_under_delay() -> None:
    """Its weakness under delay, on the paper's task (the contact itself stays steady
    at 250 ms: no bounce, no instability). The master's PD (L-4) couples it to x_s(t -
    T2), which lags k_p x_m by the round trip T1 + T2: moving freely, the operator
    pushes against K_m k_p |xd_m| (T1 + T2), growing with the delay. That drag
    passes the operator's 0.3 N contact threshold while the slave is still in the air,
    so it stops descending and starts pressing and circling above the plane, reaching
    it seconds late; and C3 feeds the drag forward to the slave (L-2), which runs ahead
    of its reference by about F_h / (k_f K_s)."""
    rows = {}
    for td in (0.0, 0.1, 0.25):
        config = _config(td, 12.0)
        result = run_lockstep(config, split=False)
        rows[td] = (config, result.master, result.slave)
    feel = {}
    for td, (config, master, slave) in rows.items():
        metrics = cell_metrics(master, slave, config)
        assert metrics["stable"], metrics["unstable_reason"]
        feel[td] = metrics["free_force_n"]
    assert feel[0.0] < 0.1  # N: free motion is light with no delay (0.05 N)
    assert feel[0.1] > 20 * feel[0.0] and feel[0.25] > 50 * feel[0.0]  # 2.0, 4.6 N
    assert 1.8 < feel[0.25] / feel[0.1] < 3.0  # about the ratio of the round trips

    config, master, slave = rows[0.25]
    km = config.scheme.lawrence.master_stiffness_n_per_m[0]
    kp, kf = config.slave.position_scale, config.master.force_scale
    touching = slave["f_e_z"] != 0.0
    first_touch = slave["t"][np.argmax(touching)]
    # the drag is the round trip through K_m: F_h ~ k_f K_m k_p |xd_m| (T1 + T2)
    moving = (master["t"] > 2.0) & (master["t"] < first_touch - 0.5)
    f_h = np.linalg.norm(_vec(master, "f_h"), axis=1)[moving]
    drag = kf * km * kp * np.linalg.norm(_vec(master, "xd_hat_m"), axis=1)[moving] * 0.5
    assert 0.6 < _rms(f_h) / _rms(drag) < 1.2  # measured 0.88
    # the operator takes it for the plane: PRESS and CIRCLE with the slave in the air
    in_air = master["phase"][moving] >= int(Phase.PRESS)
    assert in_air.mean() > 0.9
    assert (-master["f_h_z"][moving] > config.operator.contact_threshold_n).all()
    _, _, slave0 = rows[0.0]
    first_touch0 = slave0["t"][np.argmax(slave0["f_e_z"] != 0.0)]
    assert first_touch > first_touch0 + 4.0  # s: 10.3 s against 3.4 s
    # C3 pushes the drag on to the slave: it leads its delayed reference, by F_h / K_s
    ks = config.scheme.lawrence.slave_stiffness_n_per_m[0]
    idx = np.flatnonzero(moving)
    lead = _vec(slave, "x_s")[idx] - _vec(slave, "x_ref")[idx]
    heading = _vec(slave, "xd_ref")[idx]
    along = np.sum(lead * heading, axis=1) / np.linalg.norm(heading, axis=1)
    assert np.median(along) > 1e-3  # m, ahead (about 2.5 mm)
    assert 0.6 < np.median(along) / (np.median(f_h) / (kf * ks)) < 1.4


def test_check_refuses_what_breaks_its_zero_delay_conditions() -> None:
    assert schemes.payload("lawrence") == schemes.Payload(3, 6)
    base = _config(1.0, 1.0)  # no delay-independent condition: any delay is accepted
    assert schemes.violations(base) == []
    relaxed = replace_path(base, "scheme.lawrence.slave_force_feedback", 0.5, "test")
    relaxed = replace_path(relaxed, "scheme.lawrence.force_feedforward_c3", 0.5, "test")
    assert schemes.violations(relaxed) == []  # the 3-channel-ward set, C3 = 1 - c6
    cases = {
        "force_feedback_c2": (1.5, "L-C2"),
        "force_feedforward_c3": (-1.0, "L-C2"),
        "slave_force_feedback": (1.0, "L-C3"),
    }
    for field, (value, tag) in cases.items():
        bad = replace_path(base, f"scheme.lawrence.{field}", value, "test")
        found = schemes.violations(bad)
        assert any(tag in b for b in found), found
        assert any("L-T" in b for b in found) or field == "slave_force_feedback"
        with pytest.raises(ConfigError, match="stability condition"):
            with_overrides(bad)
    detuned = replace_path(base, "scheme.lawrence.force_feedforward_c3", 0.5, "test")
    assert [b for b in schemes.violations(detuned) if "L-T" in b] == schemes.violations(detuned)
    assert len(schemes.violations(detuned)) == 1
    with pytest.raises(ConfigError, match="L-T"):
        schemes.check_gains(detuned)
    # a negative PD gain (the loader refuses it already; a config built in code too)
    table = dataclasses.replace(base.scheme.lawrence, master_damping_n_s_per_m=(-1.0, 3.0, 3.0))
    negative = dataclasses.replace(base, scheme=dataclasses.replace(base.scheme, lawrence=table))
    assert any("L-C1" in b for b in schemes.violations(negative))
    unsafe = with_overrides(detuned, unsafe_gains=True)  # --unsafe-gains runs them
    assert run_lockstep(unsafe, split=False).cycles == 1000
