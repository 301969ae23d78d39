"""The master's device models and drivers, chosen by name in the config.

``[master] model`` names the device's model (:class:`~master_station.device.DeviceModel`:
the kinematics the station computes with, and the spec); ``[master] device`` names the
driver that moves it (``"simulated"``: the model's own rigid-body plant,
:class:`~master_station.simulated.SimulatedDevice`; ``"openhaptics"``: a 3D Systems
Touch through libHD, :class:`~master_station.openhaptics.OpenHapticsDevice`, paired with
the ``"touch"`` model). A real driver (docs/DEVICES.md) is one more name in
:func:`make_device` and the ``device`` key's choices, paired with the model of the
hardware it drives (:data:`DRIVES`).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from common.config import MasterConfig, PointMassConfig, ScenarioConfig
from common.errors import ConfigError, lookup
from common.point_mass import PointMassParameters
from master_station.device import DeviceModel, DeviceSpec, HapticDevice
from master_station.openhaptics import OpenHapticsDevice
from master_station.phantom import PHANTOM_MODEL
from master_station.simulated import SimulatedDevice
from master_station.touch import TOUCH_MODEL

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
    "touch": lambda master: TOUCH_MODEL,
    "point-mass": lambda master: point_mass_model(master.point_mass),
}
"""Each ``[master] model`` name and how its model is built from the ``[master]`` table."""

DEVICES = ("simulated", "openhaptics")
"""The ``[master] device`` drivers."""

DRIVES = {"openhaptics": ("touch",)}
"""The models a hardware driver can drive (its joint map is theirs); the first is the
model ``--device`` selects when the scenario names the simulated default."""


def device_model(master: MasterConfig, source: str = "<config>") -> DeviceModel:
    """The model ``[master] model`` names; :class:`ConfigError` for an unknown name."""
    # The config's own check refuses an unknown name first; this, a config built in code.
    return lookup(MODELS, master.model, source, "master.model")(master)


def make_device(config: ScenarioConfig, model: DeviceModel, q0: np.ndarray) -> HapticDevice:
    """The device ``[master] device`` names, of ``model``: simulated at rest at ``q0``,
    or a real one opened with forces off (:class:`~common.errors.DeviceError` if it
    cannot be; ``q0`` is then where the hardware is, not ours to set)."""
    device = config.master.device
    if device == "simulated":
        return SimulatedDevice(model, q0)
    if device in DRIVES and model.name not in DRIVES[device]:
        problem = f"the {device} driver drives {list(DRIVES[device])}, got {model.name!r}"
        raise ConfigError(config.name, "master.model", problem)
    if device == "openhaptics":
        return OpenHapticsDevice(model, config.master.openhaptics).open()
    problem = f"must be one of {list(DEVICES)}, got {config.master.device!r}"
    raise ConfigError(config.name, "master.device", problem)
