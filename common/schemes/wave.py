"""``wave``: wave variables, with impedance matching, a wave filter and drift correction.

Sources: G. Niemeyer and J.-J. E. Slotine, "Stable adaptive teleoperation", IEEE Journal
of Oceanic Engineering 16(1), 1991 (the wave transform and its passivity for any
constant delay); G. Niemeyer and J.-J. E. Slotine, "Telemanipulation with time delays",
International Journal of Robotics Research 23(9), 2004 (impedance matching, wave
filtering, and position tracking through the transmitted wave integral); S. Hirche and
M. Buss, "Packet loss effects in passive telepresence systems", Proc. 43rd IEEE CDC, 2004
(lost wave samples: zeroing is passive, holding the last sample is not, an energy-bounded
hold is; "Lost samples" below).

**Units.** The channel lives in the slave's units (:mod:`common.schemes`, "Port
power"): the master's port velocity is ``xd_w = k_p xd_m`` (k_p = ``slave.position_scale``)
and forces are the slave's newtons. Per axis, with the wave impedance b > 0 (N s/m)::

    u = (b xd + F) / sqrt(2b),   v = (b xd - F) / sqrt(2b)            (W1)
    u^2 - v^2 = 2 F xd                                                 (W2)

u travels master -> slave, v slave -> master; F is the force a side exerts *on the
channel* at its port (so F xd is the power into the channel there). (W2) holds for
any b > 0 and is why sqrt(2b) is the normalisation: a transform u = (b xd + F)/c with
c != sqrt(2b) breaks it, and the waves no longer carry the port power (the test breaks
it so).

**Passivity for any constant delay T** (one line): with u_s(t) = u_m(t - T) and
v_m(t) = v_s(t - T), the energy that entered the channel is
E(t) = int_0^t [F_m xd_m - F_s xd_s] = 1/2 int_{t-T}^t (u_m^2 + v_s^2) >= 0.        (W3)

**Port power** (``port_power_w``, W, :mod:`common.schemes`' definition): the power *into*
the channel at this side's port, from (W2): master ``F_m . xd_w = 1/2 sum(u_m^2 - v_m^2)``,
slave ``-F_s . xd_sd = 1/2 sum(v_s^2 - u_s^2)`` (u_m, v_s the waves a side sends, v_m,
u_s those it uses). Their integral is the channel energy (W3).

**Force scale k_f.** The master renders ``-g k_f F_m`` (g the safety ``gain``), so the
master device exchanges ``k_f F_m . xd_m = (k_f / k_p) F_m . xd_w`` with the channel: the
scaling is a power gain k_f/k_p > 0 between the device and the channel's port. A
positive constant times a supply rate keeps a system passive (its storage scaled by
k_p/k_f), so the master with its scaling stays passive at the channel's port, and the
loop of passive blocks (operator + master, channel, slave + environment) stays stable,
for any k_f > 0. The safety fade (g < 1) sits outside the channel: the port power is the
channel's side of it (F_m, not g F_m).

**Master** (velocity in, force out; eq. W4)::

    F_m = b xd_w - sqrt(2b) v_m,    u_m = sqrt(2b) xd_w - v_m          (W4)
    tau_m = g_m(q) - gain k_f J^T F_m                                  (W5)

**Slave** (force in, velocity out). The wave commands the velocity
``xd_sd = (sqrt(2b) u_s - F_s) / b`` (W6) of a point x_sd, which a task-space PD with
gravity compensation (``[scheme.wave]`` slave gains K, B) ties to the arm:
``F_s = K (x_sd - x_s) + B (xd_sd - xd_s)`` (W7), ``tau_s = g_s(q) + J^T F_s`` (W8).
(W6)-(W7) are solved together (no algebraic loop):
``xd_sd = (sqrt(2b) u_s - K (x_sd - x_s) + B xd_s) / (b + B)``, and the returned wave is
``v_s = (b xd_sd - F_s)/sqrt(2b) = u_s - 2 F_s / sqrt(2b)`` (W9). x_sd is the integral of
xd_sd, i.e. x_sd = (sqrt(2b) int u_s - int F_s) / b + const: the commanded position is
reconstructed from the integral of the wave used (W10).

**Impedance matching** (Niemeyer & Slotine 2004, wave reflections): a port terminated
by an impedance Z reflects the wave with the coefficient (Z - b)/(Z + b). At the slave,
above the bandwidth of the arm (which then barely moves), the port sees the PD's damper
B (its spring vanishes as K/s): B = b matches it, and a wave arriving at the slave is
absorbed instead of bouncing back to the master (where the stiff hand reflects it
again). The default B equals the default b.

**Wave filter**: a first-order low-pass of ``filter_hz`` on each received wave (both
sides), ``y += a (x - y)``, a = 1 - exp(-2 pi filter_hz dt) (W11). A first-order
low-pass with unit DC gain never gives out more wave energy than it took in
(y_k^2 <= (1 - a) y_{k-1}^2 + a x_k^2), so it keeps (W3).

**Drift correction** through the wave integral: each side sends, with its wave, its
integral ``U = sum u dt`` (resp. ``V``). The receiver keeps the integral Û of the wave
it used, and adds the correction ``c = lambda (U_rx - Û - y dt)`` (W12), lambda =
``drift_gain_per_s``, to the filtered wave y: the used wave's integral follows the sent
one, so the position commanded by (W10) does not drift from lost samples (held at the
receiver) or the filter's lag. ``iq`` holds the wave the slave used (y + c, after the
guard), ``omega`` the correction c.

**Energy guard** (what keeps (W3) exact under loss, jitter and the correction): each
receiver counts the energy of the *fresh* samples it got, R += 1/2 x^2 dt (a held or lost
sample brings none), and clips the wave it uses so that 1/2 y^2 dt <= R, R -= 1/2 y^2 dt
(W13), per axis. So the energy a side takes out of the channel never exceeds what
arrived, and the logged channel energy is >= 0 whatever the delay, loss or jitter.

**Lost samples** (``lost_wave``, W14): what enters the filter on a tick whose sample did
not come. Hirche & Buss (2004) show that replacing a lost wave by zero ("zeroing") keeps
the channel passive, and that holding the last received wave (hold-last-sample) does not:
a held wave can carry more energy out than ever arrived, and they propose passive
alternatives. Two choices here (their own passive hold is not reproduced):

- ``"zero"`` (default): zeroing, x = 0, Hirche & Buss's passive choice;
- ``"passive-hold"``: the last wave is held in the filter, x = x_last, and what the side
  may *use* that tick is bounded by (W13) as always: the energy of the fresh samples not
  yet used (a held sample adds none). Passive too, but not better: measured in lockstep
  (paper-td0, random loss both ways, free-motion RMS / stable), 0 s, 5 %: zero 3.5 mm,
  hold 5.1 mm; 0.1 s, 5 %: zero 5.9 mm stable, hold ends in HOLD. (A hold whose held
  samples *did* add to the reserve tracked as without loss up to 20 %: that is the
  hold-last-sample Hirche & Buss show not passive, and it is not offered.)

Either way the receiver takes in, across any run of lost samples, no more wave energy
than was sent and arrived (tested); at 10 % loss both end in HOLD.

**Holds and (re-)engagement.** When the station says ``hold`` (master lost) the slave
holds x_ref with :class:`~common.schemes.cartesian.SlaveHold` and its wave state is frozen;
it sends v = 0 (no power into the channel). :meth:`SlaveLaw.reset` (engage afresh)
re-bases: x_sd starts where the arm is, Û at the received U, filter and guard empty, so
nothing jumps. Before the first master sample (``peer`` None) the slave tracks x_ref.

**Tuning rule** (:func:`check`): the filter below the loop's Nyquist rate; the slave
damping matched to b within a reflection coefficient of 1/3 (b/2 <= B <= 2b); the drift
correction no faster than the filter (lambda <= 2 pi filter_hz), so that it restores the
integral without undoing the filtering, and lambda dt < 1.

Payload: master -> slave ``(u_0, u_1, u_2, U_0, U_1, U_2)``, slave -> master
``(v_0, v_1, v_2, V_0, V_1, V_2)`` (sqrt(W), sqrt(W) s).
"""

