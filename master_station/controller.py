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

import struct
from collections.abc import Sequence

import numpy as np

from common import vec3 as v
from common.arm import ArmWorkspace
from common.config import MasterConfig

_pack3 = struct.Struct("=3d").pack_into  # three floats into a float64 3-vector, in place


class MasterImpedanceController:
    """Eq. (14)-(15): joint torques that make the device behave as the impedance (12)."""

    aux: tuple[float, ...] = ()
    """The paper's sample (6) carries no scheme payload (:mod:`common.schemes`)."""

    def __init__(self, config: MasterConfig, arm: ArmWorkspace, position_scale: float) -> None:
        self.arm = arm
        self.kf = config.force_scale
        self.kp = position_scale
        self.port_power_w = 0.0
        self.inv_mass = tuple(1.0 / m for m in config.mass_kg)
        self.damping = tuple(config.damping_n_s_per_m)
        self.stiffness = tuple(config.stiffness_n_per_m)
        # Pinocchio's inputs of a step, written in place: qd_hat and qdd_d.
        self._qd_hat = np.zeros(3)
        self._qdd_d = np.zeros(3)

    def reset(self) -> None:
        """The controller is static: nothing to forget."""

    def step(
        self,
        q: np.ndarray,
        x_m: Sequence[float],
        jac: np.ndarray | Sequence[Sequence[float]],
        xd_hat: Sequence[float],
        f_h: Sequence[float],
        f_e_delayed: Sequence[float],
        peer: object = None,
        gain: float = 1.0,
        dt: float = 0.0,
    ) -> list[float]:
        """Joint torques tau_m (N m) for one cycle.

        ``jac``: the translational Jacobian, an array or its three rows. Plain floats per
        axis (:mod:`common.vec3`'s operations written out, in their order); numpy only
        into Pinocchio. ``peer``, ``gain``, ``dt``: the scheme interface
        (:mod:`common.schemes`); this law needs only ``f_e_delayed``, already faded.
        Port power: F_e^Td . k_p xd_hat_m, into the channel.
        """
        kf = self.kf
        im0, im1, im2 = self.inv_mass
        b0, b1, b2 = self.damping
        k0, k1, k2 = self.stiffness
        x0, x1, x2 = x_m
        v0, v1, v2 = xd_hat
        h0, h1, h2 = f_h
        e0, e1, e2 = f_e_delayed
        self.port_power_w = self.kp * (e0 * v0 + e1 * v1 + e2 * v2)
        # F_h - k_f F_e^Td, (10) in (12); eq. (12) solved for xdd_m: the bracket of (14)
        # times Mm^-1, with xd_hat_m from (11)
        a0 = im0 * ((h0 - kf * e0) - (b0 * v0 + k0 * x0))
        a1 = im1 * ((h1 - kf * e1) - (b1 * v1 + k1 * x1))
        a2 = im2 * ((h2 - kf * e2) - (b2 * v2 + k2 * x2))
        j = jac.tolist() if isinstance(jac, np.ndarray) else jac
        t0, t1, t2 = self._computed_torque(q, j, a0, a1, a2, v0, v1, v2)
        (j00, j01, j02), (j10, j11, j12), (j20, j21, j22) = j
        # the -F_h of (13)-(14), through (15): - J^T F_h
        return [
            t0 - (j00 * h0 + j10 * h1 + j20 * h2),
            t1 - (j01 * h0 + j11 * h1 + j21 * h2),
            t2 - (j02 * h0 + j12 * h1 + j22 * h2),
        ]

    def _computed_torque(
        self,
        q: np.ndarray,
        j: Sequence[Sequence[float]],
        a0: float,
        a1: float,
        a2: float,
        v0: float,
        v1: float,
        v2: float,
    ) -> list[float]:
        """Eq. (14)-(15) via (5): J^T (H_m a_d + C_m xd_hat_m + G_m), one RNEA call.

        ``j``: the Jacobian's rows; ``a0..a2``: the desired Cartesian acceleration a_d of
        (12); ``v0..v2``: xd_hat_m. Returns rnea(q, qd_hat, J^-1 (a_d - Jd qd_hat)).
        """
        (i00, i01, i02), (i10, i11, i12), (i20, i21, i22) = v.inv(j, self.arm.min_abs_det)
        # eq. (5) folded in: Cartesian acceleration to joints, no Cartesian H_m, C_m formed
        u0 = i00 * v0 + i01 * v1 + i02 * v2  # qd_hat = J^-1 xd_hat
        u1 = i10 * v0 + i11 * v1 + i12 * v2
        u2 = i20 * v0 + i21 * v1 + i22 * v2
        qd_hat = self._qd_hat
        _pack3(qd_hat, 0, u0, u1, u2)
        (d00, d01, d02), (d10, d11, d12), (d20, d21, d22) = self.arm.jacobian_dot_rows(q, qd_hat)
        a0 -= d00 * u0 + d01 * u1 + d02 * u2  # a_d - Jd qd_hat
        a1 -= d10 * u0 + d11 * u1 + d12 * u2
        a2 -= d20 * u0 + d21 * u1 + d22 * u2
        qdd_d = self._qdd_d
        _pack3(
            qdd_d,
            0,
            i00 * a0 + i01 * a1 + i02 * a2,
            i10 * a0 + i11 * a1 + i12 * a2,
            i20 * a0 + i21 * a1 + i22 * a2,
        )
        return self.arm.inverse_dynamics_list(q, qd_hat, qdd_d)
