"""Total wall time of `teleop sim` against its loop time, and where the rest goes.

Runs `teleop sim` in a child process N times and prints, per run and as median
(min-max): the total wall time seen from outside, the loop time (``wall_s`` of
metrics.json), the lockstep start-up (``startup_s``), the ratio total / loop, and the
stages the child reports on its ``timings`` stderr line (setup before the loop, the
tables, metrics, recording and the wait for the figures). "other" is what no stage
covers: interpreter start-up, the CLI's imports and process exit. Nothing is asserted.

    .venv/bin/python benchmarks/sim_total.py [--scenario paper-td0] [--repeat 3]
        [--root DIR]  # another checkout, e.g. the code before a change
        [--baseline DIR]  # also that checkout, its runs alternating with --root's

On a shared machine, ``--baseline`` gives both checkouts the same background load.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
from pathlib import Path

from _bench import ROOT, teleop_run

COLUMNS = (
    "total",
    "loop",
    "startup",
    "ratio",
    "setup",
    "write",
    "tables",
    "metrics",
    "recording",
    "figures",
    "other",
)


def run_once(root: Path, scenario: str, out: Path, extra: list[str]) -> dict[str, float]:
    """One `teleop sim` in a child process: its times in seconds, by stage."""
    metrics, proc, total = teleop_run("sim", "--scenario", scenario, *extra, out=out, tree=root)
    row = {"total": total, "loop": metrics["wall_s"], "startup": metrics.get("startup_s")}
    row["ratio"] = total / row["loop"]
    for line in proc.stderr.splitlines():
        if line.startswith("wrote ") and line.endswith(" s"):  # "wrote DIR in 4.4 s"
            row["write"] = float(line.rsplit(" ", 2)[1])
        if line.startswith("timings "):  # absent from a checkout that predates it
            stages = json.loads(line.removeprefix("timings "))
            row.update({k.removesuffix("_s"): v for k, v in stages.items()})
            row["other"] = total - stages["setup_s"] - stages["loop_s"] - stages["write_s"]
    return row


def _fmt(values: list[float]) -> str:
    if not values:
        return "-"
    if len(values) == 1:
        return f"{values[0]:.3f}"
    return f"{statistics.median(values):.3f} ({min(values):.3f}-{max(values):.3f})"


def _table(rows: list[dict[str, float]], scenario: str, root: Path) -> None:
    """The median (min-max) of each stage over ``rows``, one line each."""
    print(
        f"\nteleop sim --scenario {scenario}, {root}, {len(rows)} runs, seconds, median (min-max):"
    )
    for key in COLUMNS:
        values = [r[key] for r in rows if r.get(key) is not None]
        if values:
            print(f"  {key:<10} {_fmt(values)}")


def main() -> None:
    """Run the benchmark and print its table (one per checkout)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="paper-td0")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--root", type=Path, default=ROOT, help="checkout to run (default: this)")
    parser.add_argument(
        "--baseline", type=Path, default=None, help="a second checkout, run alternately with --root"
    )
    parser.add_argument("--no-figures", action="store_true")
    args = parser.parse_args()
    extra = ["--no-figures"] if args.no_figures else []
    roots = [r.resolve() for r in ([args.baseline] if args.baseline else []) + [args.root]]
    rows: dict[Path, list[dict[str, float]]] = {r: [] for r in roots}
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.repeat):
            for root in roots:
                out = Path(tmp) / f"run{i}-{roots.index(root)}"
                row = run_once(root, args.scenario, out, extra)
                rows[root].append(row)
                name = f" {root}" if len(roots) > 1 else ""
                print(
                    f"run {i + 1}{name}: "
                    + ", ".join(f"{k} {v:.3f}" for k, v in row.items() if v is not None)
                )
    for root in roots:
        _table(rows[root], args.scenario, root)


if __name__ == "__main__":
    main()
