"""``pd``: P+d, proportional coupling with damping injection (Nuño, Ortega, Basañez).

Sources: E. Nuño, R. Ortega, N. Barabanov, L. Basañez, "A globally stable PD controller
for bilateral teleoperators", IEEE Trans. Robotics 24(3), 753-758, 2008; the tutorial
E. Nuño, L. Basañez, R. Ortega, "Passivity-based control for bilateral teleoperation: A
tutorial", Automatica 47(3), 485-495, 2011 (section 5, the P+d controller).

**The laws** (task space, in the slave's units: the master's position scaled by k_p,
y_m = k_p x_m; both arms torque controlled with gravity compensated, ``tau = g(q) + J^T
F``, :mod:`common.schemes.cartesian`)::

    F_cm = gain K (x_s(t - T_s) - y_m)                 coupling at the master  (PD-1)
    F_m  = F_cm - B_m yd_m                             damping injection       (PD-2)
    tau_m = g_m(q_m) + J_m^T (k_f F_m)                 rendered, scaled by k_f (PD-3)

    F_cs = K (y_m(t - T_m) - x_s)                      coupling at the slave   (PD-4)
    F_s  = F_cs - B_s xd_s                             damping injection       (PD-5)
    tau_s = g_s(q_s) + J_s^T F_s                                               (PD-6)

the papers' tau_i = -K_i (q_i - q_j(t - T_j)) - B_i qd_i + g_i(q_i) with the
joint coordinates replaced by the tool points (J^T maps a task-space force with the
same passivity property, qd^T J^T F = xd^T F). T_m is the master-to-slave delay (T1),
T_s the slave-to-master one (T2). The slave's y_m(t - T_m) is the station's reference
``x_ref`` (eq. (9)); the master's x_s(t - T_s) comes in ``SlaveForce.aux`` (3 floats:
``PAYLOAD`` s2m = 3). In contact at rest, F_cm = -F_cs = -F_e: the operator feels
-k_f F_e, as the paper's (12), and F_h = k_f F_e. Before the first slave sample the
master has no coupling (only its damping); the slave tracks ``x_ref`` (its start pose).

**The stability condition** (a Lyapunov-Krasovskii argument; it is *sufficient*). Let
T̄_m >= T_m(t), T̄_s >= T_s(t) bound the delays, K the coupling, e = y_m - x_s, and V_m =
(k_p/k_f) E_m, V_s = E_s the arms' kinetic energies (so that dV_m/dt = yd_m . (F_m + F_h /
k_f), dV_s/dt = xd_s . (F_s - F_e)). Writing x_s(t - T_s) = x_s - int_{t-T_s}^t xd_s, the
function

    V = (V_m + V_s) / K + |e|^2 / 2
        + sum over (i, j) in {(m, s), (s, m)} of
          (T̄_j / (2 a_i)) int_{-T̄_j}^0 int_{t+th}^t |xd_j(r)|^2 dr dth

has, with Cauchy-Schwarz on |int xd| (|int_{t-T}^t xd|^2 <= T int_{t-T}^t |xd|^2) and
2 u.v <= a |u|^2 + |v|^2 / a, along the closed loop with F_h = F_e = 0:

    dV/dt <= -(B_m/K - a_m/2 - T̄_m^2/(2 a_s)) |yd_m|^2 - (B_s/K - a_s/2 - T̄_s^2/(2 a_m)) |xd_s|^2.

Both brackets are >= 0 for some a_m, a_s > 0 if and only if (minimising the product of
the two right-hand sides over a_m a_s: a_m a_s = T̄_m T̄_s)

    4 B_m B_s >= K^2 (T̄_m + T̄_s)^2                                             (PD-C)

per axis. This is the dissipation condition of D. Lee and M. W. Spong, "Passive bilateral
teleoperation with constant time delay", IEEE Trans. Robotics 22(2), 269-281, 2006 (its
K_dis >= ((T̄_1 + T̄_2)/2) K_P, the same K_dis on both sides, from the same lemma with
a = T̄): with B_m = B_s, (PD-C) *is* it; with unequal dampings it is that lemma with
free a_m, a_s. P+d is their law with the velocity coupling K_v and the extra P action
P_ε left out (the paper was not at hand in this session: the condition is stated from
its text as recalled, and derived above independently). ``check`` enforces (PD-C) as
it stands, ``damping_margin`` 1 by default. At equality V is non-increasing (the
teleoperator passive); with F_h = F_e = 0 the velocities and e go to zero (Barbalat)
where the brackets are strictly positive, which any B_m, B_s > 0 with a delay bound
above the true delay gives.

**The delay bound.** T̄_m, T̄_s: the age of the peer's sample when the law uses it, i.e.
each direction's channel delay (``delay_bound_s`` where set, a stated upper bound;
otherwise the configured model's own: ``delay_s`` for constant, ``range_s[1]`` for
unknown, ``delay_s + jitter_s`` for varying), plus the loop's own lag: the playout hold
(``playout.max_extra_s``) and the one tick between a sample's send and its first use
(lockstep measures ages of 1-2 ticks at 0 ms, channel + 1 tick above). The watchdog's
timeout is *not* in the bound: it is a separate safety layer (a held sample past it
makes the station HOLD, :mod:`common.safety`). A channel whose own delay exceeds a
nonzero ``delay_bound_s`` is refused.

**The minimum damping.** At 0 ms the channel needs no dissipation, but the condition
still asks for some: the loop's lag (2 ms each way at 1 kHz) is a delay, and B_m, B_s > 0
is what makes the velocities converge (the strict brackets above). So (PD-C) evaluated
with the lag alone is the floor: 4 B_m B_s = K^2 (4 ms)^2, B_m = 0.08, B_s = 4.65 N s/m
at K = 300 N/m. (It also covers the zero-order hold's own requirement for a sampled
spring, b > K dt / 2 per side: J. E. Colgate and G. G. Schenkel, "Passivity of a class of
sampled-data systems: application to haptic interfaces", J. Robotic Systems 14(1), 1997.)

**The tuning rule** (:func:`gains`, per axis). Damping left at 0 is sized from (PD-C):
the product P = margin K^2 (T̄_m + T̄_s)^2 / 4, split in the ratio of the caps
(``max_master_damping_n_s_per_m``, ``max_slave_damping_n_s_per_m``: the most damping
each side renders stably at the 1 ms step; the Phantom's tool point has an effective
mass of about 0.01-0.07 kg, the Catalyst's about 0.3-1.8 kg). Where that would pass the
caps, the damping is the caps and K is lowered instead, to the largest the condition
allows with them: K = sqrt(4 B_m B_s / (margin (T̄_m + T̄_s)^2)). This is P+d's price
for a long delay: a soft coupling (about 39 N/m at 1 s one-way, 154 N/m at 250 ms, 300
N/m up to about 125 ms) and a slow slave (its lag is about B_s / K). With one damping
given, the other is sized from it the same way. Defaults: K = 300 N/m, caps 5 and 300
N s/m (slave units; the master renders k_f k_p B_m on its own velocity), margin 1,
``delay_bound_s`` 0: every scenario gets the damping its own delay needs, 1 s one-way
included.

**Port powers** (:mod:`common.schemes`: into the channel, slave units, the force the
channel applies to the side's arm dotted with that arm's own velocity, negated):

- master: ``-F_cm . k_p xd_m`` (the channel pulls the master with F_cm);
- slave: ``-F_cs . xd_s`` (the channel pulls the slave with F_cs).

The channel is the delayed spring: with no delay F_cm = -F_cs, and the sum is
d/dt (K |e|^2 / 2), its stored energy. Under delay its observed energy may go negative:
the delayed coupling alone is not passive, the damping injection (outside the channel,
on each arm's own velocity) is what (PD-C) sizes to pay for it.

Telemetry: ``iq`` is the slave's coupling force F_cs (N, PD-4), ``omega`` the position
error y_m(t - T_m) - x_s (m). The hold is :class:`~common.schemes.cartesian.SlaveHold`
with its own (stiff) gains: the soft coupling of a long delay would let the arm sag.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

from common.arm import ArmWorkspace
from common.config import LinkConfig, ScenarioConfig
from common.schemes import Payload, Tuning
from common.schemes.cartesian import CartesianMaster, SlaveHold, Vec, difference

PAYLOAD = Payload(m2s=0, s2m=3)
# The coupling K; its damping is sized from Lee & Spong's condition for K.
TUNING = Tuning(("scheme.pd.coupling_stiffness_n_per_m",))

Vec3 = tuple[float, float, float]


def link_bound_s(link: LinkConfig) -> float:
    """The largest one-way delay of a channel direction (incl. jitter)."""
    if link.model == "unknown":
        return link.range_s[1]
    if link.model == "varying":
        return link.delay_s + link.jitter_s
    return link.delay_s


def loop_lag_s(config: ScenarioConfig) -> float:
    """The age a sample has at the law beyond the channel's delay: the playout hold and
    one tick (module docstring, "The delay bound"); not the watchdog's timeout."""
    return config.playout.max_extra_s + config.period_s


