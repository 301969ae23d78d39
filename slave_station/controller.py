"""Slave controller: passive impedance second-order sliding mode, eq. (16)-(25).

Errors against the scaled, delayed master (16): x~ = x_s - k_p x_m^Td (and likewise for
the estimated velocity and acceleration). With I_ep(t0) = Ms x~'' + Bs x~' + Ks x~ at the
engagement time t0 and the vanishing term D(t) = I_ep(t0) e^(-kappa (t - t0)):

    I_e   = Ms x~'' + Bs x~' + Ks x~ + F_e                       (17)
    I_q   = I_e - D(t)                                             I_q(t0) = F_e(t0)
    F(t)  = Ks x~ + F_e - D(t)
    xd_r  = k_p xd_m^Td - Ms^-1 [Bs x~ + int F] - Ms^-1 Ki int int sign(I_q)     (18)
    xdd_r = k_p xdd_m^Td - Ms^-1 [Bs x~' + F] - Ms^-1 Ki int sign(I_q)           (19)
    Omega = xd_s - xd_r                                                          (22)
    F_s   = H_s xdd_r + C_s xd_r + G_s + F_e - Kg Omega                          (24)

and in joint space, with qd_r = J^-1 xd_r, qdd_r = J^-1 (xdd_r - Jd qd_r):

    tau_s = H qdd_r + C(q, qd_hat) qd_r + g + J^T (F_e - Kg Omega)

Velocities and accelerations are the slave's own Levant estimates (eq. 11). The
controller does not know the delay. Before the first master sample arrives the
controller holds the slave where it is (the reference is its own pose at rest); on the
first sample it engages: t0 is set, I_ep(t0) computed and the integrals cleared, so
that I_q(t0) = F_e(t0) (= 0 off contact) by construction and no reaching phase remains.
The integrals advance by explicit Euler at the loop period, after their use.
"""

from __future__ import annotations

import math

import numpy as np

from common.arm import ArmWorkspace
from common.config import SlaveConfig


class SosmImpedanceController:
    """Eq. (16)-(25) on the Catalyst-5; one object per slave station."""

    def __init__(self, config: SlaveConfig, arm: ArmWorkspace) -> None:
        self.arm = arm
        self.kp = config.position_scale
        self.ms = np.array(config.mass_kg)
        self.inv_ms = 1.0 / self.ms
        self.bs = np.array(config.damping_n_s_per_m)
        self.ks = np.array(config.stiffness_n_per_m)
        self.kg = np.array(config.kg)
        self.ki = np.array(config.ki)
        self.kappa = config.kappa_per_s
        self.reset()

    def reset(self) -> None:
        """Disengage: clear the integrals and forget t0."""
        self.engaged = False
        self.t0_s = 0.0
        self.i_ep0 = np.zeros(3)
        self.int_f = np.zeros(3)
        self.int_sign = np.zeros(3)
        self.int2_sign = np.zeros(3)
        # Outputs of the last step, for telemetry.
        self.iq = np.zeros(3)
        self.omega = np.zeros(3)

    def engage(
        self, t_s: float, e: np.ndarray, ed: np.ndarray, edd: np.ndarray
    ) -> None:
        """Start the sliding mode at ``t_s`` from the current errors: I_q(t0) = F_e(t0)."""
        self.reset()
        self.engaged = True
        self.t0_s = t_s
        self.i_ep0 = self.ms * edd + self.bs * ed + self.ks * e

    def step(
        self,
        t_s: float,
        q: np.ndarray,
        x_s: np.ndarray,
        jac: np.ndarray,
        xd_s: np.ndarray,
        xdd_s: np.ndarray,
        x_ref: np.ndarray,
        xd_ref: np.ndarray,
        xdd_ref: np.ndarray,
        f_e: np.ndarray,
        dt: float,
    ) -> np.ndarray:
        """Joint torques tau_s (N m) for one cycle; references are k_p times the master's."""
        e = x_s - x_ref
        ed = xd_s - xd_ref
        edd = xdd_s - xdd_ref
        if not self.engaged:
            self.engage(t_s, e, ed, edd)
        vanishing = self.i_ep0 * math.exp(-self.kappa * (t_s - self.t0_s))
        impedance = self.ms * edd + self.bs * ed + self.ks * e
        self.iq = impedance + f_e - vanishing
        f_t = self.ks * e + f_e - vanishing
        sign_iq = np.sign(self.iq)

        xd_r = xd_ref - self.inv_ms * (self.bs * e + self.int_f + self.ki * self.int2_sign)
        xdd_r = xdd_ref - self.inv_ms * (self.bs * ed + f_t + self.ki * self.int_sign)
        self.omega = xd_s - xd_r

        qd_hat = self.arm.solve(jac, xd_s)
        qd_r = self.arm.solve(jac, xd_r)
        jdot = self.arm.jacobian_dot(q, qd_hat)
        qdd_r = self.arm.solve(jac, xdd_r - jdot @ qd_r)
        tau = (
            self.arm.mass_matrix(q) @ qdd_r
            + self.arm.coriolis(q, qd_hat) @ qd_r
            + self.arm.gravity(q)
            + jac.T @ (f_e - self.kg * self.omega)
        )

        self.int_f += f_t * dt
        self.int2_sign += self.int_sign * dt
        self.int_sign += sign_iq * dt
        return tau
