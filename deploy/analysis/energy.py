"""The teleoperator's energy seen from its two terminals, the same for every scheme.

The operator's hand and the environment are the only two ports through which energy
enters or leaves the teleoperator (master device, master station, channel, slave
station, slave arm). With F_h the hand's force on the master, x_m the master's tool
point, F_e the force the slave's tool applies to the environment (as logged in
``f_e_*``: negative z while it presses down on the plane) and x_s the slave's tool
point, the energy that has flowed into the teleoperator since the start is::

    E(t) = integral_0^t ( F_h . xd_m  -  (k_f / k_p) F_e . xd_s ) dt

k_p (``slave.position_scale``) and k_f (``master.force_scale``) are the scalings:
an ideal transparent teleoperator (x_s = k_p x_m, F_h = k_f F_e) has E = 0 at every
instant, so the ratio makes it lossless. A passive teleoperator that starts at rest
keeps E(t) >= 0 (it can give back no more than it took; Colgate and Hogan 1988,
Hannaford and Ryu 2002, eq. 1); a negative E is energy the teleoperator made.

Nothing of a scheme enters: E is computed from what was *applied* at the terminals,
the logged hand force and environment force and the plants' true velocities, after
every clip, fade and hold of the stations. A scheme's own observer of its channel
(``p_port_w``) is a different quantity, kept beside it.

**Discretisation.** Both forces are held over a tick (the simulated hand and the plane
are evaluated once a tick and held while the plants integrate, semi-implicit Euler:
``common.arm.ArmSimulator``), so the work of tick k is F[k] . xd[k+1] dt_k, the held
force times the velocity the step ends with, which is the displacement over the step.
Each side is integrated on its own clock (its ``t`` column), then the slave's work is
read at the master's times, so that tables of two real-time processes combine too.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from common.telemetry import vector_columns


@dataclass(frozen=True)
class TerminalEnergy:
    """E(t) at the master's ticks (module docstring) and where it is lowest."""

    t_s: np.ndarray
    energy_j: np.ndarray
    min_j: float
    """min E(t), E(0) = 0 included: 0 for a run that never gave out more than it took."""
    t_min_s: float
    """The time of ``min_j`` (the first tick of the run when it is 0)."""
    hand_j: float
    """The work the hand did on the master over the run."""
    environment_j: float
    """The work the slave did on the environment over the run, times k_f / k_p."""


def _vec(table: Mapping[str, np.ndarray], name: str) -> np.ndarray:
    return np.stack([np.asarray(table[c], dtype=float) for c in vector_columns(name)], axis=1)


def port_work(t_s: np.ndarray, force_n: np.ndarray, velocity_m_s: np.ndarray) -> np.ndarray:
    """The work a held force did through a port, at each tick, 0 at the first.

    ``force_n`` [k] is held from tick k to k + 1, ``velocity_m_s`` [k + 1] is the
    velocity the step ends with (module docstring); rows of 3-vectors.
    """
    t = np.asarray(t_s, dtype=float)
    if len(t) < 2:
        return np.zeros(len(t))
    power = np.einsum("ij,ij->i", force_n[:-1], velocity_m_s[1:])
    return np.concatenate(([0.0], np.cumsum(power * np.diff(t))))


def terminal_energy(
    master: Mapping[str, np.ndarray],
    slave: Mapping[str, np.ndarray],
    position_scale: float,
    force_scale: float,
) -> TerminalEnergy:
    """E(t) of a run from its logged station tables (module docstring).

    ``master`` needs ``t``, ``f_h_*``, ``xd_true_m_*``; ``slave`` needs ``t``, ``f_e_*``,
    ``xd_true_s_*`` (the columns of :data:`master_station.node.COLUMNS` and
    :data:`slave_station.node.COLUMNS`, as in ``master.parquet`` and ``slave.parquet``).
    """
    t_m = np.asarray(master["t"], dtype=float)
    t_s = np.asarray(slave["t"], dtype=float)
    hand = port_work(t_m, _vec(master, "f_h"), _vec(master, "xd_true_m"))
    env = port_work(t_s, _vec(slave, "f_e"), _vec(slave, "xd_true_s"))
    ratio = force_scale / position_scale
    if len(t_s) and len(t_m):
        env_at_m = np.interp(t_m, t_s, env)
    else:
        env_at_m = np.zeros(len(t_m))
    energy = hand - ratio * env_at_m
    with np.errstate(invalid="ignore"):
        finite = np.isfinite(energy)
    if len(energy) and finite.all():
        i = int(np.argmin(energy))
        min_j, t_min = min(0.0, float(energy[i])), float(t_m[i])
        if min_j == 0.0:
            t_min = float(t_m[0])
    else:
        min_j, t_min = (float("nan"), float("nan")) if len(energy) else (0.0, 0.0)
    return TerminalEnergy(
        t_s=t_m,
        energy_j=energy,
        min_j=min_j,
        t_min_s=t_min,
        hand_j=float(hand[-1]) if len(hand) else 0.0,
        environment_j=float(ratio * env[-1]) if len(env) else 0.0,
    )
