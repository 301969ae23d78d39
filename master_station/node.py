"""The master side as one unit a driver ticks: station cycle + simulated device + operator.

A tick is what one 1 ms period of the real system does: the operator's hand pushes on
the device, the station senses and computes, the device moves under the torque. The
same ``tick`` runs under the lockstep clock and under the real-time runner.
"""

from __future__ import annotations

import numpy as np

from common.config import ScenarioConfig
from common.interval import SampleInterval, substeps
from common.messages import MasterState, SlaveForce
from common.telemetry import vector_columns
from master_station import station
from master_station.operator import Operator
from master_station.phantom import SimulatedPhantom

COLUMNS = list(station.COLUMNS) + vector_columns("x_d") + vector_columns("xd_true_m") + ["phase"]


class MasterNode:
    """Master station driving a simulated Phantom held by a simulated operator."""

    def __init__(self, config: ScenarioConfig) -> None:
        self.config = config
        self.station = station.MasterStation(config)
        self.operator = Operator(config.operator)
        q0 = self.station.arm.inverse_kinematics(np.array(config.operator.start_m))
        self.device = SimulatedPhantom(q0)
        self.record: tuple[float, ...] = (0.0,) * len(COLUMNS)
        self._interval = SampleInterval(config.period_s)
        self._held: tuple | None = None  # (torque, hand force) since the last tick

    def tick(self, t_ns: int, inbox: SlaveForce | None) -> MasterState:
        """One period: move device and operator to ``t_ns``, then hand force and cycle.

        The torque and hand force of the previous tick are held over the interval.
        """
        dt = self._interval(t_ns)
        device, operator = self.device, self.operator
        if self._held is not None:
            tau, f_h = self._held
            period = self.config.period_s
            if dt == period:  # the usual tick: substeps(period, period) is 1
                device.actuate(tau, f_h, dt)
                operator.step(f_h, dt)
            else:
                # The torque is held (zero-order hold); the hand acts continuously: over a
                # stall it is re-evaluated every nominal period (common.interval.substeps).
                n = substeps(dt, period)
                for i in range(n):
                    if i:
                        f_h = operator.hand_force(*device.true_tool_rows())
                    device.actuate(tau, f_h, dt / n)
                    operator.step(f_h, dt / n)
        x_true, xd_true = device.true_tool_rows()
        f_h = operator.hand_force(x_true, xd_true)
        tau, msg = self.station.cycle(t_ns, device.sense(), f_h, inbox)
        self._held = (tau, f_h)

        self.record = (*self.station.record, *operator.x_hand, *xd_true, float(operator.phase))
        return msg

    def halt(self) -> None:
        """Command the safe torque: zero, held on the device from now on."""
        f_h = self._held[1] if self._held is not None else [0.0, 0.0, 0.0]
        self._held = ([0.0, 0.0, 0.0], f_h)  # the hand is the operator's, not commanded
