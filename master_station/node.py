"""The master side as one unit a driver ticks: station cycle + device + operator.

A tick is what one 1 ms period of the real system does: the operator's hand pushes on
the device, the station senses and computes, the device moves under the torque. The
same ``tick`` runs under the lockstep clock and under the real-time runner. The device
is the one ``[master] device`` and ``model`` name (:mod:`master_station.models`), the
operator the one ``[operator] kind`` names (:func:`~master_station.operator.make_operator`).

A real device (``[master] device = "openhaptics"``) moves by itself, held by a real
hand: the node only reads it and commands it (:meth:`MasterNode._tick_hardware`); its
row has no intended point nor phase (NaN), and ``xd_true_m`` is the device's own
velocity. Its forces are enabled at the first cycle, off in FAULT, at :meth:`halt`
and at :meth:`close`.
"""

from __future__ import annotations

import numpy as np

from common.config import ScenarioConfig
from common.interval import SampleInterval, substeps
from common.messages import MasterState, SlaveForce
from common.safety import Mode
from common.telemetry import vector_columns
from master_station import station
from master_station.models import make_device
from master_station.operator import make_operator
from master_station.simulated import SimulatedDevice

COLUMNS = list(station.COLUMNS) + vector_columns("x_d") + vector_columns("xd_true_m") + ["phase"]
_NAN = float("nan")


class MasterNode:
    """Master station driving its device: simulated (held by a simulated operator) or real."""

    def __init__(self, config: ScenarioConfig) -> None:
        self.config = config
        self.station = station.MasterStation(config)
        self.operator = make_operator(config.operator)
        q0 = self.station.arm.inverse_kinematics(np.array(config.operator.start_m))
        self.device = make_device(config, self.station.model, q0)
        self.simulated = isinstance(self.device, SimulatedDevice)
        self.record: tuple[float, ...] = (0.0,) * len(COLUMNS)
        self._interval = SampleInterval(config.period_s)
        self._ticked = False  # the device holds the previous tick's command from then on

    def tick(self, t_ns: int, inbox: SlaveForce | None) -> MasterState:
        """One period: move device and operator to ``t_ns``, then hand force and cycle.

        The torque and hand force of the previous tick are held over the interval. The
        station reads the device and commands it only through its
        :class:`~master_station.device.HapticDevice` protocol; the simulated world (the
        plant's time, the hand pushing) acts on it through ``advance`` and
        ``set_hand_force``.
        """
        if not self.simulated:
            return self._tick_hardware(t_ns, inbox)
        dt = self._interval(t_ns)
        device, operator = self.device, self.operator
        if self._ticked:
            period = self.config.period_s
            if dt == period:  # the usual tick: substeps(period, period) is 1
                device.advance(dt)
                operator.step(device.hand_force(), dt)
            else:
                # The torque is held (zero-order hold); the hand acts continuously: over a
                # stall it is re-evaluated every nominal period (common.interval.substeps).
                n = substeps(dt, period)
                for i in range(n):
                    if i:
                        device.set_hand_force(operator.hand_force(*device.true_tool_rows()))
                    device.advance(dt / n)
                    operator.step(device.hand_force(), dt / n)
        x_true, xd_true = device.true_tool_rows()
        device.set_hand_force(operator.hand_force(x_true, xd_true))
        tau, msg = self.station.cycle(t_ns, device.joint_angles(), device.hand_force(), inbox)
        device.send_joint_torques(tau)
        self._ticked = True

        self.record = (*self.station.record, *operator.x_hand, *xd_true, float(operator.phase))
        return msg

    def _tick_hardware(self, t_ns: int, inbox: SlaveForce | None) -> MasterState:
        """One period on a real device: read it, run the cycle, command it.

        A stalled device (no new servo tick for ``stall_periods`` periods) or one that
        reported an error is a FAULT: zero torque, and the forces off.
        """
        device, station = self.device, self.station
        q = device.joint_angles()
        if device.stalled or device.error():
            station.fault()
        tau, msg = station.cycle(t_ns, q, device.hand_force(), inbox)
        device.send_joint_torques(tau)
        if station.mode is Mode.FAULT:
            device.disable_forces()
        elif not self._ticked:
            device.enable_forces()  # the station runs: its first command is in the slot
        self._ticked = True
        xd = device.velocity().tolist()
        self.record = (*station.record, _NAN, _NAN, _NAN, *xd, _NAN)
        return msg

    def halt(self) -> None:
        """Command the safe torque: zero, held on the device from now on (the hand is the
        operator's, not commanded); a real device's forces off."""
        self.device.send_joint_torques([0.0, 0.0, 0.0])
        if not self.simulated:
            self.device.disable_forces()

    def close(self) -> None:
        """Release the device (a real one: forces off, servo loop stopped); idempotent."""
        if not self.simulated:
            self.device.close()

    def device_summary(self) -> dict | None:
        """A real device's own summary (library, calibration, buttons, faults, latency)."""
        return None if self.simulated else self.device.summary()
