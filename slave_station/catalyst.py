"""Catalyst-5 (Thermo Fisher Scientific), first three joints: the slave arm, eq. (2).

Table 3 of the paper gives the masses (9, 2, 1 kg) and lengths (0.2504 m each) of the
waist, upper arm and forearm; the wrist pitch and roll are fixed. Assumed here, since the
paper gives no more: each link is a uniform solid cylinder (waist column radius 8 cm,
upper arm 4 cm, forearm 3 cm) with its centre of mass at mid-length, and no motor
armature. The slave's dynamics are integrated online (common.arm.ArmSimulator:
semi-implicit Euler at the 1 ms loop period, torque held over the step).
"""

from __future__ import annotations

import numpy as np

from common.arm import ArmParameters, uniform_rod
from slave_station.environment import VirtualPlane
from slave_station.simulated import SimulatedRobot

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


class SimulatedCatalyst(SimulatedRobot):
    """The simulated Catalyst-5 (:class:`~slave_station.simulated.SimulatedRobot`)."""

    def __init__(self, q0: np.ndarray, plane: VirtualPlane) -> None:
        super().__init__(CATALYST_5, q0, plane)
