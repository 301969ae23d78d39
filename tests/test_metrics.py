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


# --------------------------------------------------------------------------- chunked

GAINS = ((10.0, 8.0, 12.0), (500.0, 450.0, 520.0), (300.0, 250.0, 320.0))
EXACT = ("max_", "fraction", "cycles", "peer_losses", "invalid_samples", "sample_age")
"""Result keys fed chunks must give exactly: counts, maxima, percentiles."""


def chunks(table: dict[str, np.ndarray], bounds: list[int]) -> list[dict[str, np.ndarray]]:
    """``table`` cut at row indices ``bounds`` (copies: nothing may keep a view)."""
    n = len(table["t"])
    edges = [0, *sorted(b for b in bounds if 0 < b < n), n]
    return [{c: v[a:b].copy() for c, v in table.items()} for a, b in zip(edges, edges[1:])]


def every(size: int, n: int) -> list[int]:
    return list(range(size, n, size))


def fed(master, slave, master_bounds, slave_bounds, interleave=True, **kw):
    """RunMetrics fed the tables cut at the given rows, stations interleaved or not."""
    from deploy.analysis.metrics import RunMetrics

    kw.setdefault("force_scale", 1.0)
    kw.setdefault("plane_z_m", PLANE_Z)
    run = RunMetrics(**kw)
    m, s = chunks(master, master_bounds), chunks(slave, slave_bounds)
    if interleave:
        for k in range(max(len(m), len(s))):
            if k < len(s):
                run.add_slave(s[k])
            if k < len(m):
                run.add_master(m[k])
    else:
        for c in m:
            run.add_master(c)
        run.add_master({c: v[:0] for c, v in master.items()})  # an empty chunk
        for c in s:
            run.add_slave(c)
    return run.result()


def assert_same(got, want, path=""):
    """Equal: exactly for counts, maxima and percentiles, to 1e-9 relative elsewhere."""
    if isinstance(want, dict):
        assert list(got) == list(want), path
        for k in want:
            assert_same(got[k], want[k], f"{path}.{k}")
    elif isinstance(want, list):
        assert len(got) == len(want), path
        for i, (g, w) in enumerate(zip(got, want)):
            assert_same(g, w, f"{path}[{i}]")
    elif want is None or isinstance(want, str) or any(e in path for e in EXACT):
        assert got == want, path
    else:
        assert got == pytest.approx(want, rel=1e-9, abs=1e-15), path


def synthetic_run(n: int = 1600, seed: int = 7):
    """Tables with every block non-trivial: torque chatter, contact, felt force, mode
    changes (ENGAGED -> HOLD at rows 700 and 1200), invalid samples, NaN sample ages."""
    rng = np.random.default_rng(seed)
    master, slave = zero_tables(n)
    t = slave["t"]
    for table in (master, slave):
        for c in table:
            if c not in ("t", "mode", "rx_invalid"):
                table[c] = table[c] + 1e-3 * rng.standard_normal(n)
        table["mode"] = np.zeros(n)
        table["mode"][700:760] = 1.0
        table["mode"][1200:1300] = 1.0
        table["mode"][1500:] = 2.0
        table["rx_invalid"] = np.cumsum(rng.random(n) < 0.01).astype(float)
        table["rx_delay_s"] = 1e-3 * (1 + rng.integers(0, 30, n))
        table["rx_delay_s"][::97] = np.nan
    contact = (t > 0.9) & (t < 1.3)
    slave["f_e_z"] = np.where(contact, -5.0 + rng.standard_normal(n), 0.0)
    slave["x_s_z"][contact] = PLANE_Z - 1e-3 * rng.random(contact.sum())
    master["f_e_delayed_z"] = np.roll(slave["f_e_z"], 20)
    for j in (1, 2, 3):
        slave[f"tau_{j}"] = 3.0 * j + np.sin(3 * t) + 0.1 * rng.standard_normal(n)
    for a in "xyz":
        slave[f"xd_ref_{a}"] = 1e-2 * rng.standard_normal(n)
    return master, slave


# Inside the first chatter window, either side of settle_s (t = 1.0 at row 1000: the
# impedance starts there, tracking after it) and of the ENGAGED -> HOLD at rows 700, 1200.
SYNTHETIC_BOUNDS = [1, 2, 5, 10, 19, 20, 21, 22, 40, 699, 700, 701, 999, 1000, 1001, 1200]


