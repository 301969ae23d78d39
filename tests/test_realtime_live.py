"""Real-time runs with rerun telemetry, start orders, unknown delay, real time vs lockstep.

Real processes, real Zenoh on a fresh loopback port per test; every wait has a timeout
and whatever is left is killed in ``finally``.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from common.config import load_toml
from deploy.realtime import gather, launch, main_demo, read_table, terminate

pytestmark = pytest.mark.slow

WAIT_S = 25.0
RERUN = Path(sys.executable).with_name("rerun")


def _wait_all(procs, timeout_s: float = WAIT_S) -> dict[str, int]:
    deadline = time.monotonic() + timeout_s
    return {r: p.wait(max(0.1, deadline - time.monotonic())) for r, p in procs.items()}


def _rows_per_entity(path: Path) -> tuple[dict[str, int], list]:
    import warnings

    from rerun.chunk import RrdReader

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        reader = RrdReader(str(path))
        rows: dict[str, int] = {}
        for chunk in reader.stream():
            if not chunk.is_static:
                rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
            else:
                rows.setdefault(chunk.entity_path, 0)
        return rows, reader.recordings()


EXPECTED = ["/master/x_m", "/master/f_h", "/master/f_e_delayed", "/master/period_ms",
            "/slave/x_s", "/slave/x_ref", "/slave/f_e", "/slave/iq", "/slave/omega",
            "/slave/tau", "/slave/xd_hat_s", "/slave/period_ms",
            "/channel/m2s/delay_s", "/channel/s2m/delay_s"]  # fmt: skip
SCENE = ["/world/plane", "/world/slave/arm", "/world/slave/tool",
         "/world/master/tool_scaled", "/world/slave/contact_force"]  # fmt: skip


def _check_entities(rows: dict[str, int], cycles: int, share: float = 0.95) -> None:
    for name in EXPECTED:
        assert rows.get(name, 0) >= share * cycles, (name, rows.get(name), cycles)
    for name in SCENE:
        assert name in rows, name


def test_demo_recording_holds_every_signal(tmp_path: Path) -> None:
    out = tmp_path / "run"
    code = main_demo(["--duration", "2.5", "--out", str(out), "--no-figures", "--id", "lv1"])
    assert code == 0
    metrics = json.loads((out / "metrics.json").read_text())
    cycles = min(metrics["cycles"].values())
    assert cycles >= 2000
    rows, _ = _rows_per_entity(out / "recording.rrd")
    _check_entities(rows, cycles)
    assert "period_ms" in read_table(out / "slave.parquet")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _port_open(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.2)
        return s.connect_ex(("127.0.0.1", port)) == 0


@pytest.mark.skipif(not RERUN.exists(), reason="no rerun CLI next to the interpreter")
def test_live_stream_reaches_one_grpc_recording(tmp_path: Path) -> None:
    """The live path: a rerun gRPC server (saving what it receives) gets all three."""
    port = _free_port()
    saved = tmp_path / "live.rrd"
    server = subprocess.Popen([str(RERUN), "--port", str(port), "--save", str(saved)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    procs = {}
    try:
        deadline = time.monotonic() + 10
        while not _port_open(port):
            assert time.monotonic() < deadline, "rerun gRPC server did not start"
            time.sleep(0.1)
        procs = launch("paper-td0", tmp_path, duration_s=2.5, teleop_id="lv2",
                       rerun_url=f"rerun+http://127.0.0.1:{port}/proxy",
                       recording_id="rid-live-test")  # fmt: skip
        codes = _wait_all(procs)
        time.sleep(0.5)
    finally:
        terminate(procs)
        server.send_signal(2)
        try:
            server.wait(10)
        except subprocess.TimeoutExpired:
            server.kill()
    assert codes == {"channel": 0, "slave": 0, "master": 0}
    infos = {r: json.loads((tmp_path / f"{r}.json").read_text()) for r in procs}
    for info in infos.values():
        assert info["live"]["dropped_rows"] == 0 and not info["live"]["errors"]
        assert info["telemetry_dropped"] == 0
    rows, recordings = _rows_per_entity(saved)
    ids = {(r.application_id, r.recording_id) for r in recordings if r.kind == "recording"}
    assert ids == {("teleop", "rid-live-test")}
    cycles = min(infos["master"]["cycles"], infos["slave"]["cycles"])
    _check_entities(rows, cycles)


ORDERS = [("slave", "master", "channel"), ("master", "slave", "channel"),
          ("channel", "slave", "master")]  # fmt: skip


@pytest.mark.parametrize("order", ORDERS, ids=["-".join(o) for o in ORDERS])
def test_any_start_order_runs(tmp_path: Path, order: tuple[str, ...]) -> None:
    procs = {}
    try:
        procs = {}
        for role in order:  # staggered, so the order really is the start order
            procs.update(launch("paper-td0", tmp_path, duration_s=1.5, teleop_id="ord",
                                order=(role,), endpoint=_endpoint(tmp_path)))  # fmt: skip
            time.sleep(0.4)
        codes = _wait_all(procs)
    finally:
        terminate(procs)
    assert codes == {"channel": 0, "slave": 0, "master": 0}
    for role in ("master", "slave"):
        info = json.loads((tmp_path / f"{role}.json").read_text())
        assert info["cycles"] >= 1400
        t = read_table(tmp_path / f"{role}.parquet")["t"]
        assert len(t) == info["cycles"] and t[0] < 0.05  # both joined the grid at its start


def _endpoint(tmp_path: Path) -> str:
    f = tmp_path / "endpoint"
    if not f.exists():
        f.write_text(f"tcp/127.0.0.1:{_free_port()}")
    return f.read_text()


def _scenario(tmp_path: Path, name: str, body: str) -> Path:
    path = tmp_path / f"{name}.toml"
    path.write_text(f'name = "{name}"\n' + body)
    return path


def _on_grid(table: dict, names: list[str], period_s: float) -> tuple[np.ndarray, np.ndarray]:
    k = np.round(table["t"] / period_s).astype(np.int64)
    return k, np.stack([table[n] for n in names], axis=1)


def estimate_delay(master: dict, slave: dict, kp: float, period_s: float,
                   max_lag_s: float = 0.3, skip_s: float = 0.5) -> float:  # fmt: skip
    """Lag (s) that best maps k_p x_m onto the slave's x_ref: least squares over lags."""
    km, xm = _on_grid(master, ["x_m_x", "x_m_y", "x_m_z"], period_s)
    ks, xr = _on_grid(slave, ["x_ref_x", "x_ref_y", "x_ref_z"], period_s)
    n = int(max(km.max(), ks.max())) + 1
    gm = np.full((n, 3), np.nan)
    gs = np.full((n, 3), np.nan)
    gm[km] = kp * xm
    gs[ks] = xr
    start = round((max_lag_s + skip_s) / period_s)
    best, best_lag = np.inf, -1
    for lag in range(round(max_lag_s / period_s) + 1):
        a = gs[start:]
        b = gm[start - lag : n - lag]
        ok = np.all(np.isfinite(a) & np.isfinite(b), axis=1)
        d = a[ok] - b[ok]
        err = float(np.mean(np.sum((d - d.mean(axis=0)) ** 2, axis=1)))
        if err < best:
            best, best_lag = err, lag
    return best_lag * period_s