from __future__ import annotations

import math
from collections.abc import Iterator

from common.arm import ArmWorkspace
from common.config import ScenarioConfig
from common.schemes import Payload, Tuning
from common.schemes.cartesian import ZERO, CartesianMaster, SlaveHold, Vec, pd_force

PAYLOAD = Payload(m2s=6, s2m=6)
# The wave impedance b (the Phantom renders k_f k_p b at rest: above ~30 it is
# unstable at 1 ms, so the factors stay below 1.2).
TUNING = Tuning(("scheme.wave.impedance_n_s_per_m",), (0.4, 0.7, 1.0, 1.2))
MATCH_REFLECTION_MAX = 1.0 / 3.0
"""Largest |(B - b)/(B + b)| :func:`check` accepts at the slave (b/2 <= B <= 2b)."""

_sqrt = math.sqrt
_exp = math.exp
_TWO_PI = 2.0 * math.pi


# ------------------------------------------------------------------ the transforms


def norm(b: float) -> float:
    """The wave normalisation sqrt(2b) of (W1)."""
    return _sqrt(2.0 * b)


def encode(b: float, s2b: float, xd: float, f: float) -> tuple[float, float]:
    """(W1): the waves (u, v) of a port with velocity ``xd`` and force ``f`` on the channel."""
    return (b * xd + f) / s2b, (b * xd - f) / s2b  # (W1)


