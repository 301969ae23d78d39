"""Speed and memory of `teleop sim` (lockstep, simulated clock), per shipped scenario.

Runs each scenario in its own process through the real CLI, in one process and split
in two, and prints, per scenario and mode: the real-time factor of the loop (simulated
seconds per wall second, start-up and output writing excluded and reported apart), the
cost of a tick, and the peak resident memory of the whole run. Then the Pinocchio floor
of a tick (the Pinocchio calls a tick needs, timed alone) and each tick against it.
Nothing is asserted: these are measurements.

    .venv/bin/python benchmarks/lockstep.py [--scenario paper-td0 ...] [--repeat 3]
        [--one-process | --split]
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from _bench import ROOT, read_json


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
    metrics = read_json(out / "metrics.json")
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


def _per_tick_us(fn, n: int, repeat: int = 5) -> float:
    """Best of ``repeat`` timings of ``n`` calls of ``fn``, in us a call."""
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, (time.perf_counter() - t0) / n)
    return best * 1e6


def pinocchio_floor_us(n: int = 20_000) -> dict[str, float]:
    """The Pinocchio calls of a tick timed alone, on the stations' models (us a tick).

    ``slave`` and ``master``: the floor of the issue ("a tick near its floor"): per
    station its forward kinematics (frame Jacobian and placement), the Jacobian's time
    variation, its model terms (slave: M, C, g; master: RNEA) and the ABA that integrates
    its plant. ``plants_fk``: the simulated plants' own tool kinematics (their contact
    and hand forces need it at each new state), one frame Jacobian and placement per arm.
    ``tick``: the calls one lockstep tick makes today, which is less than the floor plus
    the plants' kinematics: each station takes its plant's kinematics at the same joint
    angles from a memo (``common.arm.ArmWorkspace.forward_rows``) and the slave reads Jd
    from its Coriolis pass. No Python arithmetic and no conversions are timed: the
    floor under any implementation that keeps the stations in Python on these bindings.
    """
    groups = _floor_calls()
    out = {name: _per_tick_us(fn, n) for name, fn in groups.items()}
    out["floor"] = out["slave"] + out["master"]
    return out


def _floor_setup() -> tuple:
    """Pinocchio, the slave's and the master's ``(model, data, tool frame)`` and a joint
    state ``(q, qd, tau)`` for :func:`pinocchio_floor_us`."""
    import numpy as np
    import pinocchio as pin

    from common.arm import ArmWorkspace
    from master_station.phantom import PHANTOM_PREMIUM_1_0
    from slave_station.catalyst import CATALYST_5

    s, m = ArmWorkspace(CATALYST_5), ArmWorkspace(PHANTOM_PREMIUM_1_0)
    state = np.array([0.2, -0.8, 1.8]), np.array([0.1, -0.2, 0.3]), np.ones(3)
    return pin, (s.model, s.data, s.tool), (m.model, m.data, m.tool), state


def _floor_calls() -> dict[str, Callable[[], None]]:
    """The call groups of :func:`pinocchio_floor_us`, each a function of no argument."""
    pin, (sm, sd, st), (mm, md, mt), (q, qd, tau) = _floor_setup()
    lwa = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
    fj, fp = pin.computeFrameJacobian, pin.updateFramePlacement
    jtv, fjtv = pin.computeJointJacobiansTimeVariation, pin.getFrameJacobianTimeVariation
    crba, cor, grav, rnea, aba = (
        pin.crba,
        pin.computeCoriolisMatrix,
        pin.computeGeneralizedGravity,
        pin.rnea,
        pin.aba,
    )

    def slave() -> None:
        fj(sm, sd, q, st, lwa)
        fp(sm, sd, st)
        jtv(sm, sd, q, qd)
        fjtv(sm, sd, st, lwa)
        crba(sm, sd, q)
        cor(sm, sd, q, qd)
        grav(sm, sd, q)
        aba(sm, sd, q, qd, tau)

    def master() -> None:
        fj(mm, md, q, mt, lwa)
        fp(mm, md, mt)
        jtv(mm, md, q, qd)
        fjtv(mm, md, mt, lwa)
        rnea(mm, md, q, qd, tau)
        aba(mm, md, q, qd, tau)

    def plants_fk() -> None:
        fj(sm, sd, q, st, lwa)
        fp(sm, sd, st)
        fj(mm, md, q, mt, lwa)
        fp(mm, md, mt)

    def tick() -> None:
        fj(sm, sd, q, st, lwa)  # slave plant: its kinematics, then ABA
        fp(sm, sd, st)
        aba(sm, sd, q, qd, tau)
        cor(sm, sd, q, qd)  # slave station: C and, from the same pass, Jd
        fjtv(sm, sd, st, lwa)
        crba(sm, sd, q)
        grav(sm, sd, q)
        fj(mm, md, q, mt, lwa)  # master plant
        fp(mm, md, mt)
        aba(mm, md, q, qd, tau)
        jtv(mm, md, q, qd)  # master station
        fjtv(mm, md, mt, lwa)
        rnea(mm, md, q, qd, tau)

    return {"slave": slave, "master": master, "plants_fk": plants_fk, "tick": tick}


def run_table(
    scenarios: list[str], modes: list[str], repeat: int, floors: list[dict[str, float]]
) -> dict[tuple[str, str], float]:
    """The runs' table, a row per scenario and mode (the runs' medians); the best tick
    of each (us). A floor timing is added to ``floors`` after each row's runs."""
    print(
        f"{'scenario':<12} {'mode':<6} {'sim s':>6} {'RT factor (median, min-max)':>30} "
        f"{'us/tick':>8} {'start-up s':>10} {'total s':>8} {'peak PSS MB':>11} {'RSS main':>8} "
        f"{'processes':>9}"
    )
    ticks: dict[tuple[str, str], float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for scenario in scenarios:
            for mode in modes:
                runs = [
                    run_once(scenario, Path(tmp) / f"{scenario}-{mode}-{i}", mode == "one")
                    for i in range(repeat)
                ]
                rtf = [r["realtime_factor"] for r in runs]
                ticks[scenario, mode] = min(r["cycle_us"] for r in runs)
                print(
                    f"{scenario:<12} {mode:<6} {runs[0]['duration_s']:>6.0f} "
                    f"{statistics.median(rtf):>14.1f}x ({min(rtf):.1f}-{max(rtf):.1f}x)      "
                    f"{statistics.median(r['cycle_us'] for r in runs):>8.1f} "
                    f"{statistics.median(r['startup_s'] for r in runs):>10.2f} "
                    f"{statistics.median(r['total_s'] for r in runs):>8.1f} "
                    f"{max(r['peak_pss_mb'] for r in runs):>11.0f} "
                    f"{max(r['peak_rss_main_mb'] for r in runs):>8.0f} {runs[0]['processes']:>9}"
                )
                floors.append(pinocchio_floor_us())
    print(
        "mode: one = both sides in one process (`sim --one-process`), split = two processes "
        "where the scenario allows (`processes` says). RT factor = simulated seconds per wall "
        "second of the loop (master + channel + slave ticks and per-cycle logging); us/tick "
        "= loop wall time per tick (median); total includes start-up, Parquet, recording, "
        "figures. Peak PSS: all processes of the run, shared pages split between them."
    )
    return ticks


def print_floor(floors: list[dict[str, float]]) -> dict[str, float]:
    """The Pinocchio floor, the best of its timings per group; returned too."""
    f = {key: min(fl[key] for fl in floors) for key in floors[0]}
    f["floor"] = f["slave"] + f["master"]
    print(
        f"\nPinocchio floor, timed alone (us a tick, best of {len(floors)} timings spread over "
        f"the runs): slave {f['slave']:.1f} (forward, "
        f"jacobian_dot, M, C, g, ABA) + master {f['master']:.1f} (forward, jacobian_dot, RNEA, "
        f"ABA) = {f['floor']:.1f}; the plants' tool kinematics {f['plants_fk']:.1f} more; the "
        f"calls a tick makes today {f['tick']:.1f} (at most {1000.0 / f['floor']:.0f}x real "
        f"time with every line of Python around the floor free)."
    )
    return f


def print_against_floor(
    scenarios: list[str], ticks: dict[tuple[str, str], float], f: dict[str, float]
) -> None:
    """Each scenario's best ticks, one process and split, against the floor ``f``."""
    print(
        "Ticks against the floor, each the best of its runs (as the floor is the best of its "
        "timings; a shared machine only ever adds):"
    )
    print(
        f"{'scenario':<12} {'one us':>8} {'one/floor':>10} {'split us':>9} {'split/floor':>12} "
        f"{'split/one':>10}"
    )
    for scenario in scenarios:
        one, split = ticks.get((scenario, "one")), ticks.get((scenario, "split"))
        cells = [
            f"{one:>8.1f} {one / f['floor']:>9.1f}x" if one else f"{'-':>8} {'-':>10}",
            f"{split:>9.1f} {split / f['floor']:>11.1f}x" if split else f"{'-':>9} {'-':>12}",
            f"{split / one:>10.2f}" if one and split else f"{'-':>10}",
        ]
        print(f"{scenario:<12} " + " ".join(cells))


def main() -> None:
    """Measure and print."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", nargs="*", default=["paper-td0", "paper-td1"])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument(
        "--one-process", action="store_true", help="one-process runs only (`sim --one-process`)"
    )
    parser.add_argument(
        "--split", action="store_true", help="split runs only (two processes, where allowed)"
    )
    args = parser.parse_args()
    modes = [m for m, on in (("one", not args.split), ("split", not args.one_process)) if on]
    # The floor is timed before the runs and after each group of them, and the best of
    # these kept: on a shared machine either figure only ever grows with the load.
    floors = [pinocchio_floor_us()]
    ticks = run_table(args.scenario, modes, args.repeat, floors)
    print_against_floor(args.scenario, ticks, print_floor(floors))


if __name__ == "__main__":
    main()
