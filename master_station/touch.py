"""The 3D Systems Touch (formerly SensAble Phantom Omni): its model and its joint map.

Sources, and how sure each value is:

- Kinematics: A. Jarillo Silva, O. A. Dominguez Ramirez, V. Parra Vega, J. P. Ordaz
  Oliver, "PHANToM OMNI haptic device: kinematic and manipulability", CERMA 2009: a
  yaw-pitch-pitch arm, both links l1 = l2 = 133.35 mm (5.25 in), whose third encoder
  angle (OpenHaptics' ``HD_CURRENT_JOINT_ANGLES[2]``) is measured from the vertical,
  not from the upper arm (the parallelogram drive). In OpenHaptics' frame (y up, z
  towards the user) the tool is at x = -sin t1 (l1 cos t2 + l2 sin t3),
  y = l1 sin t2 - l2 cos t3 + l2, z = cos t1 (l1 cos t2 + l2 sin t3) - l1 (mm): the form
  is the paper's, the origin offsets (+l2 on y, -l1 on z) are from memory and serve only
  :meth:`OpenHapticsDevice.position` (telemetry); the station computes from the angles.
- Limits: the 3D Systems Touch data sheet (2016): 3.3 N peak force, 0.88 N continuous,
  a 160 W x 120 H x 70 D mm workspace, stiffness 1.26 (x), 2.31 (y), 1.02 (z) N/mm,
  apparent tip mass about 45 g. Joint ranges as in the ROS ``phantom_omni`` URDF, from
  memory: t1 in [-0.98, 0.98], t2 in [0, 1.75], t3 in [-0.81, 1.25] rad.
- Masses: not published. Assumed below so that the apparent tip mass along the upper
  arm's swing is the data sheet's 45 g (the model gives 33-47 g over the task).

The station's model (:class:`common.arm.ArmParameters`: z up, both links along +x at
q = 0, a positive pitch turns a link down) and OpenHaptics' angles t differ by an
affine map q = A t + b (:func:`model_joints`): q1 = -t1, q2 = -t2,
q3 = pi/2 - t3 + t2. Torques map back by A^T (:func:`device_torques`), so that the power
tau_q . qd = tau_t . td is the same on both sides.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from common.arm import ArmParameters, uniform_rod
from master_station.device import DeviceModel, DeviceSpec

LINK_M = 0.13335
"""Both links of the Touch, 5.25 in (Silva et al. 2009)."""

TOUCH = ArmParameters(
    name="touch",
    shoulder_height_m=0.0,
    upper_arm_m=LINK_M,
    forearm_m=LINK_M,
    links=(
        uniform_rod(0.08, 0.04, 0.03, axis="z"),  # turret (assumed)
        uniform_rod(0.025, LINK_M, 0.005, axis="x"),  # upper arm (assumed)
        uniform_rod(0.03, LINK_M, 0.005, axis="x"),  # forearm, gimbal, stylus (assumed)
    ),
    armature_kg_m2=(3e-5, 3e-5, 3e-5),  # reflected motor inertia (assumed)
)

JOINT_LIMITS_RAD = ((-0.98, 0.98), (0.0, 1.75), (-0.81, 1.25))
"""OpenHaptics joint ranges (t1, t2, t3), from memory of the phantom_omni URDF."""

PEAK_FORCE_N = 3.3
CONTINUOUS_FORCE_N = 0.88
WORKSPACE_MM = (160.0, 120.0, 70.0)
"""Width, height, depth of the usable workspace (data sheet)."""

JOINT_TORQUE_LIMIT_NM = 0.35
"""What the driver lets through to each motor (N m): the peak force at a lever of
about 0.1 m. An assumption, below the motors' stall torque; the station's own
``master_torque_limit_nm`` applies first."""

TOUCH_SPEC = DeviceSpec(
    name="3D Systems Touch",
    dof=3,
    max_force_n=CONTINUOUS_FORCE_N,
    max_stiffness_n_per_m=1020.0,  # the data sheet's stiffest on every axis: z's 1.02 N/mm
    workspace_radius_m=2 * LINK_M,
)

TOUCH_MODEL = DeviceModel("touch", TOUCH, TOUCH_SPEC)
"""The Touch as the station knows it (``[master] model = "touch"``)."""


def model_joints(t: Sequence[float]) -> tuple[float, float, float]:
    """The model's joints q (rad) from OpenHaptics' joint angles t (rad)."""
    t1, t2, t3 = t
    return (-t1, -t2, 0.5 * math.pi - t3 + t2)


def device_joints(q: Sequence[float]) -> tuple[float, float, float]:
    """OpenHaptics' joint angles t (rad) from the model's joints q: the inverse map."""
    q1, q2, q3 = q
    return (-q1, -q2, 0.5 * math.pi - q3 - q2)


def device_torques(tau_q: Sequence[float]) -> tuple[float, float, float]:
    """Torques on OpenHaptics' joints (A^T tau_q) from torques on the model's (N m)."""
    u1, u2, u3 = tau_q
    return (-u1, u3 - u2, -u3)


def model_position(p_mm: Sequence[float]) -> tuple[float, float, float]:
    """A point of OpenHaptics' frame (mm; y up, z to the user) in the model's (m; z up)."""
    px, py, pz = p_mm
    return (pz * 1e-3 + LINK_M, px * 1e-3, py * 1e-3 - LINK_M)


def model_vector(v_mm: Sequence[float]) -> tuple[float, float, float]:
    """A vector of OpenHaptics' frame (mm/s) in the model's frame (m/s)."""
    vx, vy, vz = v_mm
    return (vz * 1e-3, vx * 1e-3, vy * 1e-3)
