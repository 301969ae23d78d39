"""Real-time runs with rerun telemetry, start orders, unknown delay, real time vs lockstep.

Real processes, real Zenoh on a fresh loopback port per test; every wait has a timeout
and whatever is left is killed in ``finally``. Each assertion holds whatever the
scheduler did (checked as a rule on the run's own logs); how well the runs agree as
numbers is measured by ``benchmarks/realtime_agreement.py``.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from deploy.analysis.delivery_audit import audit_delivery
from deploy.analysis.replay import arrival_rows
from deploy.live.stream import LiveRates
from deploy.realtime import gather, launch, main_demo, terminate
from deploy.run.tables import read_table
from deploy.scenarios import resolve
from tests.conftest import check_follows_master, check_station_run, station_json

pytestmark = pytest.mark.slow

WAIT_S = 40.0
PEER_TIMEOUT_S = 30.0  # start-up under a loaded VM: imports alone take seconds
RERUN = Path(sys.executable).with_name("rerun")


def _wait_all(procs, timeout_s: float = WAIT_S) -> dict[str, int]:
    deadline = time.monotonic() + timeout_s
    return {r: p.wait(max(0.1, deadline - time.monotonic())) for r, p in procs.items()}


def _rows_per_entity(path: Path) -> tuple[dict[str, int], list]:
    import warnings

    from rerun.chunk import RrdReader

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rows: dict[str, int] = {}
        try:
            reader = RrdReader(str(path))
            for chunk in reader.stream():
                if not chunk.is_static:
                    rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
                else:
                    rows.setdefault(chunk.entity_path, 0)
            return rows, reader.recordings()
        except ValueError as exc:  # a sink that was sent nothing saves no recording
            if "No recording store" not in str(exc):
                raise
            return {}, []


EXPECTED = [
    "/master/f_h",
    "/master/f_e_delayed",
    "/master/period_ms",
    "/slave/x_s",
    "/slave/x_ref",
    "/slave/f_e",
    "/slave/iq",
    "/slave/omega",
    "/slave/tau",
    "/slave/xd_hat_s",
    "/slave/period_ms",
    "/channel/m2s/delay_s",
    "/channel/s2m/delay_s",
]
SCENE = [
    "/world/plane",
    "/world/slave/arm",
    "/world/slave/tool",
    "/world/master/tool_scaled",
    "/world/slave/contact_force",
]


LIVE_FLOOR = 0.9
"""Share of each signal's rows the live stream must deliver. A live sender starved of
CPU may drop rows (the loop never waits on it), but a sender only drops what its sink
could not confirm within the final 3 s flush, or after the sink was lost: on this
2-core VM loaded with four busy processes besides the run it still delivered every row.
A sender that drops everything, or most, fails."""


def _check_entities(
    rows: dict[str, int], infos: dict[str, dict], bucket: int = 1, floor: float = 1.0
) -> None:
    """Every row each process produced is in the recording: one per station cycle (a
    period from the second cycle on), one per sample the channel relayed; in the live
    stream, a min/max pair per ``bucket`` of them (and not more: it is decimated).

    ``floor``: the share of those rows that must be there (the live stream's senders
    may drop some, counted; every row not there must be counted as dropped).
    """
    for name in EXPECTED:
        role = name.split("/")[1]
        if role == "channel":
            want = infos["channel"]["link"][name.split("/")[2]]["relayed"]
        else:
            want = infos[role]["cycles"] - (1 if name.endswith("period_ms") else 0)
        live = infos[role].get("live") or {}
        dropped = live.get("dropped_rows", 0)
        got = rows.get(name, 0) * bucket / 2 if bucket > 1 else rows.get(name, 0)
        assert want > 0 and got >= floor * want, (name, rows.get(name), dropped, want)
        assert got + dropped >= want, (name, rows.get(name), dropped, want)  # none uncounted
        if bucket > 1:  # at most one partial bucket per batch
            assert rows.get(name, 0) <= 2 * (want / bucket + live["batches"] + 1), name
    for name in SCENE:
        assert name in rows, name


def test_demo_recording_holds_every_signal(tmp_path: Path) -> None:
    out = tmp_path / "run"
    code = main_demo(
        [
            "--duration",
            "2.5",
            "--out",
            str(out),
            "--no-figures",
            "--id",
            "lv1",
            "--peer-timeout",
            str(PEER_TIMEOUT_S),
        ]
    )
    assert code == 0
    metrics = json.loads((out / "metrics.json").read_text())
    cycles = min(metrics["cycles"].values())
    assert cycles > 0
    for role in ("master", "slave"):
        check_station_run(out, role, 2.5)
    for d in ("m2s", "s2m"):
        assert metrics["link"][d]["delivery"]["violations"] == [], metrics["link"][d]
    rows, _ = _rows_per_entity(out / "recording.rrd")
    infos = {
        r: json.loads(station_json(out, r).read_text()) for r in ("master", "slave", "channel")
    }
    _check_entities(rows, infos)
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
    # Its own process group: the CLI wrapper runs the viewer binary as a child, and both
    # must go (a kill of the wrapper alone leaves the binary running, listening).
    server = subprocess.Popen(
        [str(RERUN), "--port", str(port), "--save", str(saved)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    procs = {}
    try:
        deadline = time.monotonic() + 30
        while not _port_open(port):
            assert time.monotonic() < deadline, "rerun gRPC server did not start"
            time.sleep(0.1)
        procs = launch(
            "paper-td0",
            tmp_path,
            duration_s=2.5,
            teleop_id="lv2",
            rerun_url=f"rerun+http://127.0.0.1:{port}/proxy",
            recording_id="rid-live-test",
            peer_timeout_s=PEER_TIMEOUT_S,
        )
        codes = _wait_all(procs)
        time.sleep(0.5)
    finally:
        terminate(procs)
        os.killpg(server.pid, signal.SIGINT)
        try:
            server.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(server.pid, signal.SIGKILL)
            server.wait()
    assert codes == {"channel": 0, "slave": 0, "master": 0}
    infos = {r: json.loads((tmp_path / f"{r}.json").read_text()) for r in procs}
    for role, info in infos.items():
        live = info["live"]
        assert live["url"]  # each streamed; what it dropped is counted
        assert info.get("telemetry_dropped", 0) - live["dropped_rows"] == 0
        # Each sender confirmed most of its rows as sent (what it dropped is counted).
        total = live["sent_rows"] + live["dropped_rows"]
        assert total > 0 and live["sent_rows"] >= LIVE_FLOOR * total, (role, live)
    rows, recordings = _rows_per_entity(saved)
    ids = {(r.application_id, r.recording_id) for r in recordings if r.kind == "recording"}
    assert ids == {("teleop", "rid-live-test")}, ids  # one recording for all three
    # Most of every signal's rows are in it: a min/max pair per bucket of cycles.
    _check_entities(rows, infos, bucket=LiveRates().bucket, floor=LIVE_FLOOR)
    for info in infos.values():  # each sender measured how far behind the loop it was
        lag = info["live"]["lag_s"]
        assert lag["passes"] > 0 and 0 <= lag["p50"] <= lag["p99"] <= lag["max"]


ORDERS = [
    ("slave", "master", "channel"),
    ("master", "slave", "channel"),
    ("channel", "slave", "master"),
]


@pytest.mark.parametrize("order", ORDERS, ids=["-".join(o) for o in ORDERS])
def test_any_start_order_runs(tmp_path: Path, order: tuple[str, ...]) -> None:
    procs = {}
    try:
        procs = {}
        for role in order:  # staggered, so the order really is the start order
            procs.update(
                launch(
                    "paper-td0",
                    tmp_path,
                    duration_s=1.5,
                    teleop_id="ord",
                    order=(role,),
                    endpoint=_endpoint(tmp_path),
                    peer_timeout_s=PEER_TIMEOUT_S,
                )
            )
            time.sleep(0.4)
        codes = _wait_all(procs)
    finally:
        terminate(procs)
    assert codes == {"channel": 0, "slave": 0, "master": 0}
    for role in ("master", "slave"):
        check_station_run(tmp_path, role, 1.5)


def _endpoint(tmp_path: Path) -> str:
    f = tmp_path / "endpoint"
    if not f.exists():
        f.write_text(f"tcp/127.0.0.1:{_free_port()}")
    return f.read_text()


def test_unknown_delay_is_recovered_from_station_data(tmp_path: Path) -> None:
    config = resolve("unknown-delay")
    procs = launch(
        "unknown-delay", tmp_path, duration_s=4.0, teleop_id="unk", peer_timeout_s=PEER_TIMEOUT_S
    )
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
    # What the stations saw, from their own logs: the delay at which each master sample
    # was first used. The channel never undercuts the drawn delay, and the playout rule
    # held on every tick; the slave then used exactly the samples the rule named. How
    # far above the drawn delay they were used (network, playout extra: 1-2 ms) and the
    # lag recovered from the positions alone are figures of the run, printed by
    # benchmarks/realtime_agreement.py.
    first = arrival_rows(slave["rx_seq"])
    assert np.min(slave["rx_delay_s"][first]) >= drawn_s - 1e-9
    relay_log = read_table(tmp_path / "channel_m2s.parquet")  # what never arrived: its word
    audit = audit_delivery(
        master,
        slave,
        relay_log,
        round(config.period_s * 1e9),
        drawn_s,
        max_late_s=config.safety.max_lateness_s,
    )
    assert audit["violations"] == [], audit
    kp = config.slave.position_scale
    check_follows_master(slave, master, kp)


@pytest.fixture(scope="module")
def rt_and_ls(tmp_path_factory) -> dict:
    """One 8 s real-time run and the lockstep run of the same scenario (Td = 20 ms)."""
    from deploy.analysis.metrics import compute_metrics
    from deploy.lockstep import run_lockstep

    tmp_path = tmp_path_factory.mktemp("rtls")
    config = resolve("rt-vs-lockstep")
    kw = dict(
        force_scale=config.master.force_scale,
        plane_z_m=config.environment.plane_z_m,
        period_s=config.period_s,
    )
    ls = run_lockstep(config)
    work = tmp_path / "rt"
    procs = launch("rt-vs-lockstep", work, teleop_id="rtls", peer_timeout_s=PEER_TIMEOUT_S)
    try:
        codes = _wait_all(procs, timeout_s=WAIT_S + 10.0)
    finally:
        terminate(procs)
    assert codes == {"channel": 0, "slave": 0, "master": 0}
    rt = gather(work)
    return {
        "ls": (ls.master, ls.slave, compute_metrics(ls.master, ls.slave, **kw)),
        "rt": (rt["master"], rt["slave"], compute_metrics(rt["master"], rt["slave"], **kw)),
        "dir": tmp_path,
        "config": config,
    }


def test_realtime_delivers_what_lockstep_delivers(rt_and_ls: dict) -> None:
    """Robust by design, whatever the scheduler did:

    - before contact the master's path is the operator's alone (F_e = 0 comes back, and
      the device integrates over the time that actually elapsed), so real time and
      lockstep agree on x_m at the same grid times, within 2 mm over a 6 cm path;
    - the slave's reference is exactly k_p times the master sample it says it used
      (``rx_seq``), bit for bit: what crossed the channel arrived unaltered;
    - the operator presses until it feels the plane, and keeps pressing: in both runs
      the slave touched the plane at least the s2m delay before the operator's PRESS
      phase, and stays on it on every tick from then to the end
      (:func:`check_contact_held`).

    How closely the two runs' tracking, contact share and forces agree is a figure of
    delivery: ``benchmarks/realtime_agreement.py`` measures it.
    """
    (m_ls, _, _), (m_rt, s_rt, _) = rt_and_ls["ls"], rt_and_ls["rt"]
    period = rt_and_ls["config"].period_s
    free = 3.0  # s, free motion
    k_ls = np.round(m_ls["t"] / period).astype(np.int64)
    k_rt = np.round(m_rt["t"] / period).astype(np.int64)
    common, i_ls, i_rt = np.intersect1d(k_ls, k_rt, return_indices=True)
    keep = common * period < free
    a = np.stack([m_ls[f"x_m_{c}"][i_ls[keep]] for c in "xyz"], axis=1)
    b = np.stack([m_rt[f"x_m_{c}"][i_rt[keep]] for c in "xyz"], axis=1)
    assert keep.sum() > 0 and np.max(np.linalg.norm(a - b, axis=1)) < 2e-3
    kp = rt_and_ls["config"].slave.position_scale
    check_follows_master(s_rt, m_rt, kp)
    td_s2m = rt_and_ls["config"].channel.s2m.delay_s
    for master, slave, met in (rt_and_ls["ls"], rt_and_ls["rt"]):
        check_contact_held(master, slave, met, td_s2m)


def check_contact_held(master: dict, slave: dict, metrics: dict, td_s2m: float) -> None:
    """The share of the task in contact, derived from the run: the operator enters PRESS
    on the tick it feels the plane (``phase``, logged by the master), which it can only
    feel ``td_s2m`` after the slave touched it; from then on it presses, so every slave
    tick from the master's first PRESS tick to the end is in contact (f_e_z != 0). The
    contact share of the metrics is at least that share of the slave's ticks."""
    from master_station.operator import Phase

    phase, t_m = np.asarray(master["phase"]), np.asarray(master["t"])
    pressing = phase >= Phase.PRESS
    assert pressing.any(), "the operator never felt the plane"
    t_press = float(t_m[np.argmax(pressing)])
    t_s = np.asarray(slave["t"])
    contact = np.asarray(slave["f_e_z"]) != 0.0
    assert contact.any() and t_s[contact][0] <= t_press - td_s2m + 1e-9, (t_s[contact][0], t_press)
    after = t_s >= t_press
    assert after.sum() > 0.3 * len(t_s)  # the run reaches well into the task
    assert np.count_nonzero(contact[after]) == np.count_nonzero(after), (
        "off the plane after the press began at t = "
        f"{t_s[after][~contact[after]][:5]} (press at {t_press} s)"
    )
    assert metrics["contact"]["fraction"] >= np.count_nonzero(after) / len(t_s) - 1e-12


def test_replay_reproduces_the_realtime_run_bit_for_bit(rt_and_ls: dict) -> None:
    """Both nodes re-run in lockstep on the run's own tick times and deliveries give back
    every column of both tables exactly: the distributed stations are the lockstep ones,
    and whatever differs between the two kinds of run is delivery.
    """
    from deploy.analysis.replay import max_deviation, replay

    master, slave = rt_and_ls["rt"][0], rt_and_ls["rt"][1]
    again_m, again_s = replay(rt_and_ls["config"], master, slave)
    for recorded, replayed in ((master, again_m), (slave, again_s)):
        deviation = max_deviation(recorded, replayed)
        assert len(deviation) == len(replayed)  # every replayed column was recorded
        worst = max(deviation, key=deviation.get)
        assert deviation[worst] == 0.0, (worst, deviation[worst])
