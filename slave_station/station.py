"""Slave station cycle: sense, estimate, check, control, publish. Pure: no clock, no I/O.

One cycle, given the time, the encoder angles, the wrist force F_e and the master sample
due this tick from the playout buffer (or None):

1. forward kinematics x_s = f(q_s) and the Jacobian;
2. Levant differentiator (11) on x_s: xd_hat_s, xdd_hat_s;
3. the master sample checked (:meth:`SlaveStation.valid`) and the peer watchdog told;
4. references k_p x_m^Td, k_p xd_m^Td, k_p xdd_m^Td from the last good master sample;
5. the scheme's slave law (:mod:`common.schemes`; the paper's is the SOSM impedance law
   (18)-(25)), and the torque guard (finite, saturated, rate-limited);
6. the outgoing sample (7) for the master: F_e (and the scheme's payload).

Modes (:class:`common.safety.Mode`). Before the first master sample the slave holds
the pose it started in; it engages on the first good sample. When the master is lost
(no good sample for the timeout, or a burst of invalid ones) it HOLDs: still references
at :meth:`~slave_station.controller.SosmImpedanceController.hold_point`, integrals
frozen, so that it stays where it is, in contact or not. It re-engages after a run of
good samples: the sliding surface re-based (I_q(t0) and the vanishing term restarted)
and the reference brought from where the arm is to k_p x_m at ``rejoin_speed_m_per_s``.
A non-finite reading or a singular arm is a FAULT (latched): gravity compensation and a
joint brake (``[safety] fault_brake_nm_s_per_rad`` times the encoders' rate), so that an
arm that was moving stops.

Each cycle leaves its telemetry row in ``record``, a tuple in the order of ``COLUMNS``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from common import vec3 as v
from common.arm import ArmWorkspace, KinematicModel
from common.config import ScenarioConfig
from common.differentiator import LevantDifferentiator
from common.errors import SingularityError
from common.interval import SampleInterval
from common.messages import MasterState, SlaveForce
from common.safety import Mode, PeerWatchdog, TorqueGuard, finite3
from common.schemes import check_gains, station_law
from common.telemetry import joint_columns, vector_columns
from slave_station.controller import SosmImpedanceController
from slave_station.robot import robot_model

COLUMNS = (
    ["t"]
    + vector_columns("x_s")
    + vector_columns("x_ref")
    + vector_columns("xd_ref")
    + vector_columns("xd_hat_s")
    + vector_columns("xdd_hat_s")
    + vector_columns("f_e")
    + vector_columns("iq")
    + vector_columns("omega")
    + joint_columns("tau")
    + joint_columns("q_s")
    + ["rx_delay_s", "rx_seq", "engaged", "mode", "rx_invalid", "p_port_w"]
)
_ZERO = (0.0, 0.0, 0.0)
# Bound once: an Enum member read as a class attribute costs a lookup through the
# metaclass (about as much as ten float operations), and the cycle tests the mode often.
_ENGAGED, _HOLD, _FAULT = Mode.ENGAGED, Mode.HOLD, Mode.FAULT
_sqrt = math.sqrt
REJOIN_MIN_S = 0.1
"""Shortest re-engagement blend: the references' rates stay small even for a short way."""
_PEAK_RATE = 1.875  # max of the quintic blend's slope, ds/dtau, at tau = 1/2


def _blend(
    x_from: tuple, x: tuple, xd: tuple, xdd: tuple, tau: float, duration: float
) -> tuple[tuple, tuple, tuple]:
    """References going from the still ``x_from`` into the moving (x, xd, xdd).

    ``(1 - s) x_from + s x`` with the quintic s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5, whose
    first two derivatives vanish at both ends: position, velocity and acceleration
    references are continuous on entry (still) and on exit (the master's). The way left
    is covered at most ``_PEAK_RATE * distance / duration`` faster than the master moves.
    """
    s = tau * tau * tau * (10.0 + tau * (-15.0 + 6.0 * tau))
    s1 = 30.0 * tau * tau * (1.0 - tau) ** 2 / duration
    s2 = 60.0 * tau * (1.0 - tau) * (1.0 - 2.0 * tau) / (duration * duration)
    gap = v.sub(x, x_from)
    return (
        v.add(x_from, v.scale(s, gap)),
        v.add(v.scale(s, xd), v.scale(s1, gap)),
        v.add3(v.scale(s, xdd), v.scale(2.0 * s1, xd), v.scale(s2, gap)),
    )


def slave_law(config: ScenarioConfig, arm: ArmWorkspace) -> SosmImpedanceController:
    """The configured scheme's slave law (:mod:`common.schemes`); the paper's by default."""
    return station_law(config, arm, "SlaveLaw", lambda: SosmImpedanceController(config.slave, arm))


