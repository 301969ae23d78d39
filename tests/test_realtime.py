"""Real multi-process runs through the entry points: channel, slave, master over Zenoh.

Each test starts the three processes on a fresh loopback port, with timeouts everywhere,
and kills whatever is left in ``finally``. Nothing here depends on
how the scheduler treated the run: each property is checked as a rule on the run's own
logs (timing figures are in ``benchmarks/realtime_demo.py``).
"""

from __future__ import annotations

import json
import math
import signal
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

from channel.relay import DROPPED
from common.config import SafetyConfig
from common.messages import MasterState, SlaveForce, encode
from common.transport import (
    LatestSubscriber,
    free_tcp_endpoint,
    key,
    session_config,
    wait_for_matching,
)
from deploy import topology
from deploy.analysis.delivery_audit import audit_delivery
from deploy.analysis.replay import arrival_rows
from deploy.realtime import launch, terminate
from deploy.run.tables import read_table
from tests.conftest import check_station_run

pytestmark = pytest.mark.slow

WAIT_S = 40.0
PEER_TIMEOUT_S = 30.0  # start-up under a loaded VM: imports alone take seconds
PERIOD_NS = 1_000_000

MASTER_STATE, SLAVE_FORCE, SLAVE_MASTER_STATE, MASTER_SLAVE_FORCE = (
    topology.load().keys[n]
    for n in ("master_state", "slave_force", "slave_master_state", "master_slave_force")
)


def _wait_all(procs, timeout_s: float = WAIT_S) -> dict[str, int]:
    deadline = time.monotonic() + timeout_s
    codes = {}
    for role, p in procs.items():
        codes[role] = p.wait(max(0.1, deadline - time.monotonic()))
    return codes


def _wait_started(work: Path, roles=("master", "slave"), timeout_s: float = 30.0) -> None:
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


def _listening_stations() -> tuple[dict[str, list[str]], list[str]]:
    """Launch arguments that make each station listen (they listen nowhere by default:
    the channel does not route between peers), and the endpoints to reach them at."""
    eps = {r: free_tcp_endpoint() for r in ("master", "slave")}
    return {r: ["--listen", e] for r, e in eps.items()}, list(eps.values())


def _wait_ticking(endpoints: list[str], teleop_id: str, timeout_s: float = 20.0) -> None:
    """Until both stations' loops run: a sample of each, heard on the wire."""
    import zenoh

    with zenoh.open(session_config(None, [], endpoints)) as session:
        subs = [LatestSubscriber(session, key(teleop_id, n)) for n in (MASTER_STATE, SLAVE_FORCE)]
        heard = [False, False]
        deadline = time.monotonic() + timeout_s
        while not all(heard) and time.monotonic() < deadline:
            heard = [h or s.try_take() is not None for h, s in zip(heard, subs)]
            time.sleep(0.01)
        for s in subs:
            s.close()
    assert all(heard), f"stations not ticking after {timeout_s} s (master, slave): {heard}"


def _info(work: Path, role: str) -> dict:
    return json.loads((work / f"{role}.json").read_text())


def _check_station_output(work: Path, role: str, duration_s: float | None = None) -> None:
    """:func:`check_station_run`, and no cycle lost from the log."""
    assert check_station_run(work, role, duration_s, PERIOD_NS)["telemetry_dropped"] == 0


def check_relayed_count(link: dict, published: int, log: dict) -> None:
    """The channel relayed every sample it took but those it counted as dropped, each
    once, and none it was not sent. Samples published but never taken are the
    transport's to lose (Zenoh drops under congestion, and the channel's ring lets its
    oldest go when the loop is late): counted by the difference, not bounded here.

    ``link``: the channel's summary of one direction; ``published``: the sender's count;
    ``log``: the channel's table of that direction (every sample it took, by ``t_in``).
    """
    received = link["received"]
    assert received <= published, (received, published)
    # Each sample taken either went out or was counted where it stopped.
    assert link["relayed"] == received - sum(link[k] for k in DROPPED), link
    relayed = np.asarray(log["seq"])[np.isfinite(log["t_out_s"])]
    assert len(np.unique(relayed)) == len(relayed) == link["relayed"]  # none twice
    assert relayed.min() >= 0 and relayed.max() < published  # none invented


