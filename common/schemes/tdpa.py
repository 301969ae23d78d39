"""``tdpa``: a time-domain passivity network on a position-force architecture.

Sources: B. Hannaford and J.-H. Ryu, "Time-domain passivity control of haptic
interfaces", IEEE Trans. Robotics and Automation 18(1), 2002 (passivity observer and
controller); J.-H. Ryu, D.-S. Kwon and B. Hannaford, "Stable teleoperation with
time-domain passivity control", IEEE Trans. Robotics and Automation 20(2), 365-373, 2004
(the observer and PC at each port of a teleoperator, the PC dissipating exactly the
observed deficit: (T4), (T7) below); J.-H. Ryu, J. Artigas and C. Preusche, "A passive
bilateral control scheme for a teleoperator with time-varying communication delay",
Mechatronics 20(7), 2010 (the two-port network split into one observer per port, each
fed by the input energy the other port sends along with its data); J. Artigas, J.-H. Ryu,
C. Preusche and G. Hirzinger, "Time domain passivity control for position-position
teleoperation architectures", Presence 19(5), 2010 (the admittance-type PC modifying the
velocity command the slave tracks, and the resulting position drift).

**Architecture** (position-force, 2-channel, all in the slave's units: the master's
velocity scaled by k_p, forces in N). The master sends x_m, xd_m (the station's sample)
and its port's input energy; the slave tracks a velocity command, the channel's output
at its port, and sends F_e (the station's sample) and its port's input energy. The
channel network (the delay and both passivity controllers) has two ports::

    master port: force F_m' (rendered as -k_f F_m'), velocity v_m = k_p xd_m
    slave port:  force F_e (the slave on the environment), velocity v_s' (commanded)

**Port power, energies** (per axis i; running sums)::

    P_i = F_m',i v_m,i (master),  -F_e,i v_s',i (slave)                           (T1)
    E_in,i  += max(p_i, 0) dt     E_out,i += max(-p_i, 0) dt - D_i                 (T2)

p_i the raw port power (before the PC), D_i = alpha_i v_m,i^2 dt (beta_i F_e,i^2 dt at
the slave) the energy the PC dissipated this tick, booked against the port's outflow
(E_out is the energy that left the network net of what the PC took back). E_in is what
each side sends its peer. ``port_power_w`` is sum_i P_i *after* the PC, the interface's
definition (:mod:`common.schemes`): the power into the channel at this port; at zero
delay and no PC action P_m + P_s = 0.

**Per axis, not total.** The energies are kept per Cartesian axis (3 floats each way),
as is usual for 3-DOF TDPA: each axis gets its own damper, so that a deficit in one
direction (say z, in contact) damps only that direction and the other two stay
transparent, and no axis can spend energy another one stored.

**Passivity observers** (E_in of the peer: the latest good sample, i.e. at t - T)::

    W_m,i = E_in,s,i(t - T2) - E_out,m,i(t)        W_s,i = E_in,m,i(t - T1) - E_out,s,i(t)   (T3)

**Impedance-type PC at the master** (a variable damper on the rendered force), Ryu, Kwon
and Hannaford 2004's PC: it acts whenever the observer is negative, and then dissipates
exactly the deficit, no more::

    alpha_i = -W_m,i / (dt v_m,i^2)   if W_m,i < 0 and v_m,i != 0,   else 0           (T4)
    F_m',i  = F_m,i + alpha_i v_m,i,   F_m,i = F_e,i^T2 (faded)                           (T5)

so that D_i = alpha_i v_m,i^2 dt = -W_m,i and the observer is back at exactly 0 (the code
sets E_out := E_in,peer, so that no rounding residue is left for a later tick to act on).

**Admittance-type PC at the slave** (a series admittance on the velocity command)::

    v_s,i   = k_p xd_m,i^T1 + k_c (k_p x_m,i^T1 - x_d,i)   (clamped to v_max)          (T6)
    beta_i  = -W_s,i / (dt F_e,i^2)   if W_s,i < 0 and F_e,i != 0,   else 0            (T7)
    v_s',i  = v_s,i - beta_i F_e,i                                                      (T8)

**No floor, no cap: why the observer stays >= 0.** Suppose W >= 0 before a tick. An
outflow p < 0 makes W = W_before + p dt >= p dt, so the correction the PC applies,
|alpha v| = -W / (dt |v|) <= |p| / |v| = |F| (resp. |beta F| <= |v|): one tick never
needs more than the force (velocity) itself, however small v (F) is: the PC at most stops
the outflow and never reverses the port. |F_m,i| <= ``safety.max_force_n`` (the master
station's check on F_e) and |v_s,i| <= 2 v_max (v_max = ``max_reference_velocity_m_per_s``:
the station bounds k_p xd_m, (T6) clamps the drift term), so W >= 0 at every tick, by
induction, with no velocity or force floor: a damper forced large at small velocities
(what a floor with a cap covering it did, 5e7 N s/m) only chatters.

**Numerics.** The correction is computed as c = (-W / dt) / |v| (never v^2, which
underflows to 0 for |v| < 1e-162: Python would raise on the division), and clipped to
the bound above (``max_force_n`` at the master, 2 v_max at the slave): an overflow to
inf, or a NaN, becomes that bound, and F' (v') stays finite. The clip binds only off the
invariant (a peer that restarted, a hand-made state): the deficit not dissipated then
stays in W, and the next ticks' PC works it off. What is applied is bounded again by
the torque guard downstream (:class:`common.safety.TorqueGuard`). alpha, beta are
telemetry here (c / |v|, clipped to the payload's range ``_AUX_MAX``).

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

from common.arm import ArmWorkspace
from common.config import ScenarioConfig
from common.schemes import Payload, Tuning
from common.schemes.cartesian import ZERO, CartesianMaster, SlaveHold, Vec

PAYLOAD = Payload(m2s=5, s2m=3)
# The slave's position loop under the passivity controllers.
TUNING = Tuning(("scheme.tdpa.slave_stiffness_n_per_m", "scheme.tdpa.slave_damping_n_s_per_m"))
_AUX_MAX = 1e6  # common.messages.MAX_AUX_VALUE: telemetry items are clipped to it


def check(config: ScenarioConfig) -> Iterator[str]:
    """The scheme's condition for the observers to stay >= 0 (module docstring, "No
    floor, no cap"): the PC on (``passivity_control``); without it the network has no
    passivity guarantee. The bounds it relies on, |F_m| <= ``max_force_n`` and |v_s| <=
    2 v_max, are the stations' own checks, which hold for any gains."""
    if not config.scheme.tdpa.passivity_control:
        yield "tdpa.passivity_control is off: plain position-force, no passivity guarantee"


