"""Only the right peers can move the arm: mTLS and access control, with real processes.

The pair runs over mutual TLS with keys made in the test (``teleop keys init``); intruders
are real Zenoh sessions in this process, each trying for a second and a half to command
the slave with master states its playout buffer would take, were they delivered:
stamped on the run's current grid point (from the channel's start announcement) and
numbered a little ahead of the real stream. Each intruder's refusal is checked on its
own: no session (TLS refused it), or a session whose publishers never match (the
channel's access rules refused it, not the intruder's own: it carries none), and none of
its samples in the channel's relay log. At the slave nothing forged was accepted and
nothing real was pushed out as stale, and its reference is, on every tick, k_p times the
real master's sample it names (bit for bit). The same intrusion on the pair without keys
(plain TCP on loopback, as ``--insecure`` runs) gets through, and those checks see it.

The slave's own input key is attacked too, but it is reachable only through the
channel, which does not route one peer's samples to another (that publisher matches
nothing, keys or not); the slave listens nowhere (checked below).
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from common.messages import MasterState, SlaveForce, decode_start, encode
from common.runner import start_origin_ns
from common.transport import (
    LatestSubscriber,
    control_publisher,
    free_tcp_endpoint,
    key,
    session_config,
)
from deploy import topology
from deploy.realtime import launch, terminate
from deploy.run.tables import read_table
from deploy.security import keys
from tests.conftest import check_follows_master, check_station_run

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
TOPO = topology.load()
KEYS = TOPO.keys
FORGED_X_M = (0.05, 0.0, 0.02)
AHEAD = 500
"""Forged seqs run this many ahead of the grid point they are sent on: within the
channel's seq-jump watch (``channel.relay.MAX_SEQ_JUMP``) and newer than anything the
slave's playout buffer holds. No real sample is numbered so (seq n is sent on grid
point n or later, and arrives after it is sent), which is how the relay log and the
slave's log tell forged samples from real ones."""
FORGED_KEYS = ("master_state", "slave_master_state")  # the channel's input, the slave's
INTRUDERS = ["unauthenticated", "user/password", "another CA", "wrong role"]
HAS_A_SESSION = {"wrong role"}  # a valid certificate: refused by the rules, not by TLS


@pytest.fixture(scope="module")
def key_dirs(tmp_path_factory) -> tuple[Path, Path]:
    base = tmp_path_factory.mktemp("keys")
    return keys.init(base / "pair"), keys.init(base / "other-ca")


def _tls_endpoint() -> str:
    return f"tls/localhost:{free_tcp_endpoint().rsplit(':', 1)[1]}"


def _attacker(directory: Path, role: str) -> dict:
    """TLS with ``role``'s certificate, without that role's own access rules: an
    intruder does not restrict itself, so whatever refuses it is the channel's."""
    return {k: v for k, v in keys.zenoh_overrides(directory, role).items() if k != "access_control"}


def _intruder_config(kind: str, endpoint: str, key_dirs: tuple[Path, Path]):
    pair, other = key_dirs
    port = endpoint.rsplit(":", 1)[1]
    if kind == "unauthenticated":  # plain TCP to the channel's port
        return session_config(None, [], [f"tcp/127.0.0.1:{port}"])
    if kind == "user/password":  # Zenoh's own authentication, no certificate
        cfg = session_config(None, [], [f"tcp/127.0.0.1:{port}"])
        cfg.insert_json5("transport/auth/usrpwd", json.dumps({"user": "master", "password": "x"}))
        return cfg
    if kind == "another CA":  # a 'master' certificate from another authority, trusting
        overrides = _attacker(other, "master")  # the pair's CA (its certificate is public)
        overrides["transport/link/tls"]["root_ca_certificate"] = str(pair.resolve() / "ca.pem")
        return session_config(None, [], [endpoint], overrides=overrides)
    # a valid certificate of the wrong role: the slave's, publishing as the master
    return session_config(None, [], [endpoint], overrides=_attacker(pair, "slave"))


def _grid(endpoint: str, key_dirs, teleop_id: str, secure: bool) -> tuple[int, int]:
    """``(origin_ns, period_ns)`` of the running pair on this process's clock, from the
    channel's start announcement, asked for as a station asks (with the master's key)."""
    overrides = keys.zenoh_overrides(key_dirs[0], "master") if secure else None
    with zenoh.open(session_config(None, [], [endpoint], overrides=overrides)) as session:
        start = LatestSubscriber(session, TOPO.start_key(teleop_id))
        ask = session.declare_publisher(TOPO.start_request_key(teleop_id))
        deadline = time.monotonic() + 30
        try:
            while time.monotonic() < deadline:
                ask.put(b"observer")
                time.sleep(0.05)
                while (buf := start.try_take()) is not None:
                    got = decode_start(buf)
                    if got is not None:
                        return start_origin_ns(got, time.perf_counter_ns()), got.period_ns
        finally:
            start.close()
            ask.undeclare()
    raise AssertionError("no start announcement within 30 s")


