"""Overload benchmark: the demo unloaded, pinned to one core, beside one and two CPU hogs.

For each case, from the run's own files: the age of the peer sample in force on ENGAGED
ticks (p50/p99/max, and p99 over the first and the last quarter of the run: it must not
grow), the share of ticks in HOLD, the contact force (mean and peak) against lockstep's
over the same plan, each process's step p99 and CPU, what was dropped as late (channel /
station) and whether the run said it was overloaded. Measures; asserts nothing.

    .venv/bin/python benchmarks/overload.py [--duration 20] [--cases unloaded,pinned,...]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from _bench import teleop_run

CASES = ("unloaded", "pinned", "one-hog", "two-hogs")
HOG = "import time\nend = time.monotonic() + 3600\nwhile time.monotonic() < end: pass\n"


def run_demo(out: Path, duration_s: float, case: str) -> dict:
    """One ``teleop demo`` of ``case``; its metrics.json (figures skipped)."""
    prefix = ("taskset", "-c", "0") if case == "pinned" else ()
    n_hogs = {"one-hog": 1, "two-hogs": 2}.get(case, 0)
    cpus = sorted(os.sched_getaffinity(0))
    hogs = [
        subprocess.Popen(["taskset", "-c", str(cpus[i % len(cpus)]), sys.executable, "-c", HOG])
        for i in range(n_hogs)
    ]
    try:
        metrics, _, _ = teleop_run(
            "demo", "--duration", f"{duration_s:g}", "--no-figures", out=out, prefix=prefix
        )
    finally:
        for h in hogs:
            h.kill()
            h.wait()
    return metrics


def lockstep(out: Path, duration_s: float) -> dict:
    """``teleop sim`` of the same plan and length: the reference contact force."""
    return teleop_run("sim", "--duration", f"{duration_s:g}", "--no-figures", out=out)[0]


def peak_force_n(run_dir: Path) -> float:
    """The largest contact force of the slave's log."""
    from deploy.run.tables import read_table

    return float(np.abs(read_table(run_dir / "slave.parquet")["f_e_z"]).max())


def age_quarters_ms(run_dir: Path) -> tuple[float, float]:
    """Sample age p99 (ms) on the slave's ENGAGED ticks, first and last quarter."""
    from deploy.run.tables import read_table

    s = read_table(run_dir / "slave.parquet")
    engaged, age = np.asarray(s["mode"]) == 0, np.asarray(s["rx_delay_s"]) * 1e3
    q = len(age) // 4
    parts = [age[:q][engaged[:q]], age[-q:][engaged[-q:]]]
    p99 = [float(np.percentile(p[np.isfinite(p)], 99)) if p.size else float("nan") for p in parts]
    return p99[0], p99[1]


def fmt(x: object, spec: str = ".2f") -> str:
    """A number, or '-'."""
    return "-" if not isinstance(x, int | float) else f"{x:{spec}}"


def report(case: str, m: dict, run_dir: Path, ref: dict, ref_peak: float) -> None:
    """The lines of one case."""
    safety, timing, link = m["safety"], m["timing"], m["link"]
    cycles = safety["slave"]["cycles"]
    hold = cycles["hold"] / max(1, sum(cycles.values()))
    first, last = age_quarters_ms(run_dir)
    mean, ref_mean = m["contact"]["mean_force_n"], ref["contact"]["mean_force_n"]
    print(f"{case}:")
    for role in ("slave", "master"):
        a = safety[role]["sample_age_engaged_ms"]
        print(
            f"  {role:7} sample age ms (ENGAGED) p50 {fmt(a['p50'])} p99 {fmt(a['p99'])} "
            f"max {fmt(a['max'])}"
        )
    print(
        f"  slave   age p99 first quarter {first:.2f} ms, last quarter {last:.2f} ms; "
        f"HOLD {100 * hold:.1f} % of ticks, FAULT {cycles['fault']}"
    )
    print(
        f"  contact mean {fmt(mean)} N (lockstep {fmt(ref_mean)}, ratio "
        f"{fmt(mean / ref_mean if mean and ref_mean else None)}), peak "
        f"{peak_force_n(run_dir):.2f} N (lockstep {ref_peak:.2f})"
    )
    for role in ("master", "slave", "channel"):
        t = timing[role]
        cpu = (t.get("cpu") or {}).get("core_share")
        print(
            f"  {role:7} step p99 {fmt(t['step_us']['p99'], '.0f')} us, CPU {fmt(cpu)} core, "
            f"{(t.get('overload') or {}).get('said') or 'kept up'}"
        )
    late = ", ".join(
        f"{d} {b.get('late', 0)} / {b.get('late_at_station', 0)}" for d, b in link.items()
    )
    print(
        f"  dropped as late (channel / station): {late}; overloaded: "
        f"{', '.join(m.get('overloaded') or {}) or 'none'}"
    )


def main() -> int:
    """Run the cases and print their figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=20.0, help="seconds per run")
    parser.add_argument(
        "--cases", default=",".join(CASES), help=f"comma-separated, of {', '.join(CASES)}"
    )
    args = parser.parse_args()
    cases = [c for c in args.cases.split(",") if c]
    unknown = sorted(set(cases) - set(CASES))
    if unknown:
        parser.error(f"unknown cases {unknown}; known: {', '.join(CASES)}")
    with tempfile.TemporaryDirectory(prefix="overload-") as tmp:
        ref_dir = Path(tmp) / "lockstep"
        ref = lockstep(ref_dir, args.duration)
        ref_peak = peak_force_n(ref_dir)
        print(
            f"paper-td0, {args.duration:g} s per run, {os.cpu_count()} CPUs; lockstep mean "
            f"contact {ref['contact']['mean_force_n']:.3f} N"
        )
        for case in cases:
            print(f"running {case} ...", file=sys.stderr, flush=True)
            out = Path(tmp) / case
            report(case, run_demo(out, args.duration, case), out, ref, ref_peak)
    return 0


if __name__ == "__main__":
    sys.exit(main())
