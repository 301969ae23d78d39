"""Speed and memory of `teleop sim` (lockstep, simulated clock), per shipped scenario.

Runs each scenario in its own process through the real CLI and prints, per scenario:
the real-time factor of the loop (simulated seconds per wall second, start-up and
output writing excluded and reported apart), the per-cycle cost, and the peak resident
memory of the whole process. Nothing is asserted: these are measurements.

    .venv/bin/python benchmarks/lockstep.py [--scenario paper-td0 ...] [--repeat 3]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _pss_mb(pid: int) -> float:
    """Proportional set size (MB) of ``pid`` and its descendants.

    Shared pages are split between the processes that map them, so the sum is the
    memory the run really holds.
    """
    total_kb = 0
    stack = [pid]
    while stack:
        p = stack.pop()
        try:
            for line in Path(f"/proc/{p}/smaps_rollup").read_text().splitlines():
                if line.startswith("Pss:"):
                    total_kb += int(line.split()[1])
                    break
            stack += [int(c) for c in Path(f"/proc/{p}/task/{p}/children").read_text().split()]
        except (OSError, ValueError):  # gone meanwhile
            continue
    return total_kb / 1024.0


def run_once(scenario: str, out: Path, one_process: bool = False) -> dict:
    """One `teleop sim` in a child process; its metrics, wall time and peak memory.

    Peak memory: the largest proportional set size of the process and its children,
    sampled every 100 ms (the master side of a split run is a second process), and the
    kernel's peak resident set of the main process alone.
    """
    t0 = time.perf_counter()
    extra = ["--one-process"] if one_process else []
    cmd = [sys.executable, "-m", "deploy.cli", "sim", "--scenario", scenario, "--out", str(out)]
    with tempfile.TemporaryFile() as err:
        proc = subprocess.Popen([*cmd, *extra], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=err)
        peak_pss = 0.0
        while True:
            pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                break
            peak_pss = max(peak_pss, _pss_mb(proc.pid))
            time.sleep(0.1)
        proc.returncode = os.waitstatus_to_exitcode(status)
        total_s = time.perf_counter() - t0
        if proc.returncode != 0:
            err.seek(0)
            raise SystemExit(f"{scenario} failed:\n{err.read().decode()[-2000:]}")
    metrics = json.loads((out / "metrics.json").read_text())
    return {
        "realtime_factor": metrics["realtime_factor"],
        "loop_s": metrics["wall_s"],
        "startup_s": metrics["startup_s"],
        "total_s": total_s,
        "cycle_us": metrics["wall_s"] / metrics["cycles"]["master"] * 1e6,
        "peak_pss_mb": peak_pss,
        "peak_rss_main_mb": usage.ru_maxrss / 1024.0,
        "processes": metrics.get("processes", 1),
        "duration_s": metrics["duration_s"],
    }


def pinocchio_floor_us(n: int = 20_000) -> float:
    """Time of the Pinocchio calls one lockstep cycle makes, alone (us a cycle).

    The same calls on the same models as the stations and plants: per arm, the plant's
    aba and tool kinematics and the station's kinematics and Jacobian derivative; then
    the slave law's crba, Coriolis and gravity and the master law's rnea. No Python
    arithmetic, no conversions: the floor under any implementation that keeps the
    stations in Python on Pinocchio's bindings.
    """
    import numpy as np
    import pinocchio as pin

    from common.arm import ArmWorkspace
    from master_station.phantom import PHANTOM_PREMIUM_1_0
    from slave_station.catalyst import CATALYST_5

    lwa = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
    q, qd, tau = np.array([0.2, -0.8, 1.8]), np.array([0.1, -0.2, 0.3]), np.ones(3)
    arms = [(ArmWorkspace(p), ArmWorkspace(p)) for p in (CATALYST_5, PHANTOM_PREMIUM_1_0)]

    def one_cycle() -> None:
        for k, (plant, station) in enumerate(arms):
            for a in (plant, station):
                pin.computeFrameJacobian(a.model, a.data, q, a.tool, lwa)
                pin.updateFramePlacement(a.model, a.data, a.tool)
            pin.aba(plant.model, plant.data, q, qd, tau)
            m, d = station.model, station.data
            pin.computeJointJacobiansTimeVariation(m, d, q, qd)
            pin.getFrameJacobianTimeVariation(m, d, station.tool, lwa)
            if k == 0:
                pin.crba(m, d, q)
                pin.computeCoriolisMatrix(m, d, q, qd)
                pin.computeGeneralizedGravity(m, d, q)
            else:
                pin.rnea(m, d, q, qd, tau)

    t0 = time.perf_counter()
    for _ in range(n):
        one_cycle()
    return (time.perf_counter() - t0) / n * 1e6


def main() -> None:
    """Measure and print."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", nargs="*", default=["paper-td0", "paper-td1"])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument(
        "--one-process", action="store_true", help="both sides in one process (`sim --one-process`)"
    )
    args = parser.parse_args()
    print(
        f"{'scenario':<12} {'sim s':>6} {'RT factor (median, min-max)':>30} {'us/cycle':>9} "
        f"{'start-up s':>10} {'total s':>8} {'peak PSS MB':>11} {'RSS main':>8} {'processes':>9}"
    )
    with tempfile.TemporaryDirectory() as tmp:
        for scenario in args.scenario:
            runs = [run_once(scenario, Path(tmp) / f"{scenario}-{i}", args.one_process)
                    for i in range(args.repeat)]  # fmt: skip
            rtf = [r["realtime_factor"] for r in runs]
            print(
                f"{scenario:<12} {runs[0]['duration_s']:>6.0f} "
                f"{statistics.median(rtf):>14.1f}x ({min(rtf):.1f}-{max(rtf):.1f}x)      "
                f"{statistics.median(r['cycle_us'] for r in runs):>9.0f} "
                f"{statistics.median(r['startup_s'] for r in runs):>10.2f} "
                f"{statistics.median(r['total_s'] for r in runs):>8.1f} "
                f"{max(r['peak_pss_mb'] for r in runs):>11.0f} "
                f"{max(r['peak_rss_main_mb'] for r in runs):>8.0f} {runs[0]['processes']:>9}"
            )
    print(
        "RT factor = simulated seconds per wall second of the loop (master + channel + slave "
        "ticks and per-cycle logging); total includes start-up, Parquet, recording, figures. "
        "Peak PSS: all processes of the run, shared pages split between them."
    )
    floor = pinocchio_floor_us()
    print(
        f"Pinocchio calls of one cycle, alone: {floor:.0f} us, i.e. at most "
        f"{1000.0 / floor:.0f}x real time with every line of Python around them free."
    )


if __name__ == "__main__":
    main()
