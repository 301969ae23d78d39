"""Yaw-pitch-pitch serial arms in Pinocchio: the structure shared by both robots.

The Phantom Premium 1.0 (master) and the first three joints of the Catalyst-5 (slave)
are both a waist rotating about the base z axis, then a shoulder and an elbow pitching
about their local y axis. Each station builds its own model from its own parameters;
this module only holds the geometry-independent code: the Pinocchio model builder, a
kinematics/dynamics workspace (one ``pin.Data`` per owner), closed-form inverse
kinematics, and a semi-implicit Euler integrator of the rigid-body dynamics.

The workspace and the integrator take any :class:`KinematicModel`: the arms'
:class:`ArmParameters` here, or the linear stage of :mod:`common.point_mass` (the model
seam: docs/DEVICES.md). A station gets its forward kinematics, Jacobian, gravity and
dynamics from the Pinocchio model the chosen model builds, and its inverse kinematics
(for q0) and reach from the model itself.

Frames: base frame z up; with all joints at zero both links point along +x. A positive
pitch turns a link from +x towards -z. Cartesian quantities are the end-effector
position in the base frame (m); Jacobians are the translational rows in the
LOCAL_WORLD_ALIGNED convention, so J qd is the end-effector velocity in the base frame.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import pinocchio as pin

GRAVITY_M_S2 = 9.81
_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED

# Bound once: the 1 ms path calls these every tick of both stations and both plants.
_frame_jacobian = pin.computeFrameJacobian
_frame_placement = pin.updateFramePlacement
_jacobians_time_variation = pin.computeJointJacobiansTimeVariation
_frame_jacobian_time_variation = pin.getFrameJacobianTimeVariation
_crba = pin.crba
_coriolis = pin.computeCoriolisMatrix
_gravity = pin.computeGeneralizedGravity
_rnea = pin.rnea
_aba = pin.aba
_pack3 = struct.Struct("=3d").pack_into
"""Writes three floats into a float64 3-vector in place (a third of ``np.array``'s cost)."""


class Workspace(Protocol):
    """The tool positions a station may send its arm to (the slave's reference check)."""

    def contains(self, x: tuple[float, float, float]) -> bool:
        """Whether the tool may be sent to ``x`` (base frame, m)."""
        ...


class KinematicModel(Protocol):
    """A 3-DOF arm's model as a station uses it: the seam between the station and a robot.

    Hashable and immutable (a frozen dataclass): equal models build the same Pinocchio
    model and share :meth:`ArmWorkspace.forward_rows`'s memo. ``build_model``: the
    Pinocchio model and its tool frame (forward kinematics, Jacobian, gravity, dynamics);
    ``inverse_kinematics``: joint positions of tool positions, (N, 3) to (N, 3), for the
    initial pose (``elbow_up``: the branch, where the model has several);
    ``reach``: where the tool may be sent, less ``margin_m``; ``simulator``: the
    simulated plant of this model, started at ``q0``.
    """

    name: str

    def build_model(self) -> tuple[pin.Model, int]:
        """The Pinocchio model and the id of its tool frame."""
        ...

    def inverse_kinematics(self, x: np.ndarray, elbow_up: bool = True) -> np.ndarray:
        """Joint positions placing the tool at each row of ``x`` (N, 3)."""
        ...

    def reach(self, margin_m: float) -> Workspace:
        """The positions the tool may be sent to, ``margin_m`` inside the model's limits."""
        ...

    def simulator(self, q0: np.ndarray) -> ArmSimulator:
        """The simulated plant of this model at rest at ``q0``."""
        ...


@dataclass(frozen=True)
class LinkParameters:
    """One rigid link: mass (kg), centre of mass in the joint frame (m), inertia at the CoM."""

    mass_kg: float
    com_m: tuple[float, float, float]
    inertia_kg_m2: tuple[float, float, float]  # principal moments about x, y, z at the CoM


@dataclass(frozen=True)
class ArmParameters:
    """Geometry and inertia of a yaw-pitch-pitch arm.

    ``shoulder_height_m`` is the height of the shoulder axis above the waist joint;
    ``upper_arm_m`` and ``forearm_m`` are the shoulder-elbow and elbow-tool distances.
    ``armature_kg_m2`` is the reflected rotor inertia of each joint's motor.
    """

    name: str
    shoulder_height_m: float
    upper_arm_m: float
    forearm_m: float
    links: tuple[LinkParameters, LinkParameters, LinkParameters]
    armature_kg_m2: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @classmethod
    def from_dict(cls, d: dict) -> ArmParameters:
        """The inverse of ``dataclasses.asdict`` (lists back to tuples), e.g. from JSON."""
        links = tuple(
            LinkParameters(k["mass_kg"], tuple(k["com_m"]), tuple(k["inertia_kg_m2"]))
            for k in d["links"]
        )
        return cls(
            d["name"],
            d["shoulder_height_m"],
            d["upper_arm_m"],
            d["forearm_m"],
            links,
            tuple(d["armature_kg_m2"]),
        )  # type: ignore[arg-type]

    # --- KinematicModel
    def build_model(self) -> tuple[pin.Model, int]:
        """:func:`build_model` of these parameters."""
        return build_model(self)

    def inverse_kinematics(self, x: np.ndarray, elbow_up: bool = True) -> np.ndarray:
        """:func:`ik_yaw_pitch_pitch` of these parameters, (N, 3) to (N, 3)."""
        return ik_yaw_pitch_pitch(self, x, elbow_up)

    def reach(self, margin_m: float) -> Reach:
        """:class:`Reach` of this arm."""
        return Reach(self, margin_m)

    def simulator(self, q0: np.ndarray) -> ArmSimulator:
        """:class:`ArmSimulator` of this arm (no joint friction)."""
        return ArmSimulator(self, q0)


def uniform_rod(mass_kg: float, length_m: float, radius_m: float, axis: str) -> LinkParameters:
    """A solid cylinder of the given length along ``axis`` ("x" or "z"), CoM at mid-length."""
    along = mass_kg * radius_m**2 / 2.0
    across = mass_kg * (3.0 * radius_m**2 + length_m**2) / 12.0
    if axis == "x":
        return LinkParameters(mass_kg, (length_m / 2.0, 0.0, 0.0), (along, across, across))
    if axis == "z":
        return LinkParameters(mass_kg, (0.0, 0.0, length_m / 2.0), (across, across, along))
    raise ValueError(f"axis must be 'x' or 'z', got {axis!r}")


def build_model(params: ArmParameters) -> tuple[pin.Model, int]:
    """Pinocchio model of the arm and the id of its end-effector frame ``tool``."""
    model = pin.Model()
    model.name = params.name
    model.gravity = pin.Motion(np.array([0.0, 0.0, -GRAVITY_M_S2]), np.zeros(3))
    placements = (
        np.zeros(3),
        np.array([0.0, 0.0, params.shoulder_height_m]),
        np.array([params.upper_arm_m, 0.0, 0.0]),
    )
    joint_types = (pin.JointModelRZ, pin.JointModelRY, pin.JointModelRY)
    names = ("waist", "shoulder", "elbow")
    parent = 0
    for name, joint_type, offset, link in zip(
        names, joint_types, placements, params.links, strict=True
    ):
        parent = model.addJoint(parent, joint_type(), pin.SE3(np.eye(3), offset), name)
        inertia = pin.Inertia(link.mass_kg, np.array(link.com_m), np.diag(link.inertia_kg_m2))
        model.appendBodyToJoint(parent, inertia, pin.SE3.Identity())
    tool = pin.SE3(np.eye(3), np.array([params.forearm_m, 0.0, 0.0]))
    frame = model.addFrame(pin.Frame("tool", parent, 0, tool, pin.FrameType.OP_FRAME))
    model.armature = np.array(params.armature_kg_m2, dtype=float)
    return model, frame


class _LastKinematics:
    """The last (q bytes, x, J rows) of :meth:`ArmWorkspace.forward_rows` for one arm.

    One object per distinct model (:class:`KinematicModel`: equal parameters build the
    same Pinocchio model, hence the same kinematics), shared by all their workspaces;
    replaced in one assignment, so a reader in another thread sees an old entry or a new
    one.
    """

    __slots__ = ("last",)

    def __init__(self) -> None:
        self.last: tuple = (None, None, None)


_SHARED_KINEMATICS: dict[KinematicModel, _LastKinematics] = {}
_F64 = np.dtype(np.float64)


class ArmWorkspace:
    """Kinematics and dynamics of one arm, with its own ``pin.Data`` (one owner each).

    The model is shared and read-only; every method writes only into this workspace.
    ``min_abs_det`` (m^3) is the smallest |det J| a controller accepts before it stops
    with :class:`~common.errors.SingularityError`: the arm has left its workspace.

    The methods returning numpy arrays are the reference API; the ``*_rows`` ones make
    the same Pinocchio calls and hand the results over as plain lists (a vector, or the
    rows of a matrix), for the 1 ms path, whose arithmetic is in plain floats
    (:mod:`common.vec3`): one ``tolist`` each instead of one per use.
    """

    def __init__(self, params: KinematicModel, min_abs_det: float = 1e-4) -> None:
        self.params = params
        self.model, self.tool = params.build_model()
        self.data = self.model.createData()
        self.min_abs_det = min_abs_det
        self._kinematics = _SHARED_KINEMATICS.setdefault(params, _LastKinematics())

    def forward(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """End-effector position x (m) and translational Jacobian J (3x3) at ``q``."""
        jac = pin.computeFrameJacobian(self.model, self.data, q, self.tool, _LWA)[:3]
        x = pin.updateFramePlacement(self.model, self.data, self.tool).translation
        return x, jac

    def forward_rows(self, q: np.ndarray) -> tuple[list[float], list[list[float]]]:
        """:meth:`forward` as lists: x, and the three rows of J (read-only: shared).

        Memoised on the bits of ``q`` across the workspaces of equal parameters: a
        simulated plant and its station's workspace evaluate the kinematics at the same
        joint angles every tick, and the second gets the first's result (the same
        function of ``q``, so the same bits) instead of recomputing it.
        """
        shared = self._kinematics
        if q.dtype is _F64:
            key = q.tobytes()
            last = shared.last
            if last[0] == key:
                return last[1], last[2]
        else:
            key = None
        model, data = self.model, self.data
        jac = _frame_jacobian(model, data, q, self.tool, _LWA)
        x = _frame_placement(model, data, self.tool).translation.tolist()
        rows = jac[:3].tolist()
        if key is not None:
            shared.last = (key, x, rows)
        return x, rows

    def jacobian_dot_rows(self, q: np.ndarray, qd: np.ndarray) -> list[list[float]]:
        """:meth:`jacobian_dot` as the three rows of Jd."""
        model, data = self.model, self.data
        _jacobians_time_variation(model, data, q, qd)
        return _frame_jacobian_time_variation(model, data, self.tool, _LWA)[:3].tolist()

    def coriolis_jacobian_dot_rows(
        self, q: np.ndarray, qd: np.ndarray
    ) -> tuple[list[list[float]], list[list[float]]]:
        """C(q, qd) and Jd(q, qd) as rows, from one pass: :meth:`coriolis`, :meth:`jacobian_dot`.

        Pinocchio's Coriolis pass fills the joint Jacobians and their time variation
        (data.J, data.dJ, with oMi, v, ov) with the same expressions as
        computeJointJacobiansTimeVariation (src/algorithm/rnea.hxx and jacobian.hxx,
        Pinocchio 3-4), so Jd is read from it, bit for bit (tested), one pass fewer.
        """
        model, data = self.model, self.data
        c = _coriolis(model, data, q, qd).tolist()
        return c, _frame_jacobian_time_variation(model, data, self.tool, _LWA)[:3].tolist()

    def mass_gravity_rows(self, q: np.ndarray) -> tuple[list[list[float]], list[float]]:
        """H(q) and g(q) as lists (:meth:`mass_matrix`, :meth:`gravity`)."""
        model, data = self.model, self.data
        return _crba(model, data, q).tolist(), _gravity(model, data, q).tolist()

    def inverse_dynamics_list(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> list[float]:
        """:meth:`inverse_dynamics` as a list."""
        return _rnea(self.model, self.data, q, qd, qdd).tolist()

    def position(self, q: np.ndarray) -> np.ndarray:
        """End-effector position (m) at ``q``."""
        pin.forwardKinematics(self.model, self.data, q)
        return pin.updateFramePlacement(self.model, self.data, self.tool).translation.copy()

    def jacobian_dot(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """Time derivative of the translational Jacobian along (q, qd)."""
        pin.computeJointJacobiansTimeVariation(self.model, self.data, q, qd)
        return pin.getFrameJacobianTimeVariation(self.model, self.data, self.tool, _LWA)[:3]

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """Joint-space inertia matrix H(q) (symmetric, armature included).

        Pinocchio 4 fills the whole matrix (older releases filled only its upper triangle).
        """
        return pin.crba(self.model, self.data, q).copy()

    def coriolis(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """Coriolis matrix C(q, qd) with H' - 2C skew-symmetric (Christoffel symbols)."""
        return pin.computeCoriolisMatrix(self.model, self.data, q, qd)

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """Gravity torques g(q)."""
        return pin.computeGeneralizedGravity(self.model, self.data, q)

    def inverse_dynamics(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
        """H(q) qdd + C(q, qd) qd + g(q) (recursive Newton-Euler)."""
        return pin.rnea(self.model, self.data, q, qd, qdd)

    def forward_dynamics(self, q: np.ndarray, qd: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """Joint accelerations under ``tau`` (articulated-body algorithm)."""
        return pin.aba(self.model, self.data, q, qd, tau)

    def kinetic_energy(self, q: np.ndarray, qd: np.ndarray) -> float:
        """0.5 qd^T H qd (J)."""
        return float(0.5 * qd @ self.mass_matrix(q) @ qd)

    def inverse_kinematics(self, x: np.ndarray, elbow_up: bool = True) -> np.ndarray:
        """Joint positions placing the tool at ``x``, from the model's own inverse
        kinematics (the arms': closed form, :func:`ik_yaw_pitch_pitch`)."""
        return self.params.inverse_kinematics(np.asarray(x, dtype=float)[None, :], elbow_up)[0]


class Reach:
    """The positions a yaw-pitch-pitch arm reaches, less a margin from its singularities.

    The tool is within ``[|l1 - l2| + margin, l1 + l2 - margin]`` of the shoulder (the
    elbow neither folded nor stretched), at least ``margin`` off the waist axis, and not
    below the base plane z = 0.
    """

    def __init__(self, params: ArmParameters, margin_m: float) -> None:
        l1, l2 = params.upper_arm_m, params.forearm_m
        self.shoulder_z = params.shoulder_height_m
        self.r_min = abs(l1 - l2) + margin_m
        self.r_max = l1 + l2 - margin_m
        self.rho_min = margin_m

    def contains(self, x: tuple[float, float, float]) -> bool:
        """Whether the tool may be sent to ``x`` (base frame, m)."""
        rho2 = x[0] * x[0] + x[1] * x[1]
        h = x[2] - self.shoulder_z
        r = math.sqrt(rho2 + h * h)
        return x[2] >= 0.0 and self.r_min <= r <= self.r_max and rho2 >= self.rho_min * self.rho_min


def ik_yaw_pitch_pitch(params: ArmParameters, x: np.ndarray, elbow_up: bool = True) -> np.ndarray:
    """Closed-form inverse kinematics for positions ``x`` of shape (N, 3); returns (N, 3).

    Waist yaw = atan2(y, x). In the arm's vertical plane, with r the horizontal reach and
    h the height above the shoulder, the shoulder-elbow-tool triangle gives the elbow
    from the law of cosines. ``elbow_up`` selects the branch with the elbow above the
    line shoulder-tool (positive elbow angle in this frame). Unreachable points are
    clipped to the workspace boundary.
    """
    x = np.asarray(x, dtype=float)
    l1, l2 = params.upper_arm_m, params.forearm_m
    yaw = np.arctan2(x[:, 1], x[:, 0])
    r = np.hypot(x[:, 0], x[:, 1])
    h = x[:, 2] - params.shoulder_height_m
    cos_elbow = np.clip((r * r + h * h - l1 * l1 - l2 * l2) / (2.0 * l1 * l2), -1.0, 1.0)
    # In the (r, h) plane angles grow from +r towards +h, i.e. minus the pitch angles.
    psi = -np.arccos(cos_elbow) if elbow_up else np.arccos(cos_elbow)
    phi = np.arctan2(h, r) - np.arctan2(l2 * np.sin(psi), l1 + l2 * np.cos(psi))
    return np.stack([yaw, -phi, -psi], axis=1)


class ArmSimulator:
    """Rigid-body plant of an arm: H qdd + C qd + g = tau + J^T f_tool.

    Integrated by semi-implicit (symplectic) Euler at the loop period: qd += dt qdd,
    then q += dt qd, with the torque held over the step (zero-order hold, as a motor
    driver does) and the tool force evaluated at the start of the step. Its energy
    error stays bounded instead of drifting (tested), and one ``aba`` call a step keeps
    it cheap enough for faster-than-real-time runs.

    ``q`` and ``qd`` are float64 arrays updated in place each step (a reader that keeps
    them copies them, as the devices' ``sense`` does); ``qdd`` is a new array each step.
    """

    def __init__(self, params: KinematicModel, q0: np.ndarray, qd0: np.ndarray | None = None):
        self.arm = ArmWorkspace(params)
        self.q = np.array(q0, dtype=float)
        self.qd = np.zeros(3) if qd0 is None else np.array(qd0, dtype=float)
        self.qdd = np.zeros(3)
        self._u = np.zeros(3)  # the generalised force of a step, for aba

    def tool_state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """True tool position (m), velocity (m/s) and Jacobian at the current state."""
        x, jac = self.arm.forward(self.q)
        return x.copy(), jac @ self.qd, jac.copy()

    def tool_rows(self) -> tuple[list[float], list[float], list[list[float]]]:
        """:meth:`tool_state` as lists: x, xd and the rows of J, the same values.

        xd = J qd stays numpy's product: numpy hands it to BLAS, whose kernel may fuse
        multiply and add (this one does), so a sum in Python would round differently.
        The kinematics are left for the station's workspace to find
        (:meth:`ArmWorkspace.forward_rows`): read-only.
        """
        arm, q = self.arm, self.q
        model, data = arm.model, arm.data
        jac = _frame_jacobian(model, data, q, arm.tool, _LWA)[:3]
        x = _frame_placement(model, data, arm.tool).translation.tolist()
        rows = jac.tolist()
        if q.dtype is _F64:  # what the station's forward_rows(q) will find
            arm._kinematics.last = (q.tobytes(), x, rows)
        return x, jac.dot(self.qd).tolist(), rows

    def step(
        self, tau: Sequence[float], f_tool: Sequence[float], jac: np.ndarray | Sequence, dt: float
    ) -> None:
        """Advance by ``dt`` under joint torques ``tau`` and a world force on the tool.

        ``jac``: the tool Jacobian, an array or its rows. In plain floats but for ``aba``,
        in numpy's order of operations, so with the same bits: ``tau + jac.T @ f_tool``,
        which numpy hands to BLAS's dgemv_n, is summed column by column there without
        fused multiply-adds for three rows (OpenBLAS's scalar tail; checked bit for bit on
        200 000 random cases and whole runs), then the elementwise Euler steps.
        """
        (j00, j01, j02), (j10, j11, j12), (j20, j21, j22) = (
            jac.tolist() if isinstance(jac, np.ndarray) else jac
        )
        f0, f1, f2 = f_tool
        t0, t1, t2 = tau
        arm, q, qd, u = self.arm, self.q, self.qd, self._u
        _pack3(
            u,
            0,
            t0 + (j00 * f0 + j10 * f1 + j20 * f2),
            t1 + (j01 * f0 + j11 * f1 + j21 * f2),
            t2 + (j02 * f0 + j12 * f1 + j22 * f2),
        )
        self.qdd = qdd = _aba(arm.model, arm.data, q, qd, u)
        a0, a1, a2 = qdd.tolist()
        v0, v1, v2 = qd.tolist()
        p0, p1, p2 = q.tolist()
        v0, v1, v2 = v0 + dt * a0, v1 + dt * a1, v2 + dt * a2
        _pack3(qd, 0, v0, v1, v2)
        _pack3(q, 0, p0 + dt * v0, p1 + dt * v1, p2 + dt * v2)
