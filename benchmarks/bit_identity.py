"""The equalities the 1 ms path's shortcuts rest on, checked bit for bit on this machine.

The stations and plants compute some quantities another way than the straightforward
code did (issue 19), relying on results being identical to the last bit. They hold by
construction in IEEE arithmetic, except where a library decides the order of operations
(BLAS kernels differ between CPUs): this counts, over random joint states of both arms,
the cases where each pair differs. All counts but the last two rows should be 0; run it
on a new machine before comparing runs made on it with runs made elsewhere.

- Jd from the Coriolis pass (``common.arm.ArmWorkspace.coriolis_jacobian_dot_rows``)
  against computeJointJacobiansTimeVariation;
- ``tau + J^T f`` summed in Python (``common.arm.ArmSimulator.step``) against numpy's
  ``tau + jac.T @ f`` (OpenBLAS dgemv_n);
- ``J.dot(qd)`` (``ArmSimulator.tool_rows``) against ``J @ qd``;
- for contrast, two that do differ and so are not used: ``J @ qd`` against its plain sum
  in Python (the BLAS kernel fuses multiply-adds), and computeAllTerms' M against crba.

    .venv/bin/python benchmarks/bit_identity.py [--n 20000]
"""

from __future__ import annotations

import argparse

import numpy as np
import pinocchio as pin

import _bench  # noqa: F401  (the project on sys.path)
from common.arm import ArmWorkspace
from master_station.phantom import PHANTOM_PREMIUM_1_0
from slave_station.catalyst import CATALYST_5

LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


def count(params, n: int, rng: np.random.Generator) -> dict[str, int]:
    """Mismatches per check over ``n`` random states of one arm."""
    a, b = ArmWorkspace(params), ArmWorkspace(params)
    m, da, db, tool = a.model, a.data, b.data, a.tool
    bad = dict.fromkeys(("jd", "jtf", "dot", "plain J qd (used: no)", "allterms M (used: no)"), 0)
    for _ in range(n):
        q, qd = rng.normal(size=3) * 2.0, rng.normal(size=3) * 3.0
        tau, f = rng.normal(size=3) * 5.0, tuple(rng.normal(size=3) * 10.0)
        pin.computeJointJacobiansTimeVariation(m, da, q, qd)
        jd = pin.getFrameJacobianTimeVariation(m, da, tool, LWA)[:3].tolist()
        _, jd2 = b.coriolis_jacobian_dot_rows(q, qd)
        bad["jd"] += jd != jd2
        jac = pin.computeFrameJacobian(m, da, q, tool, LWA)[:3]
        j = jac.tolist()
        t = tau.tolist()
        mine = [t[i] + (j[0][i] * f[0] + j[1][i] * f[1] + j[2][i] * f[2]) for i in range(3)]
        bad["jtf"] += mine != (tau + jac.T @ f).tolist()
        ref = (jac @ qd).tolist()
        bad["dot"] += jac.dot(qd).tolist() != ref
        v = qd.tolist()
        plain = [j[i][0] * v[0] + j[i][1] * v[1] + j[i][2] * v[2] for i in range(3)]
        bad["plain J qd (used: no)"] += plain != ref
        crba = pin.crba(m, da, q).copy()
        pin.computeAllTerms(m, db, q, qd)
        bad["allterms M (used: no)"] += not np.array_equal(crba, db.M)
    return bad


def main() -> None:
    """Count and print."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=20_000, help="random states per arm")
    args = parser.parse_args()
    rng = np.random.default_rng(19)
    labels = {
        "jd": "Jd: Coriolis pass vs computeJointJacobiansTimeVariation",
        "jtf": "tau + J^T f: Python sum vs numpy (BLAS dgemv_n)",
        "dot": "J.dot(qd) vs J @ qd",
        "plain J qd (used: no)": "J @ qd vs its plain Python sum (not used)",
        "allterms M (used: no)": "computeAllTerms M vs crba (not used)",
    }
    results = {p.name: count(p, args.n, rng) for p in (CATALYST_5, PHANTOM_PREMIUM_1_0)}
    names = list(results)
    print(
        f"{'mismatches in ' + str(args.n) + ' random states':<58} "
        + " ".join(f"{n:>20}" for n in names)
    )
    for key, label in labels.items():
        print(f"{label:<58} " + " ".join(f"{results[n][key]:>20}" for n in names))


if __name__ == "__main__":
    main()
