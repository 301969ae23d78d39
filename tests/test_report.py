"""deploy.analysis.report: every figure is drawn from a synthetic run, and a bad run fails clearly."""

from __future__ import annotations

import json
import struct

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from common.errors import TeleopError
from deploy.analysis import report
from deploy.analysis.report import (
    COLUMN_FACTOR,
    FIGURE_NAMES,
    MAX_POINTS,
    FigureJob,
    decimate,
    heading,
    infer_plane_z,
    make_figures,
    minmax_per_column,
    run_info,
)

PERIOD = 1e-3
KP, KF, PLANE_Z, K_EZ = 2.7, 1.0, 0.1, 360.0
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def synthetic_run(duration_s: float = 4.0, delay_s: float = 0.2, seed: int = 0):
    """A task-like run: approach, a circle pressed into the plane, lift off."""
    rng = np.random.default_rng(seed)
    n = int(round(duration_s / PERIOD))
    t = np.arange(n) * PERIOD
    lag = int(round(delay_s / PERIOD))
    phase_angle = 2 * np.pi * t / duration_s
    x_d = np.column_stack(
        [
            0.115 + 0.018 * np.cos(phase_angle),
            0.018 * np.sin(phase_angle),
            0.040 - 0.004 * np.sin(np.pi * t / duration_s),  # dips under 0.1 / 2.7 m
        ]
    )
    x_m = x_d - 0.0005
    x_ref = KP * np.concatenate([np.repeat(x_m[:1], lag, axis=0), x_m[: n - lag]])
    x_s = x_ref + 1e-4 * np.sin(7 * t)[:, None]
    f_e = np.zeros((n, 3))
    below = x_s[:, 2] < PLANE_Z
    f_e[below, 2] = K_EZ * (x_s[below, 2] - PLANE_Z)
    f_e_delayed = np.concatenate([np.zeros((lag, 3)), f_e[: n - lag]])
    f_h = KF * f_e_delayed + 0.05 * rng.standard_normal((n, 3))
    v_m = np.gradient(x_m, PERIOD, axis=0)
    v_s = np.gradient(x_s, PERIOD, axis=0)
    decay = np.exp(-t / 0.1)[:, None]
    q_ref = np.column_stack(
        [np.arctan2(x_ref[:, 1], x_ref[:, 0]), -0.35 + x_ref[:, 2], 1.75 - x_ref[:, 0]]
    )
    q_s = q_ref + 1e-3 * decay
    tau = np.column_stack([np.sin(t), 20 + np.cos(t), 5 + 0.1 * np.sin(2 * np.pi * 200 * t)])

    master = {"t": t, "phase": np.minimum(6, (t // (duration_s / 7))).astype(np.int8)}
    slave = {"t": t.copy(), "rx_delay_s": np.full(n, delay_s)}
    master["rx_delay_s"] = np.full(n, delay_s)
    for table in (master, slave):
        table["rx_seq"] = np.maximum(np.arange(n) - lag, -1).astype(np.float64)
        table["mode"] = np.where(np.arange(n) < lag, 1.0, 0.0)  # HOLD until the first sample
        table["rx_invalid"] = np.zeros(n)

    def put(table, name, arr, suffixes=("x", "y", "z")):
        for k, s in enumerate(suffixes):
            table[f"{name}_{s}"] = np.ascontiguousarray(arr[:, k], dtype=np.float64)

    put(master, "x_m", x_m)
    put(master, "x_d", x_d)
    put(master, "xd_hat_m", v_m + 0.2 * decay)
    put(master, "xdd_hat_m", np.gradient(v_m, PERIOD, axis=0))
    put(master, "xd_true_m", v_m)
    put(master, "f_h", f_h)
    put(master, "f_e_delayed", f_e_delayed)
    put(master, "q_m", x_m * 10, ("1", "2", "3"))
    put(master, "tau_m", 0.01 * f_h, ("1", "2", "3"))
    put(slave, "x_s", x_s)
    put(slave, "x_ref", x_ref)
    put(slave, "xd_ref", np.gradient(x_ref, PERIOD, axis=0))
    put(slave, "xd_hat_s", v_s - 0.1 * decay)
    put(slave, "xdd_hat_s", np.gradient(v_s, PERIOD, axis=0))
    put(slave, "xd_true_s", v_s)
    put(slave, "f_e", f_e)
    put(slave, "iq", 0.1 * np.sin(3 * t)[:, None].repeat(3, axis=1))
    put(slave, "omega", (x_s - x_ref) * 5)
    put(slave, "tau", tau, ("1", "2", "3"))
    put(slave, "q_s", q_s, ("1", "2", "3"))
    put(slave, "q_ref", q_ref, ("1", "2", "3"))
    return master, slave


def write_run(run_dir, master, slave, *, name="paper-td1", delay_s=1.0, metrics=True):
    run_dir.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.table(master), run_dir / "master.parquet")
    pq.write_table(pa.table(slave), run_dir / "slave.parquet")
    (run_dir / "config.toml").write_text(
        f'name = "{name}"\n\n[environment]\nplane_z_m = {PLANE_Z}\n'
        f"\n[channel.m2s]\ndelay_s = {delay_s}\n\n[channel.s2m]\ndelay_s = {delay_s}\n"
        "\n[slave]\nmass_kg = [10.0, 10.0, 10.0]\ndamping_n_s_per_m = [500.0, 150.0, 180.0]\n"
        "stiffness_n_per_m = [300.0, 300.0, 300.0]\n",
        encoding="utf-8",
    )
    if metrics:
        (run_dir / "metrics.json").write_text(json.dumps({"scenario": name}), encoding="utf-8")
    return run_dir


def png_size(path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC, f"{path.name} is not a PNG"
    assert data[12:16] == b"IHDR"
    assert data[-8:-4] == b"IEND", f"{path.name} is truncated"
    return struct.unpack(">II", data[16:24])


@pytest.fixture(scope="module")
def drawn(tmp_path_factory):
    run_dir = write_run(tmp_path_factory.mktemp("run") / "r", *synthetic_run())
    return run_dir, make_figures(run_dir)


def test_every_figure_is_a_valid_png(drawn):
    run_dir, paths = drawn
    assert [p.name for p in paths] == list(FIGURE_NAMES)
    for p in paths:
        assert p.parent == run_dir / "figures" and p.is_file()
        width, height = png_size(p)
        assert width >= 600 and height >= 500, (p.name, width, height)
        # A blank or nearly empty canvas compresses to a few kB.
        assert p.stat().st_size > 30_000, (p.name, p.stat().st_size)


def test_a_run_without_delivery_columns_gets_every_other_figure(tmp_path):
    master, slave = synthetic_run()
    for table in (master, slave):
        del table["rx_seq"]
    paths = make_figures(write_run(tmp_path / "old", master, slave))
    assert [p.name for p in paths] == [n for n in FIGURE_NAMES if n != "delivery.png"]
    assert not (tmp_path / "old" / "figures" / "delivery.png").exists()


def test_a_run_without_the_impedance_columns_gets_every_other_figure(tmp_path):
    master, slave = synthetic_run()
    for a in "xyz":
        del slave[f"xd_ref_{a}"]
    paths = make_figures(write_run(tmp_path / "old", master, slave))
    assert [p.name for p in paths] == [n for n in FIGURE_NAMES if n != "impedance.png"]


def test_title_names_scenario_and_delay(tmp_path):
    run_dir = write_run(tmp_path / "r", *synthetic_run(1.0), name="paper-td1", delay_s=1.0)
    info = run_info(run_dir)
    assert info["name"] == "paper-td1"
    assert info["td"] == "1 s"
    assert info["plane_z_m"] == pytest.approx(PLANE_Z)
    (run_dir / "config.toml").write_text(
        "[channel.m2s]\ndelay_s = 0.5\n[channel.s2m]\ndelay_s = 1.0\n", encoding="utf-8"
    )
    assert "0.5 s" in run_info(run_dir)["td"] and "1 s" in run_info(run_dir)["td"]


def test_heading_without_metadata_and_explicit_title(tmp_path):
    master, slave = synthetic_run(1.0)
    run_dir = tmp_path / "bare-run"
    run_dir.mkdir()
    pq.write_table(pa.table(master), run_dir / "master.parquet")
    pq.write_table(pa.table(slave), run_dir / "slave.parquet")
    assert run_info(run_dir)["name"] is None and run_info(run_dir)["td"] is None
    assert heading(run_dir) == "bare-run"
    assert heading(run_dir, "custom") == "custom"
    write_run(run_dir, master, slave, name="paper-td0", delay_s=0.0)
    assert heading(run_dir) == "paper-td0, $T_d$ = 0 s"


def test_missing_column_fails_naming_it(tmp_path):
    master, slave = synthetic_run(0.5)
    del slave["q_ref_2"]
    run_dir = write_run(tmp_path / "r", master, slave)
    with pytest.raises(TeleopError, match=r"slave\.parquet.*q_ref_2"):
        make_figures(run_dir)
    assert not (run_dir / "figures").exists() or not any((run_dir / "figures").iterdir())


def test_missing_table_fails_naming_it(tmp_path):
    master, slave = synthetic_run(0.5)
    run_dir = write_run(tmp_path / "r", master, slave)
    (run_dir / "master.parquet").unlink()
    with pytest.raises(TeleopError, match=r"master\.parquet"):
        make_figures(run_dir)


def test_decimate_bounds_points_and_keeps_extremes():
    n = 200_000
    t = np.arange(n) * PERIOD
    y = np.sin(t)
    y[123_457] = 50.0  # a one-sample spike must survive decimation
    y[77_777] = -40.0
    td, yd = decimate(t, y)
    assert len(td) <= MAX_POINTS and len(td) == len(yd)
    assert yd.max() == 50.0 and yd.min() == -40.0
    assert np.all(np.diff(td) >= 0)  # still in time order
    assert td[0] == t[0] and td[-1] == t[-1]
    short_t, short_y = decimate(t[:100], y[:100])
    np.testing.assert_array_equal(short_y, y[:100])


def test_plane_height_is_inferred_from_contact():
    _, slave = synthetic_run(4.0)
    assert infer_plane_z(slave) == pytest.approx(PLANE_Z, abs=1e-9)
    slave["f_e_z"][:] = 0.0
    assert infer_plane_z(slave) is None


def _bins(t: np.ndarray, columns: int) -> np.ndarray:
    """The pixel column of each sample, as minmax_per_column splits [t0, t1]."""
    col = ((t - t[0]) * (columns / (t[-1] - t[0]))).astype(np.int64)
    return np.minimum(col, columns - 1)


def test_minmax_per_column_keeps_each_columns_ends_and_extremes():
    rng = np.random.default_rng(1)
    n, columns = 25_000, 300
    t = np.arange(n) * PERIOD
    y = np.sin(t) + 0.05 * rng.standard_normal(n)
    y[12_345] = 9.0  # one-sample spikes
    y[20_001] = -7.0
    td, yd = minmax_per_column(t, y, columns)
    assert len(td) <= 4 * columns and len(td) == len(yd)
    assert np.all(np.diff(td) > 0)  # time order, no sample twice
    assert td[0] == t[0] and td[-1] == t[-1] and yd[0] == y[0] and yd[-1] == y[-1]
    kept = np.searchsorted(t, td)
    np.testing.assert_array_equal(t[kept], td)  # samples of the trace, not new points
    np.testing.assert_array_equal(y[kept], yd)
    col, kept_col = _bins(t, columns), _bins(t, columns)[kept]
    for c in range(columns):
        span = np.flatnonzero(col == c)
        mine = kept[kept_col == c]
        for i in (span[0], span[-1], span[np.argmin(y[span])], span[np.argmax(y[span])]):
            assert i in mine, (c, i)
    assert 9.0 in yd and -7.0 in yd


def test_minmax_per_column_leaves_short_traces_and_keeps_gaps():
    t = np.arange(1000) * PERIOD
    y = np.cos(t)
    for columns in (len(t) // COLUMN_FACTOR + 1, 5000):  # under COLUMN_FACTOR per column
        td, yd = minmax_per_column(t, y, columns)
        np.testing.assert_array_equal(td, t)
        np.testing.assert_array_equal(yd, y)
    y[400:450] = np.nan  # a gap in the trace: stays one (a NaN is kept in its columns)
    td, yd = minmax_per_column(t, y, 100)
    assert len(td) < len(t) and np.isnan(yd[(td >= t[400]) & (td < t[450])]).any()
    assert np.isfinite(yd[(td < t[400]) | (td >= t[450])]).all()


def _pixels(path) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"), dtype=np.float64)


def test_decimated_figure_looks_like_the_full_one(tmp_path, monkeypatch):
    """torques.png of a 25 s run (a 200 Hz chatter, one-sample spikes) drawn both ways."""
    master, slave = synthetic_run(25.0)
    slave["tau_2"][7_777] += 15.0
    slave["tau_1"][15_000] -= 4.0
    thin = report._torques(tmp_path / "thin.png", master, slave, "test")
    monkeypatch.setattr(report, "COLUMN_FACTOR", 10**9)  # every sample drawn
    full = report._torques(tmp_path / "full.png", master, slave, "test")
    a, b = _pixels(thin), _pixels(full)
    assert a.shape == b.shape
    diff = np.abs(a - b)
    assert diff.mean() < 0.5, diff.mean()  # out of 255
    assert (diff.max(axis=2) > 64).mean() < 0.005  # a few edge pixels of the traces


def test_figures_drawn_by_two_processes_are_those_drawn_by_one(drawn, tmp_path):
    run_dir, paths = drawn
    one = write_run(tmp_path / "one", *synthetic_run())
    for p, q in zip(paths, make_figures(one, workers=1), strict=True):
        assert p.name == q.name
        np.testing.assert_array_equal(_pixels(p), _pixels(q), err_msg=p.name)


def test_a_figure_failing_in_the_helper_fails_the_job():
    def boom():
        raise ZeroDivisionError("no figure")

    # The helper takes sliding.png (nothing to draw), then forces.png, before finish().
    job = FigureJob({"sliding.png": lambda: None, "forces.png": boom}, workers=2)
    with pytest.raises((RuntimeError, ZeroDivisionError), match="no figure"):
        job.finish()
    job.cancel()  # a second call is harmless


def _pid_draw(tmp_path, name, seconds=0.0):
    """A draw that records the pid drawing it (in tmp_path/name) and sleeps."""
    import os
    import time

    def draw():
        (tmp_path / name).write_text(str(os.getpid()))
        time.sleep(seconds)
        return tmp_path / name

    return draw


def test_helpers_share_one_warm_up_and_draw_everything(tmp_path):
    import os

    names = ["differentiator.png", "torques.png", "forces.png", "sliding.png"]
    warmed = tmp_path / "warm"

    def warm():
        with warmed.open("a") as f:
            f.write(f"{os.getpid()}\n")

    job = FigureJob({n: _pid_draw(tmp_path, n, 0.05) for n in names}, workers=2, warm=warm)
    paths = job.finish()
    assert [p.name for p in paths] == [n for n in FIGURE_NAMES if n in names]
    drawers = {int((tmp_path / n).read_text()) for n in names}
    warmers = [int(x) for x in warmed.read_text().split()]
    assert len(warmers) == 1 and warmers[0] != os.getpid()  # once, in the first helper
    assert os.getpid() not in drawers and len(drawers) <= 2


def test_a_failing_warm_up_fails_the_job():
    def warm():
        raise OSError("no fonts")

    job = FigureJob({"sliding.png": lambda: None, "forces.png": lambda: None}, workers=2, warm=warm)
    with pytest.raises(RuntimeError, match="no fonts"):
        job.finish()


def test_a_helper_that_dies_fails_the_job():
    import os

    def die():
        os._exit(3)

    # Whichever helper takes forces.png exits without a word: finish() must not hang.
    job = FigureJob({"sliding.png": lambda: None, "forces.png": die}, workers=2)
    with pytest.raises(RuntimeError, match="figure helper died"):
        job.finish()


def test_cancel_stops_every_helper(tmp_path):
    import os
    import time

    names = ["differentiator.png", "torques.png", "forces.png"]
    job = FigureJob({n: _pid_draw(tmp_path, n, 60.0) for n in names}, workers=2)
    deadline = time.monotonic() + 30.0
    while sum((tmp_path / n).exists() for n in names) < 2 and time.monotonic() < deadline:
        time.sleep(0.02)
    pids = {int((tmp_path / n).read_text()) for n in names if (tmp_path / n).exists()}
    assert len(pids) == 2
    job.cancel()
    for pid in pids:  # the second helper is the first one's child: reaped by it, or by init
        while time.monotonic() < deadline:
            try:
                os.kill(pid, 0)
            except ProcessLookupError:
                break
            if _zombie(pid):
                break
            time.sleep(0.02)
        else:
            pytest.fail(f"helper {pid} still runs after cancel()")


def _zombie(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] == "Z"
    except OSError:
        return True


def test_titles_are_pinned_only_where_no_offset_text_could_push_them(tmp_path):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(4.0, 3.0), dpi=report.DPI)
    plain, offset = fig.subplots(1, 2)
    plain.plot([0.0, 1.0], [0.0, 1.0])
    offset.plot([0.0, 1.0], [1000.0, 1000.001])  # drawn with a "+1e3" offset text
    for ax in (plain, offset):
        ax.set_title("a title")
    report._pin_titles(fig)
    assert plain._autotitlepos is False and offset._autotitlepos is True


def test_pinned_titles_draw_the_same_pixels(tmp_path, monkeypatch):
    master, slave = synthetic_run(2.0)
    pinned = report._sliding(tmp_path / "pinned.png", slave, "test")
    monkeypatch.setattr(report, "_pin_titles", lambda fig: None)
    auto = report._sliding(tmp_path / "auto.png", slave, "test")
    np.testing.assert_array_equal(_pixels(pinned), _pixels(auto))
