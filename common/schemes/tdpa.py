"""``tdpa``: a time-domain passivity network on a position-force architecture.

Sources: B. Hannaford and J.-H. Ryu, "Time-domain passivity control of haptic
interfaces", IEEE Trans. Robotics and Automation 18(1), 2002 (passivity observer and
controller); J.-H. Ryu, J. Artigas and C. Preusche, "A passive bilateral control scheme
for a teleoperator with time-varying communication delay", Mechatronics 20(7), 2010 (the
two-port network split into one observer per port, each fed by the input energy the
other port sends along with its data); J. Artigas, J.-H. Ryu, C. Preusche and
G. Hirzinger, "Time domain passivity control for position-position teleoperation
architectures", Presence 19(5), 2010 (the admittance-type PC modifying the velocity
command the slave tracks, and the resulting position drift).

**Architecture** (position-force, 2-channel, all in the slave's units: the master's
velocity scaled by k_p, forces in N). The master sends x_m, xd_m (the station's sample)
and its port's input energy; the slave tracks a velocity command, the channel's output
at its port, and sends F_e (the station's sample) and its port's input energy. The
channel network (the delay and both passivity controllers) has two ports::

    master port: force F_m' (rendered as -k_f F_m'), velocity v_m = k_p xd_m
    slave port:  force F_e (the slave on the environment), velocity v_s' (commanded)

**Port power, energies** (per axis i; each a running sum, monotone)::

    P_m,i = F_m',i v_m,i        P_s,i = -F_e,i v_s',i                              (T1)
    E_in,i  += max(P_i, 0) dt   E_out,i += max(-P_i, 0) dt                         (T2)

with the powers taken *after* the local PC acted, so that E_out is the energy that
actually left the network at that port: the energy the PC dissipated is booked in the
port's balance (its output is the raw outflow less what the PC took). ``port_power_w``
is sum_i P_i, the interface's definition (:mod:`common.schemes`): the power into the
channel at this port; at zero delay and no PC action P_m + P_s = 0.

**Per axis, not total.** The energies are kept per Cartesian axis (3 floats each way),
as is usual for 3-DOF TDPA: each axis gets its own damper, so that a deficit in one
direction (say z, in contact) damps only that direction and the other two stay
transparent, and no axis can spend energy another one stored.

**Passivity observers** (E_in of the peer: the latest good sample, i.e. at t - T)::

    W_m,i = E_in,s,i(t - T2) - E_out,m,i(t)        W_s,i = E_in,m,i(t - T1) - E_out,s,i(t)   (T3)

**Impedance-type PC at the master** (a variable damper on the rendered force), active
only when this tick's outflow would make W_m,i negative::

    alpha_i = min(-W_m,i / (dt v_m,i^2),  -P_m,i / v_m,i^2,  cap)   if |v_m,i| > floor   (T4)
    F_m',i  = F_m,i + alpha_i v_m,i,   F_m,i = F_e,i^T2 (faded)                           (T5)

**Admittance-type PC at the slave** (a series admittance on the velocity command)::

    v_s,i   = k_p xd_m,i^T1 + k_c (k_p x_m,i^T1 - x_d,i)   (clamped to v_max)          (T6)
    beta_i  = min(-W_s,i / (dt F_e,i^2),  v_s,i / F_e,i,  cap_beta)  if |F_e,i| > f_floor   (T7)
    v_s',i  = v_s,i - beta_i F_e,i                                                      (T8)

The middle term of (T4)/(T7) keeps the modified power from changing sign: the PC at
most stops the outflow (F_m',i = 0, v_s',i = 0), it never pushes the port the other
way. With it and W >= 0 before the tick, one step of (T4) brings W back to exactly 0
(the raw outflow of a tick is never less than the deficit it creates). The observer
can go negative only where a guard holds the PC back: below the velocity floor (force
floor at the slave) by at most |F| floor dt a tick (``leak``, J per axis, counts it),
or where the cap binds, which :func:`check` refuses: it requires the cap to cover what
one tick can need at the floor, cap >= max|F| / floor (|F_m,i| <= ``max_force_n`` by
the master station's check) and cap_beta >= max|v_s,i| / f_floor (|v_s,i| <= 2 v_max,
v_max = ``max_reference_velocity_m_per_s``: the station bounds k_p xd_m, (T6) clamps
the drift term). Because of the middle term the force (velocity) change is bounded by
the force (velocity) itself however large the damping, so a large cap is harmless.

**Slave** (position-force with the PC in the velocity path): the modified command is
integrated into the slave's own position reference, re-based on ``x_ref`` at
:meth:`SlaveLaw.reset` (no jump), and a task-space PD with gravity compensation tracks
it::

    x_d += v_s' dt                                                                 (T9)
    F_s  = K (x_d - x_s) + B (v_s' - xd_s),   tau = g(q) + J^T F_s                  (T10)

The drift term of (T6) (``drift_gain_per_s``, Artigas et al. 2010 sect. 5) pulls x_d back
to k_p x_m^T1 once the PC let go; it sits inside the observed network (it changes
v_s before the PO measures it), so it cannot create energy the PC would not see.

**Master**: tau = g(q) + J^T (-k_f F_m') (T11): it renders k_f F_e^T2 through the PC with
gravity compensation; alpha in the master's own units is k_f k_p alpha.

**Hold** (master lost): :class:`~common.schemes.cartesian.SlaveHold` with the PD gains,
energies and x_d frozen, no port power.

**Messages**: MasterState.aux = (E_in,m,x, E_in,m,y, E_in,m,z, min_i W_m,i, max_i alpha_i);
SlaveForce.aux = (E_in,s,x, E_in,s,y, E_in,s,z). A peer whose energy goes backwards (it
restarted) is stitched: its energy is offset so that it continues from the last value.

**Telemetry** (the slave's ``iq``/``omega`` columns): ``iq`` = (W_s,x, W_s,y, W_s,z), the
slave port's observer after its PC (J); ``omega`` = (min_i W_m,i, the master port's
observer after its PC as the master sent it at t - T1 (J); max_i alpha_i as sent
(N s/m, slave units); max_i beta_i of the slave's PC (m/(N s))). The master has no such
columns; its ``aux`` carries what the slave logs.

1 ms path: plain floats per axis, no numpy on 3-vectors.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import numpy as np

from common.arm import ArmWorkspace
from common.config import ScenarioConfig
from common.schemes import Payload
from common.schemes.cartesian import ZERO, SlaveHold, force_torques

PAYLOAD = Payload(m2s=5, s2m=3)
_AUX_MAX = 1e6  # common.messages.MAX_AUX_VALUE: telemetry items are clipped to it


def check(config: ScenarioConfig) -> Iterator[str]:
    """The guards' conditions for the observer to stay >= 0 (module docstring).

    The floors must be positive (they guard a division). Each cap must cover what one
    tick can need at its floor, so that it never binds while the observer is >= 0:
    cap >= max_force_n / velocity_floor, cap_beta >= 2 v_max / force_floor. The PC must
    be on (``passivity_control``): without it the network has no passivity guarantee.
    """
    c = config.scheme.tdpa
    s = config.safety
    if not c.velocity_floor_m_per_s > 0.0:
        yield f"tdpa.velocity_floor_m_per_s must be > 0, got {c.velocity_floor_m_per_s}"
    elif not c.max_damping_n_s_per_m >= s.max_force_n / c.velocity_floor_m_per_s:
        need = s.max_force_n / c.velocity_floor_m_per_s
        yield (
            f"tdpa.max_damping_n_s_per_m = {c.max_damping_n_s_per_m:g} is below what one tick"
            f" can need at the velocity floor, max_force_n / velocity_floor = {need:g}"
        )
    if not c.force_floor_n > 0.0:
        yield f"tdpa.force_floor_n must be > 0, got {c.force_floor_n}"
    else:
        need = 2.0 * s.max_reference_velocity_m_per_s / c.force_floor_n
        if not c.max_admittance_m_per_n_s >= need:
            yield (
                f"tdpa.max_admittance_m_per_n_s = {c.max_admittance_m_per_n_s:g} is below what"
                f" one tick can need at the force floor, 2 v_max / force_floor = {need:g}"
            )
    if not c.passivity_control:
        yield "tdpa.passivity_control is off: plain position-force, no passivity guarantee"


class Port:
    """One port's energies, observer and PC, per axis (eq. T1-T5, T7-T8).

    ``impedance=True``: the master's PC (force modified by a damper on the velocity);
    ``False``: the slave's (velocity modified by an admittance on the force). Pure
    bookkeeping on plain floats; :meth:`step` is the whole per-tick law of one port.
    """

    __slots__ = (
        "impedance",
        "floor",
        "cap",
        "on",
        "e_in",
        "e_out",
        "w",
        "gain",
        "leak",
        "_peer_last",
        "_peer_offset",
    )

    def __init__(self, impedance: bool, floor: float, cap: float, on: bool = True) -> None:
        self.impedance = impedance
        self.floor = floor
        self.cap = cap
        self.on = on
        self.e_in = [0.0, 0.0, 0.0]
        self.e_out = [0.0, 0.0, 0.0]
        self.w = [0.0, 0.0, 0.0]  # the observer after the PC
        self.gain = [0.0, 0.0, 0.0]  # the PC's alpha (impedance) or beta (admittance)
        self.leak = [0.0, 0.0, 0.0]  # outflow the floor kept the PC from stopping
        self._peer_last = [0.0, 0.0, 0.0]
        self._peer_offset = [0.0, 0.0, 0.0]

    def peer_energy(self, aux: Sequence[float] | None) -> tuple[float, float, float]:
        """The peer's input energy E_in(t - T), stitched where it went backwards."""
        last, off = self._peer_last, self._peer_offset
        if aux is not None and len(aux) >= 3:
            for i in range(3):
                e = aux[i] + off[i]
                if e < last[i]:  # the peer restarted: continue from where it was
                    off[i] += last[i] - e
                    e = last[i]
                last[i] = e
        return last[0], last[1], last[2]

    def step(
        self,
        effort: Sequence[float],
        flow: Sequence[float],
        e_peer: Sequence[float],
        dt: float,
    ) -> tuple[float, float, float]:
        """The PC's output for one tick, energies and observer updated.

        Impedance port: ``effort`` the force F (N), ``flow`` the velocity v (m/s),
        returns F' (T5); port power F' v. Admittance port: ``effort`` F_e, ``flow`` the
        command v, returns v' (T8); port power -F_e v'.
        """
        out = [0.0, 0.0, 0.0]
        imp, floor, cap, on = self.impedance, self.floor, self.cap, self.on
        e_in, e_out, w_, g_, leak = self.e_in, self.e_out, self.w, self.gain, self.leak
        for i in range(3):
            f = effort[i]
            v = flow[i]
            p = f * v if imp else -f * v  # (T1) raw port power, into the network
            g = 0.0
            if p >= 0.0:
                e_in[i] += p * dt  # (T2)
                w = e_peer[i] - e_out[i]  # (T3)
            else:
                eo = e_out[i] - p * dt  # (T2) tentative: this tick's raw outflow
                w = e_peer[i] - eo  # (T3)
                if w < 0.0 and on:
                    # impedance: divide by v^2 (velocity floor); admittance: by F^2
                    d = v if imp else f
                    if d > floor or d < -floor:
                        d2 = d * d
                        g = min(-w / (dt * d2), -p / d2, cap)  # (T4) / (T7)
                        eo -= g * d2 * dt  # the PC's dissipation, booked at this port
                        w = e_peer[i] - eo
                    else:
                        leak[i] -= p * dt
                e_out[i] = eo
            w_[i] = w
            g_[i] = g
            if imp:
                out[i] = f + g * v  # (T5)
            else:
                out[i] = v - g * f  # (T8)
        return out[0], out[1], out[2]

    def power(self, effort: Sequence[float], flow_out: Sequence[float]) -> float:
        """Sum of the port powers (T1) after the PC (``effort``/``flow_out`` modified)."""
        s = effort[0] * flow_out[0] + effort[1] * flow_out[1] + effort[2] * flow_out[2]
        return s if self.impedance else -s


