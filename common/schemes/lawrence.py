"""``lawrence``: the 4-channel (Lawrence) architecture, transparent at zero delay.

Sources: D. A. Lawrence, "Stability and transparency in bilateral teleoperation", IEEE
Trans. Robotics and Automation 9(5), 624-637, 1993 (the four channels C1..C4 and the
transparency conditions C1 = Zs + Cs, C2 = 1, C3 = 1, C4 = -(Zm + Cm)); K.
Hashtrudi-Zaad and S. E. Salcudean, "Transparency in time-delayed systems and the effect
of local force feedback for transparent teleoperation", IEEE Trans. Robotics and
Automation 18(1), 108-114, 2002 (local force feedback, which relaxes C3 = 1 and gives
the 3-channel variants). Both arms are torque controlled with their gravity
compensated, ``tau = g(q) + J^T F`` (:mod:`common.schemes.cartesian`).

**The channels** (Lawrence's numbering): C1 carries the master's motion to the slave,
C2 the slave's (environment) force to the master, C3 the operator's force to the
slave, C4 the slave's motion to the master. C1 + C2 is the position-force architecture
(``pf``), C3 + C4 the force-position one; the 4-channel runs both.

**The laws**, in the slave's Cartesian units (y_m = k_p x_m; a master force F in the
master's units is F / k_f in the slave's). F_e is the force the tool exerts on the
environment (the paper's sign: the environment pushes -F_e on the tool, and the operator
feels -k_f F_e). T1: master to slave, T2: slave to master. The master sends F_h in
``MasterState.aux`` (3 floats); the slave sends x_s, xd_s in ``SlaveForce.aux`` (6
floats), F_e is the message's own ``f_e``.

- slave (x_ref, xd_ref: the station's references k_p x_m(t - T1), k_p xd_m(t - T1))::

      F_cs = K_s (x_ref - x_s) + B_s (xd_ref - xd_s)          C1 - Cs: position  (L-1)
      F_s  = F_cs + C3 F_h(t - T1) / k_f + c6 F_e              C3, local force   (L-2)
      tau_s = g_s(q_s) + J_s^T F_s                                               (L-3)

  c6 F_e is the local force feedback (Hashtrudi-Zaad & Salcudean's slave-side C6, with
  the sign of this project's F_e): the slave compensates a share c6 of the contact
  force itself, and needs only C3 = 1 - c6 of the operator's force fed forward.

- master (x_s(t - T2), xd_s(t - T2) from the slave's payload; ``f_e`` is F_e(t - T2)
  already faded by the safety ``gain``)::

      F_cm = K_m (x_s(t - T2) - y_m) + B_m (xd_s(t - T2) - yd_m)    C4 - Cm     (L-4)
      F_m  = k_f (gain F_cm - C2 F_e(t - T2))                      C2: force    (L-5)
      tau_m = g_m(q_m) + J_m^T F_m                                              (L-6)

  Before the first slave sample (no payload) F_cm = 0; the gain is 0 then anyway.

Lawrence's ideal C1 = Zs + Cs and C4 = -(Zm + Cm) also feed the peer's acceleration
through the own arm's impedance (Zs xdd_m, Zm xdd_s). Here C1 = Cs, C4 = -Cm: the tool
points are light (Phantom about 0.01-0.07 kg, Catalyst-5 about 0.3-1.8 kg in task
space, and configuration dependent), the task slow and the acceleration estimates noisy,
so the residual is the arms' inertial force, a free-motion lag that the feedforward of
F_h largely covers (in free motion F_h / k_f is the master's pull on the slave,
about K_m (y_m - x_s)).

**Transparency at zero delay** (statics, per axis, arms at rest, T1 = T2 = 0; e = y_m -
x_s). The master at rest: F_h + F_m = 0, so F_h / k_f = C2 F_e + K_m e. The slave at
rest: F_s = F_e, so K_s e + C3 F_h / k_f = (1 - c6) F_e. Together

    (K_s + C3 K_m) e = (1 - c6 - C2 C3) F_e,       F_h = k_f (C2 F_e + K_m e)    (L-T)

so with C2 C3 = 1 - c6 the slave sits exactly where the scaled master is (e = 0, for any
environment stiffness) and the operator feels F_h = C2 k_f F_e: the force, scaled by
C2; C2 = 1, C3 = 1 - c6 is Lawrence's (c6 = 0) and Hashtrudi-Zaad & Salcudean's
transparent set, exactly at rest and up to the arms' inertial forces in motion.

**Stability, and what ``check`` enforces.** The 4-channel architecture has no
delay-independent guarantee (Lawrence 1993, section V: transparency and robust stability
conflict; Hashtrudi-Zaad & Salcudean 2002: with delay the transparent set is not even
passive), so ``check`` looks at no delay. It refuses gains that break the zero-delay
conditions stated here:

- (L-C1) every PD gain >= 0, and K_s, K_m > 0 (both position channels exist; a PD with
  a negative gain is an active element);
- (L-C2) 0 < C2 <= 1 and 0 < C3 <= 1. The two force channels close a loop through the
  operator's hand and the plane: the slave presses C3 F_h / k_f on the plane, the master
  renders -C2 k_f F_e, and a stiff hand holding the light master passes that force on
  as F_h. It is a positive loop of quasi-static gain C2 C3: above 1 the press grows
  by itself (the position channels alone then have to stop it); and a sign flipped is
  no longer the channel;
- (L-C3) 0 <= c6 < 1: the slave keeps the share 1 - c6 > 0 of the plane's stiffness;
  at c6 >= 1 it feels none (or a negative one) and nothing stops it pressing in;
- (L-T) C2 C3 = 1 - c6 (to 1e-9): the transparency condition (L-T) above; other values
  leave a static position error in contact, (1 - c6 - C2 C3) F_e / (K_s + C3 K_m).

**Under delay** (what ``tests/test_scheme_lawrence.py`` measures): the position-force
pair lags as ``pf``'s does, and the force loop of (L-C2), of gain C2 C3 = 1, now closes
around the round trip T1 + T2: every press the slave sends back returns from the hand
as more press a round trip later, and the delayed position coupling, which fixes the
force level at zero delay, is a round trip late to do it.

**Port powers** (:mod:`common.schemes`: into the channel, slave units). The ports are
the force/velocity pairs that cross the channel, one per pair of channels: the
position-force pair (C1 forward: the velocity yd_m; C2 back: the force C2 F_e) and the
force-position pair (C3 forward: the force C3 F_h / k_f; C4 back: the velocity xd_s)::

    master: C2 F_e(t - T2) . yd_m + gain C3 (F_h / k_f) . xd_s(t - T2)
    slave:  -C2 F_e . xd_ref - C3 (F_h(t - T1) / k_f) . xd_s

(the channel takes C2 F_e from a port moving at yd_m and delivers it at xd_ref; it takes
C3 F_h / k_f at a port moving at xd_s(t - T2) and delivers it on the slave moving at
xd_s). With no delay xd_ref = yd_m and the delayed samples are the current ones: the two
sides cancel. The position channels' PD forces (L-1), (L-4) act on the side's own arm
and carry no power across the channel beyond these pairs.

Telemetry: ``iq`` is the slave's Cartesian force F_s (N, L-2), ``omega`` the position
error x_ref - x_s (m). The hold (``hold``) is :class:`~common.schemes.cartesian.SlaveHold`
with this scheme's slave PD gains; with no master sample yet (``peer`` None) the slave
tracks ``x_ref`` with (L-1) alone.
"""