def delay_bounds(config: ScenarioConfig) -> tuple[float, float]:
    """(T̄_m, T̄_s): the bounds on the age of the peer's sample at each law (docstring)."""
    table = config.scheme.pd
    lag = loop_lag_s(config)
    if table.delay_bound_s > 0.0:
        return table.delay_bound_s + lag, table.delay_bound_s + lag
    return link_bound_s(config.channel.m2s) + lag, link_bound_s(config.channel.s2m) + lag


def gains(config: ScenarioConfig) -> tuple[Vec3, Vec3, Vec3]:
    """(K, B_m, B_s) per axis, slave units, by the tuning rule of the module docstring."""
    table = config.scheme.pd
    t_m, t_s = delay_bounds(config)
    span2 = (t_m + t_s) ** 2
    margin = table.damping_margin
    ks, bms, bss = [], [], []
    for i in range(3):
        k = table.coupling_stiffness_n_per_m[i]
        bm = table.master_damping_n_s_per_m[i]
        bs = table.slave_damping_n_s_per_m[i]
        cap_m = table.max_master_damping_n_s_per_m[i]
        cap_s = table.max_slave_damping_n_s_per_m[i]
        need = margin * k * k * span2 / 4.0  # eq. (PD-C) with the margin: B_m B_s
        if bm == 0.0 and bs == 0.0:
            if need > cap_m * cap_s:
                bm, bs = cap_m, cap_s
                k = math.sqrt(4.0 * bm * bs / (margin * span2))
            else:
                scale = math.sqrt(need / (cap_m * cap_s))
                bm, bs = scale * cap_m, scale * cap_s
        elif bm == 0.0:
            bm = need / bs
            if bm > cap_m:
                bm = cap_m
                k = math.sqrt(4.0 * bm * bs / (margin * span2))
        elif bs == 0.0:
            bs = need / bm
            if bs > cap_s:
                bs = cap_s
                k = math.sqrt(4.0 * bm * bs / (margin * span2))
        ks.append(k)
        bms.append(bm)
        bss.append(bs)
    return tuple(ks), tuple(bms), tuple(bss)


