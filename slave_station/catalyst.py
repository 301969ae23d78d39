"""Catalyst-5 (Thermo Fisher Scientific), first three joints: the slave arm, eq. (2).

Table 3 of the paper gives the masses (9, 2, 1 kg) and lengths (0.2504 m each) of the
waist, upper arm and forearm; the wrist pitch and roll are fixed. Assumed here, since the
paper gives no more: each link is a uniform solid cylinder (waist column radius 8 cm,
upper arm 4 cm, forearm 3 cm) with its centre of mass at mid-length, and no motor
armature. The slave's dynamics are integrated online (common.arm.ArmSimulator:
semi-implicit Euler at the 1 ms loop period, torque held over the step).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from common.arm import ArmParameters, ArmSimulator, uniform_rod
from common.interval import substeps
from slave_station.environment import VirtualPlane

LINK_M = 0.2504

CATALYST_5 = ArmParameters(
    name="catalyst_5",
    shoulder_height_m=LINK_M,
    upper_arm_m=LINK_M,
    forearm_m=LINK_M,
    links=(
        uniform_rod(9.0, LINK_M, 0.08, axis="z"),
        uniform_rod(2.0, LINK_M, 0.04, axis="x"),
        uniform_rod(1.0, LINK_M, 0.03, axis="x"),
    ),
)


class SimulatedCatalyst:
    """The robot behind the slave station's hardware interface, touching a virtual plane.

    ``sense`` returns the encoder angles and the wrist force sensor's reading F_e (the
    force the tool exerts on the environment, eq. 2/4); ``actuate`` holds the joint
    torques for one period while the plane pushes back with -F_e.
    """

    def __init__(self, q0: np.ndarray, plane: VirtualPlane) -> None:
        self.plant = ArmSimulator(CATALYST_5, q0)
        self.plane = plane
        self._refresh()

    def sense(self) -> tuple[np.ndarray, tuple[float, float, float]]:
        """Joint angles (rad) and the measured environment force F_e (N)."""
        return self.plant.q.copy(), self._f_e

    def true_tool(self) -> tuple[np.ndarray, np.ndarray]:
        """Ground-truth tool position and velocity, for telemetry only."""
        return np.array(self._x), np.array(self._xd)

    def true_tool_rows(self) -> tuple[list[float], list[float]]:
        """:meth:`true_tool` as lists (the simulation's own, not to be changed)."""
        return self._x, self._xd

    def actuate(self, tau: Sequence[float], dt: float, max_step_s: float | None = None) -> None:
        """Hold ``tau`` (N m) for ``dt``; the environment's reaction is -F_e.

        With ``max_step_s``, a longer ``dt`` (a stall) is covered in sub-steps no longer
        than it, the contact force re-evaluated at each (``common.interval.substeps``).
        """
        n = 1 if not max_step_s or dt == max_step_s else substeps(dt, max_step_s)
        for _ in range(n):
            f0, f1, f2 = self._f_e
            self.plant.step(tau, (-f0, -f1, -f2), self._jac, dt / n)
            self._refresh()

    def _refresh(self) -> None:
        """Tool state and contact force at the plant's current state (once a step)."""
        self._x, self._xd, self._jac = self.plant.tool_rows()
        self._f_e = self.plane.force3(self._x)
