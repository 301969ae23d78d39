"""How long a long run's run directory takes to write (issue 25, "long runs stay usable").

Takes a real-time run directory (``teleop demo --out RUN``), repeats its master and
slave tables end to end (``t`` shifted) to ``--minutes`` of rows, and times
:func:`deploy.run.rundir.write_run_dir` on them, stage by stage (tables, metrics,
recording.rrd, figures). The delivery audit of the demo's gather is not included (it
needs the channel's logs to match the tiled rows). E.g.::

    taskset -c 1 nice -n 10 .venv/bin/python benchmarks/long_run_outputs.py RUN --minutes 10
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from common.config import load_toml
from deploy.run.parts import read_log
from deploy.run.rundir import write_run_dir


def tiled(table: dict[str, np.ndarray], rows: int, period_s: float) -> dict[str, np.ndarray]:
    """``table`` repeated to ``rows`` rows, its time columns continuing."""
    n = len(table["t"])
    reps = -(-rows // n)
    out = {c: np.tile(v, reps)[:rows] for c, v in table.items()}
    shift = np.repeat(np.arange(reps) * n * period_s, n)[:rows]
    for c in ("t", "t_send_s"):
        if c in out:
            out[c] = out[c] + shift
    return out


def main() -> None:
    """Tile, write, print the stages' wall seconds."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--no-figures", action="store_true")
    args = parser.parse_args()
    config = load_toml(args.run / "config.toml")
    rows = round(args.minutes * 60 / config.period_s)
    master = tiled(read_log(args.run / "processes", "master.parquet"), rows, config.period_s)
    slave = tiled(read_log(args.run / "processes", "slave.parquet"), rows, config.period_s)
    metrics = {k: v for k, v in json.loads((args.run / "metrics.json").read_text()).items()}
    timings: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        write_run_dir(
            Path(tmp) / "run",
            config,
            master,
            slave,
            metrics,
            figures=not args.no_figures,
            timings=timings,
        )
        total = time.perf_counter() - t0
    stages = ", ".join(f"{k} {v:.1f} s" for k, v in timings.items())
    print(f"{args.minutes:g} min ({rows} rows a station): {total:.1f} s in all: {stages}")


if __name__ == "__main__":
    main()