def _intrude(
    kind: str, endpoint: str, key_dirs, teleop_id: str, grid: tuple[int, int], seconds: float
) -> dict:
    """Forged master states on the channel's input and the slave's, at 500 Hz, each
    stamped on the grid point it is sent on and numbered :data:`AHEAD` beyond it.

    What the intruder saw: whether a session came up (the channel among its peers),
    whether each publisher ever matched a subscriber, what it sent (seqs ``lo..hi``).
    """
    origin_ns, period_ns = grid
    seen = {
        "session": False,
        "matched": dict.fromkeys(FORGED_KEYS, False),
        "sent": 0,
        "lo": None,
        "hi": None,
    }
    try:
        session = zenoh.open(_intruder_config(kind, endpoint, key_dirs))
    except zenoh.ZError:
        return seen  # refused at once
    with session:
        pubs = {n: control_publisher(session, key(teleop_id, KEYS[n])) for n in FORGED_KEYS}
        end = time.monotonic() + seconds
        seq = -1
        while time.monotonic() < end:
            k = (time.perf_counter_ns() - origin_ns) // period_ns  # the grid point now
            seq = max(seq + 1, k + AHEAD)
            payload = encode(MasterState(seq, k * period_ns, FORGED_X_M, (0.0,) * 3, (0.0,) * 3))
            for n, p in pubs.items():
                p.put(payload)
                seen["matched"][n] |= bool(p.matching_status.matching)
            seen["sent"] += 1
            seen["lo"] = seq if seen["lo"] is None else seen["lo"]
            seen["hi"] = seq
            seen["session"] |= bool(list(session.info.peers_zid()))
            time.sleep(0.002)
    return seen


def _run_with_intruders(work: Path, key_dirs, secure: bool, teleop_id: str) -> dict:
    """The pair (mTLS or plain TCP), every intruder in turn while it runs, then SIGINT.

    The run is long and ended by the test, so the intrusions fall inside it however
    slowly the VM opens sessions. Returns what the test needs to judge the run.
    """
    endpoint = _tls_endpoint() if secure else free_tcp_endpoint()
    procs = launch(
        "paper-td0",
        work,
        duration_s=60.0,
        teleop_id=teleop_id,
        peer_timeout_s=30.0,
        endpoint=endpoint,
        keys_dir=key_dirs[0] if secure else None,
    )
    try:
        deadline = time.monotonic() + 40
        while b"start in" not in (work / "logs" / "slave.log").read_bytes():
            assert time.monotonic() < deadline and procs["slave"].poll() is None
            time.sleep(0.1)
        grid = _grid(endpoint, key_dirs, teleop_id, secure)
        while time.perf_counter_ns() - grid[0] < 1e9:  # one second into the run
            time.sleep(0.05)
        attempts = {k: _intrude(k, endpoint, key_dirs, teleop_id, grid, 1.5) for k in INTRUDERS}
        time.sleep(0.5)  # what is in flight lands
        running = {r: p.poll() for r, p in procs.items()}
    finally:
        codes = terminate(procs, timeout_s=30.0)
    assert running == dict.fromkeys(procs, None), (running, attempts)
    assert codes == {"channel": 0, "slave": 0, "master": 0}, (codes, attempts)
    period_s = grid[1] * 1e-9
    log = read_table(work / "channel_m2s.parquet")
    for a in attempts.values():
        a["at_channel"] = 0 if a["lo"] is None else _forged_rows(log, a["lo"], a["hi"], period_s)
    slave = read_table(work / "slave.parquet")
    tick = np.round(slave["t"] / period_s)
    info = {r: json.loads((work / f"{r}.json").read_text()) for r in procs}
    return {
        "attempts": attempts,
        # Slave ticks whose newest accepted sample is numbered ahead of the tick itself.
        "forged_accepted": int(np.count_nonzero(slave["rx_newest_seq"] > tick)),
        "stale": {r: info[r]["link"]["stale"] for r in ("master", "slave")},
        "received": info["channel"]["link"]["m2s"]["received"],
        "published": info["master"]["link"]["published"],
        "work": work,
    }


