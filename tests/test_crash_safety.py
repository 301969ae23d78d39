"""Crash safety of the real-time processes: kill -9 (with the log writers started late on
purpose, as on a slow host), restart, an exception in the loop, a killed demo, a lost
rerun sink.

Real processes, real Zenoh on a fresh loopback port per test; every wait has a timeout
and whatever is left is killed in ``finally``. Times are read on the run's own grid: the
test asks the channel for the grid (the start request every station sends) and, on one
host, shares its clock (CLOCK_MONOTONIC). Nothing asserts how fast anything ran: only what
the code guarantees (a killed process's log holds every cycle up to at most a second
before the kill, the survivors run to their end, every live row is sent or counted).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from common.messages import decode_start
from common.runner import start_origin_ns
from common.transport import LatestSubscriber, free_tcp_endpoint, session_config
from deploy import topology
from deploy.live.stream import WRITER_READY, SharedBlock
from deploy.realtime import launch, terminate
from deploy.run.child import START_DELAY_ENV
from deploy.run.log_writer import DISCARD, FINISH, LogWriter
from deploy.run.tables import read_table
from master_station.node import COLUMNS as MASTER_COLUMNS
from slave_station.node import COLUMNS as SLAVE_COLUMNS
from tests.conftest import check_station_run
from tests.tools.procs import descendants, processes, stat

ROOT = Path(__file__).resolve().parents[1]
PEER_TIMEOUT_S = 30.0  # start-up under a loaded VM: imports alone take seconds
PERIOD_S = 1e-3
EXTRA = ["period_ms", "rx_newest_seq", "rx_accepted", "playout_hold_ms"]
COLUMNS = {"master": list(MASTER_COLUMNS) + EXTRA, "slave": list(SLAVE_COLUMNS) + EXTRA}
CHANNEL_COLUMNS = ["seq", "t_in_s", "t_out_s", "delay_s"]
WRITER_DELAY_S = 10.0
"""How late every child of a process starts in the kill tests (``START_DELAY_ENV``):
longer than a process takes from starting its writer to its kill at 3 s of the run, so
code that did not wait for its writer had it start after its parent's death."""
SHM = Path("/dev/shm")


def _wait_all(procs: dict, timeout_s: float = 40.0) -> dict[str, int]:
    deadline = time.monotonic() + timeout_s
    return {r: p.wait(max(0.1, deadline - time.monotonic())) for r, p in procs.items()}


def _grid_origin(endpoint: str, teleop_id: str, timeout_s: float = 40.0) -> int:
    """Grid point 0 of the run on this host's ``perf_counter_ns``: asked for as a station does."""
    import zenoh

    topo = topology.load()
    with zenoh.open(session_config(None, [], [endpoint])) as session:
        start = LatestSubscriber(session, topo.start_key(teleop_id))
        ask = session.declare_publisher(topo.start_request_key(teleop_id))
        deadline = time.monotonic() + timeout_s
        try:
            while time.monotonic() < deadline:
                ask.put(b"test")
                time.sleep(0.05)
                buf = start.try_take()
                got = decode_start(buf) if buf is not None else None
                if got is not None:
                    return start_origin_ns(got, time.perf_counter_ns())
        finally:
            start.close()
            ask.undeclare()
    raise AssertionError(f"no grid announced within {timeout_s} s")


def _kill_at(proc: subprocess.Popen, origin_ns: int, t_s: float) -> tuple[float, float]:
    """kill -9 ``proc`` at grid time ``t_s``; returns the grid times read just before the
    signal and once it is dead (this process may be descheduled between the two)."""
    while time.perf_counter_ns() < origin_ns + round(t_s * 1e9):
        time.sleep(0.005)
    assert proc.poll() is None, "the process ended before it could be killed"
    t_kill = (time.perf_counter_ns() - origin_ns) * 1e-9
    proc.send_signal(signal.SIGKILL)
    proc.wait(10)
    return t_kill, (time.perf_counter_ns() - origin_ns) * 1e-9


def _json(path: Path) -> dict:
    return json.loads(path.read_text())