def check(config: ScenarioConfig) -> Iterator[str]:
    """Violations of (PD-C) by the gains :func:`gains` gives, for the delay bound."""
    table = config.scheme.pd
    if table.damping_margin < 1.0:
        yield f"pd.damping_margin {table.damping_margin} must be at least 1"
    if table.delay_bound_s > 0.0:
        for name in ("m2s", "s2m"):
            own = link_bound_s(getattr(config.channel, name))
            if own > table.delay_bound_s:
                yield (
                    f"the {name} delay (up to {own:g} s) exceeds pd.delay_bound_s "
                    f"{table.delay_bound_s:g} s"
                )
    t_m, t_s = delay_bounds(config)
    k, bm, bs = gains(config)
    for i, axis in enumerate("xyz"):
        lhs, rhs = 4.0 * bm[i] * bs[i], k[i] * k[i] * (t_m + t_s) ** 2
        # eq. (PD-C); the relative 1e-9 forgives the rounding of a product sized to it
        if not lhs >= rhs * (1.0 - 1e-9):
            yield (
                f"pd axis {axis}: 4 B_m B_s = {lhs:.4g} < K^2 (T_m + T_s)^2 = {rhs:.4g} "
                f"(K {k[i]:g} N/m, B_m {bm[i]:g}, B_s {bs[i]:g} N s/m, "
                f"T_m {t_m:g} s, T_s {t_s:g} s)"
            )


