"""The paper's experiment end to end: `teleop sim` on paper-td0 and paper-td1 (full length).

Each run must finish stable, make and keep contact through the circle, write the whole
run directory, and its rerun recording must read back with rerun's own API.
"""

from __future__ import annotations

import numpy as np
import pyarrow.parquet as pq
import pytest
from rerun.chunk import RrdReader

from deploy.analysis.report import FIGURE_NAMES
from master_station.operator import Phase
from tests.conftest import read_metrics

pytestmark = pytest.mark.slow

SCENARIOS = ("paper-td0", "paper-td1")


@pytest.mark.parametrize("name", SCENARIOS)
def test_run_directory_is_complete(paper_runs, name):
    run = paper_runs[name]
    for f in ("metrics.json", "master.parquet", "slave.parquet", "recording.rrd", "config.toml"):
        assert (run / f).is_file(), f
    for fig in FIGURE_NAMES:
        assert (run / "figures" / fig).stat().st_size > 5_000, fig
    m = read_metrics(run)
    for key in (
        "scenario",
        "mode",
        "td_s",
        "duration_s",
        "wall_s",
        "realtime_factor",
        "cycles",
        "tracking",
        "contact",
        "transparency",
        "differentiator",
        "sliding",
        "chatter",
    ):
        assert key in m, key
    assert m["mode"] == "lockstep" and m["scenario"] == name
    n = round(m["duration_s"] * 1000)
    assert m["cycles"] == {"master": n, "slave": n}
    assert pq.read_metadata(run / "master.parquet").num_rows == n
    assert pq.read_metadata(run / "slave.parquet").num_rows == n
    assert m["td_s"]["m2s"] == (1.0 if name == "paper-td1" else 0.0)


@pytest.mark.parametrize("name", SCENARIOS)
def test_run_is_stable_and_keeps_contact(paper_runs, name):
    run = paper_runs[name]
    slave = pq.read_table(run / "slave.parquet").to_pydict()
    master = pq.read_table(run / "master.parquet").to_pydict()
    tau = np.array([slave[f"tau_{i}"] for i in (1, 2, 3)])
    assert np.isfinite(tau).all() and np.abs(tau).max() < 100.0  # N m: no blow-up
    x_s = np.array([slave[f"x_s_{a}"] for a in "xyz"])
    assert np.isfinite(x_s).all()
    phase = np.array(master["phase"])
    assert phase[-1] == Phase.HOLD, "the operator finished the whole task"
    in_contact = np.array(slave["f_e_z"]) < 0.0
    circle = phase == Phase.CIRCLE
    assert circle.sum() > 1000
    # The force the slave exerts stays on during the circle (the paper's sustained force).
    assert in_contact[circle].mean() > 0.9
    m = read_metrics(run)
    assert 1.0 < m["contact"]["mean_force_n"] < 6.0
    assert m["contact"]["max_penetration_m"] < 0.05


@pytest.mark.parametrize("name", SCENARIOS)
def test_recording_reads_back(paper_runs, name):
    rows: dict[str, int] = {}
    for chunk in RrdReader(paper_runs[name] / "recording.rrd").stream():
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    n = round(read_metrics(paper_runs[name])["duration_s"] * 1000)
    for entity in (
        "/master/x_m",
        "/master/f_h",
        "/slave/x_s",
        "/slave/x_ref",
        "/slave/f_e",
        "/slave/iq",
        "/slave/omega",
        "/slave/tau",
    ):
        assert rows.get(entity, 0) == n, entity
    for entity in ("/world/plane", "/world/slave/arm", "/world/slave/path", "/channel/m2s/delay_s"):
        assert rows.get(entity, 0) > 0, entity


def test_paper_gains_realise_the_impedance_at_1ms(paper_runs):
    """The paper's claims with its own gains, realised implicitly at 1 ms (lockstep, Td = 0):
    the closed loop follows the impedance model (16) driven by the contact force to under
    a millimetre per axis, the slave's velocity estimate is within 0.5 mm/s of the truth,
    and the sliding variable stays near zero (explicit Euler: 40 / 28 / 6 mm, 9 mm/s and
    3-4 N; benchmarks/discretisation.py).
    """
    m = read_metrics(paper_runs["paper-td0"])
    assert max(m["impedance"]["x_tilde_minus_model_rms_m"]) < 1e-3, m["impedance"]
    assert m["differentiator"]["slave_vel_rmse_mps"] < 5e-4
    assert max(m["sliding"]["iq_rms_settled"]) < 1.0


def test_figures_of_the_run_are_a_redraw_of_its_tables(paper_runs, tmp_path):
    """The figures `teleop sim` drew from its held tables, two processes at once, are
    those one process draws from the Parquet files it wrote."""
    from PIL import Image

    from deploy.analysis.report import make_figures

    run = paper_runs["paper-td0"]
    copy = tmp_path / "redraw"
    copy.mkdir()
    for f in ("master.parquet", "slave.parquet", "config.toml", "metrics.json"):
        (copy / f).write_bytes((run / f).read_bytes())
    for path in make_figures(copy, workers=1):
        with Image.open(path) as a, Image.open(run / "figures" / path.name) as b:
            assert a.size == b.size, path.name
            assert a.tobytes() == b.tobytes(), path.name