def test_unknown_delay_is_recovered_from_station_data(tmp_path: Path) -> None:
    path = _scenario(
        tmp_path,
        "unknown-delay",
        """seed = 11
[channel.m2s]
model = "unknown"
range_s = [0.05, 0.15]
[channel.s2m]
model = "unknown"
range_s = [0.05, 0.15]
""",
    )
    config = load_toml(path)
    procs = launch(str(path), tmp_path, duration_s=4.0, teleop_id="unk")
    try:
        codes = _wait_all(procs)
    finally:
        terminate(procs)
    assert codes == {"channel": 0, "slave": 0, "master": 0}
    chan = json.loads((tmp_path / "channel.json").read_text())
    drawn_s = chan["link"]["m2s"]["drawn_delay_ms"] * 1e-3
    assert 0.05 <= drawn_s <= 0.15
    # The stations are never told: only the channel draws (and records) the delay.
    master = read_table(tmp_path / "master.parquet")
    slave = read_table(tmp_path / "slave.parquet")
    est = estimate_delay(master, slave, config.slave.position_scale, config.period_s)
    assert abs(est - drawn_s) < 5e-3, (est, drawn_s)


# The differentiator of the retuned scenarios: with the paper's gains the slave sits in a
# 500 Hz limit cycle whose centimetre-level tracking error depends on sub-millisecond
# delivery jitter, so two runs of *any* kind differ by ~20% (README, numerics). The slave
# starts on k_p x_m(0) (q0 = IK of it): with a 1.7 cm initial offset the free-motion
# error is mostly the decay of that offset's slow x mode (Bs/Ks = 1.7 s), which one tick
# more or less of start-up delay shifts by tens of percent.
RT_VS_LS = """duration_s = 8.0
[channel.m2s]
model = "constant"
delay_s = 0.02
[channel.s2m]
model = "constant"
delay_s = 0.02
[master.differentiator]
lambda0 = [25.0, 25.0, 25.0]
method = "taylor"
[slave]
q0_rad = [0.233743, -0.777167, 1.880151]
[slave.differentiator]
lambda0 = [25.0, 25.0, 25.0]
method = "taylor"
"""