class MasterLaw(CartesianMaster):
    """PD-1..PD-3: the P coupling to the delayed slave position, damping, gravity."""

    def __init__(self, config: ScenarioConfig, arm: ArmWorkspace) -> None:
        super().__init__(config, arm)
        self.stiffness, self.damping, _ = gains(config)

    def force(
        self, x: Vec, xd: Vec, f_h: Vec, f_e: Vec, peer: object, gain: float, dt: float
    ) -> Vec:
        """k_f F_m (PD-1, PD-2; PD-3 is the step's); the coupling fades with ``gain``."""
        kp, kf = self.kp, self.kf
        b0, b1, b2 = self.damping
        v0, v1, v2 = kp * xd[0], kp * xd[1], kp * xd[2]  # yd_m = k_p xd_m
        aux = peer.aux if peer is not None else ()
        if len(aux) >= 3:
            k0, k1, k2 = self.stiffness
            s0, s1, s2 = aux[0], aux[1], aux[2]  # x_s(t - T_s), the slave's payload
            # eq. (PD-1): F_cm = gain K (x_s(t - T_s) - k_p x_m)
            c0 = gain * k0 * (s0 - kp * x[0])
            c1 = gain * k1 * (s1 - kp * x[1])
            c2 = gain * k2 * (s2 - kp * x[2])
        else:
            c0 = c1 = c2 = 0.0
        # port power: -F_cm . k_p xd_m, into the channel (module docstring)
        self.port_power_w = -(c0 * v0 + c1 * v1 + c2 * v2)
        # eq. (PD-2), (PD-3): k_f (F_cm - B_m yd_m)
        return (kf * (c0 - b0 * v0), kf * (c1 - b1 * v1), kf * (c2 - b2 * v2))


class SlaveLaw(SlaveHold):
    """PD-4..PD-6: the P coupling to k_p x_m(t - T_m), damping, gravity; x_s as payload."""

    def __init__(self, config: ScenarioConfig, arm: ArmWorkspace) -> None:
        self.arm = arm
        self.stiffness, _, self.damping = gains(config)
        self.aux = (0.0, 0.0, 0.0)
        self.reset()

    def held(self, x_ref: Vec, x_s: Vec, xd_s: Vec) -> Vec:
        """The hold's force, with x_s still sent for the master's (PD-1)."""
        self.aux = (x_s[0], x_s[1], x_s[2])
        return super().held(x_ref, x_s, xd_s)

    def force(
        self, x_s: Vec, xd_s: Vec, x_ref: Vec, xd_ref: Vec, f_e: Vec, dt: float, peer: object
    ) -> Vec:
        """F_s (PD-4, PD-5; PD-6 is the step's); x_s goes out as this tick's payload."""
        self.aux = (x_s[0], x_s[1], x_s[2])  # x_s for the master's (PD-1)
        e0, e1, e2 = self.omega = difference(x_ref, x_s)
        k0, k1, k2 = self.stiffness
        b0, b1, b2 = self.damping
        # eq. (PD-4): F_cs = K (k_p x_m(t - T_m) - x_s)
        c0, c1, c2 = self.iq = (k0 * e0, k1 * e1, k2 * e2)
        # port power: -F_cs . xd_s, into the channel (module docstring), as the
        # master's: the coupling force on the arm, the arm's own velocity
        self.port_power_w = -(c0 * xd_s[0] + c1 * xd_s[1] + c2 * xd_s[2])
        # eq. (PD-5): F_s = F_cs - B_s xd_s
        return (c0 - b0 * xd_s[0], c1 - b1 * xd_s[1], c2 - b2 * xd_s[2])
