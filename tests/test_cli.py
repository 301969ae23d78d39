"""The `teleop` entry point on bad input: exit status 2, a message naming file and key,
nothing written.
"""

from __future__ import annotations

import json

import pytest

from tests.conftest import run_cli


@pytest.mark.parametrize(
    ("toml", "key"),
    [
        ("[slave]\nbogus_gain = 1.0\n", "slave.bogus_gain"),
        ('[slave]\nkg = "seven"\n', "slave.kg"),
        ("[master]\ndamping_n_s_per_m = [1.0, 0.0, 1.0]\n", "master.damping_n_s_per_m"),
    ],
)
def test_sim_rejects_bad_scenario_file(tmp_path, toml, key):
    scenario = tmp_path / "bad.toml"
    scenario.write_text(toml)
    out = tmp_path / "run"
    proc = run_cli("sim", "--scenario", str(scenario), "--duration", "0.5", "--out", str(out))
    assert proc.returncode == 2, proc.stderr
    assert str(scenario) in proc.stderr and key in proc.stderr
    assert not out.exists() and not out.with_name("run.partial").exists()


def test_sim_rejects_unknown_scenario_and_negative_delay(tmp_path):
    proc = run_cli("sim", "--scenario", "no-such-scenario", "--out", str(tmp_path / "a"))
    assert proc.returncode == 2 and "unknown scenario" in proc.stderr
    proc = run_cli("sim", "--td", "-0.5", "--out", str(tmp_path / "b"))
    assert proc.returncode == 2 and "--td" in proc.stderr
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_sim_refuses_a_real_device_before_it_opens(tmp_path):
    """Lockstep needs the simulated device: a real one is named and refused (exit 2)."""
    scenario = tmp_path / "touch.toml"
    scenario.write_text('[master]\ndevice = "openhaptics"\n')
    out = tmp_path / "run"
    proc = run_cli("sim", "--scenario", str(scenario), "--duration", "0.5", "--out", str(out))
    assert proc.returncode == 2, proc.stderr
    assert "master.device" in proc.stderr and "real time" in proc.stderr
    assert not out.exists() and not out.with_name("run.partial").exists()


def test_sim_short_run_writes_the_run_directory(tmp_path):
    out = tmp_path / "short"
    proc = run_cli(
        "sim", "--duration", "1.0", "--td", "0.05", "--seed", "3", "--out", str(out), "--no-figures"
    )
    assert proc.returncode == 0, proc.stderr
    for name in ("metrics.json", "master.parquet", "slave.parquet", "recording.rrd", "config.toml"):
        assert (out / name).is_file(), name
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["td_s"] == {"m2s": 0.05, "s2m": 0.05}
    assert metrics["cycles"] == {"master": 1000, "slave": 1000}
    assert "simulated" in proc.stderr  # progress was shown
    from deploy.lockstep import can_split
    from deploy.scenarios import resolve

    assert metrics["processes"] == (2 if can_split(resolve("paper-td0")) else 1)
    one = tmp_path / "one"
    proc = run_cli(
        "sim",
        "--duration",
        "1.0",
        "--td",
        "0.05",
        "--seed",
        "3",
        "--one-process",
        "--no-figures",
        "--out",
        str(one),
    )
    assert proc.returncode == 0, proc.stderr
    single = json.loads((one / "metrics.json").read_text())
    assert single["processes"] == 1 and single["master_side_peak_rss_mb"] is None
    assert single["tracking"] == metrics["tracking"] and single["contact"] == metrics["contact"]


def test_passivity_json_reports_each_axis():
    proc = run_cli("passivity", "--json")
    assert proc.returncode == 0, proc.stderr
    data = json.loads(proc.stdout)
    assert set(data) == {"x", "y", "z"}
    for axis, (bs,) in zip("xyz", [(500.0,), (150.0,), (180.0,)]):
        # Closed form of the peak of (37)'s left side: 4 Bm / Bs at sqrt(Ks / Ms).
        assert data[axis]["max_lhs"] == pytest.approx(4 * 1.0 / bs, rel=1e-6)
        assert data[axis]["required"] == pytest.approx((1.0 + 2.7) ** 2)
        assert data[axis]["holds"] is False


def test_passivity_table_and_plot(tmp_path):
    plot = tmp_path / "p.png"
    proc = run_cli("passivity", "--scenario", "paper-td1", "--out", str(plot))
    assert proc.returncode == 0, proc.stderr
    assert "required" in proc.stdout.lower() and plot.stat().st_size > 10_000


def test_report_redraws_figures_and_rejects_non_run_dirs(tmp_path):
    out = tmp_path / "r"
    assert run_cli("sim", "--duration", "0.6", "--out", str(out), "--no-figures").returncode == 0
    proc = run_cli("report", str(out))
    assert proc.returncode == 0, proc.stderr
    assert (out / "figures" / "forces.png").is_file()
    proc = run_cli("report", str(tmp_path))
    assert proc.returncode == 2 and "not a run directory" in proc.stderr


def test_replay_reproduces_a_run_and_catches_a_tampered_one(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    out = tmp_path / "run"
    proc = run_cli(
        "sim", "--scenario", "retuned-td1", "--duration", "1.5", "--no-figures", "--out", str(out)
    )
    assert proc.returncode == 0, proc.stderr
    proc = run_cli("replay", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "reproduced" in proc.stdout and "largest deviation 0 " in proc.stdout
    # One torque sample changed by 1e-6 N m: no longer what the stations compute.
    table = pq.read_table(out / "slave.parquet")
    tau = table.column("tau_2").to_numpy().copy()
    tau[700] += 1e-6
    table = table.set_column(table.schema.get_field_index("tau_2"), "tau_2", pa.array(tau))
    pq.write_table(table, out / "slave.parquet")
    proc = run_cli("replay", str(out))
    assert proc.returncode == 1 and "tau_2" in proc.stdout and "not reproduced" in proc.stderr
    assert run_cli("replay", str(out), "--tolerance", "1e-5").returncode == 0
    proc = run_cli("replay", str(tmp_path))
    assert proc.returncode == 2 and "config.toml" in proc.stderr