from __future__ import annotations

from collections.abc import Iterator

from common.arm import ArmWorkspace
from common.config import ScenarioConfig
from common.schemes import Payload, Tuning
from common.schemes.cartesian import CartesianMaster, SlaveHold, Vec, difference

PAYLOAD = Payload(m2s=3, s2m=6)
# Both position PDs of the 4-channel architecture, Cs and Cm.
TUNING = Tuning(
    (
        "scheme.lawrence.slave_stiffness_n_per_m",
        "scheme.lawrence.slave_damping_n_s_per_m",
        "scheme.lawrence.master_stiffness_n_per_m",
        "scheme.lawrence.master_damping_n_s_per_m",
    )
)

TRANSPARENCY_TOLERANCE = 1e-9
"""How far C2 C3 may be from 1 - c6 in (L-T)."""


def check(config: ScenarioConfig) -> Iterator[str]:
    """The zero-delay conditions (L-C1), (L-C2), (L-C3), (L-T) the gains break."""
    t = config.scheme.lawrence
    for name in (
        "slave_stiffness_n_per_m",
        "slave_damping_n_s_per_m",
        "master_stiffness_n_per_m",
        "master_damping_n_s_per_m",
    ):
        values = tuple(getattr(t, name))
        stiff = "stiffness" in name
        if any(not (v > 0.0 if stiff else v >= 0.0) for v in values):  # (L-C1)
            yield f"lawrence.{name} {values} must be {'> 0' if stiff else '>= 0'} (L-C1)"
    c2, c3, c6 = t.force_feedback_c2, t.force_feedforward_c3, t.slave_force_feedback
    for name, value in (("force_feedback_c2", c2), ("force_feedforward_c3", c3)):
        if not 0.0 < value <= 1.0:  # (L-C2)
            yield f"lawrence.{name} {value:g} must lie in (0, 1] (L-C2: force loop gain)"
    if not 0.0 <= c6 < 1.0:  # (L-C3)
        yield f"lawrence.slave_force_feedback {c6:g} must lie in [0, 1) (L-C3)"
    if not abs(c2 * c3 - (1.0 - c6)) <= TRANSPARENCY_TOLERANCE:  # (L-T)
        yield (
            f"lawrence: C2 C3 = {c2 * c3:.6g} != 1 - slave_force_feedback = {1.0 - c6:.6g} "
            "(L-T: transparency at zero delay)"
        )


