"""Sessions of any length (issue 25): bounded memory, no fixed end, a clean stop at any
moment, a full disk said. Real processes through the entry points; the measured figures
(RSS against the planned length, growth over 10 minutes) are in
``benchmarks/session_memory.py``, not here."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from deploy.live.stream import SharedBlock
from deploy.run.child import START_DELAY_ENV
from deploy.run.log_writer import FINISH, LogWriter
from deploy.run.parts import log_files, read_log
from master_station.node import COLUMNS as MASTER_COLUMNS
from tests.tools.procs import descendants

ROOT = Path(__file__).resolve().parents[1]
SHM = Path("/dev/shm")


def _teleop(*args: str, env: dict[str, str] | None = None) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "deploy.cli", *args],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, **(env or {})},
    )


def _shm_names() -> set[str]:
    return {p.name for p in SHM.iterdir()} if SHM.is_dir() else set()


def _shm_mapped_bytes(pid: int) -> int:
    """Bytes of /dev/shm blocks ``pid`` maps (unlinked ones too)."""
    total = 0
    for line in Path(f"/proc/{pid}/maps").read_text().splitlines():
        fields = line.split()
        if len(fields) >= 6 and fields[5].startswith("/dev/shm/teleop_"):
            a, b = (int(x, 16) for x in fields[0].split("-"))
            total += b - a
    return total


def _station_block_bytes(tmp_path: Path, duration: str) -> int:
    """The shared block of a master started for ``duration``, while it waits for a
    channel that never comes (the block is made before the wait)."""
    proc = _teleop(
        "master", "--duration", duration, "--out", str(tmp_path / duration), "--peer-timeout", "60"
    )
    try:
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline:
            got = _shm_mapped_bytes(proc.pid) if proc.poll() is None else 0
            if got:
                return got
            time.sleep(0.05)
        raise AssertionError("the master mapped no shared block in 60 s")
    finally:
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=60)


@pytest.mark.slow
def test_the_shared_log_block_does_not_grow_with_the_planned_length(tmp_path: Path) -> None:
    short = _station_block_bytes(tmp_path, "60")
    long = _station_block_bytes(tmp_path, "36000")
    unbounded = _station_block_bytes(tmp_path, "inf")
    assert short == long == unbounded
    assert short < 16 * 2**20  # a ring of seconds, not 60 s of rows (18 MB)


def test_a_writer_behind_its_ring_drops_and_counts_the_rows(tmp_path: Path) -> None:
    """The loop never waits for its writer: rows the ring overwrote before the writer
    got to them are left out of the file and counted; the rest are the right rows."""
    ring, n, cols = 256, 2000, list(MASTER_COLUMNS)
    block = SharedBlock(
        {
            "rows": {"shape": [ring, len(cols)], "dtype": "float64", "order": "F"},
            "audit": {"shape": [ring, 3], "dtype": "int64", "fill": -1},
            "period_ns": {"shape": [ring], "dtype": "int64"},
        }
    )
    for i in range(n - ring, n):  # what a loop at row n leaves in its ring
        block.arrays["rows"][i % ring, cols.index("t")] = i * 1e-3
        block.arrays["period_ns"][i % ring] = 1_000_000
    block.count_cell(0)[0] = n  # before the writer's first pass: it is n rows behind
    feed = {"kind": "station", "columns": cols, "ring": True}
    writer = LogWriter("master", tmp_path, block, feed, interval_s=0.2).start()
    try:
        summary = writer.stop(FINISH)
    finally:
        block.release()
    t = read_log(tmp_path, "master.parquet")["t"]
    dropped = summary["files"]["master.parquet"]["dropped"]
    assert summary["dropped_rows"] == dropped > 0 and t.size + dropped == n
    assert np.array_equal(t, np.arange(n - t.size, n) * 1e-3)  # the newest rows, in order


def _wait_for_rows(work: Path, proc: subprocess.Popen, timeout_s: float) -> None:
    """Until a station's writer has a file open in ``work`` (its loop has begun)."""
    deadline = time.monotonic() + timeout_s
    while not list(work.glob(".master.parquet.*.partial")) and not log_files(
        work, "master.parquet"
    ):
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "no rows logged"
        time.sleep(0.1)