def _forged_rows(log: dict, lo: int, hi: int, period_s: float) -> int:
    """Rows of the channel's relay log that can only be forged, among seqs ``lo..hi``.

    A real seq n is sent on grid point n or later and comes in after it is sent, once:
    so a row numbered ahead of its own arrival is forged, and so is every row but one of
    a seq logged more than once (a forged sample whose real namesake came in too). The
    count is exact for real rows (never one of them) whatever the scheduler did; a
    forged row that took longer than :data:`AHEAD` periods and has no namesake is missed.
    """
    seq, t_in = log["seq"], log["t_in_s"]
    mine = (seq >= lo) & (seq <= hi)
    ahead = mine & (seq * period_s > t_in)
    rest = seq[mine & ~ahead]
    return int(np.count_nonzero(ahead)) + rest.size - np.unique(rest).size


def _check_refused(run: dict) -> None:
    """Every intruder refused, each on its own, and nothing forged reached the slave."""
    for kind, a in run["attempts"].items():
        assert a["session"] == (kind in HAS_A_SESSION), (kind, a)  # TLS let it in, or not
        assert not any(a["matched"].values()), (kind, a)  # no subscriber ever matched
        assert a["at_channel"] == 0, (kind, a)  # none of its samples in the relay log
    assert run["received"] <= run["published"], run  # the channel heard the master only
    # At the stations: nothing forged accepted, nothing real pushed out as stale.
    assert run["forged_accepted"] == 0 and run["stale"] == {"master": 0, "slave": 0}, run
    work = run["work"]
    for role in ("master", "slave"):
        check_station_run(work, role)
    master, slave = read_table(work / "master.parquet"), read_table(work / "slave.parquet")
    check_follows_master(slave, master, 2.7)  # the reference is the master's, every tick
    assert slave["rx_seq"].max() < len(master["t"])  # and names a sample the master sent


def test_the_authorised_pair_runs_and_every_intruder_is_refused(tmp_path, key_dirs):
    run = _run_with_intruders(tmp_path, key_dirs, secure=True, teleop_id="sec")
    _check_refused(run)


def test_without_keys_every_intruder_gets_through_and_is_seen(tmp_path, key_dirs):
    """The same intrusion on the plain-TCP pair: each check above sees it, so the
    refusals they record are the security's doing, not the test's."""
    run = _run_with_intruders(tmp_path, key_dirs, secure=False, teleop_id="insec")
    for kind, a in run["attempts"].items():
        if kind == "user/password":  # Zenoh's usrpwd client will not talk to a peer
            assert not a["session"], a  # without it: it refuses itself, on either pair
            continue
        assert a["session"] and a["matched"]["master_state"], (kind, a)
        assert a["at_channel"] > 0, (kind, a)  # its samples are in the relay log
        # The slave's input is reachable only through the channel, which does not route
        # one peer's samples to another: that publisher matches nothing, keys or not.
        assert not a["matched"]["slave_master_state"], (kind, a)
    assert run["received"] > run["published"], run
    assert run["forged_accepted"] > 0 and run["stale"]["slave"] > 0, run
    with pytest.raises(AssertionError):
        _check_refused(run)


