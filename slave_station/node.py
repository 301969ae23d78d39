"""The slave side as one unit a driver ticks: station cycle + simulated robot + plane.

The same ``tick`` runs under the lockstep clock and under the real-time runner. The
robot is the one ``[slave] robot`` and ``model`` name (:mod:`slave_station.robot`): by
default the simulated Catalyst-5.
"""

from __future__ import annotations

from common.config import ScenarioConfig
from common.interval import SampleInterval
from common.messages import MasterState, SlaveForce
from common.telemetry import vector_columns
from slave_station import station
from slave_station.robot import make_robot

COLUMNS = list(station.COLUMNS) + vector_columns("xd_true_s")


class SlaveNode:
    """Slave station driving a simulated robot against the virtual plane."""

    def __init__(self, config: ScenarioConfig) -> None:
        self.config = config
        self.station = station.SlaveStation(config)
        self.robot = make_robot(config, self.station.kinematics)
        self.record: tuple[float, ...] = (0.0,) * len(COLUMNS)
        self._interval = SampleInterval(config.period_s)
        self._tau: list[float] | None = None  # torque held since the previous tick

    def tick(self, t_ns: int, inbox: MasterState | None) -> SlaveForce:
        """One period: move the robot to ``t_ns`` under the held torque, then cycle.

        The station senses and computes the torque held until the next tick.
        """
        dt = self._interval(t_ns)
        if self._tau is not None:
            self.robot.actuate(self._tau, dt, self.config.period_s)
        robot = self.robot
        q, f_e = robot.sense()
        self._tau, msg = self.station.cycle(t_ns, q, f_e, inbox)
        self.record = (*self.station.record, *robot.true_tool_rows()[1])
        return msg

    def halt(self) -> None:
        """Command the safe torque: zero, held on the robot from now on."""
        self._tau = [0.0, 0.0, 0.0]
