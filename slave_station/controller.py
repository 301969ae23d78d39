"""Slave controller: passive impedance second-order sliding mode, eq. (16)-(25).

Errors against the scaled, delayed master (16): x~ = x_s - k_p x_m^Td (and likewise for
the estimated velocity and acceleration). With I_ep(t0) = Ms x~'' + Bs x~' + Ks x~ at the
engagement time t0 and the vanishing term D(t) = I_ep(t0) e^(-kappa (t - t0)):

    I_e   = Ms x~'' + Bs x~' + Ks x~ + F_e                       (17)
    I_q   = I_e - D(t)                      (defined under (19))   I_q(t0) = F_e(t0)
    F(t)  = Ks x~ + F_e - D(t)              (defined under (18))
    xd_r  = k_p xd_m^Td - Ms^-1 [Bs x~ + int F] - Ms^-1 Ki int int sign(I_q)     (18)
    xdd_r = k_p xdd_m^Td - Ms^-1 [Bs x~' + F] - Ms^-1 Ki int sign(I_q)           (19)
    Omega = xd_s - xd_r                                                          (22)
    F_s   = H_s xdd_r + C_s xd_r + G_s + F_e - Kg Omega                          (24)

and in joint space, with qd_r = J^-1 xd_r, qdd_r = J^-1 (xdd_r - Jd qd_r):

    tau_s = H qdd_r + C(q, qd_hat) qd_r + g + J^T (F_e - Kg Omega)

The model terms H_s xdd_r + C_s xd_r + G_s of (20) are evaluated from the known model
(Pinocchio), not as a regressor Y_r Theta, so (25) is (24) itself. (21) and (23), the
open-loop error dynamics and Omega', are analysis only: nothing here computes them.

Velocities and accelerations are the slave's own Levant estimates (eq. 11). The
controller does not know the delay. It engages on its first step, or again whenever
``reset`` is called (the station does so when the first master sample arrives): t0 is
set, I_ep(t0) computed and the integrals cleared, so that I_q(t0) = F_e(t0) (zero off
contact) by construction and no reaching phase remains. The integrals advance by
explicit Euler over the time that actually elapsed between steps.

Holding (the station's HOLD mode, :mod:`common.safety`): with the references still
(xd_ref = xdd_ref = 0) and the integrals frozen, C = int F + Ki int int sign(I_q) is a
constant, so (18) gives xd_r = -Ms^-1 (Bs x~ + C) and its derivative xdd_r = -Ms^-1 Bs x~'
(the F and Ki int sign(I_q) terms of (19) are the derivatives of the frozen integrals).
With Omega -> 0 the arm settles at x~ = -C / Bs: :meth:`hold_point` places the reference
so that this is where the arm is. Nothing winds up while the peer is away.

Cartesian arithmetic uses :mod:`common.vec3` (tuples); numpy only crosses into Pinocchio.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from common import vec3 as v
from common.arm import ArmWorkspace
from common.config import SlaveConfig

_ZERO = (0.0, 0.0, 0.0)


class SosmImpedanceController:
    """Eq. (16)-(25) on the Catalyst-5; one object per slave station."""

    def __init__(self, config: SlaveConfig, arm: ArmWorkspace) -> None:
        self.arm = arm
        self.kp = config.position_scale
        self.ms = tuple(config.mass_kg)
        self.inv_ms = tuple(1.0 / m for m in config.mass_kg)
        self.bs = tuple(config.damping_n_s_per_m)
        self.ks = tuple(config.stiffness_n_per_m)
        self.kg = tuple(config.kg)
        self.ki = tuple(config.ki)
        self.kappa = config.kappa_per_s
        self.implicit_sign = config.sign == "implicit"
        self.reset()

    def reset(self) -> None:
        """Disengage: clear the integrals and forget t0; the next step engages."""
        self.engaged = False
        self.t0_s = 0.0
        self.i_ep0 = _ZERO
        self.int_f = _ZERO
        self.int_sign = _ZERO
        self.int2_sign = _ZERO
        # Integrands of the last step, integrated over the interval to the next one.
        self._last_f = _ZERO
        self._last_sign = _ZERO
        # Outputs of the last step, for telemetry.
        self.iq = _ZERO
        self.omega = _ZERO

    def engage(
        self, t_s: float, e: Sequence[float], ed: Sequence[float], edd: Sequence[float]
    ) -> None:
        """Start the sliding mode at ``t_s`` from the current errors, bumpless.

        I_q(t0) = F_e(t0) through the vanishing term, and Omega(t0) = 0 through the
        integration constant of int F in (18): int F(t0) = -Ms x~'(t0) - Bs x~(t0), so that
        xd_r(t0) = xd_s(t0). The paper leaves that constant free; with int F(t0) = 0 the
        reference velocity would demand Bs/Ms x~(t0) (0.85 m/s for a 1.7 cm offset) at
        once, and Omega would go through a reaching phase of tens of newtons of I_q.
        """
        self.reset()
        self.engaged = True
        self.t0_s = t_s
        # I_ep(t0), defined under (19); t0 is this engagement, not the paper's t = 0.
        self.i_ep0 = v.add3(v.mul(self.ms, edd), v.mul(self.bs, ed), v.mul(self.ks, e))
        # int F of (18)/(22): departs from the paper's int_0^t (= 0 at t0), bumpless start.
        self.int_f = v.scale(-1.0, v.add(v.mul(self.ms, ed), v.mul(self.bs, e)))

    def hold_point(self, x_s: Sequence[float]) -> tuple[float, float, float]:
        """The still reference at which the held law (integrals frozen) keeps the arm at x_s."""
        c = v.add(self.int_f, v.mul(self.ki, self.int2_sign))
        return tuple(x + ci / b for x, ci, b in zip(x_s, c, self.bs, strict=True))  # type: ignore[return-value]

    def step(
        self,
        t_s: float,
        q: np.ndarray,
        x_s: Sequence[float],
        jac: np.ndarray,
        xd_s: Sequence[float],
        xdd_s: Sequence[float],
        x_ref: Sequence[float],
        xd_ref: Sequence[float],
        xdd_ref: Sequence[float],
        f_e: Sequence[float],
        dt: float,
        hold: bool = False,
    ) -> tuple[float, float, float]:
        """Joint torques tau_s (N m) for one cycle; references are k_p times the master's.

        ``dt`` is the time since the previous step: the integrals first advance over it
        (explicit Euler, with the integrands of that step), then the law is evaluated.
        ``hold``: the integrals stay frozen and (19) is the derivative of the frozen (18)
        (module docstring); the references must then be still.
        """
        if self.engaged and not hold:  # the integrals of (18)-(19): explicit Euler
            self.int_f = v.add(self.int_f, v.scale(dt, self._last_f))
            self.int2_sign = v.add(self.int2_sign, v.scale(dt, self.int_sign))
            self.int_sign = v.add(self.int_sign, v.scale(dt, self._last_sign))
        e = v.sub(x_s, x_ref)  # tracking errors x~, x~', x~'' of (16)
        ed = v.sub(xd_s, xd_ref)
        edd = v.sub(xdd_s, xdd_ref)
        if not self.engaged:
            self.engage(t_s, e, ed, edd)
        # vanishing term of (18)-(19), I_ep(t0) e^(-kappa t) with t counted from t0
        vanishing = v.scale(math.exp(-self.kappa * (t_s - self.t0_s)), self.i_ep0)
        ks_e = v.mul(self.ks, e)
        impedance = v.add3(v.mul(self.ms, edd), v.mul(self.bs, ed), ks_e)
        self.iq = v.sub(v.add(impedance, f_e), vanishing)  # I_q (under (19)): (17) - vanishing
        f_t = v.sub(v.add(ks_e, f_e), vanishing)  # F(t), defined under (18)
        ki_int2 = v.mul(self.ki, self.int2_sign)
        ki_int1 = v.mul(self.ki, self.int_sign)
        # eq. (18): nominal reference velocity xd_r
        xd_r = v.sub(xd_ref, v.mul(self.inv_ms, v.add3(v.mul(self.bs, e), self.int_f, ki_int2)))
        if hold:  # d/dt of the held (18): the integrals are constant
            xdd_r = v.sub(xdd_ref, v.mul(self.inv_ms, v.mul(self.bs, ed)))
        else:  # eq. (19): xdd_r in closed form, not a numerical derivative of xd_r
            xdd_r = v.sub(xdd_ref, v.mul(self.inv_ms, v.add3(v.mul(self.bs, ed), f_t, ki_int1)))
        self.omega = v.sub(xd_s, xd_r)  # eq. (22), its first form: Omega = xd_s - xd_r

        tau = self._joint_torques(q, jac, xd_s, xd_r, xdd_r, f_e)
        self._last_f = f_t
        self._last_sign = self._sign(self.iq, dt)
        return tau

    def _joint_torques(self, q: np.ndarray, jac: np.ndarray, xd_s: Sequence[float],
                       xd_r: Sequence[float], xdd_r: Sequence[float],
                       f_e: Sequence[float]) -> tuple[float, float, float]:  # fmt: skip
        """Eq. (24) in joint space with the terms of (5); (20) from the model, not a regressor."""
        j = jac.tolist()
        j_inv = v.inv(j, self.arm.min_abs_det)
        qd_hat = np.array(v.matvec(j_inv, xd_s))
        qd_r = v.matvec(j_inv, xd_r)
        jdot = self.arm.jacobian_dot(q, qd_hat).tolist()
        qdd_r = v.matvec(j_inv, v.sub(xdd_r, v.matvec(jdot, qd_r)))
        h = self.arm.mass_matrix(q).tolist()
        c = self.arm.coriolis(q, qd_hat).tolist()
        g = self.arm.gravity(q).tolist()
        wrench = v.sub(f_e, v.mul(self.kg, self.omega))  # F_e - Kg Omega of (24)
        # eq. (24) in joint space: tau_s = J^T F_s, as (15) on the master
        return v.add(v.add(v.matvec(h, qdd_r), v.matvec(c, qd_r)), v.add(g, v.matTvec(j, wrench)))

    def _sign(self, iq: Sequence[float], h: float) -> tuple[float, float, float]:
        """sign(I_q) of (18)-(19) integrated over the next step: explicit, or implicit.

        ``explicit`` is the paper's sign; ``implicit`` (set-valued) departs from it.

        Implicit: the sliding dynamics that the integrals impose, I_q' = -Ki s (Omega = 0),
        stepped backward, I_q+ = I_q - h Ki s with s in Sign(I_q+), give s = I_q / (h Ki)
        clipped to [-1, 1] (Acary & Brogliato 2010): the sign, until I_q is within one
        step's reach of zero, where it lands there instead of overshooting to the other
        side. s(0) = 0, so I_q(t0) = 0 stays exact. ``h``: the step just taken (the loop
        period), used for the next.
        """
        if not self.implicit_sign or h <= 0.0:
            return v.sign(iq)
        return tuple(
            max(-1.0, min(1.0, q / (h * k))) for q, k in zip(iq, self.ki, strict=True)
        )  # type: ignore[return-value]
