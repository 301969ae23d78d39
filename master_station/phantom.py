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

import numpy as np

from common.arm import ArmParameters, uniform_rod
from master_station.device import DeviceModel, DeviceSpec
from master_station.simulated import SimulatedDevice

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


PHANTOM_MODEL = DeviceModel("phantom-premium-1.0", PHANTOM_PREMIUM_1_0, PHANTOM_SPEC)
"""The Phantom as the station knows it (``[master] model = "phantom-premium-1.0"``)."""


class SimulatedPhantom(SimulatedDevice):
    """The simulated Phantom Premium 1.0 (:class:`~master_station.simulated.SimulatedDevice`)."""

    spec = PHANTOM_SPEC

    def __init__(self, q0: np.ndarray) -> None:
        super().__init__(PHANTOM_MODEL, q0)
