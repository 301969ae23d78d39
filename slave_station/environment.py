"""The virtual environment of the paper's experiment: a plane z = z_e, a spring on z.

Unnumbered in the paper ("Environment parameters"): F_e = K_ez dz, dz = z - z_e. Here
one-sided (zero off the plane); in contact F_e < 0 as printed, though (33) writes F_e > 0.
With a damping B_ez (``[environment] damping_n_s_per_m``, 0 in the paper) the wall is a
one-sided spring-damper, F_e = min(0, K_ez dz + B_ez z'): in contact only, and it never
pulls the tool in (the damper lets go of a tool leaving faster than the spring relaxes).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from common.config import EnvironmentConfig


class VirtualPlane:
    """F_e = K_ez (z - z_e) (+ B_ez z') on z while z < z_e (negative: the tool pushes
    down), else 0."""

    def __init__(self, config: EnvironmentConfig) -> None:
        self.z_e = config.plane_z_m
        self.k_ez = config.stiffness_n_per_m
        self.b_ez = config.damping_n_s_per_m

    def force(self, x: np.ndarray, xd: np.ndarray | None = None) -> np.ndarray:
        """Force the tool at ``x`` moving at ``xd`` exerts on the plane (N), base frame."""
        return np.array(self.force3(x, xd))

    def force3(
        self, x: Sequence[float], xd: Sequence[float] | None = None
    ) -> tuple[float, float, float]:
        """:meth:`force` as a tuple of floats (``xd`` only read with a damping)."""
        depth = float(x[2]) - self.z_e  # dz of F_e = K_ez dz (unnumbered), applied in contact only
        if not depth < 0.0:  # off the plane (a NaN too)
            return (0.0, 0.0, 0.0)
        f = self.k_ez * depth
        if self.b_ez and xd is not None:
            f = min(0.0, f + self.b_ez * float(xd[2]))
        return (0.0, 0.0, f)
