"""The haptic device seam (master_station/device.py) and the simulated Phantom behind it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from common.arm import ArmSimulator, ArmWorkspace
from deploy.scenarios import resolve
from master_station.device import DeviceSpec, HapticDevice
from master_station.node import MasterNode
from master_station.phantom import PHANTOM_PREMIUM_1_0, PHANTOM_SPEC, SimulatedPhantom

Q0 = np.array([0.1, 0.4, -0.9])
DT = 1e-3
PROTOCOL = {
    "spec",
    "joint_angles",
    "position",
    "velocity",
    "hand_force",
    "send_joint_torques",
    "send_force",
}
SIMULATION = {"advance", "set_hand_force", "true_tool_rows"}
"""What the simulated world does with the device: the plant's time, the hand's push, and
the ground truth the simulated hand feels."""


def test_the_simulated_phantom_is_a_haptic_device_with_a_complete_spec():
    device = SimulatedPhantom(Q0)
    assert isinstance(device, HapticDevice)
    assert device.spec is PHANTOM_SPEC and device.spec.dof == 3
    for f in dataclasses.fields(DeviceSpec):
        if f.name not in ("name", "dof"):
            assert getattr(PHANTOM_SPEC, f.name) > 0


@pytest.mark.parametrize("field", ["max_force_n", "max_stiffness_n_per_m", "workspace_radius_m"])
def test_a_spec_refuses_a_limit_that_is_not_positive(field: str):
    good = dataclasses.asdict(PHANTOM_SPEC)
    with pytest.raises(ValueError, match=field):
        DeviceSpec(**{**good, field: 0.0})


def test_the_state_reported_is_the_plants():
    device = SimulatedPhantom(Q0)
    x, _ = ArmWorkspace(PHANTOM_PREMIUM_1_0).forward(Q0)
    assert np.array_equal(device.joint_angles(), Q0)
    assert np.allclose(device.position(), x, rtol=0, atol=1e-12)
    assert np.allclose(device.velocity(), 0.0)


def test_a_command_sent_is_what_moves_it():
    """Torques held over a period move the device as the plant integrates them; a tool
    force is the torques J^T f."""
    tau, f_hand = np.array([0.05, -0.1, 0.02]), np.array([0.0, 0.0, -0.5])
    device = SimulatedPhantom(Q0)
    device.set_hand_force(f_hand)
    device.send_joint_torques(tau)
    device.advance(DT)
    plant = ArmSimulator(PHANTOM_PREMIUM_1_0, Q0)
    _, _, jac = plant.tool_state()
    plant.step(tau, f_hand, jac, DT)
    assert np.array_equal(device.joint_angles(), plant.q)
    assert np.array_equal(device.hand_force(), f_hand)

    f_tool = np.array([0.3, -0.2, 0.4])
    by_force, by_torque = SimulatedPhantom(Q0), SimulatedPhantom(Q0)
    _, jac0 = ArmWorkspace(PHANTOM_PREMIUM_1_0).forward(Q0)
    by_force.send_force(f_tool)
    by_torque.send_joint_torques(jac0.T @ f_tool)
    for d in (by_force, by_torque):
        d.set_hand_force(np.zeros(3))
        d.advance(DT)
    assert np.allclose(by_force.joint_angles(), by_torque.joint_angles(), rtol=0, atol=1e-15)


class Recording:
    """A device proxy that records which of its names the node uses."""

    def __init__(self, device: SimulatedPhantom) -> None:
        object.__setattr__(self, "_device", device)
        object.__setattr__(self, "used", set())

    def __getattr__(self, name: str):
        self.used.add(name)
        return getattr(self._device, name)


def test_the_master_node_talks_to_its_device_only_through_the_protocol():
    config = dataclasses.replace(resolve("paper-td0"), duration_s=0.2)
    node = MasterNode(config)
    proxy = Recording(node.device)
    node.device = proxy
    for k in range(200):
        node.tick(k * 1_000_000, None)
    assert proxy.used and proxy.used <= PROTOCOL | SIMULATION, proxy.used - PROTOCOL
    assert {"joint_angles", "hand_force", "send_joint_torques"} <= proxy.used
