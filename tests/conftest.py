"""Shared fixtures: lockstep runs of the shipped scenarios through the real CLI, once each."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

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
