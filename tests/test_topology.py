"""The declared topology: one description, read by the processes, the scripts and the docs."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from deploy import topology

ROOT = Path(__file__).resolve().parents[1]


def test_every_station_output_is_relayed_to_the_other_station():
    topo = topology.load()
    assert set(topo.stations) == {"master", "slave"} and topo.listener in topology.ROLES
    for d in topo.directions:
        sender, receiver = topo.ends(d)
        assert sender != receiver
        out_key, _ = topo.station_keys("x", sender)
        _, in_key = topo.station_keys("x", receiver)
        assert topo.relay_keys("x", d) == (out_key, in_key)
    assert {topo.ends(d) for d in topo.directions} == {("master", "slave"), ("slave", "master")}


def test_the_architecture_notes_list_the_declared_keys():
    topo = topology.load()
    doc = (ROOT / "docs" / "ARCHITECTURE.md").read_text()
    rows = dict(re.findall(r"^\| `([a-z_/]+)` \| ([a-z ]+?) \|", doc, flags=re.M))
    assert set(rows) == set(topo.keys.values())
    for d in topo.directions:
        sender, receiver = topo.ends(d)
        assert rows[topo.keys[d.source]] == sender and rows[topo.keys[d.sink]] == "channel"
    assert f"port {topo.channel_port}" in doc


def test_an_undeclared_key_is_refused(tmp_path):
    text = topology.PATH.read_text().replace('publishes = "master_state"', 'publishes = "nope"')
    bad = tmp_path / "topology.toml"
    bad.write_text(text)
    with pytest.raises(ValueError, match="'nope'"):
        topology.load(bad)


def test_the_two_host_script_reads_its_layout_from_the_topology():
    out = subprocess.run(
        [sys.executable, "-m", "deploy.topology", "--shell"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    values = dict(line.split("=", 1) for line in out.splitlines())
    topo = topology.load()
    assert int(values["port"]) == topo.channel_port
    host = values["listener_host"]
    assert topo.listener in values[f"roles_{host}"].strip("'").split()
    assert values[f"addr_{host}"] == topo.hosts[host][0]
    script = (ROOT / "deploy" / "two_hosts.sh").read_text()
    assert "deploy.topology --shell" in script and "7447" not in script
