"""Only the right peers can move the arm: mTLS and access control, with real processes.

The pair runs over mutual TLS with keys made in the test (``teleop keys init``); intruders
are real Zenoh sessions in this process, each trying for a second and a half to command
the slave. Refused means the slave's logged reference is, on every tick, k_p times the
real master's sample it names (bit for bit), so no forged sample ever reached it.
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

from common.messages import MasterState, SlaveForce, encode
from common.transport import control_publisher, free_tcp_endpoint, key, session_config
from deploy import keys, topology
from deploy.realtime import launch, terminate
from deploy.tables import read_table
from tests.conftest import check_follows_master, check_station_run

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
KEYS = topology.load().keys
FORGED = MasterState(10**6, 1, (0.05, 0.0, 0.02), (0.0,) * 3, (0.0,) * 3)


@pytest.fixture(scope="module")
def key_dirs(tmp_path_factory) -> tuple[Path, Path]:
    base = tmp_path_factory.mktemp("keys")
    return keys.init(base / "pair"), keys.init(base / "other-ca")


def _tls_endpoint() -> str:
    return f"tls/localhost:{free_tcp_endpoint().rsplit(':', 1)[1]}"


def _intruder_config(kind: str, endpoint: str, key_dirs: tuple[Path, Path]):
    pair, other = key_dirs
    port = endpoint.rsplit(":", 1)[1]
    if kind == "unauthenticated":  # plain TCP to the channel's port
        return session_config(None, [], [f"tcp/127.0.0.1:{port}"])
    if kind == "user/password":  # Zenoh's own authentication, no certificate
        cfg = session_config(None, [], [f"tcp/127.0.0.1:{port}"])
        cfg.insert_json5("transport/auth/usrpwd", json.dumps({"user": "master", "password": "x"}))
        return cfg
    if kind == "another CA":  # a 'master' certificate from another authority
        return session_config(None, [], [endpoint], overrides=keys.zenoh_overrides(other, "master"))
    # a valid certificate of the wrong role: the slave's, publishing as the master
    return session_config(None, [], [endpoint], overrides=keys.zenoh_overrides(pair, "slave"))


def _intrude(kind: str, endpoint: str, key_dirs, teleop_id: str, seconds: float) -> int:
    """Forged master states on both the channel's input and the slave's, at 500 Hz."""
    sent = 0
    try:
        session = zenoh.open(_intruder_config(kind, endpoint, key_dirs))
    except zenoh.ZError:
        return 0  # refused at once
    with session:
        pubs = [control_publisher(session, key(teleop_id, KEYS[n]))
                for n in ("master_state", "slave_master_state")]  # fmt: skip
        end = time.monotonic() + seconds
        seq = FORGED.seq
        while time.monotonic() < end:
            seq += 1
            for p in pubs:
                p.put(encode(MasterState(seq, FORGED.t_send_ns, FORGED.x_m, FORGED.xd_m,
                                         FORGED.xdd_m)))  # fmt: skip
                sent += 1
            time.sleep(0.002)
    return sent


def _reference_is_the_masters(work: Path, kp: float) -> None:
    master, slave = read_table(work / "master.parquet"), read_table(work / "slave.parquet")
    check_follows_master(slave, master, kp)
    rx = slave["rx_seq"].astype(int)
    assert slave["rx_invalid"].max() == 0 and rx.max() < len(master["t"])


INTRUDERS = ["unauthenticated", "user/password", "another CA", "wrong role"]


def test_the_authorised_pair_runs_and_every_intruder_is_refused(tmp_path, key_dirs):
    endpoint, teleop_id = _tls_endpoint(), "sec"
    procs = launch("paper-td0", tmp_path, duration_s=9.0, teleop_id=teleop_id,
                   peer_timeout_s=30.0, endpoint=endpoint, keys_dir=key_dirs[0])  # fmt: skip
    try:
        deadline = time.monotonic() + 40
        while b"start in" not in (tmp_path / "logs" / "slave.log").read_bytes():
            assert time.monotonic() < deadline and procs["slave"].poll() is None
            time.sleep(0.1)
        time.sleep(1.0)
        sent = {k: _intrude(k, endpoint, key_dirs, teleop_id, 1.5) for k in INTRUDERS}
        codes = {r: p.wait(60) for r, p in procs.items()}
    finally:
        terminate(procs)
    assert codes == {"channel": 0, "slave": 0, "master": 0}, sent
    assert sent["wrong role"] > 0  # that one got a session: refused by the rules, not TLS
    for role in ("master", "slave"):
        check_station_run(tmp_path, role)
    # Nothing forged reached the slave: its reference is the master's, every tick.
    _reference_is_the_masters(tmp_path, kp=2.7)
    chan = json.loads((tmp_path / "channel.json").read_text())["link"]["m2s"]
    published = json.loads((tmp_path / "master.json").read_text())["link"]["published"]
    assert chan["received"] <= published  # the channel heard the master only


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
                    addr = socket.inet_ntop(socket.AF_INET6, b"".join(
                        raw[i:i + 4][::-1] for i in range(0, 16, 4)))  # fmt: skip
                out.append((addr, int(port_hex, 16)))
    return out


def test_nothing_listens_but_the_channel_on_its_endpoint(tmp_path, key_dirs):
    endpoint = _tls_endpoint()
    port = int(endpoint.rsplit(":", 1)[1])
    procs = launch("paper-td0", tmp_path, duration_s=4.0, teleop_id="ports",
                   peer_timeout_s=30.0, endpoint=endpoint, keys_dir=key_dirs[0])  # fmt: skip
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
    assert seen["channel"] and all(a in ("127.0.0.1", "::1") and p == port
                                   for a, p in seen["channel"]), seen  # fmt: skip


def test_a_non_loopback_endpoint_without_keys_is_refused_unless_insecure(tmp_path):
    cmd = [sys.executable, "-m", "deploy.cli", "slave", "--connect", "tcp/10.77.0.9:7447",
           "--peer-timeout", "0.3", "--quiet"]  # fmt: skip
    refused = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert refused.returncode == 2
    assert "teleop keys init" in refused.stderr and "Traceback" not in refused.stderr
    allowed = subprocess.run([*cmd, "--insecure"], cwd=ROOT, capture_output=True, text=True,
                             timeout=60)  # fmt: skip
    assert allowed.returncode == 3  # it ran, and found no channel there


def test_keys_are_private_and_name_their_role(tmp_path):
    d = keys.init(tmp_path / "k", hosts=["10.77.0.2"])
    assert (d.stat().st_mode & 0o777) == 0o700
    for role in keys.ROLES:
        assert (d / f"{role}.key").stat().st_mode & 0o777 == 0o600
        text = subprocess.run(["openssl", "x509", "-in", str(d / f"{role}.pem"), "-noout",
                               "-subject", "-ext", "subjectAltName"], capture_output=True,
                              text=True, check=True).stdout  # fmt: skip
        assert f"CN = {role}" in text and "10.77.0.2" in text
    with pytest.raises(Exception, match="already holds keys"):
        keys.init(d)


def test_a_flood_from_an_authorised_peer_is_cut_and_adopts_nothing_out_of_order(
    tmp_path, key_dirs
):
    """The slave's certificate floods its own key; the master's samples still flow."""
    endpoint, teleop_id = _tls_endpoint(), "flood"
    procs = launch("paper-td0", tmp_path, duration_s=7.0, teleop_id=teleop_id,
                   peer_timeout_s=30.0, endpoint=endpoint, keys_dir=key_dirs[0])  # fmt: skip
    try:
        deadline = time.monotonic() + 40
        while b"start in" not in (tmp_path / "logs" / "slave.log").read_bytes():
            assert time.monotonic() < deadline
            time.sleep(0.1)
        time.sleep(1.0)
        cfg = session_config(None, [], [endpoint],
                             overrides=keys.zenoh_overrides(key_dirs[0], "slave"))  # fmt: skip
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
    # The other direction went on: the master's samples were relayed, but for what a
    # transport stall longer than the admission's burst may cut (how much later than
    # configured is measured by benchmarks/flood.py).
    m2s = link["m2s"]
    assert m2s["relayed"] >= 0.95 * m2s["received"] > 0
    master = read_table(tmp_path / "master.parquet")
    rx = master["rx_seq"][master["rx_seq"] >= 0]
    assert np.all(np.diff(rx) >= 0)  # nothing adopted out of order


def test_the_web_viewer_listens_on_loopback_only():
    import signal

    from deploy.realtime import start_viewer

    url, proc = start_viewer("web")
    try:
        group = [int(p.name) for p in Path("/proc").iterdir() if p.name.isdigit()
                 and _pgrp(int(p.name)) == proc.pid]  # fmt: skip
        seen = [s for pid in group for s in _listening(pid)]
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(10)
    assert len(seen) >= 2, seen  # the gRPC proxy and the web server
    assert all(a in ("127.0.0.1", "::1") for a, _ in seen), seen
    assert url.startswith("rerun+http://127.0.0.1:")


def _pgrp(pid: int) -> int | None:
    try:
        return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[2])
    except (OSError, IndexError, ValueError):
        return None

