"""Master station cycle: sense, estimate, control, publish. Pure: no clock, no I/O.

One cycle, given the time, the device's joint angles, the force sensor's F_h and the
slave force due this tick from the playout buffer (or None):

1. forward kinematics x_m = f(q_m) and the Jacobian;
2. Levant differentiator (11) on x_m: xd_hat_m, xdd_hat_m;
3. impedance law (14)-(15) with the last good F_e^Td (zero before the first one);
4. the outgoing sample (6) for the slave: x_m, xd_hat_m, xdd_hat_m.

Each cycle leaves its telemetry row in ``record``, a tuple in the order of ``COLUMNS``.
"""

from __future__ import annotations

import numpy as np

from common.arm import ArmWorkspace
from common.config import ScenarioConfig
from common.differentiator import LevantDifferentiator
from common.interval import SampleInterval
from common.messages import MasterState, SlaveForce
from common.telemetry import joint_columns, vector_columns
from master_station.controller import MasterImpedanceController
from master_station.phantom import PHANTOM_PREMIUM_1_0

COLUMNS = (
    ["t"]
    + vector_columns("x_m")
    + vector_columns("xd_hat_m")
    + vector_columns("xdd_hat_m")
    + vector_columns("f_h")
    + vector_columns("f_e_delayed")
    + joint_columns("q_m")
    + joint_columns("tau_m")
    + ["rx_delay_s", "rx_seq"]
)


class MasterStation:
    """The master's control cycle around a Phantom Premium 1.0 (real or simulated)."""

    def __init__(self, config: ScenarioConfig) -> None:
        self.config = config
        self.period_s = config.period_s
        self.interval = SampleInterval(config.period_s)
        self.arm = ArmWorkspace(PHANTOM_PREMIUM_1_0)
        self.differentiator = LevantDifferentiator(config.master.differentiator)
        self.controller = MasterImpedanceController(config.master, self.arm)
        self.record: tuple[float, ...] = (0.0,) * len(COLUMNS)
        self.reset()

    def reset(self) -> None:
        """Forget every estimate and the last force received."""
        self.differentiator.reset()
        self.controller.reset()
        self.f_e_delayed: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.rx_delay_s = float("nan")
        self.rx_seq = -1  # seq of the slave sample in force; -1 before the first
        self.seq = 0
        self.interval.reset()

    def cycle(
        self, t_ns: int, q_m: np.ndarray, f_h: np.ndarray, inbox: SlaveForce | None
    ) -> tuple[np.ndarray, MasterState]:
        """One control period: joint torques for the device and the sample for the slave."""
        if inbox is not None:
            self.f_e_delayed = inbox.f_e
            self.rx_delay_s = (t_ns - inbox.t_send_ns) * 1e-9
            self.rx_seq = inbox.seq
        dt = self.interval(t_ns)
        x_np, jac = self.arm.forward(q_m)
        x = tuple(x_np.tolist())
        f = f_h.tolist() if isinstance(f_h, np.ndarray) else f_h
        _, w1, w2 = self.differentiator.step(x, dt)
        tau = self.controller.step(q_m, x, jac, w1, f, self.f_e_delayed)
        msg = MasterState(seq=self.seq, t_send_ns=t_ns, x_m=x, xd_m=w1, xdd_m=w2)
        self.seq += 1

        self.record = (
            t_ns * 1e-9, *x, *w1, *w2, *f, *self.f_e_delayed, *q_m.tolist(), *tau.tolist(),
            self.rx_delay_s, self.rx_seq,
        )  # fmt: skip
        return tau, msg
