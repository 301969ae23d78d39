"""Simulated human operators: a hand impedance following an intended path.

Two kinds, chosen by ``[operator] kind`` (:func:`make_operator`): ``scripted``, the task
of the paper's Figure 3 (:class:`Operator`, below), and ``spring-damper``, the same hand
following a fixed reference with no reaction to what it feels
(:class:`SpringDamperHand`: the linear task of issue 24, where theory gives the answer).

The scripted operator:

The hand is a spring-damper between an intended position x_d(t) and the device's tool:
F_h = K_h (x_d - x_m) + B_h (xd_d - xd_m). The intention follows the task in phases:

0. reach: move from the start pose to above the start point (the "red point");
1. descend: lower the hand until the contact is felt (|F_h,z| above a threshold);
2. press: build up the target force and let it settle;
3. circle: one full circle on the plane under sustained force;
4. segment: a straight segment towards the robot (-x), still pressing;
5. release: stop exerting force, lift by a few millimetres, dwell;
6. press again while moving along the last straight segment (+y);
7. hold: stay on the plane at the end point.

In contact the operator regulates the force it feels towards its target by moving its
intended height slowly (an integral action, ``force_gain_m_per_n_s``): it never knows the
delay, but a slower task (a longer circle period in the scenario) lets it keep contact
under delay, as the paper's operator did. The operator is deterministic.

No equation of the paper: there F_h, the input of (3), (12) and (14), is measured by a
NANO17 force sensor; this model stands in for the human and that sensor.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from typing import Protocol

from common import vec3 as v
from common.config import OperatorConfig


class Phase(enum.IntEnum):
    """Task phase of the operator, logged with every master cycle."""

    REACH = 0
    DESCEND = 1
    PRESS = 2
    CIRCLE = 3
    SEGMENT = 4
    RELEASE = 5
    PRESS_SEGMENT = 6
    HOLD = 7


# Bound once: an Enum member read as a class attribute costs a lookup through the
# metaclass, and every period walks the phase chain.
_REACH, _DESCEND, _PRESS, _CIRCLE = Phase.REACH, Phase.DESCEND, Phase.PRESS, Phase.CIRCLE
_SEGMENT, _RELEASE, _PRESS_SEGMENT, _HOLD = (
    Phase.SEGMENT,
    Phase.RELEASE,
    Phase.PRESS_SEGMENT,
    Phase.HOLD,
)


class _HandImpedance:
    """The hand's spring-damper between where it is pulled to (``x_hand``, ``xd_hand``,
    set by the kind of operator) and the tool: K_h (x_hand - x_m) + B_h (xd_hand - xd_m).

    Plain floats throughout: this runs every 1 ms period of the master side.
    """

    x_hand: list[float]
    xd_hand: list[float]

    def __init__(self, config: OperatorConfig) -> None:
        self.config = config
        self._k = tuple(config.hand_stiffness_n_per_m)
        self._b = tuple(config.hand_damping_n_s_per_m)

    def hand_force(self, x_m: Sequence[float], xd_m: Sequence[float]) -> v.V3:
        """Force of the hand on the tool (N) for the device's true tool state."""
        (k0, k1, k2), (b0, b1, b2) = self._k, self._b
        x, xd = self.x_hand, self.xd_hand
        return (
            k0 * (x[0] - x_m[0]) + b0 * (xd[0] - xd_m[0]),
            k1 * (x[1] - x_m[1]) + b1 * (xd[1] - xd_m[1]),
            k2 * (x[2] - x_m[2]) + b2 * (xd[2] - xd_m[2]),
        )


