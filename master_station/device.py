"""The seam between the master station and its haptic device, real or simulated.

Modelled on CHAI3D's ``cGenericHapticDevice``: the station reads the device's state and
sends it a command once per period, and knows the device only through this protocol,
its :class:`DeviceSpec` and its :class:`DeviceModel` (the kinematics the station
computes with). :class:`~master_station.simulated.SimulatedDevice` implements it (with a
simulated operator's hand), for every model of :mod:`master_station.models`;
docs/DEVICES.md says how a 3D Systems Touch or a Force Dimension device plugs in, and
what each must guarantee at 1 kHz.

Frames and units: positions in the device's base frame (m), the tool point's velocity
(m/s), joint angles (rad) and torques (N m) in the device's own joint order, forces (N)
on the tool point in the base frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from common.arm import KinematicModel


@dataclass(frozen=True)
class DeviceSpec:
    """What a device can render, from its data sheet (CHAI3D's ``cHapticDeviceInfo``).

    ``max_stiffness_n_per_m`` is the stiffest virtual spring it renders stably at the
    station's 1 kHz; ``workspace_radius_m`` the radius of the sphere about the base
    origin its tool point can reach; ``max_force_n`` the largest continuous force.
    """

    name: str
    dof: int
    max_force_n: float
    max_stiffness_n_per_m: float
    workspace_radius_m: float

    def __post_init__(self) -> None:
        for name in ("max_force_n", "max_stiffness_n_per_m", "workspace_radius_m"):
            value = getattr(self, name)
            if not value > 0:
                raise ValueError(f"DeviceSpec.{name} must be > 0, got {value!r}")
        if self.dof < 1:
            raise ValueError(f"DeviceSpec.dof must be >= 1, got {self.dof!r}")


@dataclass(frozen=True)
class DeviceModel:
    """A device as the station knows it: ``name`` (the ``[master] model`` key), its
    kinematic and dynamic model (forward kinematics, Jacobian, gravity and inverse
    kinematics, :class:`~common.arm.KinematicModel`) and its :class:`DeviceSpec`.

    A driver for a real device pairs its hardware with one of these: the station's
    laws compute with the model, the driver moves the motors.
    """

    name: str
    kinematics: KinematicModel
    spec: DeviceSpec


@runtime_checkable
class HapticDevice(Protocol):
    """A haptic device the master station drives (CHAI3D's ``cGenericHapticDevice``).

    Read once a period, before the station's cycle: :meth:`joint_angles` (the encoders),
    and where the device has them :meth:`position`, :meth:`velocity` (its own forward
    kinematics and filtered velocity; the station computes its own from the joint angles)
    and :meth:`hand_force` (a force sensor between the hand and the tool). Then one
    command: :meth:`send_joint_torques` (what the station computes) or :meth:`send_force`
    (a device that maps tool forces to its motors itself). Every call returns at once:
    the station's period is the device's servo period.
    """

    spec: DeviceSpec

    def joint_angles(self) -> np.ndarray:
        """The joint angles (rad), as the encoders report them."""
        ...

    def position(self) -> np.ndarray:
        """The tool point's position (m), base frame."""
        ...

    def velocity(self) -> np.ndarray:
        """The tool point's velocity (m/s), base frame."""
        ...

    def hand_force(self) -> np.ndarray:
        """The operator's force on the tool (N), base frame: F_h of eq. (1)."""
        ...

    def send_joint_torques(self, tau_nm: np.ndarray) -> None:
        """Hold these joint torques (N m) until the next command."""
        ...

    def send_force(self, force_n: np.ndarray) -> None:
        """Hold this force (N) on the tool point until the next command."""
        ...
