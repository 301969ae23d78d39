"""The virtual environment of the paper's experiment: a plane z = z_e, a spring on z.

Unnumbered in the paper ("Environment parameters"): F_e = K_ez dz, dz = z - z_e. Here
one-sided (zero off the plane); in contact F_e < 0 as printed, though (33) writes F_e > 0.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from common.config import EnvironmentConfig


class VirtualPlane:
    """F_e = K_ez (z - z_e) on z while z < z_e (negative: the tool pushes down), else 0."""

    def __init__(self, config: EnvironmentConfig) -> None:
        self.z_e = config.plane_z_m
        self.k_ez = config.stiffness_n_per_m

    def force(self, x: np.ndarray) -> np.ndarray:
        """Force the tool at ``x`` exerts on the plane (N), in the base frame."""
        return np.array(self.force3(x))

    def force3(self, x: Sequence[float]) -> tuple[float, float, float]:
        """:meth:`force` as a tuple of floats."""
        depth = float(x[2]) - self.z_e  # dz of F_e = K_ez dz (unnumbered), applied in contact only
        return (0.0, 0.0, self.k_ez * depth if depth < 0.0 else 0.0)
