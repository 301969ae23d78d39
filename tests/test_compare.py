"""`teleop compare`: the grid through the CLI, its cache, its metrics, its stability
detection and its Dask back end."""

from __future__ import annotations

import argparse
import importlib
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from common.config import ScenarioConfig, replace_path
from common.schemes import NAMES
from common.telemetry import vector_columns
from deploy import cli
from deploy.analysis import compare
from deploy.analysis.comparison import METRICS, TRACKING_BOUND_M, cell_metrics
from deploy.scenarios import path_of
from tests.conftest import ROOT, run_cli

ISSUE_COLUMNS = (
    "scheme",
    "task",
    "delay_s",
    "jitter_s",
    "loss",
    "stable",
    "free_rmse_m",
    "force_rmse_n",
    "drift_m",
    "peak_force_n",
    "penetration_m",
    "channel_energy_min_j",
    "wall_s",
)


def available_schemes() -> list[str]:
    """Every registered scheme, each imported: a module that fails to import raises here
    and fails the test that asked, never drops out of the grid."""
    for name in NAMES:
        importlib.import_module(f"common.schemes.{name}")
    return list(NAMES)


def grid_2x2() -> list[str]:
    """The first 2 registered schemes x 2 delays."""
    schemes = available_schemes()
    assert len(schemes) >= 2, f"the registry names fewer than 2 schemes: {schemes}"
    return ["--schemes", ",".join(schemes[:2]), "--delays", "0,0.05", "--loss", "0"]


def read_rows(out: Path) -> list[dict]:
    return pq.read_table(out / "cells.parquet").to_pylist()


# --------------------------------------------------------------------------- the CLI


