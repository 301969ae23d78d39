"""The table that decides the discrete-time realisation of the paper's scheme at 1 ms.

Rows: the differentiator of eq. (11) by explicit Euler (the paper's), Livne & Levant's
Taylor step, explicit Euler in 10 sub-steps (the control: finer integration of the same
explicit law), and the implicit (set-valued) step; each with the paper's gains (45, 35,
120) on both stations, in lockstep, for paper-td0, paper-td1 and an unknown delay drawn
in [50, 150] ms (``unknown-delay``). Columns: free-motion tracking RMS, the largest joint
error during the circle, x~ against the impedance model (16) per axis, I_q RMS per axis
after 1 s, the slave's velocity and acceleration estimate RMS errors, the torque
high-frequency RMS per joint, the cost of one differentiator call (3 axes), and the
sensitivity: the relative change of the tracking RMS when 1 % of the deliveries (both
ways) come one tick late (``deploy/analysis/replay.py``, seeded). Measures; asserts
nothing.

    .venv/bin/python benchmarks/discretisation.py [--scenarios paper-td0,...] [--json F]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from _bench import run_metrics  # the project on sys.path
from common.config import DifferentiatorConfig, replace_path  # noqa: E402
from common.differentiator import LevantDifferentiator  # noqa: E402
from deploy.analysis.metrics import slave_impedance, stack, vec  # noqa: E402
from deploy.analysis.replay import replay  # noqa: E402
from deploy.lockstep import run_lockstep  # noqa: E402
from deploy.run.rundir import with_joint_reference  # noqa: E402
from deploy.scenarios import resolve  # noqa: E402
from master_station.operator import Phase  # noqa: E402

METHODS = {
    "euler": ("euler", 1),
    "taylor": ("taylor", 1),
    "euler x10": ("euler", 10),
    "implicit": ("implicit", 1),
}


def with_method(config, method: str, substeps: int):
    """Both stations' differentiators set to ``method`` (the paper's gains kept)."""
    for side in ("master", "slave"):
        config = replace_path(config, f"{side}.differentiator.method", method)
        config = replace_path(config, f"{side}.differentiator.substeps", substeps)
    return config


def move_deliveries(table: dict, share: float, rng: np.random.Generator) -> dict:
    """The table with ``share`` of its deliveries one tick late (the sample in force kept)."""
    seq = np.asarray(table["rx_seq"]).copy()
    arrived = np.flatnonzero(np.diff(seq) > 0) + 1
    late = rng.choice(arrived, size=max(1, round(share * arrived.size)), replace=False)
    seq[late] = seq[late - 1]
    out = dict(table)
    out["rx_seq"] = seq
    return out


def tracking(config, master: dict, slave: dict) -> float:
    """Free-motion tracking RMS of a pair of tables (m)."""
    m = run_metrics(config, master, slave, period_s=config.period_s)
    return m["tracking"]["rmse_free_m"]


def cost_us(method: str, substeps: int, n: int = 20000) -> float:
    """Mean cost of one differentiator call over 3 axes (us)."""
    d = LevantDifferentiator(DifferentiatorConfig(method=method, substeps=substeps))
    x = [0.0, 0.1, 0.2]
    t0 = time.perf_counter()
    for k in range(n):
        x[0] = 1e-5 * k
        d.step(x, 1e-3)
    return (time.perf_counter() - t0) / n * 1e6


def row(config) -> dict:
    """Every column for one scenario and method."""
    r = run_lockstep(config, split=False)
    m = run_metrics(
        config, r.master, r.slave, period_s=config.period_s, impedance=slave_impedance(config)
    )
    slave = with_joint_reference(r.slave)
    circle = np.asarray(r.master["phase"])[: len(slave["t"])] == Phase.CIRCLE
    q = np.stack([slave[f"q_s_{i}"] for i in (1, 2, 3)], axis=1)
    q_ref = np.stack([slave[f"q_ref_{i}"] for i in (1, 2, 3)], axis=1)
    t = slave["t"]
    after = t > 1.0
    xdd_true = np.gradient(stack(slave, vec("xd_true_s")), t, axis=0)
    acc_err = stack(slave, vec("xdd_hat_s")) - xdd_true
    vel_err = stack(slave, vec("xd_hat_s")) - stack(slave, vec("xd_true_s"))
    base = tracking(config, r.master, r.slave)
    rng = np.random.default_rng(2026)
    moved_m = move_deliveries(r.master, 0.01, rng)
    moved_s = move_deliveries(r.slave, 0.01, rng)
    again_m, again_s = replay(config, moved_m, moved_s)
    return {
        "free_tracking_rms_mm": base * 1e3,
        "joint_err_max_circle_rad": float(np.abs(q - q_ref)[circle].max())
        if circle.any()
        else None,
        "x_tilde_vs_16_mm": [v * 1e3 for v in m["impedance"]["x_tilde_minus_model_rms_m"]],
        "iq_rms_after_1s_n": m["sliding"]["iq_rms_settled"],
        "vel_err_rms_mm_s": float(np.sqrt(np.mean(np.sum(vel_err[after] ** 2, axis=1)))) * 1e3,
        "acc_err_rms_m_s2": float(np.sqrt(np.mean(np.sum(acc_err[after] ** 2, axis=1)))),
        "torque_hf_rms_nm": m["chatter"]["hf_rms_nm"],
        "contact_fraction": m["contact"]["fraction"],
        "mean_force_n": m["contact"]["mean_force_n"],
        "transparency_n": m["transparency"]["rmse_fh_minus_kf_fe_n"],
        "sensitivity": abs(tracking(config, again_m, again_s) - base) / base,
        "realtime_factor": config.duration_s / r.wall_s,
    }


def _fmt(v) -> str:
    if isinstance(v, list):
        return "/".join(f"{x:.3g}" for x in v)
    return f"{v:.3g}" if isinstance(v, float) else str(v)


def main() -> int:
    """Every row, printed as a table per scenario."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", default="paper-td0,paper-td1,unknown-delay")
    parser.add_argument("--json", type=Path, default=None, help="write the numbers here")
    args = parser.parse_args()
    costs = {label: cost_us(*spec) for label, spec in METHODS.items()}
    result: dict = {"cost_us": costs, "rows": {}}
    cols = [
        "free_tracking_rms_mm",
        "joint_err_max_circle_rad",
        "x_tilde_vs_16_mm",
        "iq_rms_after_1s_n",
        "vel_err_rms_mm_s",
        "acc_err_rms_m_s2",
        "torque_hf_rms_nm",
        "sensitivity",
        "contact_fraction",
        "mean_force_n",
        "transparency_n",
        "realtime_factor",
    ]
    for name in args.scenarios.split(","):
        base = resolve(name)
        print(f"\n{name} ({base.duration_s:g} s, paper's gains), cost per call in us")
        print(" | ".join(["method", *cols, "cost_us"]))
        for label, (method, substeps) in METHODS.items():
            t0 = time.perf_counter()
            got = row(with_method(base, method, substeps))
            result["rows"][f"{name}/{label}"] = got
            print(
                " | ".join([label, *(_fmt(got[c]) for c in cols), f"{costs[label]:.2f}"]),
                flush=True,
            )
            print(f"  ({time.perf_counter() - t0:.0f} s)", file=sys.stderr)
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