def _listening(pid: int) -> list[tuple[str, int]]:
    """(address, port) of every TCP socket ``pid`` listens on (from /proc, IPv4 and 6)."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    out = []
    for table, width in (("tcp", 8), ("tcp6", 32)):
        for line in Path(f"/proc/{pid}/net/{table}").read_text().splitlines()[1:]:
            f = line.split()
            if f[3] == "0A" and f[9] in inodes:  # LISTEN
                addr_hex, port_hex = f[1].split(":")
                raw = bytes.fromhex(addr_hex)
                if width == 8:
                    addr = socket.inet_ntop(socket.AF_INET, raw[::-1])
                else:
                    addr = socket.inet_ntop(
                        socket.AF_INET6, b"".join(raw[i : i + 4][::-1] for i in range(0, 16, 4))
                    )
                out.append((addr, int(port_hex, 16)))
    return out


def test_nothing_listens_but_the_channel_on_its_endpoint(tmp_path, key_dirs):
    endpoint = _tls_endpoint()
    port = int(endpoint.rsplit(":", 1)[1])
    procs = launch(
        "paper-td0",
        tmp_path,
        duration_s=4.0,
        teleop_id="ports",
        peer_timeout_s=30.0,
        endpoint=endpoint,
        keys_dir=key_dirs[0],
    )
    try:
        deadline = time.monotonic() + 40
        while b"start in" not in (tmp_path / "logs" / "master.log").read_bytes():
            assert time.monotonic() < deadline and procs["master"].poll() is None
            time.sleep(0.1)
        seen = {r: _listening(p.pid) for r, p in procs.items()}
        codes = {r: p.wait(60) for r, p in procs.items()}
    finally:
        terminate(procs)
    assert codes == {"channel": 0, "slave": 0, "master": 0}
    assert seen["master"] == [] and seen["slave"] == [], seen
    assert seen["channel"] and all(
        a in ("127.0.0.1", "::1") and p == port for a, p in seen["channel"]
    ), seen


def test_a_non_loopback_endpoint_without_keys_is_refused_unless_insecure(tmp_path):
    cmd = [
        sys.executable,
        "-m",
        "deploy.cli",
        "slave",
        "--connect",
        "tcp/10.77.0.9:7447",
        "--peer-timeout",
        "0.3",
        "--quiet",
    ]
    refused = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert refused.returncode == 2
    assert "teleop keys init" in refused.stderr and "Traceback" not in refused.stderr
    allowed = subprocess.run(
        [*cmd, "--insecure"], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert allowed.returncode == 3  # it ran, and found no channel there


def test_keys_are_private_and_name_their_role(tmp_path):
    d = keys.init(tmp_path / "k", hosts=["10.77.0.2"])
    assert (d.stat().st_mode & 0o777) == 0o700
    for role in keys.ROLES:
        assert (d / f"{role}.key").stat().st_mode & 0o777 == 0o600
        text = subprocess.run(
            [
                "openssl",
                "x509",
                "-in",
                str(d / f"{role}.pem"),
                "-noout",
                "-subject",
                "-ext",
                "subjectAltName",
            ],
            capture_output=True,
            text=True,
            check=True,
        ).stdout
        assert f"CN = {role}" in text and "10.77.0.2" in text
    with pytest.raises(Exception, match="already holds keys"):
        keys.init(d)


def test_a_flood_from_an_authorised_peer_is_cut_and_adopts_nothing_out_of_order(tmp_path, key_dirs):
    """The slave's certificate floods its own key; the master's samples still flow."""
    endpoint, teleop_id = _tls_endpoint(), "flood"
    procs = launch(
        "paper-td0",
        tmp_path,
        duration_s=7.0,
        teleop_id=teleop_id,
        peer_timeout_s=30.0,
        endpoint=endpoint,
        keys_dir=key_dirs[0],
    )
    try:
        deadline = time.monotonic() + 40
        while b"start in" not in (tmp_path / "logs" / "slave.log").read_bytes():
            assert time.monotonic() < deadline
            time.sleep(0.1)
        time.sleep(1.0)
        cfg = session_config(
            None, [], [endpoint], overrides=keys.zenoh_overrides(key_dirs[0], "slave")
        )
        with zenoh.open(cfg) as session:
            pub = control_publisher(session, key(teleop_id, KEYS["slave_force"]))
            end, n = time.monotonic() + 2.5, 0
            while time.monotonic() < end:
                n += 1
                pub.put(encode(SlaveForce(n, 0, (0.0, 0.0, -1.0))))
        codes = {r: p.wait(60) for r, p in procs.items()}
    finally:
        terminate(procs)
    assert codes == {"channel": 0, "slave": 0, "master": 0}
    link = json.loads((tmp_path / "channel.json").read_text())["link"]
    assert link["s2m"]["rate_limited"] + link["s2m"]["overflowed"] > 0  # the flood was cut
    # The other direction went on: the flood never took the master's admission or queue
    # (only a channel stall longer than the admission's 100 ms burst may cut a few), and
    # its samples were relayed but for those a busy host made late (dropped, never sent
    # late; how much later than configured is measured by benchmarks/flood.py).
    m2s = link["m2s"]
    assert m2s["rejected"] == m2s["suspicious"] == m2s["future"] == 0
    assert m2s["rate_limited"] + m2s["overflowed"] <= 0.05 * m2s["received"]
    assert m2s["relayed"] >= 0.5 * m2s["received"] > 0
    master = read_table(tmp_path / "master.parquet")
    rx = master["rx_seq"][master["rx_seq"] >= 0]
    assert np.all(np.diff(rx) >= 0)  # nothing adopted out of order


def test_the_web_viewer_listens_on_loopback_only():

    from deploy.realtime import start_viewer, stop_viewer

    url, proc = start_viewer("web")
    try:
        group = [
            int(p.name)
            for p in Path("/proc").iterdir()
            if p.name.isdigit() and _pgrp(int(p.name)) == proc.pid
        ]
        seen = [s for pid in group for s in _listening(pid)]
    finally:
        stop_viewer(proc)
    assert proc.poll() is not None  # the group is gone, whatever the load
    assert len(seen) >= 2, seen  # the gRPC proxy and the web server
    assert all(a in ("127.0.0.1", "::1") for a, _ in seen), seen
    assert url.startswith("rerun+http://127.0.0.1:")


def _pgrp(pid: int) -> int | None:
    try:
        return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[2])
    except (OSError, IndexError, ValueError):
        return None