class MasterLaw(CartesianMaster):
    """L-4..L-6: the PD on the delayed slave position, the force feedback, gravity."""

    def __init__(self, config: ScenarioConfig, arm: ArmWorkspace) -> None:
        super().__init__(config, arm)
        t = config.scheme.lawrence
        self.stiffness = tuple(t.master_stiffness_n_per_m)
        self.damping = tuple(t.master_damping_n_s_per_m)
        self.c2 = t.force_feedback_c2
        self.c3 = t.force_feedforward_c3
        self.reset()

    def reset(self) -> None:
        """The law is static: nothing to forget."""
        self.aux: tuple[float, ...] = (0.0, 0.0, 0.0)
        self.port_power_w = 0.0

    def force(
        self, x: Vec, xd: Vec, f_h: Vec, f_e: Vec, peer: object, gain: float, dt: float
    ) -> Vec:
        """F_m (L-4, L-5; L-6 is the step's); F_h goes out as this tick's payload."""
        kp, kf, c2 = self.kp, self.kf, self.c2
        h0, h1, h2 = float(f_h[0]), float(f_h[1]), float(f_h[2])
        self.aux = (h0, h1, h2)  # F_h for the slave's (L-2)
        y0, y1, y2 = kp * x[0], kp * x[1], kp * x[2]  # y_m = k_p x_m
        v0, v1, v2 = kp * xd[0], kp * xd[1], kp * xd[2]  # yd_m = k_p xd_m
        e0, e1, e2 = f_e  # F_e(t - T2), faded by gain
        aux = peer.aux if peer is not None else ()
        if len(aux) >= 6:
            k0, k1, k2 = self.stiffness
            b0, b1, b2 = self.damping
            s0, s1, s2, u0, u1, u2 = aux[0], aux[1], aux[2], aux[3], aux[4], aux[5]
            # eq. (L-4): F_cm = K_m (x_s(t - T2) - y_m) + B_m (xd_s(t - T2) - yd_m)
            c0 = gain * (k0 * (s0 - y0) + b0 * (u0 - v0))
            c1 = gain * (k1 * (s1 - y1) + b1 * (u1 - v1))
            cz = gain * (k2 * (s2 - y2) + b2 * (u2 - v2))
            g3 = gain * self.c3 / kf
            # port power: C2 F_e(t - T2) . yd_m + gain C3 F_h / k_f . xd_s(t - T2)
            self.port_power_w = c2 * (e0 * v0 + e1 * v1 + e2 * v2) + g3 * (
                h0 * u0 + h1 * u1 + h2 * u2
            )
        else:
            c0 = c1 = cz = 0.0
            self.port_power_w = c2 * (e0 * v0 + e1 * v1 + e2 * v2)
        # eq. (L-5): F_m = k_f (gain F_cm - C2 F_e(t - T2))
        return (kf * (c0 - c2 * e0), kf * (c1 - c2 * e1), kf * (cz - c2 * e2))


