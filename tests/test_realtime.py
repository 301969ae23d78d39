"""Real multi-process runs through the entry points: channel, slave, master over Zenoh.

Each test starts the three processes on a fresh loopback port, with timeouts everywhere,
and kills whatever is left in ``finally``. Timing bounds are loose (2-core VM).
"""

from __future__ import annotations

import json
import math
import os
import signal
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

from common.messages import MasterState, SlaveForce, encode
from common.transport import (
    MASTER_SLAVE_FORCE,
    MASTER_STATE,
    SLAVE_MASTER_STATE,
    free_tcp_endpoint,
    key,
    session_config,
)
from deploy.realtime import launch, read_table, terminate

pytestmark = pytest.mark.slow

WAIT_S = 25.0


def _wait_all(procs, timeout_s: float = WAIT_S) -> dict[str, int]:
    deadline = time.monotonic() + timeout_s
    codes = {}
    for role, p in procs.items():
        codes[role] = p.wait(max(0.1, deadline - time.monotonic()))
    return codes


def _wait_started(work: Path, roles=("master", "slave"), timeout_s: float = 15.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        logs = [work / "logs" / f"{r}.log" for r in roles]
        if all(p.exists() and b"start in" in p.read_bytes() for p in logs):
            return
        time.sleep(0.05)
    raise AssertionError(
        "stations did not start: "
        + " | ".join((work / "logs" / f"{r}.log").read_text(errors="replace") for r in roles)
    )


def _info(work: Path, role: str) -> dict:
    return json.loads((work / f"{role}.json").read_text())


def _check_station_output(work: Path, role: str) -> None:
    info = _info(work, role)
    table = read_table(work / f"{role}.parquet")
    assert len(table["t"]) == info["cycles"] > 0  # every cycle is in the Parquet file
    assert info["telemetry_dropped"] == 0
    t = np.asarray(table["t"])
    assert np.all(np.diff(t) > 0)


@pytest.mark.parametrize("td_s", [0.0, 0.2])
def test_short_run_delay_matches_configured(tmp_path: Path, td_s: float) -> None:
    # Dirty pages left by earlier tests (run directories of hundreds of MB) would be
    # written back during the run, by kernel threads competing with Zenoh's: flush first.
    os.sync()
    procs = launch("paper-td0", tmp_path, td_s=td_s, duration_s=4.0, teleop_id="t1")
    try:
        codes = _wait_all(procs)
    finally:
        terminate(procs)
    assert codes == {"channel": 0, "slave": 0, "master": 0}
    for role in ("master", "slave"):
        _check_station_output(tmp_path, role)
    chan = _info(tmp_path, "channel")
    for d in ("m2s", "s2m"):
        link = chan["link"][d]
        assert link["relayed"] > 1000 and link["lost"] == 0 and link["rejected"] == 0
        measured = link["measured_delay_ms"]
        assert measured["min"] >= td_s * 1e3 - 1e-6
        assert abs(measured["p99"] - td_s * 1e3) < 2.0
        log = read_table(tmp_path / f"channel_{d}.parquet")
        assert np.all(np.diff(log["seq"]) > 0)  # order kept
    # End to end (master stamp to slave use) adds the network and up to a tick or two of
    # sampling on top of the configured delay; both loops tick on one grid.
    slave = read_table(tmp_path / "slave.parquet")
    rx = slave["rx_delay_s"]
    rx = rx[np.isfinite(rx)]
    assert td_s <= np.median(rx) <= td_s + 3.5e-3
    # The playout buffer holds each sample its extra 1 ms past the smallest delay seen:
    # once settled, the slave gets one master sample per tick, all at that one delay.
    for role in ("master", "slave"):
        hold_ms = _info(tmp_path, role)["link"]["playout_hold_ms"]
        assert td_s * 1e3 + 1.0 <= hold_ms <= td_s * 1e3 + 3.0, (role, hold_ms)
    seq = slave["rx_seq"][slave["rx_seq"] >= 0]
    assert np.mean(np.diff(seq[500:]) == 1) > 0.99


def test_start_order_does_not_matter_and_sigint_ends_all(tmp_path: Path) -> None:
    procs = launch("paper-td0", tmp_path, duration_s=60.0, teleop_id="t2",
                   order=("master", "slave", "channel"))  # fmt: skip
    try:
        _wait_started(tmp_path)
        time.sleep(1.0)
        assert all(p.poll() is None for p in procs.values())
        t0 = time.monotonic()
        for p in procs.values():
            p.send_signal(signal.SIGINT)
        codes = _wait_all(procs, timeout_s=5.0)
        elapsed = time.monotonic() - t0
    finally:
        terminate(procs)
    assert codes == {"channel": 0, "slave": 0, "master": 0}
    assert elapsed < 2.0  # each exits within about a second
    for role in ("master", "slave"):
        _check_station_output(tmp_path, role)
        assert _info(tmp_path, role)["cycles"] > 500


def test_bad_messages_are_rejected_and_the_run_goes_on(tmp_path: Path) -> None:
    import zenoh

    endpoint = free_tcp_endpoint()
    procs = launch("paper-td0", tmp_path, duration_s=3.0, teleop_id="t3", endpoint=endpoint)
    nan_force = encode(SlaveForce(seq=10**9, t_send_ns=0, f_e=(math.nan, 0.0, 0.0)))
    nan_state = encode(MasterState(10**9, 0, (math.nan, 0, 0), (0, 0, 0), (0, 0, 0)))
    wrong_version = msgpack.packb([99, 2, 0, 0, 0.0, 0.0, 0.0])
    bad = [b"\xc1garbage", wrong_version, nan_force, nan_state, b""]
    try:
        _wait_started(tmp_path)
        with zenoh.open(session_config(None, [], [endpoint])) as session:
            pubs = [
                session.declare_publisher(key("t3", n))
                for n in (MASTER_STATE, SLAVE_MASTER_STATE, MASTER_SLAVE_FORCE)
            ]
            time.sleep(0.3)
            for _ in range(20):
                for pub in pubs:
                    for payload in bad:
                        pub.put(payload)
                time.sleep(0.01)
            time.sleep(0.2)
        codes = _wait_all(procs)
    finally:
        terminate(procs)
    assert codes == {"channel": 0, "slave": 0, "master": 0}
    for role in ("master", "slave"):
        _check_station_output(tmp_path, role)
        info = _info(tmp_path, role)
        assert info["link"]["rejected"] > 0
        assert info["cycles"] >= 2900  # the loop never stopped
    chan = _info(tmp_path, "channel")
    assert chan["link"]["m2s"]["rejected"] > 0
    # Nothing bad reached the tables: the slave reference stays finite.
    x_ref = read_table(tmp_path / "slave.parquet")["x_ref_x"]
    assert np.all(np.isfinite(x_ref))
