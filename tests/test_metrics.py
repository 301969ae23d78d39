"""deploy.analysis.metrics on synthetic tables whose answers are known in closed form."""

from __future__ import annotations

import json
import math

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from common.errors import TeleopError
from deploy.analysis.metrics import (
    MASTER_COLUMNS,
    SLAVE_COLUMNS,
    compute_metrics,
    load_tables,
    torque_chatter,
)
from deploy.run.tables import RunTableError

PERIOD = 1e-3
PLANE_Z = 0.1


def zero_tables(n: int = 2000) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Every required column, all zero except time (1 ms cycles)."""
    t = np.arange(n) * PERIOD
    master = {c: np.zeros(n) for c in MASTER_COLUMNS}
    slave = {c: np.zeros(n) for c in SLAVE_COLUMNS}
    master["t"] = t.copy()
    slave["t"] = t.copy()
    slave["x_s_z"] = np.full(n, 0.2)  # above the plane
    slave["x_ref_z"] = np.full(n, 0.2)
    return master, slave


def metrics(master, slave, **kw):
    kw.setdefault("force_scale", 1.0)
    kw.setdefault("plane_z_m", PLANE_Z)
    return compute_metrics(master, slave, **kw)


def write(path, table: dict[str, np.ndarray]) -> None:
    pq.write_table(pa.table(table), path)


# --------------------------------------------------------------------------- blocks


def test_safety_counts_modes_losses_and_invalid_samples():
    master, slave = zero_tables(10)
    slave["mode"] = np.array([1, 0, 0, 1, 1, 0, 0, 1, 2, 2], dtype=float)
    slave["rx_invalid"] = np.array([0, 0, 0, 1, 2, 2, 2, 3, 3, 3], dtype=float)
    # The age of the sample in force counts on ENGAGED ticks only (the 9 s one is HOLD).
    slave["rx_delay_s"] = np.array([9, 1, 2, 9, 9, 3, 4, 9, 9, 9], dtype=float) * 1e-3
    got = metrics(master, slave)["safety"]
    age = got["slave"].pop("sample_age_engaged_ms")
    assert got["slave"] == {
        "cycles": {"engaged": 4, "hold": 4, "fault": 2},
        "peer_losses": 2,
        "invalid_samples": 3,
    }
    assert age["max"] == pytest.approx(4.0) and age["p50"] == pytest.approx(2.5)
    assert got["master"]["cycles"] == {"engaged": 10, "hold": 0, "fault": 0}
    assert got["master"]["sample_age_engaged_ms"] == {"p50": None, "p99": None, "max": None}


def test_blocks_are_exactly_the_contract():
    m = metrics(*zero_tables())
    assert list(m) == [
        "tracking",
        "contact",
        "transparency",
        "differentiator",
        "sliding",
        "chatter",
        "safety",
    ]
    assert set(m["tracking"]) == {"rmse_free_m", "max_free_m"}
    assert set(m["contact"]) == {"fraction", "mean_force_n", "max_penetration_m"}
    assert set(m["transparency"]) == {"rmse_fh_minus_kf_fe_n"}
    assert set(m["differentiator"]) == {"master_vel_rmse_mps", "slave_vel_rmse_mps"}
    assert set(m["sliding"]) == {"iq_rms", "iq_rms_settled", "omega_rms"}
    assert set(m["chatter"]) == {"hf_rms_nm", "hf_ratio", "definition"}


def test_constant_offset_gives_known_free_motion_rmse():
    master, slave = zero_tables(3000)
    t = slave["t"]
    slave["x_s_x"] = slave["x_ref_x"] + 0.003
    slave["x_s_y"] = slave["x_ref_y"] - 0.004  # |offset| = 5 mm
    # Before settling and in contact the error is huge: both must be left out.
    slave["x_s_x"][t <= 1.0] += 1.0
    contact = (t > 2.0) & (t < 2.5)
    slave["f_e_z"][contact] = -1.0
    slave["x_s_y"][contact] += 0.5
    m = metrics(master, slave)
    assert m["tracking"]["rmse_free_m"] == pytest.approx(0.005, rel=1e-9)
    assert m["tracking"]["max_free_m"] == pytest.approx(0.005, rel=1e-9)
    # A force on x alone also means "not free" (all of f_e must be zero).
    slave["f_e_z"][contact] = 0.0
    slave["f_e_x"][contact] = 0.1
    assert metrics(master, slave)["tracking"]["rmse_free_m"] == pytest.approx(0.005)


def test_contact_fraction_force_and_penetration():
    master, slave = zero_tables(1000)
    idx = np.arange(200, 450)  # 250 of 1000 samples
    depth = np.linspace(0.001, 0.004, idx.size)
    slave["x_s_z"][idx] = PLANE_Z - depth
    slave["f_e_z"][idx] = -360.0 * depth
    slave["f_e_x"][idx] = 0.0
    m = metrics(master, slave)["contact"]
    assert m["fraction"] == pytest.approx(0.25)
    assert m["mean_force_n"] == pytest.approx(360.0 * depth.mean())
    assert m["max_penetration_m"] == pytest.approx(0.004)


def test_no_contact_gives_null_not_nan_and_json_serialises():
    master, slave = zero_tables(100)  # shorter than the run's settle time, too
    m = metrics(master, slave)
    assert m["contact"]["fraction"] == 0.0
    assert m["contact"]["mean_force_n"] is None
    assert m["contact"]["max_penetration_m"] == 0.0
    assert m["transparency"]["rmse_fh_minus_kf_fe_n"] is None
    assert m["tracking"]["rmse_free_m"] is None  # every sample is before settle_s
    json.dumps(m, allow_nan=False)


def test_nan_in_data_never_reaches_the_metrics():
    master, slave = zero_tables(2000)
    slave["x_s_x"][1500] = np.nan
    slave["iq_y"][10] = np.inf
    m = metrics(master, slave)
    assert m["tracking"]["rmse_free_m"] is None
    assert m["sliding"]["iq_rms"][1] is None
    json.dumps(m, allow_nan=False)


def test_transparency_only_over_felt_contact():
    master, slave = zero_tables(2000)
    felt = np.zeros(2000, dtype=bool)
    felt[500:1500] = True
    master["f_e_delayed_z"][felt] = -2.0
    k_f = 0.5
    master["f_h_z"][felt] = k_f * -2.0
    master["f_h_x"][felt] = 0.3  # the known error, N
    master["f_h_z"][~felt] = 50.0  # free motion pushing: not part of the metric
    m = metrics(master, slave, force_scale=k_f)
    assert m["transparency"]["rmse_fh_minus_kf_fe_n"] == pytest.approx(0.3)
    # The wrong force scale must show up.
    m1 = metrics(master, slave, force_scale=1.0)
    assert m1["transparency"]["rmse_fh_minus_kf_fe_n"] == pytest.approx(math.hypot(0.3, 1.0))


def test_differentiator_error_after_transient():
    master, slave = zero_tables(2000)
    t = master["t"]
    master["xd_true_m_x"] = np.sin(t)
    master["xd_hat_m_x"] = np.sin(t) + 0.01
    master["xd_hat_m_x"][t <= 0.5] += 10.0  # transient, excluded
    slave["xd_true_s_z"] = np.cos(t)
    slave["xd_hat_s_z"] = np.cos(t)
    slave["xd_hat_s_y"] = np.full(t.size, 0.02)
    m = metrics(master, slave)["differentiator"]
    assert m["master_vel_rmse_mps"] == pytest.approx(0.01)
    assert m["slave_vel_rmse_mps"] == pytest.approx(0.02)


def test_sliding_rms_per_axis():
    master, slave = zero_tables(4000)
    t = slave["t"]
    slave["iq_x"] = np.full(t.size, 3.0)
    slave["iq_z"] = 2.0 * np.sin(2 * np.pi * 5.0 * t)  # whole periods: RMS = 2/sqrt(2)
    slave["omega_y"] = np.full(t.size, -0.5)
    m = metrics(master, slave)["sliding"]
    assert m["iq_rms"] == pytest.approx([3.0, 0.0, math.sqrt(2.0)], abs=1e-9)
    assert m["omega_rms"] == pytest.approx([0.0, 0.5, 0.0], abs=1e-12)


# --------------------------------------------------------------------------- chatter


def test_chatter_of_200hz_sinusoid_is_its_rms():
    n = 5000
    t = np.arange(n) * PERIOD
    slow = 4.0 + 3.0 * np.sin(2 * np.pi * 0.5 * t)
    amp = np.array([0.5, 0.05, 0.0])
    tau = slow[:, None] + amp * np.sin(2 * np.pi * 200.0 * t + 0.3)[:, None]
    c = torque_chatter(tau, PERIOD)
    hf = np.array(c["hf_rms_nm"])
    # Within a few % of amplitude / sqrt(2) ...
    np.testing.assert_allclose(hf[:2], amp[:2] / math.sqrt(2), rtol=0.06)
    # ... and exactly the residual of a 21-tap average: gain 1 - 1/21 at fs/5.
    np.testing.assert_allclose(hf[:2], amp[:2] / math.sqrt(2) * (1 - 1 / 21), rtol=0.01)
    assert hf[2] < 2e-3  # the slow torque alone
    rms = np.sqrt(np.mean(tau**2, axis=0))
    np.testing.assert_allclose(c["hf_ratio"], hf / rms, rtol=1e-9)
    assert "21" in c["definition"] and "\n" not in c["definition"]


def test_chatter_of_slow_torque_is_near_zero():
    t = np.arange(20000) * PERIOD
    tau = np.column_stack(
        [
            10.0 * np.sin(2 * np.pi * 0.3 * t),
            2.0 + 0.5 * t,  # a ramp: a centred average leaves nothing
            np.full(t.size, -7.0),
        ]
    )
    c = torque_chatter(tau, PERIOD)
    assert max(c["hf_rms_nm"]) < 1e-3
    assert max(c["hf_ratio"]) < 1e-4
    assert c["hf_rms_nm"][1] < 1e-9 and c["hf_rms_nm"][2] < 1e-9


def test_chatter_handles_short_and_zero_arrays():
    short = torque_chatter(np.ones((10, 3)), PERIOD)
    assert short["hf_rms_nm"] is None and short["hf_ratio"] is None
    assert torque_chatter(np.zeros((0, 3)), PERIOD)["hf_rms_nm"] is None
    zeros = torque_chatter(np.zeros((100, 3)), PERIOD)
    assert zeros["hf_rms_nm"] == [0.0, 0.0, 0.0]
    assert zeros["hf_ratio"] == [None, None, None]
    exact = torque_chatter(np.ones((21, 3)), PERIOD)  # exactly one window
    assert exact["hf_rms_nm"] == pytest.approx([0.0, 0.0, 0.0])


def test_chatter_window_follows_the_period():
    t = np.arange(4000) * 2e-3  # 500 Hz loop: 100 Hz = fs/5 again
    tau = np.sin(2 * np.pi * 100.0 * t)[:, None].repeat(3, axis=1)
    c = torque_chatter(tau, 2e-3)
    assert "11-sample" in c["definition"]
    np.testing.assert_allclose(c["hf_rms_nm"], 1 / math.sqrt(2) * (1 - 1 / 11), rtol=0.01)


# --------------------------------------------------------------------------- loading


def test_load_tables_roundtrip(tmp_path):
    master, slave = zero_tables(50)
    master["phase"] = np.zeros(50, dtype=np.int8)
    write(tmp_path / "master.parquet", master)
    write(tmp_path / "slave.parquet", slave)
    m, s = load_tables(tmp_path)
    assert set(m) == set(master) and set(s) == set(slave)
    assert m["phase"].dtype == np.int8
    np.testing.assert_array_equal(s["t"], slave["t"])


def test_missing_column_is_named(tmp_path):
    master, slave = zero_tables(50)
    del slave["omega_y"]
    write(tmp_path / "master.parquet", master)
    write(tmp_path / "slave.parquet", slave)
    with pytest.raises(TeleopError, match=r"slave\.parquet.*omega_y") as info:
        load_tables(tmp_path)
    assert isinstance(info.value, RunTableError)
    assert info.value.columns == ("omega_y",)


def test_missing_file_is_named(tmp_path):
    master, _ = zero_tables(50)
    write(tmp_path / "master.parquet", master)
    with pytest.raises(TeleopError, match=r"slave\.parquet"):
        load_tables(tmp_path)
    (tmp_path / "master.parquet").write_bytes(b"not parquet")
    with pytest.raises(TeleopError, match=r"master\.parquet.*cannot read"):
        load_tables(tmp_path)


def _impedance_run(n: int = 6000, ms=10.0, bs=500.0, ks=300.0):
    """x~ of Ms x~'' + Bs x~' + Ks x~ = -F_e, in closed form for a held force step on z.

    F_e_z = 2 N from t = 2 s: x~_z(t) = -F/Ks (1 - modal decay), from rest; x and y decay
    from an offset. The logged x~ is x_s - x_ref, its rate xd_true_s - xd_ref.
    """
    master, slave = zero_tables(n)
    t = slave["t"]
    roots = np.roots([ms, bs, ks])  # two real, negative
    r1, r2 = roots

    def step(tt):  # unit-force response from rest
        tt = np.maximum(tt, 0.0)
        a = (r2 * np.exp(r1 * tt) - r1 * np.exp(r2 * tt)) / (r2 - r1)
        return -(1.0 - a) / ks, -(r1 * r2 / (r2 - r1)) * (np.exp(r1 * tt) - np.exp(r2 * tt)) / ks

    def free(tt, x0):
        c1, c2 = x0 * r2 / (r2 - r1), -x0 * r1 / (r2 - r1)
        return c1 * np.exp(r1 * tt) + c2 * np.exp(r2 * tt), c1 * r1 * np.exp(
            r1 * tt
        ) + c2 * r2 * np.exp(r2 * tt)

    for axis, x0 in (("x", 0.01), ("y", -0.004)):
        e, ed = free(t, x0)
        slave[f"x_s_{axis}"] = slave[f"x_ref_{axis}"] + e
        slave[f"xd_true_s_{axis}"] = ed
        slave[f"xd_ref_{axis}"] = np.zeros(n)
    ez, edz = step(t - 2.0)
    slave["f_e_z"] = np.where(t >= 2.0, 2.0, 0.0)
    slave["x_s_z"] = slave["x_ref_z"] + 2.0 * ez
    slave["xd_true_s_z"] = 2.0 * edz
    slave["xd_ref_z"] = np.zeros(n)
    return master, slave


def test_impedance_metric_is_zero_on_the_model_and_sees_a_deviation():
    from deploy.analysis.metrics import impedance_prediction

    gains = ((10.0,) * 3, (500.0,) * 3, (300.0,) * 3)
    master, slave = _impedance_run()
    m = metrics(master, slave, impedance=gains)["impedance"]["x_tilde_minus_model_rms_m"]
    assert max(m) < 1e-5, m  # the held-force sampling at the step only
    t, pred = impedance_prediction(slave, *gains, from_s=1.0)
    assert t[0] >= 1.0 and pred.shape == (len(t), 3)
    bumped = dict(slave)
    bumped["x_s_y"] = slave["x_s_y"] + 1e-3 * (slave["t"] > 3.0)  # 1 mm off the model
    m2 = metrics(master, bumped, impedance=gains)["impedance"]["x_tilde_minus_model_rms_m"]
    assert m2[0] == m[0] and 5e-4 < m2[1] < 1e-3 and m2[2] == m[2]
    assert "impedance" not in metrics(master, slave)  # only with the gains given


def test_iq_rms_settled_leaves_out_the_first_second():
    master, slave = zero_tables(3000)
    slave["iq_x"] = np.where(slave["t"] < 1.0, 5.0, 0.5)
    s = metrics(master, slave)["sliding"]
    assert s["iq_rms_settled"][0] == pytest.approx(0.5) and s["iq_rms"][0] > 2.0