class SlaveLaw(SlaveHold):
    """L-1..L-3: PD on k_p x_m(t - T1), F_h fed forward, local force feedback, gravity."""

    def __init__(self, config: ScenarioConfig, arm: ArmWorkspace) -> None:
        t = config.scheme.lawrence
        self.own_hold(arm, t.slave_stiffness_n_per_m, t.slave_damping_n_s_per_m)
        self.kf = config.master.force_scale
        self.c2 = t.force_feedback_c2
        self.c3 = t.force_feedforward_c3
        self.c6 = t.slave_force_feedback
        self.aux = (0.0,) * 6
        self.reset()

    def held(self, x_ref: Vec, x_s: Vec, xd_s: Vec) -> Vec:
        """The hold's force, with x_s, xd_s still sent for the master's (L-4)."""
        self.aux = (x_s[0], x_s[1], x_s[2], xd_s[0], xd_s[1], xd_s[2])
        return super().held(x_ref, x_s, xd_s)

    def force(
        self, x_s: Vec, xd_s: Vec, x_ref: Vec, xd_ref: Vec, f_e: Vec, dt: float, peer: object
    ) -> Vec:
        """F_s (L-1, L-2; L-3 is the step's); x_s, xd_s go out as this tick's payload."""
        u0, u1, u2 = xd_s[0], xd_s[1], xd_s[2]
        self.aux = (x_s[0], x_s[1], x_s[2], u0, u1, u2)  # x_s, xd_s for the master's (L-4)
        e0, e1, e2 = self.omega = difference(x_ref, x_s)
        k0, k1, k2 = self.stiffness
        b0, b1, b2 = self.damping
        w0, w1, w2 = xd_ref
        # eq. (L-1): F_cs = K_s (k_p x_m(t - T1) - x_s) + B_s (k_p xd_m(t - T1) - xd_s)
        c0 = k0 * e0 + b0 * (w0 - u0)
        c1 = k1 * e1 + b1 * (w1 - u1)
        cz = k2 * e2 + b2 * (w2 - u2)
        f0, f1, f2 = f_e
        c2 = self.c2
        aux = peer.aux if peer is not None else ()
        if len(aux) >= 3:
            g3 = self.c3 / self.kf
            h0, h1, h2 = g3 * aux[0], g3 * aux[1], g3 * aux[2]  # C3 F_h(t - T1) / k_f
        else:
            h0 = h1 = h2 = 0.0  # no master yet: track x_ref with (L-1) alone
        c6 = self.c6
        # eq. (L-2): F_s = F_cs + C3 F_h(t - T1) / k_f + c6 F_e
        self.iq = force = (c0 + h0 + c6 * f0, c1 + h1 + c6 * f1, cz + h2 + c6 * f2)
        # port power: -C2 F_e . xd_ref - C3 F_h(t - T1) / k_f . xd_s
        self.port_power_w = -c2 * (f0 * w0 + f1 * w1 + f2 * w2) - (h0 * u0 + h1 * u1 + h2 * u2)
        return force
