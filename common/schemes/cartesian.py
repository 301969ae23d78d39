"""What the schemes other than the paper's share: a Cartesian force on the tool point,
rendered through J^T with gravity compensation, and the slave's hold.

Every such law commands ``tau = g(q) + J^T F`` (a torque-controlled arm with its gravity
compensated: the "gravity compensation" of each scheme's published law), with F the
scheme's Cartesian force. While the master is lost (``hold``), the slave holds the
still reference ``x_ref`` the station set at :meth:`SlaveHold.hold_point` (where the arm
was) with a task-space PD, integrals frozen: the arm stays where it is, in contact or
not, whatever the scheme.

The interface's ``step`` (:mod:`common.schemes`) is written once for all of them:
:class:`CartesianMaster` and :class:`SlaveHold` evaluate the scheme's Cartesian force
(its ``force``, or the hold's :meth:`SlaveHold.held`) and render it through
:func:`force_torques`. A law is its ``force``: plain floats per axis, no numpy.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from common.arm import ArmWorkspace
from common.config import ScenarioConfig
from common.errors import SingularityError

Vec3 = tuple[float, float, float]
ZERO: Vec3 = (0.0, 0.0, 0.0)
Vec = Sequence[float]
"""A 3-vector as a law takes it (tuple, list or array row)."""
Rows = Sequence[Sequence[float]]
"""A 3x3 matrix as its three rows (the translational Jacobian)."""


def force_torques(
    arm: ArmWorkspace, q: np.ndarray, jac: Sequence[Sequence[float]], force: Sequence[float]
) -> list[float]:
    """``g(q) + J^T F``: joint torques that apply ``force`` (N) at the tool point of an arm
    whose gravity is compensated. ``jac``: the translational Jacobian's rows.

    Raises :class:`~common.errors.SingularityError` where ``|det J|`` is below the arm's
    ``min_abs_det``, as the paper's laws do where they invert J: near a singularity a
    task-space force asks for unbounded joint motion, and the station makes it a FAULT
    (gravity compensation only), for every scheme alike.
    """
    (j00, j01, j02), (j10, j11, j12), (j20, j21, j22) = jac
    det = (
        j00 * (j11 * j22 - j12 * j21)
        + j01 * (j12 * j20 - j10 * j22)
        + j02 * (j10 * j21 - j11 * j20)
    )
    if not abs(det) > arm.min_abs_det:  # also catches NaN
        raise SingularityError(f"singular arm (det J = {det:.3g})")
    g = arm.gravity(q)
    f0, f1, f2 = force
    return [
        float(g[0]) + (j00 * f0 + j10 * f1 + j20 * f2),
        float(g[1]) + (j01 * f0 + j11 * f1 + j21 * f2),
        float(g[2]) + (j02 * f0 + j12 * f1 + j22 * f2),
    ]


def pd_force(
    stiffness: Sequence[float],
    damping: Sequence[float],
    x_ref: Sequence[float],
    x: Sequence[float],
    xd_ref: Sequence[float],
    xd: Sequence[float],
) -> Vec3:
    """Task-space PD, per axis: K (x_ref - x) + B (xd_ref - xd)."""
    return (
        stiffness[0] * (x_ref[0] - x[0]) + damping[0] * (xd_ref[0] - xd[0]),
        stiffness[1] * (x_ref[1] - x[1]) + damping[1] * (xd_ref[1] - xd[1]),
        stiffness[2] * (x_ref[2] - x[2]) + damping[2] * (xd_ref[2] - xd[2]),
    )


def dot(a: Sequence[float], b: Sequence[float]) -> float:
    """a . b of two 3-vectors."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def difference(a: Sequence[float], b: Sequence[float]) -> Vec3:
    """a - b of two 3-vectors (the position error x_ref - x_s of the laws' telemetry)."""
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