def _check_killed_log(t: np.ndarray, t_kill: float, t_dead: float) -> None:
    """Rows on the grid, in order, from the start up to at least a second before the kill,
    and none after it."""
    k = t / PERIOD_S
    assert np.allclose(k, np.round(k), atol=1e-6)
    assert np.all(np.diff(t) > 0)
    assert t[0] < 1.0  # it ran from the start of the run (joined at most a second late)
    assert t_kill - 1.0 <= t[-1] <= t_dead + 0.1, (t[-1], t_kill, t_dead)


def _running(pid: int, start: int) -> bool:
    """Whether the process ``pid`` that started at ``start`` still runs (not a zombie)."""
    got = stat(pid)
    return got is not None and got[1] != "Z" and got[2] == start


def _writer_of(proc: subprocess.Popen, timeout_s: float = 60.0) -> dict:
    """The log writer child of ``proc`` once it runs: pid, start time, block name."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for pid in descendants(proc.pid):
            try:
                argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")[:-1]
            except OSError:
                continue
            got = stat(pid)
            if got is not None and any(
                a in (b"log_writer", b"deploy.run.log_writer") for a in argv
            ):
                return {"pid": pid, "start": got[2], "shm": json.loads(argv[-1])["shm"]}
        time.sleep(0.02)
    raise AssertionError(f"no log writer under pid {proc.pid} within {timeout_s} s")


def _maps_block(pid: int, shm: str) -> bool:
    """Whether process ``pid`` has the block ``shm`` mapped."""
    try:
        return f"/{shm}" in Path(f"/proc/{pid}/maps").read_text()
    except OSError:
        return False


def _check_writers_end(writers: list[dict], timeout_s: float) -> None:
    """Every writer has ended within ``timeout_s`` (none is left waiting for a dead
    parent) and no block is left in /dev/shm."""
    deadline = time.monotonic() + timeout_s
    while any(_running(w["pid"], w["start"]) for w in writers) and time.monotonic() < deadline:
        time.sleep(0.1)
    running = [w for w in writers if _running(w["pid"], w["start"])]
    for w in running:
        os.kill(w["pid"], signal.SIGKILL)
    assert not running, f"leaked log writers: {running}"
    assert not [w["shm"] for w in writers if (SHM / w["shm"]).exists()]


@pytest.mark.slow
@pytest.mark.parametrize("victim", ["master", "slave", "channel"])
def test_kill_9_of_any_process_keeps_every_log(tmp_path: Path, victim: str, monkeypatch) -> None:
    """A kill -9 at 3 s of the run, every writer having started ``WRITER_DELAY_S`` late."""
    monkeypatch.setenv(START_DELAY_ENV, str(WRITER_DELAY_S))
    endpoint, tid = free_tcp_endpoint(), f"k9{victim}"
    procs = launch(
        "paper-td0",
        tmp_path,
        duration_s=6.0,
        teleop_id=tid,
        endpoint=endpoint,
        peer_timeout_s=PEER_TIMEOUT_S,
    )
    writers: list[dict] = []
    try:
        writers = [_writer_of(p) for p in procs.values()]
        t_kill, t_dead = _kill_at(procs[victim], _grid_origin(endpoint, tid, 60.0), 3.0)
        codes = _wait_all({r: p for r, p in procs.items() if r != victim})
    finally:
        terminate(procs)
        _check_writers_end(writers, 30.0)
    assert procs[victim].returncode == -signal.SIGKILL
    assert set(codes.values()) == {0}, codes
    for role in ("master", "slave"):  # the survivors ran to their end, every cycle logged
        if role != victim:
            assert check_station_run(tmp_path, role, 6.0)["telemetry_dropped"] == 0
    assert not list(tmp_path.glob(".*partial"))
    if victim != "channel":
        table = read_table(tmp_path / f"{victim}.parquet")
        assert list(table) == COLUMNS[victim]
        _check_killed_log(table["t"], t_kill, t_dead)
        assert np.all(np.isfinite(table["period_ms"][1:-1]))
        crashed = _json(tmp_path / f"{victim}.json")["crashed"]
        assert crashed["cycle"] == len(table["t"]) and crashed["t_s"] == table["t"][-1]
        chan = _json(tmp_path / "channel.json")
        assert all(chan["link"][d]["relayed"] > 0 for d in ("m2s", "s2m"))
    else:
        for d in ("m2s", "s2m"):
            table = read_table(tmp_path / f"channel_{d}.parquet")
            assert list(table) == CHANNEL_COLUMNS
            relayed = np.isfinite(table["t_out_s"])  # rows come as events do (relay.LOG_COLUMNS)
            assert np.all(np.diff(table["seq"][relayed]) > 0)
            assert t_kill - 1.0 <= table["t_in_s"].max() <= t_dead + 0.1
        assert "crashed" in _json(tmp_path / "channel.json")


@pytest.mark.slow
@pytest.mark.parametrize("victim", ["master", "slave", "channel"])
def test_kill_9_while_its_log_writer_starts_leaves_the_record_and_no_process(
    tmp_path: Path, victim: str, monkeypatch
) -> None:
    """A kill -9 while the process's writer is still starting: the writer, started after
    its parent's death, still leaves the crash record, ends, and unlinks the block."""
    monkeypatch.setenv(START_DELAY_ENV, str(WRITER_DELAY_S))
    endpoint = free_tcp_endpoint()
    procs = launch(
        "paper-td0",
        tmp_path,
        duration_s=6.0,
        teleop_id=f"ks{victim}",
        endpoint=endpoint,
        order=(victim,),
        peer_timeout_s=PEER_TIMEOUT_S,
    )
    writer: dict | None = None
    try:
        writer = _writer_of(procs[victim])
        procs[victim].send_signal(signal.SIGKILL)
        procs[victim].wait(10)
        # Still in its start-up delay: it mapped the block only after its parent died.
        assert not _maps_block(writer["pid"], writer["shm"])
    finally:
        terminate(procs)
        if writer is not None:
            _check_writers_end([writer], WRITER_DELAY_S + 30.0)
    assert procs[victim].returncode == -signal.SIGKILL
    crashed = _json(tmp_path / f"{victim}.json")["crashed"]
    assert crashed["cycle"] == 0 and crashed["t_s"] is None  # killed before its loop
    assert not list(tmp_path.glob(".*partial")) and not list(tmp_path.glob("*.parquet"))