class MasterLaw:
    """The master: renders k_f F_e^T2 through the impedance-type PC, gravity compensated."""

    def __init__(self, config: ScenarioConfig, arm: ArmWorkspace) -> None:
        c = config.scheme.tdpa
        self.arm = arm
        self.kp = config.slave.position_scale
        self.kf = config.master.force_scale
        self.port = Port(
            True, c.velocity_floor_m_per_s, c.max_damping_n_s_per_m, c.passivity_control
        )
        self.aux: tuple[float, ...] = (0.0,) * PAYLOAD.m2s
        self.port_power_w = 0.0
        self.iq = ZERO
        self.omega = ZERO

    def reset(self) -> None:
        """Energies are running sums shared with the peer: they persist (a loss does not
        break them; a restarted peer is stitched, :meth:`Port.peer_energy`)."""

    def step(
        self,
        q: np.ndarray,
        x: Sequence[float],
        jac: Sequence[Sequence[float]],
        xd: Sequence[float],
        f_h: Sequence[float],
        f_e: Sequence[float],
        peer: object = None,
        gain: float = 1.0,
        dt: float = 0.001,
    ) -> list[float]:
        """Joint torques (T11); ``aux`` and ``port_power_w`` of this tick."""
        kp = self.kp
        port = self.port
        v = (kp * xd[0], kp * xd[1], kp * xd[2])  # v_m = k_p xd_m, slave units
        e_peer = port.peer_energy(peer.aux if peer is not None else None)
        if dt > 0.0:
            f = port.step(f_e, v, e_peer, dt)  # (T1)-(T5)
        else:
            f = (f_e[0], f_e[1], f_e[2])
        self.port_power_w = port.power(f, v)  # (T1) after the PC
        e, w, a = port.e_in, port.w, port.gain
        self.aux = (e[0], e[1], e[2], max(min(w[0], w[1], w[2]), -_AUX_MAX), min(max(a), _AUX_MAX))
        kf = self.kf
        return force_torques(self.arm, q, jac, (-kf * f[0], -kf * f[1], -kf * f[2]))  # (T11)