@pytest.mark.parametrize("td_s", [0.0, 0.2])
def test_short_run_delay_matches_configured(tmp_path: Path, td_s: float) -> None:
    """What the code guarantees, checked on the run's own logs whatever the VM did.

    The channel never undercuts the configured delay and keeps order; each station uses
    exactly the sample its playout rule names on every tick (``deploy.analysis.delivery_audit``), so a
    tick that got no sample is one whose due sample had not arrived, never a lapse of the
    buffer. How often that happens (one sample per tick in 96-100 % of ticks here) and the
    delay percentiles are measured by ``benchmarks/realtime_demo.py``.
    """
    procs = launch(
        "paper-td0",
        tmp_path,
        td_s=td_s,
        duration_s=4.0,
        teleop_id="t1",
        peer_timeout_s=PEER_TIMEOUT_S,
    )
    try:
        codes = _wait_all(procs)
    finally:
        terminate(procs)
    assert codes == {"channel": 0, "slave": 0, "master": 0}
    for role in ("master", "slave"):
        _check_station_output(tmp_path, role, duration_s=4.0)
    chan = _info(tmp_path, "channel")
    for d, sender in (("m2s", "master"), ("s2m", "slave")):
        link = chan["link"][d]
        assert link["lost"] == 0 and link["rejected"] == 0
        assert link["measured_delay_ms"]["min"] >= td_s * 1e3 - 1e-6
        log = read_table(tmp_path / f"channel_{d}.parquet")
        check_relayed_count(link, _info(tmp_path, sender)["link"]["published"], log)
        # One row per sample taken: relayed (t_out set) or dropped as late (NaN t_out).
        # A VM stall of over max_lateness_s may make a few late; none is ever relayed late.
        assert np.isfinite(log["t_out_s"]).sum() == link["relayed"]
        assert len(log["seq"]) == link["relayed"] + link["late"] + link["lost"]
        # Rows come as events do (relay.LOG_COLUMNS): a sample dropped late on arrival is
        # logged then, ahead of earlier ones still held. What is relayed goes out in order.
        assert np.all(np.diff(log["seq"][np.isfinite(log["t_out_s"])]) > 0)
    master = read_table(tmp_path / "master.parquet")
    slave = read_table(tmp_path / "slave.parquet")
    extra_s = 1e-3  # [playout] max_extra_s of the scenario
    for sender, receiver, role, d in (
        (master, slave, "slave", "m2s"),
        (slave, master, "master", "s2m"),
    ):
        relayed = read_table(tmp_path / f"channel_{d}.parquet")
        audit = audit_delivery(
            sender, receiver, relayed, PERIOD_NS, td_s, SafetyConfig().max_lateness_s
        )
        assert audit["violations"] == [], (role, audit)
        hold_ms = _info(tmp_path, role)["link"]["playout_hold_ms"]
        assert abs(hold_ms - receiver["playout_hold_ms"][-1]) < 1e-6
        assert hold_ms >= (td_s + extra_s) * 1e3 - 1e-6, (role, hold_ms)
        # The hold is the smallest delay seen plus the extra: no first use came sooner.
        first = arrival_rows(receiver["rx_seq"])
        assert hold_ms <= np.min(receiver["rx_delay_s"][first]) * 1e3 + extra_s * 1e3 + 1e-6


def test_start_order_does_not_matter_and_sigint_ends_all(tmp_path: Path) -> None:
    """SIGINT ends each process cleanly, with every cycle it ran written (how fast it
    exits is measured by ``benchmarks/realtime_demo.py``; the bound here only catches a
    process that ignores the signal).
    """
    endpoint = free_tcp_endpoint()
    extra, stations = _listening_stations()
    procs = launch(
        "paper-td0",
        tmp_path,
        duration_s=60.0,
        teleop_id="t2",
        endpoint=endpoint,
        order=("master", "slave", "channel"),
        peer_timeout_s=PEER_TIMEOUT_S,
        extra=extra,
    )
    try:
        _wait_ticking(stations, "t2", timeout_s=PEER_TIMEOUT_S + 10)
        assert all(p.poll() is None for p in procs.values())
        for p in procs.values():
            p.send_signal(signal.SIGINT)
        codes = _wait_all(procs, timeout_s=20.0)
    finally:
        terminate(procs)
    assert codes == {"channel": 0, "slave": 0, "master": 0}
    for role in ("master", "slave"):
        _check_station_output(tmp_path, role)


def test_bad_messages_are_rejected_and_the_run_goes_on(tmp_path: Path) -> None:
    import zenoh

    endpoint = free_tcp_endpoint()
    extra, stations = _listening_stations()
    procs = launch(
        "paper-td0",
        tmp_path,
        duration_s=60.0,  # ended by SIGINT once the bad samples are in, however slow the host
        teleop_id="t3",
        endpoint=endpoint,
        peer_timeout_s=PEER_TIMEOUT_S,
        extra=extra,
    )
    nan_force = encode(SlaveForce(seq=10**9, t_send_ns=0, f_e=(math.nan, 0.0, 0.0)))
    nan_state = encode(MasterState(10**9, 0, (math.nan, 0, 0), (0, 0, 0), (0, 0, 0)))
    wrong_version = msgpack.packb([99, 2, 0, 0, 0.0, 0.0, 0.0])
    bad = [b"\xc1garbage", wrong_version, nan_force, nan_state, b""]
    try:
        _wait_started(tmp_path, timeout_s=PEER_TIMEOUT_S)
        with zenoh.open(session_config(None, [], [endpoint, *stations])) as session:
            pubs = [
                session.declare_publisher(key("t3", n))
                for n in (MASTER_STATE, SLAVE_MASTER_STATE, MASTER_SLAVE_FORCE)
            ]
            assert all(wait_for_matching(pub, 20.0) for pub in pubs)
            for _ in range(20):
                for pub in pubs:
                    for payload in bad:
                        pub.put(payload)
                time.sleep(0.01)
            time.sleep(1.0)  # taken by the loops, which ran on through them
        assert all(p.poll() is None for p in procs.values())
        for p in procs.values():
            p.send_signal(signal.SIGINT)
        codes = _wait_all(procs, timeout_s=20.0)
    finally:
        terminate(procs)
    assert codes == {"channel": 0, "slave": 0, "master": 0}
    for role in ("master", "slave"):
        _check_station_output(tmp_path, role)  # the loop never stopped
        assert _info(tmp_path, role)["link"]["rejected"] > 0
    chan = _info(tmp_path, "channel")
    assert chan["link"]["m2s"]["rejected"] > 0
    # Nothing bad reached the tables: the slave reference stays finite.
    x_ref = read_table(tmp_path / "slave.parquet")["x_ref_x"]
    assert np.all(np.isfinite(x_ref))