PARENT = """import json, os, signal, sys
from deploy.live.stream import SharedBlock
from deploy.run.log_writer import LogWriter
from master_station.node import COLUMNS

n, cols = int(sys.argv[2]), list(COLUMNS)
block = SharedBlock({"rows": {"shape": [n, len(cols)], "dtype": "float64", "order": "F"},
                     "audit": {"shape": [n, 3], "dtype": "int64", "fill": -1},
                     "period_ns": {"shape": [1000], "dtype": "int64"}})
block.arrays["rows"][:, cols.index("t")] = [k * 1e-3 for k in range(n)]
block.arrays["period_ns"][:] = 1_000_000
block.count_cell(0)[0] = n  # the loop committed n rows
writer = LogWriter("master", sys.argv[1], block, {"kind": "station", "columns": cols}).start()
print(json.dumps({"pid": writer.proc.pid, "shm": block.name}), flush=True)
os.kill(os.getpid(), signal.SIGKILL)  # before the writer has read anything
"""


def test_a_writer_that_starts_after_its_parent_died_writes_every_row(
    tmp_path: Path, monkeypatch
) -> None:
    """The slow host's case without the stack: the writer starts 2 s late, its parent is
    killed at once; the writer still finds the block and every committed row."""
    monkeypatch.setenv(START_DELAY_ENV, "2.0")
    n = 1500
    parent = subprocess.Popen(
        [sys.executable, "-c", PARENT, str(tmp_path), str(n)],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        text=True,
    )
    out, _ = parent.communicate(timeout=60)
    assert parent.returncode == -signal.SIGKILL
    got = json.loads(out)
    st = stat(got["pid"])
    writer = {**got, "start": st[2] if st else 0}
    _check_writers_end([writer], 60.0)
    table = read_table(tmp_path / "master.parquet")
    assert np.array_equal(table["t"], np.arange(n) * 1e-3)
    assert _json(tmp_path / "master.json")["crashed"]["cycle"] == n
    assert not list(tmp_path.glob(".*partial"))