def master_port(b: float, s2b: float, xd: float, v: float) -> tuple[float, float]:
    """(W4), velocity in: the force on the channel and the wave sent, ``(F, u)``."""
    return b * xd - s2b * v, s2b * xd - v  # (W4)


def slave_port(b: float, s2b: float, u: float, f: float) -> tuple[float, float]:
    """(W6), (W9), force in: the commanded velocity and the wave sent, ``(xd, v)``.

    ``f`` is the force the channel delivers to the slave (F_s: the slave exerts -F_s on
    the channel, so the power into the channel here is -F_s xd)."""
    return (s2b * u - f) / b, u - 2.0 * f / s2b  # (W6), (W9)


def power_in(sent: float, used: float) -> float:
    """(W2): power into the channel at a port that sends ``sent`` and uses ``used``."""
    return 0.5 * (sent * sent - used * used)  # (W2)


def filter_coefficient(filter_hz: float, dt: float) -> float:
    """(W11): the first-order low-pass's step coefficient at the step ``dt``."""
    return 1.0 - _exp(-_TWO_PI * filter_hz * dt)


# ------------------------------------------------------------------ the tuning rule


def check(config: ScenarioConfig) -> Iterator[str]:
    """The conditions of the module docstring's tuning rule that ``config`` violates."""
    w = config.scheme.wave
    b = w.impedance_n_s_per_m
    nyquist = 0.5 / config.period_s
    if not w.filter_hz < nyquist:
        yield (
            f"wave filter_hz = {w.filter_hz:g} is not below the loop's Nyquist rate {nyquist:g} Hz"
        )
    for axis, damping in enumerate(w.slave_damping_n_s_per_m):
        gamma = abs(damping - b) / (damping + b)
        if gamma > MATCH_REFLECTION_MAX + 1e-12:
            yield (
                f"slave damping B[{axis}] = {damping:g} does not match the wave impedance "
                f"b = {b:g} (reflection {gamma:.2f} > {MATCH_REFLECTION_MAX:.2f}: "
                "need b/2 <= B <= 2b)"
            )
    lam = w.drift_gain_per_s
    if lam > _TWO_PI * w.filter_hz:
        yield (
            f"drift_gain_per_s = {lam:g} is faster than the wave filter "
            f"(2 pi filter_hz = {_TWO_PI * w.filter_hz:g} /s)"
        )
    if not lam * config.period_s < 1.0:
        yield f"drift_gain_per_s = {lam:g} is not below 1/period"


# ------------------------------------------------------------------ the receiver


