"""The master's device models and drivers, chosen by name in the config.

``[master] model`` names the device's model (:class:`~master_station.device.DeviceModel`:
the kinematics the station computes with, and the spec); ``[master] device`` names the
driver that moves it (``"simulated"``: the model's own rigid-body plant,
:class:`~master_station.simulated.SimulatedDevice`). A real driver (docs/DEVICES.md) is
one more name in :func:`make_device` and the ``device`` key's choices, paired with the
model of the hardware it drives.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from common.config import MasterConfig, PointMassConfig, ScenarioConfig
from common.errors import ConfigError
from common.point_mass import PointMassParameters
from master_station.device import DeviceModel, DeviceSpec, HapticDevice
from master_station.phantom import PHANTOM_MODEL
from master_station.simulated import SimulatedDevice

POINT_MASS_STIFFNESS_N_PER_M = 1e5
"""What the simulated point mass renders stably at 1 kHz: a spring k on a mass m under
explicit stepping is stable for k dt^2 / m < 4; this keeps a hundredfold margin at 1 kg."""


def point_mass_model(table: PointMassConfig) -> DeviceModel:
    """The point-mass stage of ``[master.point_mass]`` as a device."""
    params = PointMassParameters(
        "master_point_mass", table.mass_kg, table.friction_n_s_per_m, table.travel_m
    )
    spec = DeviceSpec(
        name="point mass on a linear stage (simulated)",
        dof=3,
        max_force_n=50.0,
        max_stiffness_n_per_m=POINT_MASS_STIFFNESS_N_PER_M * table.mass_kg,
        workspace_radius_m=table.travel_m * 3.0**0.5,
    )
    return DeviceModel("point-mass", params, spec)


MODELS: dict[str, Callable[[MasterConfig], DeviceModel]] = {
    "phantom-premium-1.0": lambda master: PHANTOM_MODEL,
    "point-mass": lambda master: point_mass_model(master.point_mass),
}
"""Each ``[master] model`` name and how its model is built from the ``[master]`` table."""

DEVICES = ("simulated",)
"""The ``[master] device`` drivers."""


def device_model(master: MasterConfig, source: str = "<config>") -> DeviceModel:
    """The model ``[master] model`` names; :class:`ConfigError` for an unknown name."""
    build = MODELS.get(master.model)
    if build is None:  # the config's own check refuses it first; a config built in code
        problem = f"must be one of {sorted(MODELS)}, got {master.model!r}"
        raise ConfigError(source, "master.model", problem)
    return build(master)


def make_device(config: ScenarioConfig, model: DeviceModel, q0: np.ndarray) -> HapticDevice:
    """The device ``[master] device`` names, of ``model``, at rest at ``q0``."""
    if config.master.device == "simulated":
        return SimulatedDevice(model, q0)
    problem = f"must be one of {list(DEVICES)}, got {config.master.device!r}"
    raise ConfigError(config.name, "master.device", problem)
