"""Slave station cycle: sense, estimate, control, publish. Pure: no clock, no I/O.

One cycle, given the time, the encoder angles, the wrist force F_e and the master sample
due this tick from the playout buffer (or None):

1. forward kinematics x_s = f(q_s) and the Jacobian;
2. Levant differentiator (11) on x_s: xd_hat_s, xdd_hat_s;
3. references k_p x_m^Td, k_p xd_m^Td, k_p xdd_m^Td from the last good master sample
   (before the first one: hold the pose the slave had when it started);
4. SOSM impedance law (18)-(25);
5. the outgoing sample (7) for the master: F_e.

Each cycle leaves its telemetry row in ``record``, a tuple in the order of ``COLUMNS``.
"""

from __future__ import annotations

import numpy as np

from common import vec3 as v
from common.arm import ArmWorkspace
from common.config import ScenarioConfig
from common.differentiator import LevantDifferentiator
from common.interval import SampleInterval
from common.messages import MasterState, SlaveForce
from common.telemetry import joint_columns, vector_columns
from slave_station.catalyst import CATALYST_5
from slave_station.controller import SosmImpedanceController

COLUMNS = (
    ["t"]
    + vector_columns("x_s")
    + vector_columns("x_ref")
    + vector_columns("xd_ref")
    + vector_columns("xd_hat_s")
    + vector_columns("xdd_hat_s")
    + vector_columns("f_e")
    + vector_columns("iq")
    + vector_columns("omega")
    + joint_columns("tau")
    + joint_columns("q_s")
    + ["rx_delay_s", "rx_seq", "engaged"]
)


class SlaveStation:
    """The slave's control cycle around a Catalyst-5 (real or simulated)."""

    def __init__(self, config: ScenarioConfig) -> None:
        self.config = config
        self.period_s = config.period_s
        self.interval = SampleInterval(config.period_s)
        self.kp = config.slave.position_scale
        self.arm = ArmWorkspace(CATALYST_5)
        self.differentiator = LevantDifferentiator(config.slave.differentiator)
        self.controller = SosmImpedanceController(config.slave, self.arm)
        self.record: tuple[float, ...] = (0.0,) * len(COLUMNS)
        self.reset()

    def reset(self) -> None:
        """Forget every estimate, the references and the sliding-mode state."""
        self.differentiator.reset()
        self.controller.reset()
        self.x_ref: tuple[float, float, float] | None = None
        self.xd_ref = (0.0, 0.0, 0.0)
        self.xdd_ref = (0.0, 0.0, 0.0)
        self.have_master = False
        self.rx_delay_s = float("nan")
        self.rx_seq = -1  # seq of the master sample in force; -1 before the first
        self.seq = 0
        self.interval.reset()

    def cycle(
        self, t_ns: int, q_s: np.ndarray, f_e: np.ndarray, inbox: MasterState | None
    ) -> tuple[np.ndarray, SlaveForce]:
        """One control period: joint torques for the robot and the sample for the master."""
        t_s = t_ns * 1e-9
        dt = self.interval(t_ns)
        x_np, jac = self.arm.forward(q_s)
        x_s = x_np.tolist()
        f = f_e.tolist()
        _, w1, w2 = self.differentiator.step(x_s, dt)
        if inbox is not None:
            # eq. (9): the references are k_p times the delayed master sample (6).
            self.x_ref = v.scale(self.kp, inbox.x_m)
            self.xd_ref = v.scale(self.kp, inbox.xd_m)
            self.xdd_ref = v.scale(self.kp, inbox.xdd_m)
            self.rx_delay_s = (t_ns - inbox.t_send_ns) * 1e-9
            self.rx_seq = inbox.seq
            if not self.have_master:  # engage on the first master sample
                self.have_master = True
                self.controller.reset()
        elif self.x_ref is None:  # no master yet: hold the initial pose
            self.x_ref = tuple(x_s)
        tau = self.controller.step(
            t_s, q_s, x_s, jac, w1, w2, self.x_ref, self.xd_ref, self.xdd_ref, f, dt
        )
        msg = SlaveForce(seq=self.seq, t_send_ns=t_ns, f_e=tuple(f))
        self.seq += 1

        self.record = (
            t_s, *x_s, *self.x_ref, *self.xd_ref, *w1, *w2, *f, *self.controller.iq,
            *self.controller.omega, *tau.tolist(), *q_s.tolist(), self.rx_delay_s, self.rx_seq,
            1.0 if self.have_master else 0.0,
        )  # fmt: skip
        return tau, msg