class Operator(_HandImpedance):
    """Hand impedance plus the task state machine of Figure 3."""

    def __init__(self, config: OperatorConfig) -> None:
        super().__init__(config)
        cx, cy = config.circle_center_m
        self._start_point = (cx + config.circle_radius_m, cy)
        self._segment_end = (self._start_point[0] - config.segment_length_m, cy)
        self._final_end = (self._segment_end[0], cy + config.segment_length_m)
        self.reset()

    def reset(self) -> None:
        """Back to the start pose, phase REACH."""
        self.phase = _REACH
        self.x_d = list(self.config.start_m)
        self.xd_d = (0.0, 0.0, 0.0)
        # Where the hand is pulled to: the plan x_d through the intent lag (see config).
        self.x_hand = list(self.config.start_m)
        self.xd_hand = [0.0, 0.0, 0.0]
        self._phase_t = 0.0
        self._lift_z = 0.0

    @property
    def done(self) -> bool:
        """True once the whole task has been performed."""
        return self.phase is _HOLD

    def step(self, f_h: Sequence[float], dt: float) -> None:
        """Advance the intention by ``dt`` given the force the hand currently applies."""
        c = self.config
        self._phase_t += dt
        pressing_z = -f_h[2]  # downward push felt by the hand, N
        previous = tuple(self.x_d)
        x_d = self.x_d
        phase = self.phase
        if phase is _REACH:
            target = (*self._start_point, c.start_m[2])
            if self._move_towards(target, c.approach_speed_m_per_s, dt):
                self._enter(_DESCEND)
        elif phase is _DESCEND:
            x_d[2] -= c.approach_speed_m_per_s * dt
            if pressing_z > c.contact_threshold_n:
                self._enter(_PRESS)
        elif phase is _PRESS:
            self._regulate_force(pressing_z, dt)
            if self._phase_t >= c.settle_s:
                self._enter(_CIRCLE)
        elif phase is _CIRCLE:
            self._regulate_force(pressing_z, dt)
            angle = 2.0 * math.pi * min(self._phase_t / c.circle_period_s, 1.0)
            cx, cy = c.circle_center_m
            x_d[0] = cx + c.circle_radius_m * math.cos(angle)
            x_d[1] = cy + c.circle_radius_m * math.sin(angle)
            if self._phase_t >= c.circle_period_s:
                self._enter(_SEGMENT)
        elif phase is _SEGMENT:
            self._regulate_force(pressing_z, dt)
            if self._move_xy(self._segment_end, c.segment_speed_m_per_s, dt):
                self._lift_z = x_d[2] + c.release_height_m + pressing_z / self._k[2]
                self._enter(_RELEASE)
        elif phase is _RELEASE:
            x_d[2] = min(x_d[2] + c.approach_speed_m_per_s * dt, self._lift_z)
            if x_d[2] >= self._lift_z and self._phase_t >= c.release_dwell_s:
                self._enter(_PRESS_SEGMENT)
        elif phase is _PRESS_SEGMENT:
            if pressing_z > c.contact_threshold_n:
                self._regulate_force(pressing_z, dt)
                if self._move_xy(self._final_end, c.segment_speed_m_per_s, dt):
                    self._enter(_HOLD)
            else:
                x_d[2] -= c.approach_speed_m_per_s * dt
        else:  # HOLD
            self._regulate_force(pressing_z, dt)
        r = 1.0 / dt
        self.xd_d = (
            r * (x_d[0] - previous[0]),
            r * (x_d[1] - previous[1]),
            r * (x_d[2] - previous[2]),
        )
        self._follow_plan(dt)

    # ------------------------------------------------------------------ internals

    def _follow_plan(self, dt: float) -> None:
        """Advance the hand's intention towards the plan: x'' = wn^2 (x_d - x) - 2 wn x'.

        Semi-implicit Euler (wn dt = 0.02 at 1 ms: well inside its stability region); a
        velocity step of the plan becomes a smooth start, peak acceleration about
        wn v / e, as a human's movement would.
        """
        wn = self.config.intent_bandwidth_rad_s
        if wn <= 0.0:
            self.x_hand[:] = self.x_d
            self.xd_hand[:] = self.xd_d
            return
        x, xd, plan = self.x_hand, self.xd_hand, self.x_d
        k, b = wn * wn * dt, 2.0 * wn * dt
        v0 = xd[0] + (k * (plan[0] - x[0]) - b * xd[0])  # xd += k (x_d - x) - b xd
        v1 = xd[1] + (k * (plan[1] - x[1]) - b * xd[1])
        v2 = xd[2] + (k * (plan[2] - x[2]) - b * xd[2])
        xd[0], xd[1], xd[2] = v0, v1, v2
        x[0], x[1], x[2] = x[0] + dt * v0, x[1] + dt * v1, x[2] + dt * v2

    def _enter(self, phase: Phase) -> None:
        self.phase = phase
        self._phase_t = 0.0

    def _regulate_force(self, pressing_z: float, dt: float) -> None:
        """Integral force regulation: lower the hand while it presses less than its target."""
        error_n = self.config.press_force_n - pressing_z
        self.x_d[2] -= self.config.force_gain_m_per_n_s * error_n * dt

    def _move_towards(self, target: Sequence[float], speed: float, dt: float) -> bool:
        """Step the intention straight towards ``target``; True once it is there."""
        delta = v.sub(target, self.x_d)
        dist = v.norm(delta)
        if dist <= speed * dt:
            self.x_d[:] = target
            return True
        self.x_d[:] = v.add(self.x_d, v.scale(speed * dt / dist, delta))
        return False

    def _move_xy(self, target_xy: Sequence[float], speed: float, dt: float) -> bool:
        return self._move_towards((target_xy[0], target_xy[1], self.x_d[2]), speed, dt)