@pytest.mark.slow
def test_duration_inf_runs_until_sigint_and_writes_the_run_in_parts(tmp_path: Path) -> None:
    out = tmp_path / "run"
    demo = _teleop(
        "demo", "--duration", "inf", "--insecure", "--no-figures", "--out", str(out),
        "--log-part-s", "1.5",
    )  # fmt: skip
    _wait_for_rows(tmp_path / "run.processes", demo, 90.0)
    time.sleep(6.0)
    demo.send_signal(signal.SIGINT)
    _, err = demo.communicate(timeout=120)
    assert demo.returncode == 0, err
    assert err.strip().splitlines()[-1] == f"teleop demo: wrote {out} (interrupted)"
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["interrupted"] is True and metrics["log"]["complete"], metrics["log"]
    parts = log_files(out / "processes", "master.parquet")
    assert len(parts) >= 3  # rolled every 1.5 s of rows
    t = read_log(out / "processes", "master.parquet")["t"]
    assert np.all(np.diff(t) > 0)  # one run, in order, across the parts
    assert metrics["duration_s"] == pytest.approx(t[-1] - t[0] + 1e-3)
    assert not descendants(demo.pid, live=True)
    # The run directory's tables are in parts of 1.5 s of rows; made again from the
    # same logs read 777 rows at a time, in one part, it is the same run.
    from common.config import load_toml
    from deploy.realtime import write_outputs

    work = tmp_path / "whole.processes"
    shutil.copytree(out / "processes", work)
    config = load_toml(out / "config.toml")
    whole = write_outputs(tmp_path / "whole", config, work, False, True, chunk_rows=777)
    assert len(log_files(out, "master.parquet")) == -(-len(t) // 1500)  # 1.5 s of rows each
    assert log_files(whole, "master.parquet") == [whole / "master.parquet"]
    for name in ("master.parquet", "slave.parquet"):
        a, b = read_log(out, name), read_log(whole, name)
        assert a.keys() == b.keys() and all(np.array_equal(a[c], b[c], equal_nan=True) for c in a)
    _same(json.loads((whole / "metrics.json").read_text()), metrics)
    assert _rrd_rows(whole / "recording.rrd") == _rrd_rows(out / "recording.rrd")


def _same(a: object, b: object, where: str = "metrics") -> None:
    """``a`` and ``b`` equal, floats to 1e-9 (sums taken in another order)."""
    if isinstance(a, dict) and isinstance(b, dict):
        assert a.keys() == b.keys(), where
        for k in a:
            _same(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, list) and isinstance(b, list):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _same(x, y, f"{where}[{i}]")
    elif isinstance(a, float) and isinstance(b, float):
        assert a == pytest.approx(b, rel=1e-9, abs=1e-12), where
    else:
        assert a == b, where


def _rrd_rows(path: Path) -> dict[str, int]:
    """Rows per entity of a recording, read back."""
    import warnings

    from rerun.chunk import RrdReader

    rows: dict[str, int] = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for chunk in RrdReader(str(path)).stream():
            rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    return rows


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_stop_during_start_up_leaves_nothing_and_says_so(tmp_path: Path, sig: int) -> None:
    """Every helper child starts 10 s late (the test hook): 3 s in, no loop has begun."""
    before = _shm_names()
    out = tmp_path / "run"
    demo = _teleop(
        "demo", "--duration", "36000", "--insecure", "--no-figures", "--out", str(out),
        env={START_DELAY_ENV: "10"},
    )  # fmt: skip
    time.sleep(3.0)
    kids = descendants(demo.pid, live=True)
    demo.send_signal(sig)
    _, err = demo.communicate(timeout=60)
    assert demo.returncode == 130, err
    said = [line for line in err.splitlines() if not line.startswith(("demo ", "teleop demo: "))]
    assert said == [], err  # no traceback, no other noise
    assert "stopped during start-up" in err.splitlines()[-1]
    assert not out.exists() and not (tmp_path / "run.processes").exists()
    time.sleep(0.5)
    assert not [p for p in kids if Path(f"/proc/{p}").exists() and p in descendants(1, live=True)]
    left = {n for n in _shm_names() - before if n.startswith("teleop_") or n.endswith(".zenoh")}
    assert not left


@pytest.fixture
def small_disk(tmp_path: Path):
    """A 3 MB tmpfs, unmounted after the test."""
    mnt = tmp_path / "small"
    mnt.mkdir()
    got = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(mnt)], capture_output=True
    )
    if got.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here (root needed): {got.stderr!r}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


