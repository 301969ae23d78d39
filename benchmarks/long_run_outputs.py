"""How long a long run's run directory takes to write, and in how much memory (issue 25).

Takes a real-time run directory (``teleop demo --out RUN``) and repeats its processes'
logs end to end (master, slave and both channel logs; times and seqs shifted, in parts
of ``LOG_PART_S``) to each ``--minutes``, on disk. Then, in a fresh process each, writes
the run directory from them as ``teleop demo`` does at its end
(:func:`deploy.realtime.write_outputs`: the delivery audit, metrics, tables, recording,
figures) and prints its wall time and peak RSS. Memory bounded by a part, not by the run,
reads as a peak ratio near 1 between the lengths. E.g.::

    .venv/bin/python benchmarks/long_run_outputs.py RUN --minutes 10 60 180

(A tiled run's seams break the playout rule where one copy meets the next: its audit
names violations, which are not the point here.)
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import _bench  # noqa: F401 - the project on sys.path
from common.config import load_toml
from deploy.run.parts import LOG_PART_S, log_rows, part_path, read_log
from deploy.run.tables import write_table

LOGS = {  # log: the columns holding seqs of the sender of that direction (into shifts)
    "master.parquet": ("slave.parquet", ("rx_seq", "rx_newest_seq")),
    "slave.parquet": ("master.parquet", ("rx_seq", "rx_newest_seq")),
    "channel_m2s.parquet": ("master.parquet", ("seq",)),
    "channel_s2m.parquet": ("slave.parquet", ("seq",)),
}
TIME_COLUMNS = ("t", "t_in_s", "t_out_s")


def tile_logs(processes: Path, work: Path, minutes: float, period_s: float) -> int:
    """The logs of ``processes`` repeated to ``minutes`` of master rows into ``work``,
    in parts; returns the repeats."""
    base = {name: read_log(processes, name) for name in LOGS}
    rows = {name: len(next(iter(t.values()))) for name, t in base.items()}
    t = base["master.parquet"]["t"]
    span = float(t[-1] - t[0] + period_s)
    reps = max(1, -(-round(minutes * 60 / period_s) // rows["master.parquet"]))
    part = round(LOG_PART_S / period_s)
    for name, table in base.items():
        sender, seq_columns = LOGS[name]
        n, total = rows[name], reps * rows[name]
        for k, a in enumerate(range(0, total, part)):
            i = np.arange(a, min(a + part, total))
            rep, row = i // n, i % n
            chunk = {c: v[row] for c, v in table.items()}
            for c in TIME_COLUMNS:
                if c in chunk:
                    chunk[c] = chunk[c] + rep * span
            for c in seq_columns:
                chunk[c] = np.where(chunk[c] >= 0, chunk[c] + rep * rows[sender], chunk[c])
            write_table(part_path(work / name, k) if total > part else work / name, chunk)
    for f in processes.glob("*.json"):
        shutil.copy2(f, work / f.name)
    return reps


def write_child(run: Path, work: Path, out: Path, figures: bool) -> None:
    """In this process: the run directory from ``work``; prints wall s and peak RSS."""
    from deploy.realtime import write_outputs

    config = load_toml(run / "config.toml")
    t0 = time.perf_counter()
    write_outputs(out, config, work, figures)
    wall = time.perf_counter() - t0
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    helpers = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    print(json.dumps({"wall_s": wall, "peak_rss_mb": own, "figure_helper_peak_mb": helpers}))


def main() -> None:
    """Tile each length, write it in a fresh process, print the table and the ratios."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--minutes", type=float, nargs="+", default=[10.0, 60.0])
    parser.add_argument("--no-figures", action="store_true")
    parser.add_argument("--child", nargs=2, type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        write_child(args.run, *args.child, figures=not args.no_figures)
        return
    config = load_toml(args.run / "config.toml")
    print(f"{'minutes':>8} {'rows a station':>15} {'wall s':>8} {'peak RSS MB':>12} "
          f"{'helpers MB':>11} {'peak ratio':>11}")  # fmt: skip
    first = None
    for minutes in args.minutes:
        with tempfile.TemporaryDirectory(dir=args.run.parent) as tmp:
            work, out = Path(tmp) / "run.processes", Path(tmp) / "run"
            work.mkdir()
            tile_logs(args.run / "processes", work, minutes, config.period_s)
            rows = log_rows(work, "master.parquet")
            cmd = [sys.executable, __file__, str(args.run), "--child", str(work), str(out)]
            cmd += ["--no-figures"] if args.no_figures else []
            got = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout)
        first = first or got["peak_rss_mb"]
        print(
            f"{minutes:8g} {rows:15d} {got['wall_s']:8.1f} {got['peak_rss_mb']:12.0f} "
            f"{got['figure_helper_peak_mb']:11.0f} {got['peak_rss_mb'] / first:11.2f}",
            flush=True,
        )


if __name__ == "__main__":
    main()
