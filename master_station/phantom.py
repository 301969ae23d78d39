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
from master_station.device import DeviceSpec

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


PHANTOM_SPEC = DeviceSpec(
    name="Phantom Premium 1.0 (simulated)",
    dof=3,
    max_force_n=1.4,  # continuous (8.5 N peak), from the device's data sheet
    max_stiffness_n_per_m=3500.0,  # 3.5 N/mm, the data sheet's
    workspace_radius_m=PHANTOM_PREMIUM_1_0.upper_arm_m + PHANTOM_PREMIUM_1_0.forearm_m,
)
"""What the simulated device renders: the real one's published limits, its model's reach."""


class SimulatedPhantom:
    """The simulated device behind the master station's :class:`HapticDevice` seam.

    The protocol (:mod:`master_station.device`): ``joint_angles`` is what the encoders
    report, ``position``/``velocity`` the tool point as the device's own kinematics
    gives it, ``hand_force`` what a force sensor between hand and tool reads, and
    ``send_joint_torques``/``send_force`` the command held until the next. The world
    around it: ``set_hand_force`` is the simulated hand pushing, ``advance(dt)``
    integrates the plant over ``dt`` under the held command and that push, and
    ``true_tool_rows`` is the simulation's ground truth, for the simulated hand and for
    telemetry only.
    """

    spec = PHANTOM_SPEC

    def __init__(self, q0: np.ndarray) -> None:
        self.plant = ArmSimulator(PHANTOM_PREMIUM_1_0, q0)
        self._x, self._xd, self._jac = self.plant.tool_rows()
        self._tau: Sequence[float] = (0.0, 0.0, 0.0)
        self._f_hand: Sequence[float] = (0.0, 0.0, 0.0)

    # --- HapticDevice
    def joint_angles(self) -> np.ndarray:
        """Joint angles (rad)."""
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
        """Hold ``tau_nm`` (N m) from now on."""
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
