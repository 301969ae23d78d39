"""What every benchmark shares: the project on ``sys.path``, running ``teleop``, metrics.

A benchmark is a script (``.venv/bin/python benchmarks/NAME.py``): its own directory is
on ``sys.path``, so ``import _bench`` finds this module, which puts the project root
before it so that ``common``, ``deploy``, ... import from this checkout.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from argparse import ArgumentParser
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def teleop(
    *args: str, tree: Path = ROOT, prefix: tuple[str, ...] = ()
) -> subprocess.CompletedProcess:
    """``teleop ARGS`` from the checkout ``tree`` (its own modules, this interpreter),
    under ``prefix`` (e.g. ``taskset -c 0``); exits with its stderr's tail if it fails."""
    proc = subprocess.run(
        [*prefix, sys.executable, "-m", "deploy.cli", *args],
        cwd=tree,
        capture_output=True,
        text=True,
    )
    if proc.returncode != 0:
        raise SystemExit(
            f"{tree}: teleop {' '.join(args)} failed ({proc.returncode}):\n{proc.stderr[-2000:]}"
        )
    return proc


def teleop_run(
    *args: str, out: Path, tree: Path = ROOT, prefix: tuple[str, ...] = ()
) -> tuple[dict[str, Any], subprocess.CompletedProcess, float]:
    """``teleop ARGS --out OUT`` (sim or demo): its ``metrics.json``, the finished
    process (stdout, stderr) and its wall time (s)."""
    t0 = time.perf_counter()
    proc = teleop(*args, "--out", str(out), tree=tree, prefix=prefix)
    wall_s = time.perf_counter() - t0
    return read_json(out / "metrics.json"), proc, wall_s


def add_fifo_option(parser: ArgumentParser, flag: str, default: int | None, whose: str) -> None:
    """The option ``flag``: the SCHED_FIFO priority of ``whose`` (its help text)."""
    parser.add_argument(flag, type=int, default=default, help=f"SCHED_FIFO priority of {whose}")


def read_json(path: Path) -> dict[str, Any]:
    """A JSON file a run wrote."""
    return json.loads(Path(path).read_text())


def run_metrics(config: Any, master: dict, slave: dict, **options: Any) -> dict[str, Any]:
    """The metrics of a pair of tables (:func:`deploy.analysis.metrics.compute_metrics`)
    with ``config``'s force scale and contact plane; ``options``: its other arguments."""
    from deploy.analysis.metrics import compute_metrics

    return compute_metrics(
        master,
        slave,
        force_scale=config.master.force_scale,
        plane_z_m=config.environment.plane_z_m,
        **options,
    )
