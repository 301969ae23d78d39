"""The simulated robot: a model's rigid-body plant against the environment, eq. (2).

Any :class:`~common.arm.KinematicModel` can be simulated: its plant
(:meth:`~common.arm.KinematicModel.simulator`) under the held joint torques, with the
environment's reaction -F_e on the tool. :class:`~slave_station.catalyst.SimulatedCatalyst`
is this robot with the Catalyst-5's model.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from common.arm import KinematicModel
from common.interval import substeps
from slave_station.environment import VirtualPlane


class SimulatedRobot:
    """A robot behind the slave station's :class:`~slave_station.robot.Robot` seam,
    touching a virtual environment.

    ``sense`` returns the encoder readings and the wrist force sensor's F_e (the force
    the tool exerts on the environment, eq. 2/4); ``actuate`` holds the joint torques
    for one period while the environment pushes back with -F_e.
    """

    def __init__(self, kinematics: KinematicModel, q0: np.ndarray, plane: VirtualPlane) -> None:
        self.kinematics = kinematics
        self.plant = kinematics.simulator(q0)
        self.plane = plane
        self._refresh()

    def sense(self) -> tuple[np.ndarray, tuple[float, float, float]]:
        """Joint positions (rad, or m for a prismatic joint) and the measured F_e (N)."""
        return self.plant.q.copy(), self._f_e

    def true_tool(self) -> tuple[np.ndarray, np.ndarray]:
        """Ground-truth tool position and velocity, for telemetry only."""
        return np.array(self._x), np.array(self._xd)

    def true_tool_rows(self) -> tuple[list[float], list[float]]:
        """:meth:`true_tool` as lists (the simulation's own, not to be changed)."""
        return self._x, self._xd

    def actuate(self, tau: Sequence[float], dt: float, max_step_s: float | None = None) -> None:
        """Hold ``tau`` (N m; N for a prismatic joint) for ``dt``; the reaction is -F_e.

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
        self._f_e = self.plane.force3(self._x, self._xd)
