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

from collections.abc import Sequence

import numpy as np

from common import vec3 as v
from common.arm import ArmWorkspace
from common.config import MasterConfig


class MasterImpedanceController:
    """Eq. (14)-(15): joint torques that make the device behave as the impedance (12)."""

    def __init__(self, config: MasterConfig, arm: ArmWorkspace) -> None:
        self.arm = arm
        self.kf = config.force_scale
        self.inv_mass = tuple(1.0 / m for m in config.mass_kg)
        self.damping = tuple(config.damping_n_s_per_m)
        self.stiffness = tuple(config.stiffness_n_per_m)

    def reset(self) -> None:
        """The controller is static: nothing to forget."""

    def step(
        self,
        q: np.ndarray,
        x_m: Sequence[float],
        jac: np.ndarray,
        xd_hat: Sequence[float],
        f_h: Sequence[float],
        f_e_delayed: Sequence[float],
    ) -> np.ndarray:
        """Joint torques tau_m (N m) for one cycle."""
        force_error = v.sub(f_h, v.scale(self.kf, f_e_delayed))  # F_h - k_f F_e^Td, (10) in (12)
        # eq. (12) solved for xdd_m: the bracket of (14) times Mm^-1, with xd_hat_m from (11)
        accel_d = v.mul(
            self.inv_mass,
            v.sub(force_error, v.add(v.mul(self.damping, xd_hat), v.mul(self.stiffness, x_m))),
        )
        j = jac.tolist()
        j_inv = v.inv(j, self.arm.min_abs_det)
        # eq. (5) folded in: Cartesian acceleration to joints, no Cartesian H_m, C_m formed
        qd_hat = np.array(v.matvec(j_inv, xd_hat))
        jdot_qd = v.matvec(self.arm.jacobian_dot(q, qd_hat).tolist(), qd_hat.tolist())
        qdd_d = np.array(v.matvec(j_inv, v.sub(accel_d, jdot_qd)))
        # eq. (14)-(15) via (5): J^T (H_m a_d + C_m xd_hat_m + G_m), one RNEA call
        tau = self.arm.inverse_dynamics(q, qd_hat, qdd_d)
        return tau - np.array(v.matTvec(j, f_h))  # the -F_h of (13)-(14), through (15)
