"""Two hosts: master in one network namespace, channel and slave in another, over veth.

Needs root and iproute2 (skipped otherwise). The addresses live only inside the
namespaces this test creates and removes.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import pyarrow.parquet as pq
import pytest

ROOT = Path(__file__).resolve().parents[1]

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(os.geteuid() != 0 or shutil.which("ip") is None, reason="needs root + ip"),
]


def _netns_available() -> bool:
    probe = f"teleop-probe-{os.getpid()}"
    ok = subprocess.run(["ip", "netns", "add", probe], capture_output=True).returncode == 0
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return ok


def test_master_and_slave_on_two_hosts(tmp_path: Path) -> None:
    if not _netns_available():
        pytest.skip("ip netns not permitted here")
    proc = subprocess.run(
        ["bash", str(ROOT / "deploy" / "two_hosts.sh"), "3", str(tmp_path)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=90,
        env={**os.environ, "PATH": f"{Path(os.sys.executable).parent}:{os.environ['PATH']}"},
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    for role in ("master", "slave"):
        info = json.loads((tmp_path / f"{role}.json").read_text())
        timing = info["timing"]
        # Every cycle logged, and the loop ran to its last grid point of the 3 s run.
        assert pq.read_metadata(tmp_path / f"{role}.parquet").num_rows == info["cycles"] > 0
        assert timing["first_index"] + info["cycles"] + timing["skipped"] >= 3000
    channel = json.loads((tmp_path / "channel.json").read_text())
    m2s = channel["link"]["m2s"]
    assert m2s["relayed"] > 0 and m2s["rejected"] == 0
    # The configured 50 ms is never undercut (its median is a benchmark figure).
    assert m2s["measured_delay_ms"]["min"] >= 50.0 - 1e-6
    # The slave really followed the master across the namespaces.
    slave = pq.read_table(tmp_path / "slave.parquet").to_pydict()
    assert max(slave["engaged"]) == 1.0