class SlaveStation:
    """The slave's control cycle around a robot (real or simulated).

    Its kinematics (forward kinematics, Jacobian, gravity, reach) are those of
    ``kinematics``, by default the model ``[slave] model`` names (a Catalyst-5).
    """

    def __init__(self, config: ScenarioConfig, kinematics: KinematicModel | None = None) -> None:
        check_gains(config, config.name)  # the scheme's own stability condition
        self.config = config
        self.period_s = config.period_s
        self._period_ns = round(config.period_s * 1e9)
        self.interval = SampleInterval(config.period_s)
        self.kp = config.slave.position_scale
        if kinematics is None:
            kinematics = robot_model(config.slave, config.name)
        self.kinematics = kinematics
        self.arm = ArmWorkspace(kinematics)
        self.differentiator = LevantDifferentiator(config.slave.differentiator)
        self.controller = slave_law(config, self.arm)
        self.safety = config.safety
        self.reach = kinematics.reach(config.safety.workspace_margin_m)
        self.ks = tuple(config.slave.stiffness_n_per_m)
        self.record: tuple[float, ...] = (0.0,) * len(COLUMNS)
        self.reset()

    def reset(self) -> None:
        """Forget every estimate, the references, the peer and the sliding-mode state."""
        safety = self.safety
        self.differentiator.reset()
        self.controller.reset()
        self.watchdog = PeerWatchdog(
            safety.peer_timeout_periods, safety.rejoin_samples, safety.bad_burst
        )
        self.guard = TorqueGuard(safety.slave_torque_limit_nm, safety.slave_torque_step_nm)
        self.mode = _HOLD
        self.x_ref: tuple[float, float, float] | None = None  # reference in force
        self.xd_ref = _ZERO
        self.xdd_ref = _ZERO
        self.held = False  # HOLD after an engagement: the frozen law
        # Re-engaging: (t0 s, duration s, the held reference), blended into k_p x_m.
        self._blend: tuple[float, float, tuple[float, float, float]] | None = None
        self._target: MasterState | None = None  # the last good master sample
        self._seen: MasterState | None = None  # the last that passed the static checks
        self.invalid = 0
        self.rx_delay_s = float("nan")
        self.rx_seq = -1  # seq of the master sample in force; -1 before the first
        self.seq = 0
        self._q_last: list[float] | None = None
        self.interval.reset()

    def valid(self, msg: MasterState) -> bool:
        """Whether a master sample may drive the arm: reachable, plausible, no jump.

        The reference k_p x_m must lie in the arm's reach (with margin), its velocity and
        acceleration within bounds, and it may move from the last good sample (the last
        plausible one while not engaged, so that a peer that came back elsewhere can
        rejoin) no faster than ``max_reference_speed_m_per_s``.
        """
        s, kp = self.safety, self.kp
        x, xd, xdd = msg.x_m, msg.xd_m, msg.xdd_m
        # Written as "not <=" so that a NaN fails every check; norms as common.vec3.norm.
        if not (
            self.reach.contains((kp * x[0], kp * x[1], kp * x[2]))
            and kp * _sqrt(xd[0] * xd[0] + xd[1] * xd[1] + xd[2] * xd[2])
            <= s.max_reference_velocity_m_per_s
            and kp * _sqrt(xdd[0] * xdd[0] + xdd[1] * xdd[1] + xdd[2] * xdd[2])
            <= s.max_reference_acceleration_m_per_s2
        ):
            return False
        last = self._target if self.mode is _ENGAGED else self._seen
        self._seen = msg
        if last is None:
            return True
        dt_ns = max(msg.t_send_ns - last.t_send_ns, self._period_ns)
        y = last.x_m
        d0, d1, d2 = x[0] - y[0], x[1] - y[1], x[2] - y[2]
        step = kp * _sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        return step <= s.max_reference_speed_m_per_s * dt_ns * 1e-9

    def cycle(
        self, t_ns: int, q_s: np.ndarray, f_e: Sequence[float], inbox: MasterState | None
    ) -> tuple[list[float], SlaveForce]:
        """One control period: joint torques for the robot and the sample for the master."""
        t_s = t_ns * 1e-9
        dt = self.interval(t_ns)
        x_s, jac = self.arm.forward_rows(q_s)
        f = f_e.tolist() if isinstance(f_e, np.ndarray) else f_e
        _, w1, w2 = self.differentiator.step(x_s, dt)
        if self.x_ref is None:  # no master yet: hold the initial pose
            self.x_ref = tuple(x_s)
        if inbox is not None:
            if self.valid(inbox):
                self._target = inbox
                self.rx_delay_s = (t_ns - inbox.t_send_ns) * 1e-9
                self.rx_seq = inbox.seq
                alive = self.watchdog.observe(True)
            else:
                self.invalid += 1
                alive = self.watchdog.observe(False)
        else:
            alive = self.watchdog.observe(None)
        if self.mode is not _FAULT:
            self._set_mode(alive, x_s, t_s)
            self._references(t_s)
        tau = self._torque(t_s, q_s, x_s, jac, w1, w2, f, dt)
        q = q_s.tolist()
        self._q_last = q  # for the brake in FAULT: the encoders' last reading
        seq = self.seq
        ctrl = self.controller
        msg = SlaveForce(seq, t_ns, tuple(f), ctrl.aux)
        self.seq = seq + 1

        self.record = (
            t_s,
            *x_s,
            *self.x_ref,
            *self.xd_ref,
            *w1,
            *w2,
            *f,
            *ctrl.iq,
            *ctrl.omega,
            *tau,
            *q,
            self.rx_delay_s,
            self.rx_seq,
            1.0 if self.mode is _ENGAGED else 0.0,
            float(self.mode),
            float(self.invalid),
            ctrl.port_power_w if self.mode is not _FAULT else 0.0,
        )
        return tau, msg

    def _set_mode(self, alive: bool, x_s: list[float], t_s: float) -> None:
        """ENGAGED while the master is alive, HOLD otherwise; the transitions' work."""
        if alive and self.mode is _HOLD:
            if self.held:  # re-engage: from the held reference, blended into k_p x_m
                distance = v.norm(v.sub(v.scale(self.kp, self._target.x_m), self.x_ref))
                speed = self.safety.rejoin_speed_m_per_s
                duration = max(REJOIN_MIN_S, _PEAK_RATE * distance / speed)
                self._blend = (t_s, duration, self.x_ref)
            self.mode, self.held = _ENGAGED, False
            self.controller.reset()  # (re-)engage: I_q(t0) and the vanishing term afresh
        elif not alive and self.mode is _ENGAGED:
            self.mode, self.held, self._blend = _HOLD, True, None
            self.x_ref = self.controller.hold_point(x_s)

    def _references(self, t_s: float) -> None:
        """The references of this tick, eq. (9), for the mode (and the re-engagement)."""
        if self.mode is _HOLD:
            if self.held:
                self.xd_ref = self.xdd_ref = _ZERO
            return
        m, kp = self._target, self.kp
        # eq. (9): the references are k_p times the delayed master sample (6).
        a, b, c = m.x_m, m.xd_m, m.xdd_m
        x = (kp * a[0], kp * a[1], kp * a[2])
        xd = (kp * b[0], kp * b[1], kp * b[2])
        xdd = (kp * c[0], kp * c[1], kp * c[2])
        if self._blend is not None:
            t0, duration, x_from = self._blend
            tau = (t_s - t0) / duration
            if tau < 1.0:
                x, xd, xdd = _blend(x_from, x, xd, xdd, tau, duration)
            else:
                self._blend = None
        self.x_ref, self.xd_ref, self.xdd_ref = x, xd, xdd

    def _torque(
        self,
        t_s: float,
        q_s: np.ndarray,
        x_s: list[float],
        jac: list,
        w1: tuple,
        w2: tuple,
        f: Sequence[float],
        dt: float,
    ) -> list[float]:
        """The law's torques through the guard; the safe torque in FAULT."""
        if self.mode is not _FAULT:
            try:
                tau = self.controller.step(
                    t_s,
                    q_s,
                    x_s,
                    jac,
                    w1,
                    w2,
                    self.x_ref,
                    self.xd_ref,
                    self.xdd_ref,
                    f,
                    dt,
                    self.held,
                    self._target,
                )
                # the state (as sum(x_s) + sum(f) would); the guard checks tau
                if math.isfinite((x_s[0] + x_s[1] + x_s[2]) + (f[0] + f[1] + f[2])):
                    return self.guard.apply(tau)
            except SingularityError:
                pass
            self.mode = _FAULT
        try:  # gravity compensation and the brake, where they can still be computed
            tau = self.arm.gravity(q_s).tolist()
        except Exception:  # noqa: BLE001 - a broken state must still give a command
            tau = [0.0, 0.0, 0.0]
        if not finite3(tau):
            tau = [0.0, 0.0, 0.0]
        last, q = self._q_last, q_s.tolist()
        if last is not None and dt > 0.0 and finite3(q):  # the brake: -D (q - q_last) / dt
            d0, d1, d2 = self.safety.fault_brake_nm_s_per_rad
            tau = [
                tau[0] - d0 * (q[0] - last[0]) / dt,
                tau[1] - d1 * (q[1] - last[1]) / dt,
                tau[2] - d2 * (q[2] - last[2]) / dt,
            ]
        return self.guard.apply(tau if finite3(tau) else [0.0, 0.0, 0.0])
