"""``pf``: position-force (2-channel) bilateral teleoperation, the baseline that goes unstable.

Sources: D. A. Lawrence, "Stability and transparency in bilateral teleoperation", IEEE
Trans. Robotics and Automation 9(5), 624-637, 1993 (the 2-channel position-force
architecture, and why it has no delay-independent stability); P. F. Hokayem and M. W.
Spong, "Bilateral teleoperation: An historical survey", Automatica 42(12), 2035-2057,
2006 (section 2: position-force under delay). Both arms are torque controlled with their
gravity compensated, ``tau = g(q) + J^T F`` (:mod:`common.schemes.cartesian`).

The laws, in the slave's Cartesian units (the master's position scaled by k_p):

- slave, task-space PD on the delayed, scaled master position (the station's
  references, eq. (9) of the paper: x_ref = k_p x_m(t - T1), xd_ref = k_p xd_m(t - T1))::

      F_s = K_s (x_ref - x_s) + B_s (xd_ref - xd_s)                       (PF-1)
      tau_s = g_s(q_s) + J_s^T F_s                                        (PF-2)

- master, the delayed environment force scaled by k_f (``f_e``, already faded by the
  safety layer's gain), plus an optional damping on its own velocity::

      F_m = -k_f F_e(t - T2) - B_m xd_m                                   (PF-3)
      tau_m = g_m(q_m) + J_m^T F_m                                        (PF-4)

  (F_e is the force the tool exerts on the environment, so the operator feels -k_f F_e:
  the paper's eq. (12) sign; in contact at rest F_h = k_f F_e.)

Stability: none is guaranteed for a nonzero delay. The loop gain around the channel is
k_f K_s-ish times exp(-s (T1 + T2)), and with a stiff environment or a stiff operator's
hand the loop has a finite delay margin (Lawrence 1993, section IV; Hokayem & Spong 2006,
section 2), past which it oscillates with growing amplitude. ``check`` therefore finds no
violation at any gain: there is no condition to enforce. This is the baseline that the
delay-robust schemes are compared against, and the scheme whose divergence exercises the
stability detection of ``teleop compare``.

Port powers (:mod:`common.schemes`: into the channel, slave units). The channel carries
the position-force pair (k_p xd_m forward, F_e back), as the paper's:

- master: ``F_e(t - T2) . k_p xd_m`` (the channel pushes -F_e on a port moving at k_p xd_m);
- slave: ``-F_e . xd_ref`` (the channel takes F_e from a port moving at xd_ref).

With no delay xd_ref = k_p xd_m and F_e(t - T2) = F_e: the two cancel.

Telemetry: ``iq`` is the slave's PD force F_s (N, PF-1), ``omega`` the position error
x_ref - x_s (m). The hold (``hold``) is :class:`~common.schemes.cartesian.SlaveHold` with
this scheme's own PD gains.
"""

from __future__ import annotations

from collections.abc import Iterator

from common.arm import ArmWorkspace
from common.config import ScenarioConfig
from common.schemes import Payload, Tuning
from common.schemes.cartesian import CartesianMaster, SlaveHold, Vec, difference

PAYLOAD = Payload(m2s=0, s2m=0)
# The slave's task-space PD on k_p x_m^T1, stiffness and damping together.
TUNING = Tuning(("scheme.pf.slave_stiffness_n_per_m", "scheme.pf.slave_damping_n_s_per_m"))


def check(config: ScenarioConfig) -> Iterator[str]:
    """No delay-independent condition exists for position-force (module docstring)."""
    return iter(())


class MasterLaw(CartesianMaster):
    """PF-3, PF-4: render k_f F_e(t - T2) with gravity compensation and optional damping."""

    def __init__(self, config: ScenarioConfig, arm: ArmWorkspace) -> None:
        super().__init__(config, arm)
        self.damping = tuple(config.scheme.pf.master_damping_n_s_per_m)

    def force(
        self, x: Vec, xd: Vec, f_h: Vec, f_e: Vec, peer: object, gain: float, dt: float
    ) -> Vec:
        """F_m (PF-3; PF-4 is the step's); ``f_e`` is already faded by ``gain``."""
        kf = self.kf
        b0, b1, b2 = self.damping
        e0, e1, e2 = f_e
        v0, v1, v2 = xd
        # port power: F_e(t - T2) . k_p xd_m, into the channel (module docstring)
        self.port_power_w = self.kp * (e0 * v0 + e1 * v1 + e2 * v2)
        # eq. (PF-3): F_m = -k_f F_e(t - T2) - B_m xd_m
        return (-kf * e0 - b0 * v0, -kf * e1 - b1 * v1, -kf * e2 - b2 * v2)


class SlaveLaw(SlaveHold):
    """PF-1, PF-2: task-space PD on k_p x_m(t - T1) with gravity compensation."""

    def __init__(self, config: ScenarioConfig, arm: ArmWorkspace) -> None:
        table = config.scheme.pf
        self.own_hold(arm, table.slave_stiffness_n_per_m, table.slave_damping_n_s_per_m)
        self.reset()

    def force(
        self, x_s: Vec, xd_s: Vec, x_ref: Vec, xd_ref: Vec, f_e: Vec, dt: float, peer: object
    ) -> Vec:
        """F_s (PF-1; PF-2 is the step's): PD on the station's references."""
        e0, e1, e2 = self.omega = difference(x_ref, x_s)
        k0, k1, k2 = self.stiffness
        b0, b1, b2 = self.damping
        w0, w1, w2 = xd_ref
        # eq. (PF-1): F_s = K_s (k_p x_m(t - T1) - x_s) + B_s (k_p xd_m(t - T1) - xd_s)
        self.iq = force = (
            k0 * e0 + b0 * (w0 - xd_s[0]),
            k1 * e1 + b1 * (w1 - xd_s[1]),
            k2 * e2 + b2 * (w2 - xd_s[2]),
        )
        # port power: -F_e . xd_ref, into the channel (module docstring)
        self.port_power_w = -(f_e[0] * w0 + f_e[1] * w1 + f_e[2] * w2)
        return force