@pytest.mark.slow
def test_a_full_disk_stops_the_log_not_the_loops(small_disk: Path) -> None:
    out = small_disk / "run"
    demo = _teleop("demo", "--duration", "12", "--insecure", "--no-figures", "--out", str(out))
    _, err = demo.communicate(timeout=180)
    assert demo.returncode == 1, err
    assert "Traceback" not in err
    work = small_disk / "run.processes"
    last = err.strip().splitlines()[-1]
    assert "the log stopped early" in last and str(work) in last, err
    import json

    for role in ("master", "slave"):
        info = json.loads((work / f"{role}.json").read_text())
        assert info["timing"]["wall_s"] > 11.0  # the loop ran on to its end
        stop = info["log"]["stopped"][f"{role}.parquet"]
        assert stop["t_s"] is not None and stop["t_s"] < 11.0, stop
        kept = pq.read_table(work / f"{role}.parquet")  # valid Parquet, what it kept
        assert kept.num_rows > 500
        assert kept.column("t").to_numpy()[-1] == pytest.approx(stop["t_s"])


def test_a_run_directory_in_parts_reads_as_one_run(tmp_path: Path) -> None:
    """A long run's tables are written in parts (deploy.run.parts.write_log); the metrics,
    ``report`` and ``replay`` read them as the one table they were."""
    from deploy.analysis.metrics import load_tables
    from deploy.run.parts import write_log

    run = tmp_path / "run"
    sim = _teleop("sim", "--duration", "1.5", "--no-figures", "--out", str(run))
    _, err = sim.communicate(timeout=300)
    assert sim.returncode == 0, err
    whole = load_tables(run)
    for name, table in zip(("master", "slave"), whole, strict=True):
        (run / f"{name}.parquet").unlink()
        assert len(write_log(run / f"{name}.parquet", table, part_rows=400)) == 4
    parted = load_tables(run)
    for a, b in zip(whole, parted, strict=True):
        assert a.keys() == b.keys() and all(np.array_equal(a[c], b[c], equal_nan=True) for c in a)
    replay = _teleop("replay", str(run))
    out, err = replay.communicate(timeout=300)
    assert replay.returncode == 0, err
    report = _teleop("report", str(run))
    out, err = report.communicate(timeout=300)
    assert report.returncode == 0 and ".png" in out, err


def test_a_long_runs_recording_is_decimated_to_its_bound(tmp_path: Path) -> None:
    """Past ``most_rows`` a station's series go into recording.rrd as min/max pairs
    (the whole run, within the bound) and the scene at a stride as long; read back."""
    from deploy.analysis.metrics import load_tables
    from deploy.live.recording import (
        SCENE_STRIDE,
        RecordingWriter,
        recording_bucket,
        write_recording,
    )
    from slave_station.catalyst import CATALYST_5

    run = tmp_path / "run"
    sim = _teleop("sim", "--duration", "3", "--no-figures", "--out", str(run))
    assert sim.wait(timeout=300) == 0
    master, slave = load_tables(run)
    n, most = len(slave["t"]), 1000
    bucket = recording_bucket(n, most)
    assert bucket == 6
    path = tmp_path / "decimated.rrd"
    write_recording(str(path), master, slave, {}, CATALYST_5, 1.0, 0.0, most_rows=most)
    rows = _rrd_rows(path)
    assert rows["/slave/f_e"] == rows["/master/x_m"] == 2 * -(-n // bucket) <= most
    assert rows["/world/slave/arm"] == -(-n // (SCENE_STRIDE * bucket))
    # Fed a chunk at a time (250 rows: not a whole number of buckets), the same recording.
    chunked = tmp_path / "chunked.rrd"
    writer = RecordingWriter(str(chunked), n, CATALYST_5, 1.0, 0.0, most_rows=most)
    for role, table in (("master", master), ("slave", slave)):
        for a in range(0, n, 250):
            writer.add(role, {c: v[a : a + 250] for c, v in table.items()})
    writer.close()
    assert _rrd_rows(chunked) == rows
