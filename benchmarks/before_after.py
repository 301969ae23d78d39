"""The checkout against an earlier commit, on the same machine in one run, interleaved.

For each of ``--repeat`` rounds, in alternating order: a lockstep ``teleop sim`` (the
real-time factor of its loop) and a real-time ``teleop demo`` without live telemetry
(each station's loop period p99 and step time p99). The earlier commit runs from a
temporary ``git worktree`` with this checkout's interpreter. Prints medians and the
ratio after / before; asserts nothing.

Wall-clock figures on a shared 2-core VM vary by +-5 % from run to run; with
``--instructions`` (needs valgrind) the CPU work of one lockstep tick is also counted:
instructions of a 1 s one-process run minus those of a 2-tick run, over 998 ticks, which
repeats within 0.2 % whatever else the machine does.

    .venv/bin/python benchmarks/before_after.py REV [--repeat 3] [--demo-s 20] [--instructions]
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from _bench import ROOT, teleop_run


def measure(tree: Path, out: Path, scenario: str, demo_s: float) -> dict[str, float]:
    """One lockstep run and one real-time demo from ``tree``: the figures compared."""
    sim, _, _ = teleop_run(
        "sim", "--scenario", scenario, "--no-figures", out=out / "sim", tree=tree
    )
    demo, _, _ = teleop_run(
        "demo",
        "--scenario",
        scenario,
        "--duration",
        str(demo_s),
        "--no-figures",
        out=out / "demo",
        tree=tree,
    )
    got = {"lockstep RT factor": sim["realtime_factor"]}
    for role in ("master", "slave"):
        timing = demo["timing"][role]
        got[f"{role} period p99 ms"] = timing["period_ms"]["p99"]
        got[f"{role} step p99 us"] = timing["step_us"]["p99"]
    return got


_TICKS = """
import sys
from common.config import replace_path
from deploy.lockstep import run_lockstep
from deploy.scenarios import resolve
run_lockstep(replace_path(resolve(sys.argv[1]), "duration_s", float(sys.argv[2])), split=False)
"""


def instructions_per_tick(tree: Path, scenario: str) -> float:
    """Instructions of one one-process lockstep tick from ``tree`` (valgrind callgrind)."""

    def count(duration_s: float) -> int:
        with tempfile.TemporaryDirectory() as tmp:
            proc = subprocess.run(
                [
                    "valgrind",
                    "--tool=callgrind",
                    f"--callgrind-out-file={tmp}/cg.out",
                    sys.executable,
                    "-c",
                    _TICKS,
                    scenario,
                    str(duration_s),
                ],
                cwd=tree,
                capture_output=True,
                text=True,
                check=True,
                env={**os.environ, "PYTHONHASHSEED": "0"},
            )
        return int(re.search(r"Collected : (\d+)", proc.stderr).group(1))

    return (count(1.0) - count(0.002)) / 998


def main() -> int:
    """Interleave the two checkouts and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("rev", help="the earlier commit (e.g. a hash or HEAD~3)")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--scenario", default="paper-td0")
    parser.add_argument("--demo-s", type=float, default=20.0, help="real-time demo length, s")
    parser.add_argument(
        "--instructions",
        action="store_true",
        help="also count the instructions of a lockstep tick (valgrind)",
    )
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="teleop-before-after-") as tmp:
        before = Path(tmp) / "before"
        subprocess.run(
            ["git", "worktree", "add", "--detach", str(before), args.rev],
            cwd=ROOT,
            check=True,
            capture_output=True,
        )
        try:
            runs: dict[str, list[dict[str, float]]] = {"before": [], "after": []}
            for i in range(args.repeat):
                order = [("before", before), ("after", ROOT)]
                for name, tree in order if i % 2 == 0 else order[::-1]:
                    out = Path(tmp) / f"{name}-{i}"
                    got = measure(tree, out, args.scenario, args.demo_s)
                    if args.instructions:
                        got["lockstep instructions/tick"] = instructions_per_tick(
                            tree, args.scenario
                        )
                    runs[name].append(got)
                    print(f"round {i + 1}/{args.repeat} {name}: {runs[name][-1]}", flush=True)
        finally:
            subprocess.run(
                ["git", "worktree", "remove", "--force", str(before)], cwd=ROOT, capture_output=True
            )
    print(
        f"\n{args.scenario}, {args.repeat} rounds interleaved, medians "
        f"(before = {args.rev}, after = this checkout)"
    )
    print(f"{'':26} {'before':>10} {'after':>10} {'after/before':>13}")
    for key in runs["before"][0]:
        b = statistics.median(r[key] for r in runs["before"])
        a = statistics.median(r[key] for r in runs["after"])
        print(f"{key:26} {b:10.3f} {a:10.3f} {a / b:13.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