class CartesianMaster:
    """The master side every non-paper law shares: ``tau_m = g_m(q) + J_m^T F_m``.

    A law sets its gains after ``CartesianMaster.__init__`` (which keeps the arm and the
    scales k_f, k_p) and implements :meth:`force`, F_m in the master's units, setting
    ``aux`` and ``port_power_w`` of the tick.
    """

    aux: tuple[float, ...] = ()

    def __init__(self, config: ScenarioConfig, arm: ArmWorkspace) -> None:
        self.arm = arm
        self.kf = config.master.force_scale
        self.kp = config.slave.position_scale
        self.port_power_w = 0.0

    def reset(self) -> None:
        """The law is static: nothing to forget."""
        self.port_power_w = 0.0

    def step(
        self,
        q: np.ndarray,
        x: Vec,
        jac: Rows,
        xd: Vec,
        f_h: Vec,
        f_e: Vec,
        peer: object,
        gain: float,
        dt: float,
    ) -> list[float]:
        """Joint torques of the master (the interface's step, :mod:`common.schemes`)."""
        return force_torques(self.arm, q, jac, self.force(x, xd, f_h, f_e, peer, gain, dt))

    def force(
        self, x: Vec, xd: Vec, f_h: Vec, f_e: Vec, peer: object, gain: float, dt: float
    ) -> Vec:
        """F_m (N), the law's Cartesian force on the master's tool point."""
        raise NotImplementedError


class SlaveHold:
    """The slave side every non-paper law shares: the hold (module docstring) and
    ``tau_s = g_s(q) + J_s^T F_s``.

    A law sets ``hold_stiffness`` and ``hold_damping`` (its own PD gains, or gains of
    its choosing) and implements :meth:`force`, F_s while engaged, setting ``aux``,
    ``port_power_w``, ``iq`` and ``omega`` of the tick; :meth:`held` is F_s when the
    station says ``hold``.
    """

    hold_stiffness: Vec3 = (2000.0, 2000.0, 2000.0)
    hold_damping: Vec3 = (60.0, 60.0, 60.0)
    aux: tuple[float, ...] = ()
    port_power_w: float = 0.0
    iq: Vec3 = ZERO
    omega: Vec3 = ZERO

    def reset(self) -> None:
        """Engage afresh; a static law (no integral) only clears its telemetry."""
        self.port_power_w = 0.0
        self.iq = self.omega = ZERO

    def hold_point(self, x_s: Sequence[float]) -> Vec3:
        """Hold the arm where it is: the still reference is its position."""
        return (x_s[0], x_s[1], x_s[2])

    def hold_force(
        self, x_ref: Sequence[float], x_s: Sequence[float], xd_s: Sequence[float]
    ) -> Vec3:
        """The PD force that keeps the arm at the still ``x_ref``."""
        return pd_force(self.hold_stiffness, self.hold_damping, x_ref, x_s, ZERO, xd_s)

    def own_hold(self, arm: ArmWorkspace, stiffness: Vec, damping: Vec) -> None:
        """Keep ``arm`` and the law's PD gains, and hold with those same gains."""
        self.arm = arm
        self.stiffness = self.hold_stiffness = tuple(stiffness)
        self.damping = self.hold_damping = tuple(damping)

    def step(
        self,
        t_s: float,
        q: np.ndarray,
        x_s: Vec,
        jac: Rows,
        xd_s: Vec,
        xdd_s: Vec,
        x_ref: Vec,
        xd_ref: Vec,
        xdd_ref: Vec,
        f_e: Vec,
        dt: float,
        hold: bool,
        peer: object,
    ) -> list[float]:
        """Joint torques of the slave (the interface's step, :mod:`common.schemes`)."""
        if hold:
            force = self.held(x_ref, x_s, xd_s)
        else:
            force = self.force(x_s, xd_s, x_ref, xd_ref, f_e, dt, peer)
        return force_torques(self.arm, q, jac, force)

    def held(self, x_ref: Vec, x_s: Vec, xd_s: Vec) -> Vec:
        """F_s in the hold: no power through the port, logged as a PD law logs its own
        (``iq`` the force, ``omega`` the position error x_ref - x_s)."""
        self.port_power_w = 0.0
        self.omega = difference(x_ref, x_s)
        self.iq = force = self.hold_force(x_ref, x_s, xd_s)
        return force

    def force(
        self, x_s: Vec, xd_s: Vec, x_ref: Vec, xd_ref: Vec, f_e: Vec, dt: float, peer: object
    ) -> Vec:
        """F_s (N), the law's Cartesian force on the slave's tool point while engaged."""
        raise NotImplementedError
