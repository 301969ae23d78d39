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
import struct
from collections.abc import Sequence

import numpy as np

from common import vec3 as v
from common.arm import ArmWorkspace
from common.config import SlaveConfig

_ZERO = (0.0, 0.0, 0.0)
_pack3 = struct.Struct("=3d").pack_into  # three floats into a float64 3-vector, in place


class SosmImpedanceController:
    """Eq. (16)-(25) on the Catalyst-5; one object per slave station."""

    aux: tuple[float, ...] = ()
    """The paper's sample (7) carries no scheme payload (:mod:`common.schemes`)."""

    def __init__(self, config: SlaveConfig, arm: ArmWorkspace) -> None:
        self.arm = arm
        self.port_power_w = 0.0
        self.kp = config.position_scale
        self.ms = tuple(config.mass_kg)
        self.inv_ms = tuple(1.0 / m for m in config.mass_kg)
        self.bs = tuple(config.damping_n_s_per_m)
        self.ks = tuple(config.stiffness_n_per_m)
        self.kg = tuple(config.kg)
        self.ki = tuple(config.ki)
        self.kappa = config.kappa_per_s
        self.implicit_sign = config.sign == "implicit"
        self._qd_hat = np.zeros(3)  # Pinocchio's input of a step, written in place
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
        peer: object = None,
    ) -> tuple[float, float, float]:
        """Joint torques tau_s (N m) for one cycle; references are k_p times the master's.

        ``dt`` is the time since the previous step: the integrals first advance over it
        (explicit Euler, with the integrands of that step), then the law is evaluated.
        ``hold``: the integrals stay frozen and (19) is the derivative of the frozen (18)
        (module docstring); the references must then be still. ``peer``: the scheme
        interface (:mod:`common.schemes`), unused: the references carry the master.
        Port power: -F_e . xd_ref, into the channel.
        """
        bs0, bs1, bs2 = self.bs
        (ki0, ki1, ki2), (im0, im1, im2) = self.ki, self.inv_ms
        if self.engaged and not hold:
            self._advance_integrals(dt)
        # tracking errors x~, x~', x~'' of (16)
        e0, e1, e2 = x_s[0] - x_ref[0], x_s[1] - x_ref[1], x_s[2] - x_ref[2]
        ed0, ed1, ed2 = xd_s[0] - xd_ref[0], xd_s[1] - xd_ref[1], xd_s[2] - xd_ref[2]
        edd0, edd1, edd2 = xdd_s[0] - xdd_ref[0], xdd_s[1] - xdd_ref[1], xdd_s[2] - xdd_ref[2]
        if not self.engaged:
            self.engage(t_s, (e0, e1, e2), (ed0, ed1, ed2), (edd0, edd1, edd2))
        fe0, fe1, fe2 = f_e
        self.port_power_w = -(fe0 * xd_ref[0] + fe1 * xd_ref[1] + fe2 * xd_ref[2])
        f_t = self._sliding_terms(t_s, e0, e1, e2, ed0, ed1, ed2, edd0, edd1, edd2, fe0, fe1, fe2)
        ft0, ft1, ft2 = f_t
        i_f, i1, i2 = self.int_f, self.int_sign, self.int2_sign
        # eq. (18): nominal reference velocity xd_r
        xdr0 = xd_ref[0] - im0 * ((bs0 * e0 + i_f[0]) + ki0 * i2[0])
        xdr1 = xd_ref[1] - im1 * ((bs1 * e1 + i_f[1]) + ki1 * i2[1])
        xdr2 = xd_ref[2] - im2 * ((bs2 * e2 + i_f[2]) + ki2 * i2[2])
        if hold:  # d/dt of the held (18): the integrals are constant
            xddr0 = xdd_ref[0] - im0 * (bs0 * ed0)
            xddr1 = xdd_ref[1] - im1 * (bs1 * ed1)
            xddr2 = xdd_ref[2] - im2 * (bs2 * ed2)
        else:  # eq. (19): xdd_r in closed form, not a numerical derivative of xd_r
            xddr0 = xdd_ref[0] - im0 * ((bs0 * ed0 + ft0) + ki0 * i1[0])
            xddr1 = xdd_ref[1] - im1 * ((bs1 * ed1 + ft1) + ki1 * i1[1])
            xddr2 = xdd_ref[2] - im2 * ((bs2 * ed2 + ft2) + ki2 * i1[2])
        # eq. (22), its first form: Omega = xd_s - xd_r
        self.omega = (xd_s[0] - xdr0, xd_s[1] - xdr1, xd_s[2] - xdr2)

        tau = self._joint_torques(q, jac, xd_s, (xdr0, xdr1, xdr2), (xddr0, xddr1, xddr2), f_e)
        self._last_f = f_t
        self._last_sign = self._sign(self.iq, dt)
        return tau

    def _advance_integrals(self, dt: float) -> None:
        """The integrals of (18)-(19) over the ``dt`` since the last step: explicit Euler,
        with that step's integrands F and sign(I_q)."""
        i_f, i1, i2, lf, ls = (
            self.int_f,
            self.int_sign,
            self.int2_sign,
            self._last_f,
            self._last_sign,
        )
        self.int_f = (i_f[0] + dt * lf[0], i_f[1] + dt * lf[1], i_f[2] + dt * lf[2])
        self.int2_sign = (i2[0] + dt * i1[0], i2[1] + dt * i1[1], i2[2] + dt * i1[2])
        self.int_sign = (i1[0] + dt * ls[0], i1[1] + dt * ls[1], i1[2] + dt * ls[2])

    def _sliding_terms(
        self,
        t_s: float,
        e0: float,
        e1: float,
        e2: float,
        ed0: float,
        ed1: float,
        ed2: float,
        edd0: float,
        edd1: float,
        edd2: float,
        fe0: float,
        fe1: float,
        fe2: float,
    ) -> tuple[float, float, float]:
        """I_q (defined under (19), set as ``iq``) and F(t) (under (18), returned), both
        net of the vanishing term D(t) = I_ep(t0) e^(-kappa (t - t0)).

        ``e*``, ``ed*``, ``edd*``: the errors x~, x~', x~'' of (16); ``fe*``: F_e.
        """
        (ms0, ms1, ms2), (bs0, bs1, bs2), (ks0, ks1, ks2) = self.ms, self.bs, self.ks
        # vanishing term of (18)-(19), I_ep(t0) e^(-kappa t) with t counted from t0
        w = math.exp(-self.kappa * (t_s - self.t0_s))
        p = self.i_ep0
        van0, van1, van2 = w * p[0], w * p[1], w * p[2]
        kse0, kse1, kse2 = ks0 * e0, ks1 * e1, ks2 * e2
        # I_q (under (19)): (17) - vanishing, (17) = Ms x~'' + Bs x~' + Ks x~ + F_e
        self.iq = (
            ((ms0 * edd0 + bs0 * ed0 + kse0) + fe0) - van0,
            ((ms1 * edd1 + bs1 * ed1 + kse1) + fe1) - van1,
            ((ms2 * edd2 + bs2 * ed2 + kse2) + fe2) - van2,
        )
        # F(t), defined under (18)
        return (kse0 + fe0) - van0, (kse1 + fe1) - van1, (kse2 + fe2) - van2

    def _joint_torques(
        self,
        q: np.ndarray,
        jac: np.ndarray | Sequence[Sequence[float]],
        xd_s: Sequence[float],
        xd_r: Sequence[float],
        xdd_r: Sequence[float],
        f_e: Sequence[float],
    ) -> tuple[float, float, float]:
        """Eq. (24) in joint space with the terms of (5); (20) from the model, not a regressor.

        Plain floats per axis (:mod:`common.vec3`'s operations written out, in their
        order); numpy only into Pinocchio.
        """
        j = jac.tolist() if isinstance(jac, np.ndarray) else jac
        (i00, i01, i02), (i10, i11, i12), (i20, i21, i22) = v.inv(j, self.arm.min_abs_det)
        s0, s1, s2 = xd_s
        qd_hat = self._qd_hat  # qd_hat = J^-1 xd_s
        _pack3(
            qd_hat,
            0,
            i00 * s0 + i01 * s1 + i02 * s2,
            i10 * s0 + i11 * s1 + i12 * s2,
            i20 * s0 + i21 * s1 + i22 * s2,
        )
        r0, r1, r2 = xd_r  # qd_r = J^-1 xd_r
        u0 = i00 * r0 + i01 * r1 + i02 * r2
        u1 = i10 * r0 + i11 * r1 + i12 * r2
        u2 = i20 * r0 + i21 * r1 + i22 * r2
        arm = self.arm
        (k0, k1, k2), jd = arm.coriolis_jacobian_dot_rows(q, qd_hat)  # C(q, qd_hat), Jd
        (d00, d01, d02), (d10, d11, d12), (d20, d21, d22) = jd
        a0 = xdd_r[0] - (d00 * u0 + d01 * u1 + d02 * u2)  # xdd_r - Jd qd_r
        a1 = xdd_r[1] - (d10 * u0 + d11 * u1 + d12 * u2)
        a2 = xdd_r[2] - (d20 * u0 + d21 * u1 + d22 * u2)
        c0 = i00 * a0 + i01 * a1 + i02 * a2  # qdd_r = J^-1 (xdd_r - Jd qd_r)
        c1 = i10 * a0 + i11 * a1 + i12 * a2
        c2 = i20 * a0 + i21 * a1 + i22 * a2
        (h0, h1, h2), g = arm.mass_gravity_rows(q)
        kg0, kg1, kg2 = self.kg
        om = self.omega
        # F_e - Kg Omega of (24)
        w0, w1, w2 = f_e[0] - kg0 * om[0], f_e[1] - kg1 * om[1], f_e[2] - kg2 * om[2]
        (j00, j01, j02), (j10, j11, j12), (j20, j21, j22) = j
        # eq. (24) in joint space: tau_s = H qdd_r + C qd_r + g + J^T F_s, as (15) on the master
        return (
            ((h0[0] * c0 + h0[1] * c1 + h0[2] * c2) + (k0[0] * u0 + k0[1] * u1 + k0[2] * u2))
            + (g[0] + (j00 * w0 + j10 * w1 + j20 * w2)),
            ((h1[0] * c0 + h1[1] * c1 + h1[2] * c2) + (k1[0] * u0 + k1[1] * u1 + k1[2] * u2))
            + (g[1] + (j01 * w0 + j11 * w1 + j21 * w2)),
            ((h2[0] * c0 + h2[1] * c1 + h2[2] * c2) + (k2[0] * u0 + k2[1] * u1 + k2[2] * u2))
            + (g[2] + (j02 * w0 + j12 * w1 + j22 * w2)),
        )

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
            q0, q1, q2 = iq
            return (
                1.0 if q0 > 0.0 else (-1.0 if q0 < 0.0 else 0.0),
                1.0 if q1 > 0.0 else (-1.0 if q1 < 0.0 else 0.0),
                1.0 if q2 > 0.0 else (-1.0 if q2 < 0.0 else 0.0),
            )
        return tuple(max(-1.0, min(1.0, q / (h * k))) for q, k in zip(iq, self.ki, strict=True))  # type: ignore[return-value]
