"""The simulated haptic device: a model's rigid-body plant behind the device seam.

Any :class:`~master_station.device.DeviceModel` can be simulated: its plant
(:meth:`common.arm.KinematicModel.simulator`, eq. (1)) under the held command and the
simulated hand's push. :class:`~master_station.phantom.SimulatedPhantom` is this
device with the Phantom Premium 1.0's model.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from master_station.device import DeviceModel, DeviceSpec


class SimulatedDevice:
    """A simulated device behind the master station's :class:`HapticDevice` seam.

    The protocol (:mod:`master_station.device`): ``joint_angles`` is what the encoders
    report, ``position``/``velocity`` the tool point as the device's own kinematics
    gives it, ``hand_force`` what a force sensor between hand and tool reads, and
    ``send_joint_torques``/``send_force`` the command held until the next. The world
    around it: ``set_hand_force`` is the simulated hand pushing, ``advance(dt)``
    integrates the plant over ``dt`` under the held command and that push, and
    ``true_tool_rows`` is the simulation's ground truth, for the simulated hand and for
    telemetry only.
    """

    def __init__(self, model: DeviceModel, q0: np.ndarray) -> None:
        self.spec: DeviceSpec = model.spec
        self.plant = model.kinematics.simulator(q0)
        self._x, self._xd, self._jac = self.plant.tool_rows()
        self._tau: Sequence[float] = (0.0, 0.0, 0.0)
        self._f_hand: Sequence[float] = (0.0, 0.0, 0.0)

    # --- HapticDevice
    def joint_angles(self) -> np.ndarray:
        """Joint angles (rad; m for a prismatic joint)."""
        return self.plant.q.copy()

    def position(self) -> np.ndarray:
        """Tool point position (m)."""
        return np.array(self._x)

    def velocity(self) -> np.ndarray:
        """Tool point velocity (m/s)."""
        return np.array(self._xd)

    def hand_force(self) -> Sequence[float]:
        """The hand's force on the tool (N), as the simulated sensor reads it."""
        return self._f_hand

    def send_joint_torques(self, tau_nm: Sequence[float]) -> None:
        """Hold ``tau_nm`` (N m; N for a prismatic joint) from now on."""
        self._tau = tau_nm

    def send_force(self, force_n: Sequence[float]) -> None:
        """Hold the joint torques J^T ``force_n`` of the present pose from now on."""
        (j00, j01, j02), (j10, j11, j12), (j20, j21, j22) = self._jac
        f0, f1, f2 = force_n
        self._tau = [
            j00 * f0 + j10 * f1 + j20 * f2,
            j01 * f0 + j11 * f1 + j21 * f2,
            j02 * f0 + j12 * f1 + j22 * f2,
        ]

    # --- the simulated world
    def set_hand_force(self, f_hand: Sequence[float]) -> None:
        """The simulated hand pushes on the tool with ``f_hand`` (N) from now on."""
        self._f_hand = f_hand

    def advance(self, dt: float) -> None:
        """Integrate the device over ``dt`` under the held command and the hand's push."""
        self.plant.step(self._tau, self._f_hand, self._jac, dt)
        self._x, self._xd, self._jac = self.plant.tool_rows()

    def true_tool(self) -> tuple[np.ndarray, np.ndarray]:
        """Ground-truth tool position (m) and velocity (m/s)."""
        return np.array(self._x), np.array(self._xd)

    def true_tool_rows(self) -> tuple[list[float], list[float]]:
        """:meth:`true_tool` as lists (the simulation's own, not to be changed)."""
        return self._x, self._xd