def test_compare_runs_a_2x2_grid_and_resumes(tmp_path):
    out = tmp_path / "cmp"
    args = ["compare", *grid_2x2(), "--jitter", "0", "--duration", "2", "--out", str(out)]
    proc = run_cli(*args, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "4 cells (4 computed, 0 cached)" in proc.stdout
    assert "grid wall time" in proc.stdout
    assert "4/4 cells" in proc.stderr and "ETA" in proc.stderr

    table = pq.read_table(out / "cells.parquet")
    assert set(ISSUE_COLUMNS) <= set(table.column_names)
    assert set(compare.columns()) <= set(table.column_names)
    rows = table.to_pylist()
    assert len(rows) == 4
    for row in rows:
        assert row["error"] == "", row["error"]
        assert row["task"] == "paper-td0" and row["jitter_s"] == 0.0
        assert math.isfinite(row["free_rmse_m"]) and row["wall_s"] > 0
        assert row["simulated_s"] == pytest.approx(2.0)
        if row["scheme"] == "paper":
            assert row["stable"] and row["free_rmse_m"] < 1e-3, row
    md = (out / "comparison.md").read_text()
    assert "| paper |" in md and "50 ms" in md and "free_rmse_m" in md and "wall time" in md
    figures = sorted(p.name for p in (out / "figures" / "paper-td0").glob("*.png"))
    assert figures == sorted([f"{m}.png" for m in METRICS] + ["stability.png"])
    assert all((out / "figures" / "paper-td0" / f).stat().st_size > 1000 for f in figures)
    cached = sorted((out / "cells").glob("*.json"))
    assert len(cached) == 4
    mtimes = [p.stat().st_mtime_ns for p in cached]

    # A rerun computes nothing: every cell comes from the cache, as it was.
    proc = run_cli(*args, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "4 cells (0 computed, 4 cached)" in proc.stdout
    assert [p.stat().st_mtime_ns for p in cached] == mtimes
    assert read_rows(out) == rows


def test_a_diverging_cell_stops_early_and_the_grid_goes_on(tmp_path):
    # The paper's slave with a 1000 times lighter impedance mass: its explicit impedance
    # model blows up within a few ticks (absurd gains, run with --unsafe-gains).
    bad = tmp_path / "absurd.toml"
    base = path_of("paper-td0").read_text()
    bad.write_text(base.replace("[slave]\n", "[slave]\nmass_kg = [0.01, 0.01, 0.01]\n"))
    out = tmp_path / "cmp"
    proc = run_cli(
        "compare",
        "--schemes",
        "paper",
        "--tasks",
        f"paper-td0,{bad}",
        "--delays",
        "0",
        "--jitter",
        "0",
        "--loss",
        "0",
        "--duration",
        "1.5",
        "--unsafe-gains",
        "--keep-tables",
        "--out",
        str(out),
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = {r["task"]: r for r in read_rows(out)}
    good, diverged = rows["paper-td0"], rows[str(bad)]
    assert good["stable"] and not good["stopped"] and good["simulated_s"] == pytest.approx(1.5)
    assert not diverged["stable"] and diverged["stopped"], diverged
    assert diverged["simulated_s"] < 0.5 and "stopped early" in diverged["unstable_reason"]
    assert diverged["error"] == ""
    # Its data are saved: the tables of what ran.
    slave = pq.read_table(out / "cells" / diverged["key"] / "slave.parquet")
    assert slave.num_rows == round(diverged["simulated_s"] / 1e-3)
    assert diverged["verdict"] == "diverging" and good["verdict"] == "stable"
    assert "| paper | jitter 0 ms, loss 0 % | ↑ |" in (out / "comparison.md").read_text()


def test_a_cell_that_raises_is_recorded_not_fatal(monkeypatch):
    monkeypatch.setattr(
        "deploy.lockstep.run_lockstep",
        lambda *a, **k: (_ for _ in ()).throw(RuntimeError("boom in the loop")),
    )
    from common.config import to_toml

    row = compare.run_cell(to_toml(ScenarioConfig(duration_s=0.1)))
    assert row["stable"] is False and "boom in the loop" in row["error"]
    assert all(row[m] is None for m in METRICS) and row["wall_s"] >= 0


@pytest.mark.parametrize(
    "extra, problem",
    [
        (["--schemes", "paper,nope"], "unknown scheme 'nope'"),
        (["--scheme", "nope"], "unknown scheme 'nope'"),  # the spelling of sim's flag
        (["--delays", "0,-0.1"], "a delay must be >= 0"),
        (["--loss", "1.0"], "loss probability must be in [0, 1)"),
        (["--jitter", "x"], "not a number"),
        (["--tasks", "no-such-task"], "unknown scenario"),
    ],
)
def test_bad_input_is_refused_before_anything_runs(tmp_path, capsys, extra, problem):
    out = tmp_path / "cmp"
    assert cli.main(["compare", *extra, "--out", str(out)]) == 2
    assert problem in capsys.readouterr().err
    assert not out.exists()


def test_grid_file_sets_the_grid_and_flags_override_it(tmp_path, capsys):
    grid_file = tmp_path / "grid.toml"
    grid_file.write_text('schemes = ["paper"]\ndelays = [0.01, 0.2]\nloss = [0.05]\nduration = 4\n')
    ns = argparse.Namespace(
        grid=str(grid_file),
        schemes=None,
        delays="0,0.02",
        jitter=None,
        loss=None,
        tasks=None,
        duration=None,
    )
    grid = compare.grid_from(ns)
    assert grid.schemes == ("paper",) and grid.delays == (0.0, 0.02) and grid.loss == (0.05,)
    assert grid.jitter == compare.DEFAULT_JITTER and grid.duration_s == 4.0

    grid_file.write_text("delays = [0.01]\nspeed = 2\n")
    out = tmp_path / "cmp"
    assert cli.main(["compare", "--grid", str(grid_file), "--out", str(out)]) == 2
    assert "speed: unknown key" in capsys.readouterr().err
    assert not out.exists()


def test_the_default_grid_is_the_issues():
    grid = compare.Grid()
    # every scheme, the issue's five among them
    assert grid.schemes == NAMES and {"paper", "wave", "tdpa", "pd", "pf"} <= set(grid.schemes)
    assert grid.delays == (0.0, 0.01, 0.05, 0.1, 0.25, 0.5, 1.0)
    assert grid.jitter == (0.0, 0.005) and grid.loss == (0.0, 0.05)
    assert grid.tasks == ("paper-td0",) and grid.duration_s is None
    assert grid.size == len(NAMES) * 7 * 2 * 2


def test_cells_are_seeded_from_their_config_and_set_both_links():
    grid = compare.Grid(schemes=("paper",), delays=(0.0, 0.1), jitter=(0.0, 0.005), loss=(0.05,))
    cells = compare.build_cells(grid)
    again = compare.build_cells(grid)
    assert [c.key for c in cells] == [c.key for c in again]
    assert len({c.key for c in cells}) == 4
    assert len({c.config.channel.seed for c in cells}) == 4
    by = {(c.delay_s, c.jitter_s): c.config for c in cells}
    constant, varying = by[(0.1, 0.0)], by[(0.1, 0.005)]
    for link in (constant.channel.m2s, constant.channel.s2m):
        assert link.model == "constant" and link.delay_s == 0.1
        assert link.loss.model == "random" and link.loss.probability == 0.05
    for link in (varying.channel.m2s, varying.channel.s2m):
        assert link.model == "varying" and link.jitter_s == 0.005 and not link.reorder
    assert constant.duration_s == 25.0  # the task's own
    # The channel's seed ignores the scheme: every scheme sees the same channel.
    other = replace_path(constant, "scheme.unsafe_gains", True)
    other = replace_path(other, "scheme.wave.impedance_n_s_per_m", 77.0)
    assert compare.channel_seed(other) == constant.channel.seed
    # Nor does a key that does not shape the channel (a device's, the hand's).
    other = replace_path(constant, "master.openhaptics.stall_periods", 99)
    assert compare.channel_seed(other) == constant.channel.seed
    assert compare.channel_seed(replace_path(constant, "duration_s", 3.0)) != constant.channel.seed


# --------------------------------------------------------------------------- metrics

N = 2000
PERIOD = 1e-3
K_P = ScenarioConfig().slave.position_scale
PLANE = ScenarioConfig().environment.plane_z_m


def _put(table: dict, name: str, value: np.ndarray) -> None:
    for i, col in enumerate(vector_columns(name)):
        table[col] = np.ascontiguousarray(value[:, i], dtype=float)


def synthetic(lag_m: int = 5, lag_s: int = 3) -> tuple[dict, dict]:
    """Master and slave tables: the master ramps in x, the slave follows k_p x_m(t - T1)
    exactly, free motion, a passive (silent) channel, both engaged from tick 1."""
    t = np.arange(N) * PERIOD
    x_m = np.stack([0.1 + 0.01 * t, 0.02 + 0 * t, 0.08 + 0 * t], axis=1)
    m_seq = np.arange(N) - lag_s  # the slave sample in force at the master
    s_seq = np.arange(N) - lag_m  # the master sample in force at the slave
    m_seq[m_seq < 0] = -1
    s_seq[s_seq < 0] = -1
    x_s = K_P * x_m[np.maximum(s_seq, 0)]
    x_s[s_seq < 0] += 0.05  # before the first sample: not counted
    zero = np.zeros((N, 3))
    master = {"t": t, "rx_seq": m_seq.astype(float), "mode": np.r_[1.0, np.zeros(N - 1)]}
    master.update(rx_invalid=np.zeros(N), p_port_w=np.zeros(N))
    _put(master, "x_m", x_m)
    _put(master, "f_h", zero)
    _put(master, "f_e_delayed", zero)
    slave = {"t": t, "rx_seq": s_seq.astype(float), "mode": np.r_[1.0, np.zeros(N - 1)]}
    slave.update(rx_invalid=np.zeros(N), p_port_w=np.zeros(N))
    _put(slave, "x_s", x_s)
    _put(slave, "x_ref", x_s)
    _put(slave, "f_e", zero)
    _put(slave, "xd_true_s", zero)
    _put(slave, "xd_ref", zero)
    _put(master, "x_d", x_m)
    _put(master, "xd_true_m", np.tile([0.01, 0.0, 0.0], (N, 1)))
    return master, slave


def _vec(table: dict, name: str) -> np.ndarray:
    return np.stack([table[c] for c in vector_columns(name)], axis=1)


def test_free_rmse_is_a_constant_offset_against_the_sample_in_force():
    master, slave = synthetic()
    config = ScenarioConfig()
    assert cell_metrics(master, slave, config)["free_rmse_m"] == pytest.approx(0.0, abs=1e-12)
    x_s = _vec(slave, "x_s")
    x_s[5:] += np.array([0.003, -0.004, 0.0])  # |offset| = 5 mm, from the first sample on
    _put(slave, "x_s", x_s)
    out = cell_metrics(master, slave, config)
    assert out["free_rmse_m"] == pytest.approx(0.005, rel=1e-9)
    assert out["stable"], out["unstable_reason"]


def test_force_rmse_counts_contact_only_against_the_force_given():
    master, slave = synthetic()
    f_e = np.zeros((N, 3))
    f_e[500:1500, 2] = -2.0  # in contact with the plane
    _put(slave, "f_e", f_e)
    seq = master["rx_seq"].astype(int)
    f_delayed = np.where(seq[:, None] >= 0, f_e[np.maximum(seq, 0)], 0.0)
    _put(master, "f_e_delayed", f_delayed)
    f_h = f_delayed + np.array([0.0, 0.3, 0.4])  # 0.5 N off in contact
    f_h[seq < 500] = [5.0, 0.0, 0.0]  # free motion: not counted
    f_h[seq >= 1500] = [5.0, 0.0, 0.0]
    _put(master, "f_h", f_h)
    out = cell_metrics(master, slave, ScenarioConfig())
    assert out["force_rmse_n"] == pytest.approx(0.5, rel=1e-9)
    assert out["peak_force_n"] == pytest.approx(2.0)
    # The feel of free motion: the operator's 5 N off contact, the contact ticks left out.
    assert out["free_force_n"] == pytest.approx(5.0, rel=1e-9)
    # Without contact there is no force tracking to measure.
    assert cell_metrics(*synthetic(), ScenarioConfig())["force_rmse_n"] is None


def test_drift_peak_force_and_penetration():
    master, slave = synthetic()
    x_m = _vec(master, "x_m")
    x_s = _vec(slave, "x_s")
    # the last 0.5 s: 2 mm off along the plane, and 5 mm pressed in (compliance, not drift)
    x_s[-500:] = K_P * x_m[-500:] + np.array([0.0, 0.002, -0.005])
    x_s[700, 2] = PLANE - 0.004  # 4 mm past the plane z = z_e, once
    _put(slave, "x_s", x_s)
    f_e = np.zeros((N, 3))
    f_e[700, 2] = -1.44
    _put(slave, "f_e", f_e)
    out = cell_metrics(master, slave, ScenarioConfig())
    assert out["drift_m"] == pytest.approx(0.002, rel=1e-9)
    assert out["penetration_m"] == pytest.approx(0.004, rel=1e-9)
    assert out["peak_force_n"] == pytest.approx(1.44)
    assert cell_metrics(*synthetic(), ScenarioConfig())["penetration_m"] == 0.0


def test_channel_energy_min_is_negative_when_the_channel_makes_energy():
    master, slave = synthetic()
    master["p_port_w"] = np.full(N, 1.0)  # 1 W in at the master, all along
    slave["p_port_w"] = np.r_[np.zeros(N // 2), np.full(N // 2, -3.0)]  # 3 W out, late
    out = cell_metrics(master, slave, ScenarioConfig())
    # E peaks at 1 J (t = 1 s), then falls by 2 W over 1 s: -1 J at the end.
    assert out["channel_energy_min_j"] == pytest.approx(-1.0, abs=2e-3)
    slave["p_port_w"] = np.full(N, -0.5)  # passive: E grows, never below 0
    assert cell_metrics(master, slave, ScenarioConfig())["channel_energy_min_j"] == 0.0


def test_the_terminal_energy_is_the_applied_forces_whatever_the_scheme_reports():
    master, slave = synthetic()
    master["p_port_w"] = np.full(N, 1.0)  # the scheme's observer says: passive
    # ... while the slave drives the plane down at 0.01 m/s with 2 N, the hand still.
    _put(slave, "f_e", np.tile([0.0, 0.0, -2.0], (N, 1)))
    _put(slave, "xd_true_s", np.tile([0.0, 0.0, -0.01], (N, 1)))
    config = ScenarioConfig()
    out = cell_metrics(master, slave, config)
    ratio = config.master.force_scale / config.slave.position_scale
    assert out["channel_energy_min_j"] == 0.0
    assert out["energy_min_j"] == pytest.approx(-ratio * 0.02 * (N - 1) * PERIOD, rel=1e-9)
    assert out["energy_min_t_s"] == pytest.approx((N - 1) * PERIOD)


def test_the_bounds_of_a_diverging_run_and_the_verdict_columns():
    config = ScenarioConfig()
    out = cell_metrics(*synthetic(), config)
    assert out["stable"] and out["verdict"] == "stable" and out["osc_amplitude"] is None

    master, slave = synthetic()
    slave["mode"] = slave["mode"].copy()
    slave["mode"][1500:] = 2  # FAULT
    out = cell_metrics(master, slave, config)
    assert out["verdict"] == "held" and "slave FAULT" in out["unstable_reason"]

    master, slave = synthetic()
    x_s = _vec(slave, "x_s")
    x_s[1200, 0] += 1.5 * TRACKING_BOUND_M
    _put(slave, "x_s", x_s)
    out = cell_metrics(master, slave, config)
    assert out["verdict"] == "diverging" and "tracking error" in out["unstable_reason"]

    master, slave = synthetic()
    slave["f_e_z"] = slave["f_e_z"].copy()
    slave["f_e_z"][900] = -(config.safety.max_force_n + 1)
    assert "|F_e|" in cell_metrics(master, slave, config)["unstable_reason"]

    master, slave = synthetic()
    slave["xd_true_s_y"] = slave["xd_true_s_y"].copy()
    slave["xd_true_s_y"][900] = 5.0
    assert "slave speed" in cell_metrics(master, slave, config)["unstable_reason"]

    master, slave = synthetic()
    slave["x_s_z"] = slave["x_s_z"].copy()
    slave["x_s_z"][900] = np.nan
    out = cell_metrics(master, slave, config)
    assert out["verdict"] == "diverging" and "non-finite" in out["unstable_reason"]

    out = cell_metrics(*synthetic(), config, stopped=True)
    assert out["verdict"] == "diverging" and out["unstable_reason"] == "stopped early"


def test_energy_recomputed_from_the_kept_tables_is_the_rows_number(tmp_path):
    # TDPA at 100 ms, the scheme whose own observer cannot go negative: the row's
    # energy is the formula over master.parquet and slave.parquet, recomputed here.
    out = tmp_path / "cmp"
    args = ["compare", "--schemes", "tdpa", "--delays", "0.1", "--jitter", "0", "--loss", "0"]
    proc = run_cli(*args, "--duration", "6", "--keep-tables", "--out", str(out), timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    (row,) = read_rows(out)
    folder = out / "cells" / row["key"]
    m = {k: np.asarray(v) for k, v in pq.read_table(folder / "master.parquet").to_pydict().items()}
    s = {k: np.asarray(v) for k, v in pq.read_table(folder / "slave.parquet").to_pydict().items()}
    config = ScenarioConfig()
    ratio = config.master.force_scale / config.slave.position_scale
    p_hand = sum(m[f"f_h_{a}"][:-1] * m[f"xd_true_m_{a}"][1:] for a in "xyz")
    p_env = sum(s[f"f_e_{a}"][:-1] * s[f"xd_true_s_{a}"][1:] for a in "xyz")
    energy = np.r_[0.0, np.cumsum((p_hand - ratio * p_env) * np.diff(m["t"]))]
    assert row["energy_min_j"] == pytest.approx(min(0.0, energy.min()), rel=1e-9, abs=1e-15)


def test_the_early_stop_hook_changes_nothing_until_it_fires():
    from deploy.lockstep import run_lockstep

    config = replace_path(ScenarioConfig(duration_s=0.35), "scheme.name", "paper")
    plain = run_lockstep(config, split=False)
    hooked = run_lockstep(config, split=False, stop=lambda m, s: False)
    assert not plain.stopped and not hooked.stopped and hooked.cycles == plain.cycles == 350
    for name in plain.master:
        assert np.array_equal(plain.master[name], hooked.master[name], equal_nan=True), name
    for name in plain.slave:
        assert np.array_equal(plain.slave[name], hooked.slave[name], equal_nan=True), name
    calls = []
    stopped = run_lockstep(config, split=False, stop=lambda m, s: calls.append(m[0]) or True)
    assert stopped.stopped and stopped.cycles == 100 and len(stopped.slave["t"]) == 100
    assert calls == [pytest.approx(0.099)]  # after tick 99, with its rows logged
    for name in plain.slave:
        assert np.array_equal(plain.slave[name][:100], stopped.slave[name], equal_nan=True)


# --------------------------------------------------------------------------- Dask


DASK_RUN = """
import sys
import distributed
from deploy import cli

with distributed.LocalCluster(
    n_workers=1, processes=False, threads_per_worker=1, dashboard_address=None
) as cluster:
    code = cli.main([*sys.argv[1:], "--dask", cluster.scheduler_address])
    assert "cell" in cluster.scheduler.task_prefixes, "the cell did not run on the cluster"
sys.exit(code)
"""


def test_dask_gives_the_row_of_the_local_pool(tmp_path):
    pytest.importorskip("distributed")
    args = ["compare", "--schemes", "paper", "--delays", "0.01", "--jitter", "0.005"]
    args += ["--loss", "0.05", "--duration", "1"]
    proc = run_cli(*args, "--workers", "1", "--out", str(tmp_path / "local"), timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    # The cluster lives in a process of its own: its threads would outlive it here.
    proc = subprocess.run(
        [sys.executable, "-c", DASK_RUN, *args, "--out", str(tmp_path / "dask")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "1 cells (1 computed, 0 cached)" in proc.stdout
    (local,), (remote,) = read_rows(tmp_path / "local"), read_rows(tmp_path / "dask")
    assert local["error"] == "" and local["stable"]
    local.pop("wall_s"), remote.pop("wall_s")
    assert remote == local


def test_dask_without_distributed_is_a_clear_error(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed fails
    out = tmp_path / "cmp"
    argv = ["compare", "--schemes", "paper", "--delays", "0", "--jitter", "0", "--loss", "0"]
    assert cli.main([*argv, "--dask", "tcp://127.0.0.1:1", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "distributed" in err and ".[dask]" in err
    assert not out.exists()


def test_the_cache_key_covers_the_code_that_makes_a_cell():
    """A cached cell is reused only while the code that made it is unchanged: the key's
    code version hashes every scheme, both stations, the channel and lockstep."""
    from deploy.analysis.comparison import code_files

    names = {p.relative_to(ROOT).as_posix() for p in code_files()}
    for needed in (
        "common/schemes/wave.py",
        "common/schemes/pd.py",
        "slave_station/controller.py",
        "master_station/station.py",
        "channel/link.py",
        "deploy/lockstep.py",
        "deploy/analysis/comparison.py",
    ):
        assert needed in names, needed


def test_a_jitter_cell_sizes_the_jitter_buffer_to_its_jitter():
    """Jitter reaches every scheme as the delay it adds, not as samples off schedule:
    the playout hold covers it; a cell without jitter keeps the scenario's."""
    from deploy.scenarios import resolve

    base = resolve("paper-td0")
    plain = compare.cell_config(base, "paper", 0.05, 0.0, 0.0)
    jittery = compare.cell_config(base, "paper", 0.05, 0.005, 0.0)
    assert plain.playout.max_extra_s == base.playout.max_extra_s
    assert jittery.playout.max_extra_s >= 0.005 + compare.JITTER_BUFFER_MARGIN_S - 1e-12
    assert jittery.channel.m2s.model == "varying" and jittery.channel.m2s.jitter_s == 0.005


def test_tune_searches_each_schemes_own_gains_and_adds_a_tuned_row(tmp_path):
    # P+d at 0 ms, 2 s: four candidate couplings; the tuned row is the stable candidate
    # that tracks best, its gains named in the table.
    from deploy.analysis import tuning

    out = tmp_path / "cmp"
    args = ["compare", "--schemes", "pd", "--delays", "0", "--jitter", "0", "--loss", "0"]
    proc = run_cli(*args, "--duration", "2", "--tune", "--out", str(out), timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = {r["gains"]: r for r in read_rows(out)}
    assert set(rows) == {"published", "tuned"}
    trials = pq.read_table(out / "tuning.parquet").to_pylist()
    assert len(trials) == len(tuning.SPACES["pd"][1])
    stable = [t for t in trials if t["verdict"] == "stable"]
    best = min(stable, key=lambda t: t["free_rmse_m"])
    assert rows["tuned"]["tuning"] == best["tuning"]
    assert rows["tuned"]["free_rmse_m"] == pytest.approx(best["free_rmse_m"])
    assert rows["tuned"]["free_rmse_m"] <= rows["published"]["free_rmse_m"]
    md = (out / "comparison.md").read_text()
    assert "| pd tuned |" in md and "## Tuned gains" in md and best["tuning"] in md