class SlaveLaw(SlaveHold):
    """The slave: task-space PD with gravity compensation on its own reference, the
    integral of the velocity command through the admittance-type PC (T6)-(T10)."""

    def __init__(self, config: ScenarioConfig, arm: ArmWorkspace) -> None:
        c = config.scheme.tdpa
        self.arm = arm
        self.stiffness = tuple(c.slave_stiffness_n_per_m)
        self.damping = tuple(c.slave_damping_n_s_per_m)
        self.hold_stiffness = self.stiffness
        self.hold_damping = self.damping
        self.drift_gain = c.drift_gain_per_s
        self.v_max = config.safety.max_reference_velocity_m_per_s
        self.port = Port(False, c.force_floor_n, c.max_admittance_m_per_n_s, c.passivity_control)
        self.aux: tuple[float, ...] = (0.0,) * PAYLOAD.s2m
        self.port_power_w = 0.0
        self.iq = ZERO
        self.omega = ZERO
        self.x_d: tuple[float, float, float] | None = None  # the integrated reference (T9)

    def reset(self) -> None:
        """Re-base the integrated reference on the next step's ``x_ref`` (no jump)."""
        self.x_d = None

    def step(
        self,
        t_s: float,
        q: np.ndarray,
        x_s: Sequence[float],
        jac: Sequence[Sequence[float]],
        xd_s: Sequence[float],
        xdd_s: Sequence[float],
        x_ref: Sequence[float],
        xd_ref: Sequence[float],
        xdd_ref: Sequence[float],
        f_e: Sequence[float],
        dt: float,
        hold: bool,
        peer: object = None,
    ) -> tuple[float, float, float]:
        """Joint torques (T10), or the hold's; ``aux``, ``port_power_w``, ``iq``, ``omega``."""
        if hold:  # energies and x_d frozen, no flow through the port
            self.port_power_w = 0.0
            self.omega = (self.omega[0], self.omega[1], 0.0)
            return tuple(force_torques(self.arm, q, jac, self.hold_force(x_ref, x_s, xd_s)))
        x_d = self.x_d
        if x_d is None:  # re-based at reset: start on the station's reference
            x_d = (x_ref[0], x_ref[1], x_ref[2])
        kc, vm = self.drift_gain, self.v_max
        v = [0.0, 0.0, 0.0]
        for i in range(3):
            c = kc * (x_ref[i] - x_d[i])
            c = vm if c > vm else (-vm if c < -vm else c)
            v[i] = xd_ref[i] + c  # (T6)
        port = self.port
        e_peer = port.peer_energy(getattr(peer, "aux", None))
        if dt > 0.0:
            vs = port.step(f_e, v, e_peer, dt)  # (T1)-(T3), (T7)-(T8)
        else:
            vs = (v[0], v[1], v[2])
        self.port_power_w = port.power(f_e, vs)  # (T1) after the PC
        x_d = (x_d[0] + vs[0] * dt, x_d[1] + vs[1] * dt, x_d[2] + vs[2] * dt)  # (T9)
        self.x_d = x_d
        k, b = self.stiffness, self.damping
        force = (
            k[0] * (x_d[0] - x_s[0]) + b[0] * (vs[0] - xd_s[0]),
            k[1] * (x_d[1] - x_s[1]) + b[1] * (vs[1] - xd_s[1]),
            k[2] * (x_d[2] - x_s[2]) + b[2] * (vs[2] - xd_s[2]),
        )  # (T10)
        e, w, g = port.e_in, port.w, port.gain
        self.aux = (e[0], e[1], e[2])
        self.iq = (w[0], w[1], w[2])
        pa = getattr(peer, "aux", ())
        if len(pa) >= 5:
            self.omega = (pa[3], pa[4], max(g))
        else:
            self.omega = (0.0, 0.0, max(g))
        return tuple(force_torques(self.arm, q, jac, force))  # (T10)