class Port:
    """One port's energies, observer and PC, per axis (eq. T1-T5, T7-T8).

    ``impedance=True``: the master's PC (force modified by a damper on the velocity);
    ``False``: the slave's (velocity modified by an admittance on the force).
    ``bound``: the largest correction one tick applies, N (impedance) or m/s
    (admittance): a numeric guard that binds only off the invariant (module docstring,
    "Numerics"). Pure bookkeeping on plain floats; :meth:`step` is the whole per-tick
    law of one port.
    """

    __slots__ = (
        "impedance",
        "bound",
        "on",
        "e_in",
        "e_out",
        "w",
        "gain",
        "_peer_last",
        "_peer_offset",
    )

    def __init__(self, impedance: bool, bound: float, on: bool = True) -> None:
        self.impedance = impedance
        self.bound = bound
        self.on = on
        self.e_in = [0.0, 0.0, 0.0]
        self.e_out = [0.0, 0.0, 0.0]  # net of the PC's dissipation (T2)
        self.w = [0.0, 0.0, 0.0]  # the observer after the PC
        self.gain = [0.0, 0.0, 0.0]  # the PC's alpha (impedance) or beta (admittance)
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
        imp, bound, on = self.impedance, self.bound, self.on
        e_in, e_out, w_, g_ = self.e_in, self.e_out, self.w, self.gain
        for i in range(3):
            f = effort[i]
            v = flow[i]
            p = f * v if imp else -f * v  # (T1) raw port power, into the network
            if p >= 0.0:
                e_in[i] += p * dt  # (T2)
            elif p < 0.0:  # (T2); a NaN power (a NaN input) books nothing
                e_out[i] -= p * dt
            w = e_peer[i] - e_out[i]  # (T3)
            d = v if imp else f  # what the damper (admittance) multiplies
            g = c = 0.0
            if w < 0.0 and on and (d > 0.0 or d < 0.0):  # d != 0, and not NaN
                ad = d if d > 0.0 else -d
                c = (-w / dt) / ad  # |alpha v| of (T4) / |beta F| of (T7): no v^2
                if c <= bound:
                    e_out[i] = e_peer[i]  # D = -W: exactly the deficit, W = 0
                else:  # also inf and NaN: the guard (module docstring, "Numerics")
                    c = bound
                    e_out[i] -= c * ad * dt  # D: what the bounded PC took back
                w = e_peer[i] - e_out[i]
                g = min(c / ad, _AUX_MAX)  # alpha (T4) / beta (T7), telemetry
                if d < 0.0:
                    c = -c
            w_[i] = w
            g_[i] = g
            out[i] = f + c if imp else v - c  # (T5): F + alpha v; (T8): v - beta F
        return out[0], out[1], out[2]

    def power(self, effort: Sequence[float], flow_out: Sequence[float]) -> float:
        """Sum of the port powers (T1) after the PC (``effort``/``flow_out`` modified)."""
        s = effort[0] * flow_out[0] + effort[1] * flow_out[1] + effort[2] * flow_out[2]
        return s if self.impedance else -s


