"""A point mass on a three-axis linear stage: the linear, decoupled model of issue 24.

Three prismatic joints along the base frame's x, y and z, in that order, carry one
point mass: the tool point is the mass, the joint positions are its coordinates (m),
the joint forces (N) are the forces on it. So H = m I (constant), C = 0, J = I, and
the inverse kinematics is the identity: each axis is m x'' = f, linear and decoupled.

No gravity in the model (``model.gravity`` is zero): a stage whose weight the bearing
carries, so that nothing couples the axes or needs compensating, and a law's g(q)
(:mod:`common.schemes.cartesian`) is exactly zero. Viscous friction, ``b`` per axis,
acts on the simulated plant (:class:`PointMassSimulator`: tau - b qd held over the
step); Pinocchio's dynamics do not include it (its ``model.damping`` is set to b, for
the record only: ``aba`` and ``rnea`` ignore it), so a controller that uses the model
does not know it, as it would not know a real stage's friction.

It implements :class:`common.arm.KinematicModel`: the model seam of both stations
(``[master] model`` and ``[slave] model = "point-mass"``; docs/DEVICES.md).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from common.arm import ArmSimulator

_AXES = ("x", "y", "z")


@dataclass(frozen=True)
class PointMassParameters:
    """A point mass of ``mass_kg`` on a stage with viscous friction ``friction_n_s_per_m``
    on each axis and ``travel_m`` of travel either side of its origin on each axis."""

    name: str
    mass_kg: float
    friction_n_s_per_m: float
    travel_m: float = 0.5

    def build_model(self) -> tuple[pin.Model, int]:
        """Three prismatic joints (x, y, z), the mass on the last; its tool frame."""
        model = pin.Model()
        model.name = self.name
        model.gravity = pin.Motion.Zero()  # a gravity-free stage (module docstring)
        joints = (pin.JointModelPX, pin.JointModelPY, pin.JointModelPZ)
        parent = 0
        for axis, joint_type in zip(_AXES, joints, strict=True):
            parent = model.addJoint(parent, joint_type(), pin.SE3.Identity(), f"stage_{axis}")
        # the intermediate carriages are massless: every joint moves the one mass
        point = pin.Inertia(self.mass_kg, np.zeros(3), np.zeros((3, 3)))
        model.appendBodyToJoint(parent, point, pin.SE3.Identity())
        frame = pin.Frame("tool", parent, 0, pin.SE3.Identity(), pin.FrameType.OP_FRAME)
        tool = model.addFrame(frame)
        model.damping = np.full(3, self.friction_n_s_per_m)  # for the record: not in aba
        return model, tool

    def inverse_kinematics(self, x: np.ndarray, elbow_up: bool = True) -> np.ndarray:
        """The joint positions are the tool's: a copy of ``x`` (N, 3); no branches."""
        return np.array(x, dtype=float, copy=True)

    def reach(self, margin_m: float) -> StageReach:
        """The stage's travel less ``margin_m`` on each axis."""
        return StageReach(self.travel_m - margin_m)

    def simulator(self, q0: np.ndarray) -> PointMassSimulator:
        """The plant with its viscous friction."""
        return PointMassSimulator(self, q0)


class StageReach:
    """Positions within ``half_width_m`` of the origin on every axis (a box)."""

    def __init__(self, half_width_m: float) -> None:
        self.half_width_m = half_width_m

    def contains(self, x: tuple[float, float, float]) -> bool:
        """Whether the tool may be sent to ``x`` (base frame, m); NaN is not."""
        w = self.half_width_m
        return -w <= x[0] <= w and -w <= x[1] <= w and -w <= x[2] <= w


class PointMassSimulator(ArmSimulator):
    """:class:`~common.arm.ArmSimulator` of the stage plus its viscous friction.

    The friction force -b qd of the step's start is held over the step with the
    torque (explicit in the friction: b dt / m = 2e-3 for the slave at 1 ms, far inside
    the stable range b dt / m < 2).
    """

    def __init__(
        self, params: PointMassParameters, q0: np.ndarray, qd0: np.ndarray | None = None
    ) -> None:
        super().__init__(params, q0, qd0)
        self.friction_n_s_per_m = params.friction_n_s_per_m

    def step(
        self, tau: Sequence[float], f_tool: Sequence[float], jac: np.ndarray | Sequence, dt: float
    ) -> None:
        """Advance by ``dt`` under ``tau`` less the friction, and the tool force."""
        b = self.friction_n_s_per_m
        v0, v1, v2 = self.qd.tolist()
        t0, t1, t2 = tau
        super().step((t0 - b * v0, t1 - b * v1, t2 - b * v2), f_tool, jac, dt)
