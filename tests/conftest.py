"""Shared fixtures: lockstep runs of the shipped scenarios through the real CLI, once each."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def run_cli(
    *args: str, cwd: Path | None = None, timeout: float = 900
) -> subprocess.CompletedProcess:
    """Run ``teleop ARGS`` as a separate process, exactly as a user would."""
    return subprocess.run(
        [sys.executable, "-m", "deploy.cli", *args],
        cwd=cwd or ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@pytest.fixture(scope="session")
def paper_runs(tmp_path_factory) -> dict[str, Path]:
    """Run directories of ``teleop sim`` on paper-td0 and paper-td1 (full length)."""
    out = {}
    base = tmp_path_factory.mktemp("runs")
    for name in ("paper-td0", "paper-td1"):
        run_dir = base / name
        proc = run_cli("sim", "--scenario", name, "--out", str(run_dir))
        assert proc.returncode == 0, proc.stderr[-3000:]
        out[name] = run_dir
    return out


def read_metrics(run_dir: Path) -> dict:
    """metrics.json of a run directory."""
    return json.loads((run_dir / "metrics.json").read_text())


def station_json(work: Path, role: str) -> Path:
    """A real-time process's ``ROLE.json``: in its work directory or a run's processes/."""
    for path in (work / f"{role}.json", work / "processes" / f"{role}.json"):
        if path.exists():
            return path
    raise AssertionError(f"no {role}.json under {work}")


def check_station_run(
    work: Path, role: str, duration_s: float | None = None, period_ns: int = 1_000_000
) -> dict:
    """Every cycle run is in the station's Parquet file, on the grid; with ``duration_s``,
    the loop reached its last grid point: the cycles run, the grid points skipped after
    overruns and those before a late join add up to the run, whatever stalls the VM had.
    Returns the station's json.
    """
    from deploy.run.tables import read_table

    info = json.loads(station_json(work, role).read_text())
    t = np.asarray(read_table(work / f"{role}.parquet")["t"])
    timing = info["timing"]
    assert len(t) == info["cycles"] > 0
    assert np.all(np.diff(t) > 0)
    assert round(t[0] * 1e9 / period_ns) == timing["first_index"]
    if duration_s is not None:
        n_cycles = round(duration_s * 1e9 / period_ns)
        assert timing["first_index"] + info["cycles"] + timing["skipped"] >= n_cycles
    return info


def check_follows_master(slave: dict, master: dict, kp: float) -> int:
    """The slave's reference is k_p times the master sample it names (bit for bit) on
    every ENGAGED tick, but for the blend that re-engages after a HOLD (a peer quiet for
    the timeout, as a stalled VM can make it in real time; common.safety): from the first
    engagement on, and in each later engaged stretch from the end of its blend on.
    Returns the ticks checked.
    """
    mode, rx = np.asarray(slave["mode"]), np.asarray(slave["rx_seq"]).astype(np.int64)
    on = (mode == 0) & (rx >= 0)
    equal = np.zeros(len(mode), dtype=bool)
    equal[on] = np.all(
        [slave[f"x_ref_{a}"][on] == kp * master[f"x_m_{a}"][rx[on]] for a in "xyz"], axis=0
    )
    edges = np.flatnonzero(np.diff(np.concatenate(([0], on.astype(np.int8), [0]))))
    checked = 0
    for n, (start, end) in enumerate(zip(edges[::2], edges[1::2], strict=True)):
        hits = np.flatnonzero(equal[start:end])
        if n == 0:  # the first engagement has no blend
            assert hits.size and hits[0] == 0, "the first engagement does not follow"
        if hits.size:
            assert equal[start + hits[0] : end].all(), f"left the master's reference at {start}"
            checked += end - start - hits[0]
    assert checked > 0
    return checked