@pytest.mark.parametrize("period_s", [None, PERIOD])
@pytest.mark.parametrize(
    "bounds",
    [SYNTHETIC_BOUNDS, every(1, 1600), every(7, 1600), every(20, 1600), every(333, 1600)],
    ids=["edges", "1", "7", "20", "333"],
)
def test_chunks_give_the_whole_tables_metrics_on_synthetic_tables(bounds, period_s):
    master, slave = synthetic_run()
    kw = dict(force_scale=0.8, period_s=period_s, impedance=GAINS)
    want = metrics(master, slave, **kw)
    assert want["safety"]["slave"]["peer_losses"] == 2
    assert want["contact"]["fraction"] > 0 and want["transparency"]["rmse_fh_minus_kf_fe_n"]
    assert_same(fed(master, slave, bounds, bounds, **kw), want)
    # The stations apart: all the master first, and cut elsewhere than the slave.
    assert_same(fed(master, slave, every(13, 1600), bounds, interleave=False, **kw), want)


def test_a_peer_loss_across_two_chunks_counts_once():
    master, slave = synthetic_run()
    want = metrics(master, slave)["safety"]
    got = fed(master, slave, [700], [700, 1200])["safety"]
    assert got == want and got["slave"]["peer_losses"] == 2


def test_one_row_and_empty_tables_fed_in_chunks():
    for n in (0, 1, 2, 25):
        master, slave = synthetic_run(n) if n else zero_tables(0)
        assert_same(fed(master, slave, every(1, n), every(1, n)), metrics(master, slave))


@pytest.fixture(scope="module")
def lockstep_run():
    """A 4 s lockstep run of retuned-td0 with a lossy channel: contact from 3.4 s on,
    two peer losses on the slave, the target impedance."""
    from common.config import replace_path
    from deploy.analysis.metrics import slave_impedance
    from deploy.lockstep import run_lockstep
    from deploy.scenarios import resolve

    config = resolve("retuned-td0")
    for path, value in (
        ("duration_s", 4.0),
        ("channel.m2s.loss.model", "bursty"),
        ("channel.m2s.loss.probability", 0.3),
        ("channel.s2m.model", "unknown"),
        ("channel.s2m.range_s", (0.002, 0.03)),
    ):
        config = replace_path(config, path, value)
    run = run_lockstep(config, split=False)
    kw = dict(
        force_scale=config.master.force_scale,
        plane_z_m=config.environment.plane_z_m,
        impedance=slave_impedance(config),
    )
    return run.master, run.slave, kw


@pytest.mark.parametrize("size", [1, 7, 20, 333, 4000])
def test_chunks_give_the_whole_tables_metrics_on_a_lockstep_run(lockstep_run, size):
    master, slave, kw = lockstep_run
    n = len(slave["t"])
    want = compute_metrics(master, slave, **kw)
    assert want["contact"]["fraction"] > 0.1 and want["safety"]["slave"]["peer_losses"] > 0
    assert_same(fed(master, slave, every(size, n), every(size, n), **kw), want)


def test_chatter_and_impedance_fed_whole_are_the_stream_fed_whole():
    from deploy.analysis.metrics import impedance_prediction

    master, slave = synthetic_run()
    got = fed(master, slave, [], [], period_s=PERIOD, impedance=GAINS)
    assert got["chatter"] == torque_chatter(
        np.column_stack([slave[f"tau_{j}"] for j in (1, 2, 3)]), PERIOD
    )
    t, pred = impedance_prediction(slave, *GAINS, from_s=1.0)
    e = np.column_stack([slave[f"x_s_{a}"] - slave[f"x_ref_{a}"] for a in "xyz"])[-len(t) :]
    rms = np.sqrt(np.mean(np.square(e - pred), axis=0))
    assert got["impedance"]["x_tilde_minus_model_rms_m"] == pytest.approx(rms, rel=1e-12)
    assert t[0] == 1.0


def test_state_does_not_grow_with_the_rows_fed():
    import pickle

    from deploy.analysis.metrics import RunMetrics

    master, slave = synthetic_run(600)
    for table in (master, slave):
        del table["rx_delay_s"]  # the sample ages alone are kept (Quantiles)
    sizes = []
    for repeats in (5, 50):
        run = RunMetrics(force_scale=1.0, plane_z_m=PLANE_Z, impedance=GAINS, period_s=PERIOD)
        for k in range(repeats):
            shift = {"t": master["t"] + 0.6 * k}
            run.add_master({**master, **shift})
            run.add_slave({**slave, **shift})
        sizes.append(len(pickle.dumps(run)))
    assert abs(sizes[1] - sizes[0]) < 2000, sizes  # a chunk pair is ~240 kB


@pytest.mark.parametrize("size", [1, 2, 3, 500])
def test_chunks_find_the_period_of_a_2ms_loop_from_the_first_rows(size):
    master, slave = synthetic_run(1000)
    for table in (master, slave):
        table["t"] = table["t"] * 2.0  # 500 Hz: an 11-sample window, not the default 21
    want = metrics(master, slave)
    assert "11-sample" in want["chatter"]["definition"]
    assert_same(fed(master, slave, every(size, 1000), every(size, 1000)), want)
