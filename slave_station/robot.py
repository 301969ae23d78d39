"""The seam between the slave station and its robot, real or simulated, chosen by name.

The station knows the robot only through :class:`Robot` (joint state and the wrist
force in, joint torques out) and its model (:class:`~common.arm.KinematicModel`: the
Pinocchio model the station's laws compute with, its inverse kinematics and reach).
``[slave] model`` names the model (:data:`MODELS`), ``[slave] robot`` the driver
(``"simulated"``: the model's own plant against the environment,
:class:`~slave_station.simulated.SimulatedRobot`). A real arm's driver is one more
name in :func:`make_robot` and the ``robot`` key's choices, paired with its model.

Frames and units: the robot's base frame; joint positions (rad, or m for a prismatic
joint), torques (N m, or N) in the robot's joint order; forces (N) on the tool point.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Protocol, runtime_checkable

import numpy as np

from common.arm import KinematicModel
from common.config import ScenarioConfig, SlaveConfig
from common.errors import ConfigError, lookup
from common.point_mass import PointMassParameters
from slave_station.catalyst import CATALYST_5
from slave_station.environment import VirtualPlane
from slave_station.simulated import SimulatedRobot


@runtime_checkable
class Robot(Protocol):
    """A robot the slave station drives, once a period: :meth:`sense`, then :meth:`actuate`."""

    def sense(self) -> tuple[np.ndarray, Sequence[float]]:
        """Joint positions (the encoders) and the wrist force sensor's F_e (N)."""
        ...

    def actuate(self, tau: Sequence[float], dt: float, max_step_s: float | None = None) -> None:
        """Hold the joint torques ``tau`` over the next ``dt`` (s)."""
        ...

    def true_tool_rows(self) -> tuple[list[float], list[float]]:
        """The tool's position (m) and velocity (m/s), for telemetry only."""
        ...


def point_mass_model(slave: SlaveConfig) -> PointMassParameters:
    """The point-mass stage of ``[slave.point_mass]``."""
    table = slave.point_mass
    return PointMassParameters(
        "slave_point_mass", table.mass_kg, table.friction_n_s_per_m, table.travel_m
    )


MODELS: dict[str, Callable[[SlaveConfig], KinematicModel]] = {
    "catalyst-5": lambda slave: CATALYST_5,
    "point-mass": point_mass_model,
}
"""Each ``[slave] model`` name and how its model is built from the ``[slave]`` table."""

ROBOTS = ("simulated",)
"""The ``[slave] robot`` drivers."""


def robot_model(slave: SlaveConfig, source: str = "<config>") -> KinematicModel:
    """The model ``[slave] model`` names; :class:`ConfigError` for an unknown name."""
    # The config's own check refuses an unknown name first; this, a config built in code.
    return lookup(MODELS, slave.model, source, "slave.model")(slave)


def initial_joints(slave: SlaveConfig, kinematics: KinematicModel) -> np.ndarray:
    """Where the robot starts: ``q0_rad`` for an arm, ``point_mass.start_m`` for the stage."""
    if slave.model == "point-mass":
        return kinematics.inverse_kinematics(np.array([slave.point_mass.start_m]))[0]
    return np.array(slave.q0_rad)


def make_robot(config: ScenarioConfig, kinematics: KinematicModel) -> Robot:
    """The robot ``[slave] robot`` names, of ``kinematics``, at rest where it starts."""
    if config.slave.robot == "simulated":
        q0 = initial_joints(config.slave, kinematics)
        return SimulatedRobot(kinematics, q0, VirtualPlane(config.environment))
    problem = f"must be one of {list(ROBOTS)}, got {config.slave.robot!r}"
    raise ConfigError(config.name, "slave.robot", problem)