def test_the_parent_waits_for_its_writer_to_attach_but_not_forever(
    tmp_path: Path, monkeypatch, capsys
) -> None:
    from deploy.run.child import wait_ready
    from deploy.run.process import Children

    spec = {"log_m2s": {"shape": [10, 4], "dtype": "float64"}}
    feed = {"kind": "channel", "directions": ["m2s"], "columns": ["a", "b", "c", "d"]}
    block = SharedBlock(spec)
    block.release()  # its name is gone before the writer starts: it maps what it inherited
    monkeypatch.setenv(START_DELAY_ENV, "3.0")
    writer = LogWriter("channel", tmp_path, block, feed).start()
    try:
        assert wait_ready([writer], 0.5) == [writer]  # not ready yet: the bound holds
        assert not writer.exited()
        assert wait_ready([writer], 60.0) == [] and block.header[WRITER_READY] == 1
    finally:
        assert writer.stop(DISCARD)["ok"]
    assert not list(tmp_path.iterdir())  # DISCARD: nothing written
    monkeypatch.delenv(START_DELAY_ENV)
    block = SharedBlock(spec)
    assert (SHM / block.name).exists()
    Children(None, None, block)  # built once the children are started: they need no name
    assert not (SHM / block.name).exists()
    broken = LogWriter("channel", tmp_path, block, {"kind": "channel"}).start()  # fails
    Children(broken, None, block).wait_ready("channel", quiet=False)
    assert "[channel] log writer exited; the loop starts without waiting" in capsys.readouterr().err
    assert not broken.stop()["ok"]


@pytest.mark.slow
@pytest.mark.parametrize("victim", ["master", "slave"])
def test_a_restarted_station_rejoins_the_running_grid(tmp_path: Path, victim: str) -> None:
    # 20 s: the restarted process (import, writer, session, join) has 18.5 s to join on
    # a slow, busy host; the run is cut short by its end, never by a timeout.
    endpoint, tid, duration = free_tcp_endpoint(), f"re{victim}", 20.0
    kw = dict(duration_s=duration, teleop_id=tid, endpoint=endpoint, peer_timeout_s=PEER_TIMEOUT_S)
    procs = launch("paper-td0", tmp_path, **kw)
    try:
        t_kill, _ = _kill_at(procs[victim], _grid_origin(endpoint, tid), 1.5)
        first = procs.pop(victim)
        procs.update(launch("paper-td0", tmp_path, order=(victim,), **kw))  # the same args
        codes = _wait_all(procs)
    finally:
        terminate(procs)
    assert first.returncode == -signal.SIGKILL
    assert codes == {"channel": 0, "slave": 0, "master": 0}, codes
    # The new process joined the running grid after the kill and ran to the run's end.
    info = check_station_run(tmp_path, victim, duration)
    assert info["timing"]["first_index"] * PERIOD_S > t_kill
    assert "crashed" not in info
    other = "slave" if victim == "master" else "master"
    # The other ran on from before the kill (its first tick may trail the origin if its
    # start was late: what matters is that it was never restarted).
    assert check_station_run(tmp_path, other, duration)["timing"]["first_index"] * PERIOD_S < t_kill
    log = (tmp_path / "logs" / f"{victim}.log").read_text()
    assert "joining the running grid" in log


BUG = """import sys
if sys.orig_argv[1:4] == ["-m", "deploy.cli", "slave"]:
    from slave_station.node import SlaveNode

    _tick = SlaveNode.tick

    def tick(self, t_ns, inbox):
        if t_ns >= 1_500_000_000:
            raise RuntimeError("injected bug: the node failed at t = 1.5 s")
        return _tick(self, t_ns, inbox)

    SlaveNode.tick = tick
"""