@pytest.fixture(scope="module")
def rt_and_ls(tmp_path_factory) -> dict:
    """One 8 s real-time run and the lockstep run of the same scenario (Td = 20 ms)."""
    from deploy.lockstep import run_lockstep
    from deploy.metrics import compute_metrics

    tmp_path = tmp_path_factory.mktemp("rtls")
    config = load_toml(_scenario(tmp_path, "rt-vs-ls", RT_VS_LS))
    kw = dict(force_scale=config.master.force_scale, plane_z_m=config.environment.plane_z_m,
              period_s=config.period_s)  # fmt: skip
    ls = run_lockstep(config)
    work = tmp_path / "rt"
    procs = launch(str(tmp_path / "rt-vs-ls.toml"), work, teleop_id="rtls")
    try:
        codes = _wait_all(procs, timeout_s=30.0)
    finally:
        terminate(procs)
    assert codes == {"channel": 0, "slave": 0, "master": 0}
    rt = gather(work)
    return {"ls": (ls.master, ls.slave, compute_metrics(ls.master, ls.slave, **kw)),
            "rt": (rt["master"], rt["slave"], compute_metrics(rt["master"], rt["slave"], **kw)),
            "dir": tmp_path, "config": config}  # fmt: skip


def _pairs(rt_and_ls: dict, names: list[str]) -> dict:
    m_rt, m_ls = rt_and_ls["rt"][2], rt_and_ls["ls"][2]
    out = {}
    for name in names:
        block, key_ = name.split(".")
        out[name] = (m_rt[block][key_], m_ls[block][key_])
    (rt_and_ls["dir"] / f"compare-{len(names)}.json").write_text(json.dumps(out, indent=2))
    return {k: (a, b, abs(a - b) / abs(b)) for k, (a, b) in out.items()}


def test_realtime_delivers_what_lockstep_delivers(rt_and_ls: dict) -> None:
    """Same operator path, same reference: x_m and x_ref agree before contact (< 2 mm).

    Real time delivers one tick (plus the network) later than lockstep, so x_ref is
    compared with a lag of up to 2 ticks, from 0.1 s on (after the first delivery).
    """
    (m_ls, s_ls, met_ls), (m_rt, s_rt, _) = rt_and_ls["ls"], rt_and_ls["rt"]
    n = min(len(m_ls["t"]), len(m_rt["t"]), 3000)  # free motion: the first 3 s
    for table_ls, table_rt, name in ((m_ls, m_rt, "x_m"), (s_ls, s_rt, "x_ref")):
        a = np.stack([table_ls[f"{name}_{c}"][:n] for c in "xyz"], axis=1)
        b = np.stack([table_rt[f"{name}_{c}"][:n] for c in "xyz"], axis=1)
        err = min(np.max(np.linalg.norm(a[100 : n - lag] - b[100 + lag :], axis=1))
                  for lag in range(3))  # fmt: skip
        assert err < 2e-3, (name, err)  # m, over a 6 cm path
    assert met_ls["contact"]["fraction"] > 0.1  # the scenario does include contact
    bad = {k: v for k, v in _pairs(rt_and_ls, ["contact.fraction"]).items()
           if v[2] > 0.10}  # fmt: skip
    assert not bad, f"real time vs lockstep differ by more than 10%: {bad}"


def test_realtime_force_metrics_within_10_percent_of_lockstep(rt_and_ls: dict) -> None:
    """Contact force and penetration agree within 10% (measured: 1-4%)."""
    pairs = _pairs(rt_and_ls, ["contact.mean_force_n", "contact.max_penetration_m"])
    bad = {k: v for k, v in pairs.items() if v[2] > 0.10}
    assert not bad, f"real time vs lockstep differ by more than 10%: {bad}"


def test_realtime_tracking_within_10_percent_of_lockstep(rt_and_ls: dict) -> None:
    """Free-motion tracking RMS agrees within 10% (measured: under 1%).

    This holds because the playout buffer hands each station one sample per tick at a
    constant delay, in real time as in lockstep. Delivered on arrival instead, 1-2% of
    the slave's ticks got no sample or two, and the tracking RMS ranged over 0.7-2.3 mm
    against 2.63 mm (README, numerics, for the mechanism).
    """
    ((rt, ls, rel),) = _pairs(rt_and_ls, ["tracking.rmse_free_m"]).values()
    assert rel <= 0.10, f"tracking RMS real time {rt:.4f} m vs lockstep {ls:.4f} m"


def test_replay_reproduces_the_realtime_run_bit_for_bit(rt_and_ls: dict) -> None:
    """Both nodes re-run in lockstep on the run's own tick times and deliveries give back
    every column of both tables exactly: the distributed stations are the lockstep ones,
    and whatever differs between the two kinds of run is delivery.
    """
    from deploy.replay import max_deviation, replay

    master, slave = rt_and_ls["rt"][0], rt_and_ls["rt"][1]
    again_m, again_s = replay(rt_and_ls["config"], master, slave)
    for recorded, replayed in ((master, again_m), (slave, again_s)):
        deviation = max_deviation(recorded, replayed)
        assert len(deviation) == len(replayed)  # every replayed column was recorded
        worst = max(deviation, key=deviation.get)
        assert deviation[worst] == 0.0, (worst, deviation[worst])
