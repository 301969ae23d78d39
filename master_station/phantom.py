"""Simulated Phantom Premium 1.0: the master haptic device, eq. (1).

Modelled as a 3-DOF yaw-pitch-pitch serial arm (the real device's parallelogram drive
only changes how the motors reach the joints). Assumed parameters, chosen to match the
published figures of the Premium 1.0 (work space about 13 x 18 x 25 cm, apparent tip
mass under 75 g, nominal links of about 14 cm):

- base turret: 0.12 kg, treated as a cylinder of radius 3 cm, height 5 cm, on the yaw axis;
- upper arm: 0.14 m, 35 g, a rod of radius 5 mm;
- forearm (with the gimbal and the force sensor): 0.14 m, 25 g, a rod of radius 5 mm;
- reflected motor inertia 5e-5 kg m^2 per joint (capstan-driven Maxon motors).

The shoulder axis sits at the base origin (shoulder height 0), so master coordinates
are centred on the device.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from common.arm import ArmParameters, ArmSimulator, uniform_rod

PHANTOM_PREMIUM_1_0 = ArmParameters(
    name="phantom_premium_1_0",
    shoulder_height_m=0.0,
    upper_arm_m=0.14,
    forearm_m=0.14,
    links=(
        uniform_rod(0.12, 0.05, 0.03, axis="z"),
        uniform_rod(0.035, 0.14, 0.005, axis="x"),
        uniform_rod(0.025, 0.14, 0.005, axis="x"),
    ),
    armature_kg_m2=(5e-5, 5e-5, 5e-5),
)


class SimulatedPhantom:
    """The device behind the master station's hardware interface.

    ``sense`` returns what the real device's encoders report; ``actuate`` applies the
    joint torques for one period, with the operator's hand force acting on the tool. A
    real driver replaces this class with the same two methods. ``true_tool`` is the
    simulation's ground truth, for the simulated hand and for telemetry only.
    """

    def __init__(self, q0: np.ndarray) -> None:
        self.plant = ArmSimulator(PHANTOM_PREMIUM_1_0, q0)
        self._x, self._xd, self._jac = self.plant.tool_rows()

    def sense(self) -> np.ndarray:
        """Joint angles (rad)."""
        return self.plant.q.copy()

    def true_tool(self) -> tuple[np.ndarray, np.ndarray]:
        """Ground-truth tool position (m) and velocity (m/s)."""
        return np.array(self._x), np.array(self._xd)

    def true_tool_rows(self) -> tuple[list[float], list[float]]:
        """:meth:`true_tool` as lists (the simulation's own, not to be changed)."""
        return self._x, self._xd

    def actuate(self, tau: Sequence[float], f_hand: Sequence[float], dt: float) -> None:
        """Hold ``tau`` (N m) for ``dt`` with the hand pushing on the tool with ``f_hand`` (N)."""
        self.plant.step(tau, f_hand, self._jac, dt)
        self._x, self._xd, self._jac = self.plant.tool_rows()