class MasterLaw(CartesianMaster):
    """The master: renders k_f F_e^T2 through the impedance-type PC, gravity compensated."""

    def __init__(self, config: ScenarioConfig, arm: ArmWorkspace) -> None:
        super().__init__(config, arm)
        c = config.scheme.tdpa
        # |F_m| <= max_force_n: the station's check on F_e (module docstring)
        self.port = Port(True, config.safety.max_force_n, c.passivity_control)
        self.aux: tuple[float, ...] = (0.0,) * PAYLOAD.m2s
        self.iq = ZERO
        self.omega = ZERO

    def reset(self) -> None:
        """Energies are running sums shared with the peer: they persist (a loss does not
        break them; a restarted peer is stitched, :meth:`Port.peer_energy`)."""

    def force(
        self, x: Vec, xd: Vec, f_h: Vec, f_e: Vec, peer: object, gain: float, dt: float
    ) -> Vec:
        """-k_f F_m' (T11, rendered by the step); ``aux`` and ``port_power_w`` of this tick."""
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
        return (-kf * f[0], -kf * f[1], -kf * f[2])  # (T11)


class SlaveLaw(SlaveHold):
    """The slave: task-space PD with gravity compensation on its own reference, the
    integral of the velocity command through the admittance-type PC (T6)-(T10)."""

    def __init__(self, config: ScenarioConfig, arm: ArmWorkspace) -> None:
        c = config.scheme.tdpa
        self.own_hold(arm, c.slave_stiffness_n_per_m, c.slave_damping_n_s_per_m)
        self.drift_gain = c.drift_gain_per_s
        self.v_max = config.safety.max_reference_velocity_m_per_s
        # |v_s| <= 2 v_max: the station's bound on xd_ref plus (T6)'s clamp
        self.port = Port(False, 2.0 * self.v_max, c.passivity_control)
        self.aux: tuple[float, ...] = (0.0,) * PAYLOAD.s2m
        self.port_power_w = 0.0
        self.iq = ZERO
        self.omega = ZERO
        self.x_d: tuple[float, float, float] | None = None  # the integrated reference (T9)

    def reset(self) -> None:
        """Re-base the integrated reference on the next step's ``x_ref`` (no jump)."""
        self.x_d = None

    def held(self, x_ref: Vec, x_s: Vec, xd_s: Vec) -> Vec:
        """The hold's force: energies and x_d frozen, no flow through the port."""
        self.port_power_w = 0.0
        self.omega = (self.omega[0], self.omega[1], 0.0)
        return self.hold_force(x_ref, x_s, xd_s)

    def force(
        self, x_s: Vec, xd_s: Vec, x_ref: Vec, xd_ref: Vec, f_e: Vec, dt: float, peer: object
    ) -> Vec:
        """F_s (T6)-(T10); ``aux``, ``port_power_w``, ``iq``, ``omega`` of this tick."""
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
        return force  # (T10) through the step's g(q) + J^T F_s
