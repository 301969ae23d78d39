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
        if self._held is not None:
            tau, f_h = self._held
            # The torque is held (zero-order hold); the hand acts continuously: over a
            # stall it is re-evaluated every nominal period (common.interval.substeps).
            n = substeps(dt, self.config.period_s)
            for i in range(n):
                if i:
                    x_i, xd_i = self.device.true_tool()
                    f_h = self.operator.hand_force(x_i.tolist(), xd_i.tolist())
                self.device.actuate(tau, f_h, dt / n)
                self.operator.step(f_h, dt / n)
        x_true, xd_true = self.device.true_tool()
        xd_true = xd_true.tolist()
        f_h = self.operator.hand_force(x_true.tolist(), xd_true)
        tau, msg = self.station.cycle(t_ns, self.device.sense(), f_h, inbox)
        self._held = (tau, f_h)

        self.record = (
            *self.station.record,
            *self.operator.x_hand,
            *xd_true,
            float(self.operator.phase),
        )
        return msg

    def halt(self) -> None:
        """Command the safe torque: zero, held on the device from now on."""
        f_h = self._held[1] if self._held is not None else [0.0, 0.0, 0.0]
        self._held = ([0.0, 0.0, 0.0], f_h)  # the hand is the operator's, not commanded