class _Receiver:
    """One side's handling of the received wave: lost samples (W14), filter (W11),
    correction (W12), energy guard (W13). Plain lists of three floats."""

    __slots__ = ("hz", "lam", "hold", "y", "used", "integral", "reserve", "seq", "rebase", "corr")

    def __init__(self, filter_hz: float, drift_gain_per_s: float, lost_wave: str = "zero") -> None:
        self.hz = filter_hz
        self.lam = drift_gain_per_s
        self.hold = lost_wave == "passive-hold"  # (W14); else "zero"
        self.reset()

    def reset(self) -> None:
        self.y = [0.0, 0.0, 0.0]  # the filter's state
        self.used = (0.0, 0.0, 0.0)  # the wave used this tick
        self.corr = (0.0, 0.0, 0.0)  # the drift correction this tick
        self.integral = [0.0, 0.0, 0.0]  # Û: the integral of the used wave
        self.reserve = [0.0, 0.0, 0.0]  # R: fresh energy not yet used (J)
        self.seq = -1
        self.rebase = True  # Û := U_rx at the next sample

    def step(self, aux: tuple[float, ...], seq: int, dt: float) -> tuple[float, float, float]:
        """The wave to use this tick, from the peer's last good payload ``aux``."""
        fresh = seq != self.seq
        if seq < self.seq:  # a restarted peer: its integral starts again
            self.rebase = True
        self.seq = seq
        integral = self.integral
        if self.rebase:
            integral[0], integral[1], integral[2] = aux[3], aux[4], aux[5]
            self.rebase = False
        a = filter_coefficient(self.hz, dt)
        lam = self.lam
        y, reserve = self.y, self.reserve
        used = [0.0, 0.0, 0.0]
        corr = [0.0, 0.0, 0.0]
        hold = self.hold
        for i in (0, 1, 2):
            # (W14): the held wave or zero; neither adds to the reserve below (W13)
            x = aux[i] if fresh or hold else 0.0
            yi = y[i] = y[i] + a * (x - y[i])  # (W11)
            c = lam * (aux[3 + i] - integral[i] - yi * dt)  # (W12)
            w = yi + c
            r = reserve[i] + (0.5 * x * x * dt if fresh else 0.0)  # (W13)
            e = 0.5 * w * w * dt
            if e > r:  # (W13): no more energy out than came in
                w = _sqrt(2.0 * r / dt) if w > 0.0 else -_sqrt(2.0 * r / dt)
                e = r
            reserve[i] = r - e
            integral[i] += w * dt  # Û
            used[i] = w
            corr[i] = c
        self.used = u = (used[0], used[1], used[2])
        self.corr = (corr[0], corr[1], corr[2])
        return u


# ------------------------------------------------------------------ the laws


class MasterLaw(CartesianMaster):
    """(W4)-(W5): the master's wave port and the force it renders (module docstring)."""

    def __init__(self, config: ScenarioConfig, arm: ArmWorkspace) -> None:
        super().__init__(config, arm)
        w = config.scheme.wave
        self.b = w.impedance_n_s_per_m
        self.s2b = norm(self.b)
        self.rx = _Receiver(w.filter_hz, w.drift_gain_per_s, w.lost_wave)
        self.reset()

    def reset(self) -> None:
        """Engage afresh: the integrals, filter and guard from zero."""
        self.rx.reset()
        self.sent = [0.0, 0.0, 0.0]  # U: the integral of the wave sent
        self.aux: tuple[float, ...] = (0.0,) * 6
        self.port_power_w = 0.0

    def force(
        self, x: Vec, xd: Vec, f_h: Vec, f_e: Vec, peer: object, gain: float, dt: float
    ) -> Vec:
        """One tick: (W4)-(W5) on the received v; ``aux`` = (u, U)."""
        b, s2b, kp = self.b, self.s2b, self.kp
        if peer is None or len(peer.aux) < 6:
            v = ZERO  # no slave yet: nothing comes back
        else:
            v = self.rx.step(peer.aux, peer.seq, dt)
        sent = self.sent
        f0, u0 = master_port(b, s2b, kp * xd[0], v[0])  # (W4)
        f1, u1 = master_port(b, s2b, kp * xd[1], v[1])
        f2, u2 = master_port(b, s2b, kp * xd[2], v[2])
        sent[0] += u0 * dt  # U = int u
        sent[1] += u1 * dt
        sent[2] += u2 * dt
        self.aux = (u0, u1, u2, sent[0], sent[1], sent[2])
        # into the channel: F_m . xd_w = 1/2 sum(u^2 - v^2)  (W2)
        self.port_power_w = power_in(u0, v[0]) + power_in(u1, v[1]) + power_in(u2, v[2])
        s = -gain * self.kf
        return (s * f0, s * f1, s * f2)  # (W5)


