"""Discretisations and gains of the Levant differentiator, compared in the run metrics.

Runs the paper-td0 scenario in lockstep with each variant on both stations and prints
the metrics the differentiator shapes: velocity estimation error, free-motion tracking,
the sliding variable I_q, and the high-frequency content ("chatter") of the slave's
joint torques. Nothing is asserted.

    .venv/bin/python benchmarks/differentiator.py [--scenario paper-td0] [--duration 25]
"""

from __future__ import annotations

import argparse
import dataclasses

from _bench import run_metrics
from common.config import DifferentiatorConfig, ScenarioConfig, replace_path
from deploy.lockstep import run_lockstep
from deploy.scenarios import resolve

PAPER = (45.0, 35.0, 120.0)
VARIANTS = {
    "paper gains, euler (paper)": (PAPER, "euler"),
    "paper gains, taylor": (PAPER, "taylor"),
    "(25, 35, 120), euler": ((25.0, 35.0, 120.0), "euler"),
    "(25, 35, 120), taylor (retuned)": ((25.0, 35.0, 120.0), "taylor"),
}


def with_differentiator(config: ScenarioConfig, gains, method: str) -> ScenarioConfig:
    """Both stations' differentiators set to ``gains`` (same on every axis) and ``method``."""
    l0, l1, l2 = gains
    d = DifferentiatorConfig((l0,) * 3, (l1,) * 3, (l2,) * 3, method)
    return dataclasses.replace(
        config,
        master=dataclasses.replace(config.master, differentiator=d),
        slave=dataclasses.replace(config.slave, differentiator=d),
    )


def main() -> None:
    """Run every variant and print one row each."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="paper-td0")
    parser.add_argument("--duration", type=float)
    args = parser.parse_args()
    base = resolve(args.scenario)
    if args.duration:
        base = replace_path(base, "duration_s", args.duration)
    print(f"scenario {base.name}, {base.duration_s:g} s")
    print(
        f"{'variant':<32} {'vel err m/s (m, s)':>20} {'track rmse mm':>13} "
        f"{'|Iq| rms N (x,y,z)':>20} {'torque HF rms N m (1,2,3)':>27} {'HF/RMS':>18}"
    )
    for label, (gains, method) in VARIANTS.items():
        config = with_differentiator(base, gains, method)
        r = run_lockstep(config)
        m = run_metrics(config, r.master, r.slave)
        d, c = m["differentiator"], m["chatter"]
        print(
            f"{label:<32} {d['master_vel_rmse_mps']:>9.4f} {d['slave_vel_rmse_mps']:>9.4f} "
            f"{m['tracking']['rmse_free_m'] * 1e3:>13.1f} "
            f"{' '.join(f'{v:5.2f}' for v in m['sliding']['iq_rms']):>20} "
            f"{' '.join(f'{v:7.3f}' for v in c['hf_rms_nm']):>27} "
            f"{' '.join(f'{v:5.2f}' for v in c['hf_ratio']):>18}"
        )


if __name__ == "__main__":
    main()
