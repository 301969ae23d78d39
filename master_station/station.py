"""Master station cycle: sense, estimate, control, publish. Pure: no clock, no I/O.

One cycle, given the time, the device's joint angles, the force sensor's F_h and the
slave force due this tick from the playout buffer (or None):

1. the slave sample checked (``|F_e| <= max_force_n`` per axis) and the watchdog told;
2. forward kinematics x_m = f(q_m) and the Jacobian;
3. Levant differentiator (11) on x_m: xd_hat_m, xdd_hat_m;
4. the scheme's master law (:mod:`common.schemes`; the paper's is the impedance law
   (14)-(15) with the last good F_e^Td times the force gain), and the torque guard
   (finite, saturated, rate-limited);
5. the outgoing sample (6) for the slave: x_m, xd_hat_m, xdd_hat_m (and the scheme's
   payload).

Modes (:class:`common.safety.Mode`): ENGAGED renders the slave's force from its first
good sample on. When the slave is lost (no good sample for the timeout, or a burst of
invalid ones) the master HOLDs: the rendered force fades to zero over ``fade_s`` and
the impedance stays; after a run of good samples it fades back in. A non-finite
reading or a singular device is a FAULT (latched): no torque.

Each cycle leaves its telemetry row in ``record``, a tuple in the order of ``COLUMNS``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from common.arm import ArmWorkspace
from common.config import ScenarioConfig
from common.differentiator import LevantDifferentiator
from common.errors import SingularityError
from common.interval import SampleInterval
from common.messages import MasterState, SlaveForce
from common.safety import Mode, PeerWatchdog, TorqueGuard
from common.schemes import check_gains, station_law
from common.telemetry import joint_columns, vector_columns
from master_station.controller import MasterImpedanceController
from master_station.device import DeviceModel
from master_station.models import device_model

COLUMNS = (
    ["t"]
    + vector_columns("x_m")
    + vector_columns("xd_hat_m")
    + vector_columns("xdd_hat_m")
    + vector_columns("f_h")
    + vector_columns("f_e_delayed")
    + joint_columns("q_m")
    + joint_columns("tau_m")
    + ["rx_delay_s", "rx_seq", "mode", "rx_invalid", "p_port_w"]
)
_ZERO = (0.0, 0.0, 0.0)
# Bound once: an Enum member read as a class attribute costs a lookup through the
# metaclass (about as much as ten float operations), and the cycle tests the mode often.
_ENGAGED, _HOLD, _FAULT = Mode.ENGAGED, Mode.HOLD, Mode.FAULT


def master_law(config: ScenarioConfig, arm: ArmWorkspace) -> MasterImpedanceController:
    """The configured scheme's master law (:mod:`common.schemes`); the paper's by default."""
    k_p = config.slave.position_scale
    return station_law(
        config, arm, "MasterLaw", lambda: MasterImpedanceController(config.master, arm, k_p)
    )


class MasterStation:
    """The master's control cycle around a haptic device (real or simulated).

    Its kinematics (forward kinematics, Jacobian, gravity, inverse kinematics) are those
    of ``model``, by default the one ``[master] model`` names (a Phantom Premium 1.0).
    """

    def __init__(self, config: ScenarioConfig, model: DeviceModel | None = None) -> None:
        check_gains(config, config.name)  # the scheme's own stability condition
        self.config = config
        self.period_s = config.period_s
        self.interval = SampleInterval(config.period_s)
        self.model = device_model(config.master, config.name) if model is None else model
        self.arm = ArmWorkspace(self.model.kinematics)
        self.differentiator = LevantDifferentiator(config.master.differentiator)
        self.controller = master_law(config, self.arm)
        self.safety = config.safety
        self.record: tuple[float, ...] = (0.0,) * len(COLUMNS)
        self.reset()

    def reset(self) -> None:
        """Forget every estimate, the peer and the last force received."""
        safety = self.safety
        self.differentiator.reset()
        self.controller.reset()
        self.watchdog = PeerWatchdog(
            safety.peer_timeout_periods, safety.rejoin_samples, safety.bad_burst
        )
        self.guard = TorqueGuard(safety.master_torque_limit_nm, safety.master_torque_step_nm)
        self.mode = _HOLD
        self.gain = 0.0  # of the rendered force: 1 engaged, fading to 0 in HOLD
        self.f_e_last: tuple[float, float, float] = _ZERO  # the last good F_e^Td
        self.peer: SlaveForce | None = None  # the last good sample (for the scheme's law)
        self.f_e_delayed: tuple[float, float, float] = _ZERO  # what is rendered
        self.invalid = 0
        self.rx_delay_s = float("nan")
        self.rx_seq = -1  # seq of the slave sample in force; -1 before the first
        self.seq = 0
        self.interval.reset()

    def fault(self) -> None:
        """Latch FAULT from outside the cycle (the device stalled or reported an error):
        no torque from the next cycle on."""
        self.mode = _FAULT

    def valid(self, msg: SlaveForce) -> bool:
        """Whether a slave force may be rendered: every axis within ``max_force_n``."""
        b = self.safety.max_force_n
        f0, f1, f2 = msg.f_e
        return -b <= f0 <= b and -b <= f1 <= b and -b <= f2 <= b  # NaN fails too

    def cycle(
        self, t_ns: int, q_m: np.ndarray, f_h: Sequence[float], inbox: SlaveForce | None
    ) -> tuple[list[float], MasterState]:
        """One control period: joint torques for the device and the sample for the slave."""
        if inbox is not None:
            if self.valid(inbox):
                self.f_e_last = inbox.f_e
                self.peer = inbox
                self.rx_delay_s = (t_ns - inbox.t_send_ns) * 1e-9
                self.rx_seq = inbox.seq
                alive = self.watchdog.observe(True)
            else:
                self.invalid += 1
                alive = self.watchdog.observe(False)
        else:
            alive = self.watchdog.observe(None)
        dt = self.interval(t_ns)
        self._fade(alive, dt)
        x, jac = self.arm.forward_rows(q_m)
        x = tuple(x)
        f = f_h.tolist() if isinstance(f_h, np.ndarray) else f_h
        _, w1, w2 = self.differentiator.step(x, dt)
        tau = self._torque(q_m, x, jac, w1, f, dt)
        seq = self.seq
        ctrl = self.controller
        msg = MasterState(seq, t_ns, x, w1, w2, ctrl.aux)
        self.seq = seq + 1

        self.record = (
            t_ns * 1e-9,
            *x,
            *w1,
            *w2,
            *f,
            *self.f_e_delayed,
            *q_m.tolist(),
            *tau,
            self.rx_delay_s,
            self.rx_seq,
            float(self.mode),
            float(self.invalid),
            ctrl.port_power_w if self.mode is not _FAULT else 0.0,
        )
        return tau, msg

    def _fade(self, alive: bool, dt: float) -> None:
        """The mode, and the force gain: 1 from the first sample, ramps after a loss."""
        mode = self.mode
        if mode is _FAULT:
            return
        if alive:
            if mode is _HOLD and self.watchdog.losses == 0:
                self.gain = 1.0  # the first join: nothing was rendered before
            g = self.gain = min(1.0, self.gain + dt / self.safety.fade_s)
            self.mode = _ENGAGED
        else:
            g = self.gain = max(0.0, self.gain - dt / self.safety.fade_s)
            self.mode = _HOLD
        f = self.f_e_last
        self.f_e_delayed = f if g == 1.0 else (g * f[0], g * f[1], g * f[2])

    def _torque(
        self, q_m: np.ndarray, x: tuple, jac: list, w1: tuple, f: Sequence[float], dt: float
    ) -> list[float]:
        """The law's torques through the guard; none in FAULT."""
        if self.mode is not _FAULT:
            try:
                tau = self.controller.step(
                    q_m, x, jac, w1, f, self.f_e_delayed, self.peer, self.gain, dt
                )
                # the state (as sum(x) + sum(f) would); the guard checks tau
                if math.isfinite((x[0] + x[1] + x[2]) + (f[0] + f[1] + f[2])):
                    return self.guard.apply(tau)
            except SingularityError:
                pass
            self.mode = _FAULT
        return self.guard.apply([0.0, 0.0, 0.0])