@pytest.mark.slow
def test_an_exception_in_the_loop_is_recorded_and_exits_1(tmp_path: Path, monkeypatch) -> None:
    """A bug in the slave's node at t = 1.5 s: safe torque, log and record, one line, exit 1.

    The station cycles turn every numeric failure into their FAULT mode themselves (a
    singular arm included), so no scenario makes a loop raise: the bug is put into the
    slave's process from outside, through Python's own ``sitecustomize`` start-up hook
    (nothing in the code under test reads it).
    """
    (tmp_path / "inject").mkdir()
    (tmp_path / "inject" / "sitecustomize.py").write_text(BUG)
    work, endpoint = tmp_path / "run", free_tcp_endpoint()
    kw = dict(duration_s=3.0, teleop_id="crash", endpoint=endpoint, peer_timeout_s=PEER_TIMEOUT_S)
    procs = launch("paper-td0", work, order=("channel", "master"), **kw)
    try:
        with monkeypatch.context() as m:
            m.setenv("PYTHONPATH", os.pathsep.join([str(tmp_path / "inject"), str(ROOT)]))
            procs.update(launch("paper-td0", work, order=("slave",), **kw))
        codes = _wait_all(procs)
    finally:
        terminate(procs)
    assert codes == {"channel": 0, "master": 0, "slave": 1}, codes
    text = (work / "logs" / "slave.log").read_text()
    lines = [line for line in text.splitlines() if line.startswith("[slave] crashed: ")]
    assert lines == ["[slave] crashed: RuntimeError: injected bug: the node failed at t = 1.5 s"]
    assert "Traceback" not in text
    info = _json(work / "slave.json")
    crashed, timing = info["crashed"], info["timing"]
    table = read_table(work / "slave.parquet")  # what was logged, in the usual columns
    assert list(table) == COLUMNS["slave"]
    assert "injected bug" in crashed["reason"] and crashed["cycle"] == info["cycles"]
    assert len(table["t"]) == info["cycles"] > 0 and table["t"][-1] < 1.5 <= crashed["t_s"] + 1e-9
    # Every cycle up to the one that raised is in the log.
    assert timing["first_index"] + info["cycles"] + timing["skipped"] >= 1500
    check_station_run(work, "master", 3.0)  # the master went on to its end


def test_halt_holds_zero_torque() -> None:
    from deploy.scenarios import resolve
    from master_station.node import MasterNode
    from slave_station.node import SlaveNode

    config = resolve("paper-td0")
    master, slave = MasterNode(config), SlaveNode(config)
    master.tick(0, None)
    slave.tick(0, None)
    master.halt()
    slave.halt()
    assert list(master.device._tau) == [0.0, 0.0, 0.0] and list(slave._tau) == [0.0, 0.0, 0.0]


def test_a_crash_says_one_line_and_the_traceback_only_with_debug(capsys) -> None:
    from deploy.run.process import say_crashed

    try:
        raise RuntimeError("boom\nsecond line")
    except RuntimeError as exc:
        say_crashed("slave", exc, debug=False)
        assert capsys.readouterr().err == "[slave] crashed: RuntimeError: boom\n"
        say_crashed("slave", exc, debug=True)
        err = capsys.readouterr().err
        assert "Traceback" in err and err.endswith("[slave] crashed: RuntimeError: boom\n")


def test_the_log_writer_streams_the_table_the_process_wrote(tmp_path: Path) -> None:
    """Row groups while rows come, the rest at the end: the same table as written at once."""
    n, cols = 2500, list(MASTER_COLUMNS)
    block = SharedBlock(
        {
            "rows": {"shape": [n, len(cols)], "dtype": "float64", "order": "F"},
            "audit": {"shape": [n, 3], "dtype": "int64", "fill": -1},
            "period_ns": {"shape": [1000], "dtype": "int64"},
        }
    )
    rng = np.random.default_rng(1)
    rows, audit, periods = block.arrays["rows"], block.arrays["audit"], block.arrays["period_ns"]
    rows[:] = rng.normal(size=rows.shape)
    rows[:, cols.index("phase")] = rng.integers(0, 5, n)
    audit[:] = rng.integers(0, 10**6, audit.shape)
    periods[:] = rng.integers(900_000, 1_100_000, periods.shape)
    writer = LogWriter(
        "master", tmp_path, block, {"kind": "station", "columns": cols}, interval_s=0.2
    ).start()
    try:
        block.count_cell(0)[0] = 1200
        # Until the child (however slow its start) has written a row group of these.
        deadline = time.monotonic() + 60.0
        while not any(tmp_path.glob(".master.parquet.*.partial")):
            assert time.monotonic() < deadline, "the writer wrote no row group in 60 s"
            time.sleep(0.05)
        block.count_cell(0)[0] = n
        summary = writer.stop(FINISH)
    finally:
        block.release()
    assert summary["ok"], summary
    assert summary["files"]["master.parquet"]["row_groups"] >= 2
    got = read_table(tmp_path / "master.parquet")
    assert list(got) == cols + EXTRA
    for i, c in enumerate(cols):
        want = rows[:, i].astype(np.int8) if c == "phase" else rows[:, i]
        assert np.array_equal(got[c], want), c
    want_period = periods[np.arange(n) % 1000] * 1e-6
    want_period[0] = np.nan
    assert np.array_equal(got["period_ms"], want_period, equal_nan=True)
    assert np.array_equal(got["rx_newest_seq"], audit[:, 0])
    assert np.array_equal(got["playout_hold_ms"], audit[:, 2] * 1e-6)
    assert not list(tmp_path.glob(".*partial"))
    assert not (SHM / block.name).exists()