class Hand(Protocol):
    """What the master node needs of an operator: the hand's force on the tool for the
    device's true state, one step of the intention a period, and what is logged."""

    x_hand: list[float]
    phase: int

    def reset(self) -> None:
        """Back to the start."""
        ...

    def hand_force(self, x_m: Sequence[float], xd_m: Sequence[float]) -> v.V3:
        """Force of the hand on the tool (N) for the device's true tool state."""
        ...

    def step(self, f_h: Sequence[float], dt: float) -> None:
        """Advance the intention by ``dt`` given the force the hand applies."""
        ...


class SpringDamperHand(_HandImpedance):
    """A hand impedance on a fixed reference: F_h = K_h (x_r - x_m) + B_h (xd_r - xd_m).

    x_r(t) is ``[operator] start_m`` until ``reference.start_s``, then goes to
    ``reference.target_m`` along the minimum-jerk path s(u) = 10 u^3 - 15 u^4 + 6 u^5,
    u = (t - start_s) / duration_s (velocity and acceleration zero at both ends), and
    stays there. The hand does not react to what it feels: a linear, time-invariant
    impedance (K_h, B_h: ``hand_stiffness_n_per_m``, ``hand_damping_n_s_per_m``) driven
    by a known input, so that the loop through it is what the theory of a scheme
    analyses. ``phase``: 0 while the reference is still or moving, 1 once it holds.
    """

    def __init__(self, config: OperatorConfig) -> None:
        super().__init__(config)
        self._start = tuple(config.start_m)
        self._gap = v.sub(config.reference.target_m, config.start_m)
        self.reset()

    def reset(self) -> None:
        """Back to the start pose, time zero."""
        self.t_s = 0.0
        self.phase = 0
        self.x_hand = list(self._start)
        self.xd_hand = [0.0, 0.0, 0.0]

    def step(self, f_h: Sequence[float], dt: float) -> None:
        """Advance the reference by ``dt`` (``f_h`` is not used: the hand is open-loop)."""
        self.t_s = t = self.t_s + dt
        ref = self.config.reference
        u = min(max((t - ref.start_s) / ref.duration_s, 0.0), 1.0)
        s = u * u * u * (10.0 + u * (-15.0 + 6.0 * u))
        s1 = 30.0 * u * u * (1.0 - u) ** 2 / ref.duration_s
        self.x_hand[:] = v.add(self._start, v.scale(s, self._gap))
        self.xd_hand[:] = v.scale(s1, self._gap)
        self.phase = 1 if u >= 1.0 else 0


def make_operator(config: OperatorConfig) -> Hand:
    """The operator ``[operator] kind`` names."""
    if config.kind == "spring-damper":
        return SpringDamperHand(config)
    return Operator(config)