class SlaveLaw(SlaveHold):
    """(W6)-(W10): the slave's matched wave port and its PD (module docstring)."""

    def __init__(self, config: ScenarioConfig, arm: ArmWorkspace) -> None:
        w = config.scheme.wave
        self.own_hold(arm, w.slave_stiffness_n_per_m, w.slave_damping_n_s_per_m)
        self.b = w.impedance_n_s_per_m
        self.s2b = norm(self.b)
        self.rx = _Receiver(w.filter_hz, w.drift_gain_per_s, w.lost_wave)
        self.sent = [0.0, 0.0, 0.0]  # V: kept across re-engagements (the master's Û)
        self.reset()

    def reset(self) -> None:
        """Engage afresh on the next step: x_sd where the arm is, Û at the received U."""
        self.rx.reset()
        self.x_sd: list[float] | None = None
        self.aux: tuple[float, ...] = (0.0, 0.0, 0.0, *self.sent)
        self.port_power_w = 0.0
        self.iq = ZERO
        self.omega = ZERO

    def _idle(self) -> None:
        """No power into the channel this tick: v = 0, V unchanged."""
        s = self.sent
        self.aux = (0.0, 0.0, 0.0, s[0], s[1], s[2])
        self.port_power_w = 0.0

    def held(self, x_ref: Vec, x_s: Vec, xd_s: Vec) -> Vec:
        """Master lost: hold x_ref, the wave state frozen."""
        self._idle()
        return self.hold_force(x_ref, x_s, xd_s)

    def force(
        self, x_s: Vec, xd_s: Vec, x_ref: Vec, xd_ref: Vec, f_e: Vec, dt: float, peer: object
    ) -> Vec:
        """One tick: track x_ref (no master yet), or (W6)-(W10); ``aux`` = (v, V)."""
        if peer is None or len(peer.aux) < 6:  # no master yet: track x_ref
            self._idle()
            return pd_force(self.stiffness, self.damping, x_ref, x_s, xd_ref, xd_s)
        if self.x_sd is None:
            self.x_sd = [x_s[0], x_s[1], x_s[2]]  # re-based: no jump on engagement
        u = self.rx.step(peer.aux, peer.seq, dt)
        b, s2b, k, bd, x_sd, sent = (
            self.b,
            self.s2b,
            self.stiffness,
            self.damping,
            self.x_sd,
            self.sent,
        )
        force = [0.0, 0.0, 0.0]
        v = [0.0, 0.0, 0.0]
        power = 0.0
        for i in (0, 1, 2):
            e = x_sd[i] - x_s[i]
            xd_sd = (s2b * u[i] - k[i] * e + bd[i] * xd_s[i]) / (b + bd[i])  # (W6)+(W7)
            f = k[i] * e + bd[i] * (xd_sd - xd_s[i])  # (W7)
            _, vi = slave_port(b, s2b, u[i], f)  # (W9)
            x_sd[i] += xd_sd * dt  # (W10)
            sent[i] += vi * dt  # V = int v
            power += power_in(vi, u[i])  # -F_s xd_sd = 1/2 (v^2 - u^2)  (W2)
            force[i] = f
            v[i] = vi
        self.aux = (v[0], v[1], v[2], sent[0], sent[1], sent[2])
        self.port_power_w = power
        self.iq = u
        self.omega = self.rx.corr
        return force  # (W8) through the step's g(q) + J^T F_s