def _alive(pids: set[int]) -> set[int]:
    procs = processes()
    return {p for p in pids if p in procs and procs[p][1] != "Z"}  # a zombie has ended


def _start_demo(out: Path, tid: str) -> tuple[subprocess.Popen, Path]:
    """A 30 s ``teleop demo`` and its work directory, once both stations tick."""
    demo = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "deploy.cli",
            "demo",
            "--duration",
            "30",
            "--out",
            str(out),
            "--no-figures",
            "--id",
            tid,
            "--peer-timeout",
            str(PEER_TIMEOUT_S),
        ],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 40.0
    while time.monotonic() < deadline:
        for child in descendants(demo.pid):
            try:
                argv = Path(f"/proc/{child}/cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            if b"--out" in argv:
                work = Path(argv[argv.index(b"--out") + 1].decode())
                logs = [work / "logs" / f"{r}.log" for r in ("master", "slave")]
                if all(p.exists() and b"start in" in p.read_bytes() for p in logs):
                    time.sleep(1.0)  # well inside the run
                    return demo, work
        time.sleep(0.1)
    demo.kill()
    raise AssertionError("the demo's stations did not start")


@pytest.mark.slow
def test_the_demo_s_processes_die_with_it(tmp_path: Path) -> None:
    demo, _ = _start_demo(tmp_path / "out", "orph")
    children = descendants(demo.pid)
    try:
        assert len(children) >= 3  # channel, slave, master (and their helpers)
        demo.kill()
        demo.wait(10)
        deadline = time.monotonic() + 20.0
        while _alive(children) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not _alive(children), _alive(children)
    finally:
        for pid in _alive(children):
            os.kill(pid, signal.SIGKILL)


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_an_interrupted_demo_writes_its_run(tmp_path: Path, sig: int) -> None:
    out = tmp_path / "out"
    demo, _ = _start_demo(out, f"int{int(sig)}")
    try:
        demo.send_signal(sig)
        _, err = demo.communicate(timeout=60)
    finally:
        if demo.poll() is None:
            demo.kill()
    assert demo.returncode == 0, err[-3000:]
    assert "(interrupted)" in err
    metrics = _json(out / "metrics.json")
    assert metrics["mode"] == "realtime" and min(metrics["cycles"].values()) > 0
    for role in ("master", "slave"):
        check_station_run(out, role)  # every cycle each ran is in its table


def _wait_connections(port: int, n: int, until_ns: int) -> bool:
    """Whether ``n`` TCP connections to ``port`` on this host are established by then."""
    while time.perf_counter_ns() < until_ns:
        found = 0
        for table in ("/proc/net/tcp", "/proc/net/tcp6"):
            for line in Path(table).read_text().splitlines()[1:]:
                fields = line.split()
                if fields[3] == "01" and int(fields[2].rsplit(":", 1)[1], 16) == port:
                    found += 1
        if found >= n:
            return True
        time.sleep(0.05)
    return False


SERVER = """import sys, time
import rerun as rr
rec = rr.RecordingStream("sink", recording_id="sink")
print(rec.serve_grpc(grpc_port=int(sys.argv[1])), flush=True)
while True:
    time.sleep(1)
"""


@pytest.mark.slow
def test_a_lost_rerun_sink_is_counted_as_dropped_rows(tmp_path: Path) -> None:
    port = int(free_tcp_endpoint().rsplit(":", 1)[1])
    server = subprocess.Popen(
        [sys.executable, "-c", SERVER, str(port)], stdout=subprocess.PIPE, text=True
    )
    endpoint, procs = free_tcp_endpoint(), {}
    try:
        url = server.stdout.readline().strip()
        assert url.startswith("rerun+http"), url
        procs = launch(
            "paper-td0",
            tmp_path,
            duration_s=8.0,
            teleop_id="sink",
            endpoint=endpoint,
            rerun_url=url,
            peer_timeout_s=PEER_TIMEOUT_S,
        )
        origin = _grid_origin(endpoint, "sink")
        # The senders run best-effort: on a host busy with other work they may take seconds
        # to connect (or get no CPU until the loop ends); the sink dies once they stream,
        # or at 6 s. What is asserted below holds either way.
        _wait_connections(port, 3, until_ns=origin + 6 * 10**9)
        _kill_at(server, origin, 1.5)
        codes = _wait_all(procs)
    finally:
        terminate(procs)
        server.kill()
        server.wait()
    assert codes == {"channel": 0, "slave": 0, "master": 0}, codes
    for role in ("master", "slave", "channel"):
        info = _json(tmp_path / f"{role}.json")
        live = info["live"]
        assert live["dropped_rows"] > 0, live
        # The sender saw the sink go, unless it was starved (it runs best-effort) and killed
        # at the end, when every row it had not confirmed is counted as dropped.
        assert live.get("sink_lost") or "sender killed after 5 s" in live["errors"], live
        assert info["telemetry_dropped"] >= live["dropped_rows"]
        # Every row is accounted for: sent (confirmed by a flush) or dropped.
        if role == "channel":
            want = sum(
                len(read_table(tmp_path / f"channel_{d}.parquet")["seq"]) for d in ("m2s", "s2m")
            )
        else:
            want = info["cycles"]
        assert live["sent_rows"] + live["dropped_rows"] == want, (role, live, want)


def test_the_answer_to_a_late_joiner_decodes_however_old_the_grid() -> None:
    from common.messages import decode_start, encode_start

    now = 10**15
    old = encode_start(now - 60 * 10**9, 1_000_000, now, "boot")  # a grid a minute old
    got = decode_start(old)  # a station joining late gets it: accepted
    assert got is not None and got.origin_ns == now - 60 * 10**9 and got.remaining_ns == -60 * 10**9
    ahead = decode_start(encode_start(now + 10**8, 1_000_000, now, "boot"))
    assert ahead is not None and ahead.remaining_ns == 10**8
    assert decode_start(encode_start(now - 2 * 86_400 * 10**9, 1_000_000, now, "boot")) is None
    assert decode_start(b"\xc1garbage") is None


@pytest.mark.slow
def test_a_station_without_a_channel_says_what_is_missing(tmp_path: Path) -> None:
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "deploy.cli",
            "master",
            "--id",
            "alone",
            "--connect",
            free_tcp_endpoint(),
            "--peer-timeout",
            "1",
            "--out",
            str(tmp_path),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 3, proc.stderr
    assert "no start announcement and no subscriber on teleop/alone/master/state" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not list(tmp_path.iterdir())  # no run, no files


class _Feed:
    """A feed of ``n`` new rows per poll (what the live sender's feeds report)."""

    def __init__(self) -> None:
        self.n, self.final = 0, False

    def poll(self, rec) -> int:
        n, self.n = self.n, 0
        return n

    def skip(self) -> int:
        n, self.n = self.n, 0
        return n

    def lag_s(self) -> float | None:
        return None


class _Rec:
    """A rerun stream whose flush says what rerun 0.41 says: timed out, or severed."""

    def __init__(self) -> None:
        self.fail: str | None = None

    def flush(self, timeout_sec: float) -> None:
        if self.fail:
            raise RuntimeError(self.fail)

    def disconnect(self) -> None:
        pass


def test_live_rows_count_as_sent_only_once_a_flush_confirms_them() -> None:
    from deploy.live.stream import LiveTelemetry

    feed, rec = _Feed(), _Rec()
    live = LiveTelemetry("master", "rerun+http://x/proxy", "rid", feed)
    live.rec = rec
    feed.n = 100
    live.once()
    assert (live.sent, live.dropped) == (100, 0)
    rec.fail, feed.n = "Flush timed out - not all log messages were sent", 50
    live.once()  # a slow sink: not confirmed yet, not lost either
    assert (live.sent, live.dropped, live.unconfirmed) == (100, 0, 50)
    rec.fail, feed.n = "gRPC connection severed: Failed to send messages", 30
    live.once()  # the sink is gone: what it did not confirm is dropped, and all after
    assert (live.sent, live.dropped, live.sink_lost) == (100, 80, True)
    feed.n = 20
    summary = live.finish()
    assert (summary["sent_rows"], summary["dropped_rows"]) == (100, 100) and summary["sink_lost"]
