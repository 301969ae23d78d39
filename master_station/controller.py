"""Master impedance controller, eq. (12)-(15).

The desired closed loop (12) is  Mm xdd_m + Bm xd_m + Km x_m = F_h - k_f F_e^Td.
Solving the Cartesian dynamics (3) for the force that realises it gives (13)-(14):

    F_m = H_m Mm^-1 [F_h - k_f F_e^Td - Bm xd_hat_m - Km x_m] + C_m xd_hat_m + G_m - F_h

with the velocity replaced by the differentiator's estimate. Mapped to the joints by
(15), tau_m = J^T F_m, and written with the joint-space terms of (5) this is a computed
torque on the desired Cartesian acceleration a_d = Mm^-1 [...]:

    tau_m = H J^-1 (a_d - Jd qd_hat) + C(q, qd_hat) qd_hat + g - J^T F_h,   qd_hat = J^-1 xd_hat

which is one recursive Newton-Euler call, rnea(q, qd_hat, J^-1 (a_d - Jd qd_hat)).
"""

from __future__ import annotations

import numpy as np

from common.arm import ArmWorkspace
from common.config import MasterConfig


class MasterImpedanceController:
    """Eq. (14)-(15): joint torques that make the device behave as the impedance (12)."""

    def __init__(self, config: MasterConfig, arm: ArmWorkspace) -> None:
        self.arm = arm
        self.kf = config.force_scale
        self.inv_mass = 1.0 / np.array(config.mass_kg)
        self.damping = np.array(config.damping_n_s_per_m)
        self.stiffness = np.array(config.stiffness_n_per_m)

    def reset(self) -> None:
        """The controller is static: nothing to forget."""

    def step(
        self,
        q: np.ndarray,
        x_m: np.ndarray,
        jac: np.ndarray,
        xd_hat: np.ndarray,
        f_h: np.ndarray,
        f_e_delayed: np.ndarray,
    ) -> np.ndarray:
        """Joint torques tau_m (N m) for one cycle."""
        accel_d = self.inv_mass * (
            f_h - self.kf * f_e_delayed - self.damping * xd_hat - self.stiffness * x_m
        )
        qd_hat = self.arm.solve(jac, xd_hat)
        jdot_qd = self.arm.jacobian_dot(q, qd_hat) @ qd_hat
        qdd_d = self.arm.solve(jac, accel_d - jdot_qd)
        return self.arm.inverse_dynamics(q, qd_hat, qdd_d) - jac.T @ f_h
