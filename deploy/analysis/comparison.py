"""The metrics of ``teleop compare``: one definition each, the same for every scheme.

A pure function of a cell's two station tables (one row per tick, the stations' logged
columns: :data:`master_station.node.COLUMNS`, :data:`slave_station.node.COLUMNS`) and
its config (:func:`cell_metrics`). Nothing here knows which scheme ran: every scheme's
stations log the same columns, and the schemes' own telemetry (``iq``, ``omega``) is not
read. Vectors are compared by their Euclidean norm.

Definitions (``k_p`` = ``slave.position_scale``, ``k_f`` = ``master.force_scale``):

- **contact**: a slave tick whose |F_e| exceeds :data:`CONTACT_THRESHOLD_N` (0.05 N,
  0.14 mm into the 360 N/m plane: above rounding, far below the operator's 0.3 N
  contact threshold and the 2.5 N press). The master's tick is in contact when the
  slave sample in force there (its ``rx_seq``) is.
- ``free_rmse_m``: over the slave's ticks not in contact that have a master sample in
  force (``rx_seq >= 0``: slave row n uses master row ``rx_seq[n]``, master row m being
  its sample of seq m), the RMS of |x_s - k_p x_m(t - T1)|, x_m(t - T1) being that
  sample's x_m. None when there is no such tick.
- ``force_rmse_n``: over the master's ticks in contact, the RMS of
  |F_h - k_f F_e(t - T2)|, F_h the operator's force (``f_h``) and F_e(t - T2) the slave
  force the master was given (``f_e_delayed``). None when never in contact.
- ``free_force_n``: the feel of free motion, the impedance the scheme puts in the
  operator's hand: over the master's ticks not in contact (the slave sample in force
  not in contact) that have a slave sample, the RMS of |F_h|, the force the operator
  must apply to move the device along the task. None when there is no such tick.
- ``drift_m``: the mean over the last :data:`DRIFT_WINDOW_S` (0.5 s) of the run of the
  offset of x_s from k_p x_m along the plane (x and y), both at the same tick (the task
  ends at rest, so no delay enters). It ends pressing on the plane, where the offset
  along z is each law's compliance under the press force (F_e over its stiffness), not
  drift: z is left out so that the metric measures what drifted.
- ``peak_force_n``: max |F_e| over the run.
- ``penetration_m``: the deepest excursion of the tool past the plane z = z_e (the
  environment pushes back while z_s < z_e, :mod:`slave_station.environment`):
  max(z_e - z_s), 0 if never past it.
- ``energy_min_j``: the teleoperator's energy seen from its terminals,
  E(t) = integral (F_h . xd_m - (k_f / k_p) F_e . xd_s) dt from the applied forces and
  true velocities (:mod:`deploy.analysis.energy`, the same function for every scheme),
  and its minimum over the run, E(0) = 0 included: 0 for a passive run, negative when
  the teleoperator gave out more energy than it took; ``energy_min_t_s`` is when.
- ``channel_energy_min_j``: the scheme's own observer of its channel, sum over ticks of
  (master ``p_port_w`` + slave ``p_port_w``) * period (:mod:`common.schemes`: the
  power each side puts into the channel, in each scheme's own port variables), and
  its minimum. Kept as a second, labelled column: for wave and TDPA it is made of the
  very quantities their guards keep passive, so it is >= 0 by construction, and it
  leaves out what lies outside the ports (clipping, fades); ``energy_min_j`` is the
  one to compare schemes by.
- ``verdict``: what the run did (:func:`deploy.analysis.stability.classify`): stable,
  oscillating (with ``osc_signal``, ``osc_amplitude`` and ``osc_frequency_hz``),
  diverging or held (by which rule), ``verdict_reason`` saying why; ``stable`` is
  ``verdict == "stable"``. Divergence bounds no task comes near (:func:`bounds`):

  1. tracking error |x_s - k_p x_m(t - T1)| at most :data:`TRACKING_BOUND_M` (0.2 m:
     the whole task spans about 0.1 m at the slave, k_p times an 18 mm circle);
  2. |F_e| and |F_h| at most ``safety.max_force_n`` (50 N, the largest force the safety
     layer passes on; the task presses with 2.5 N);
  3. the slave's true speed at most :data:`SPEED_BOUND_FACTOR` (2) times
     ``safety.max_reference_velocity_m_per_s``;
  4. the run was not stopped early (:func:`early_stop`: a FAULT, a non-finite state or
     1-3 seen while it ran).
"""

from __future__ import annotations

import functools
import hashlib
import math
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from common.config import ScenarioConfig
from common.safety import Mode
from common.telemetry import vector_columns
from deploy.analysis.energy import terminal_energy
from deploy.analysis.stability import classify

CONTACT_THRESHOLD_N = 0.05
"""|F_e| above which a slave tick is in contact (module docstring)."""
DRIFT_WINDOW_S = 0.5
"""The end of the run over which ``drift_m`` is averaged."""
TRACKING_BOUND_M = 0.2
"""Largest tracking error of a stable cell."""
SPEED_BOUND_FACTOR = 2.0
"""A stable slave moves at most this times ``safety.max_reference_velocity_m_per_s``."""

METRICS = (
    "free_rmse_m",
    "force_rmse_n",
    "free_force_n",
    "drift_m",
    "peak_force_n",
    "penetration_m",
    "energy_min_j",
    "energy_min_t_s",
    "channel_energy_min_j",
    "osc_amplitude",
    "osc_frequency_hz",
)
"""The numeric metrics, in table order."""
VERDICT_COLUMNS = ("verdict", "verdict_reason", "osc_signal")
"""The verdict's text columns (:func:`deploy.analysis.stability.classify`)."""

_FAULT = int(Mode.FAULT)


CODE_PACKAGES = ("common", "master_station", "slave_station", "channel")
"""The packages whose code makes a cell's tables (with deploy/lockstep.py)."""


def code_files() -> list[Path]:
    """The source files :func:`metrics_version` hashes, in a fixed order."""
    root = Path(__file__).resolve().parents[2]
    files = [Path(__file__).resolve(), root / "deploy" / "lockstep.py"]
    for package in CODE_PACKAGES:
        files.extend(sorted((root / package).rglob("*.py")))
    return files


@functools.cache
def metrics_version() -> str:
    """The code version of a cell's result, for cache keys: a hash of these definitions
    and of every source file that computes a run (the schemes, the stations, the arms,
    the channel, the lockstep driver), so that a change to any of them recomputes the
    cells it may change, and nothing else does."""
    root = Path(__file__).resolve().parents[2]
    digest = hashlib.sha256()
    for path in code_files():
        digest.update(path.relative_to(root).as_posix().encode() + b"\0" + path.read_bytes())
    return digest.hexdigest()[:16]


def _vec(table: Mapping[str, np.ndarray], name: str) -> np.ndarray:
    return np.stack([np.asarray(table[c], dtype=float) for c in vector_columns(name)], axis=1)


def _norm(v: np.ndarray) -> np.ndarray:
    return np.linalg.norm(v, axis=1)


def _rms(v: np.ndarray) -> float | None:
    return float(np.sqrt(np.mean(v * v))) if len(v) else None


def _max(v: np.ndarray, empty: float = 0.0) -> float:
    return float(np.max(v)) if len(v) else empty


def _sample_in_force(rx_seq: np.ndarray, n_peer: int) -> tuple[np.ndarray, np.ndarray]:
    """``(mask, index)``: the ticks with a peer sample in force and its peer row."""
    seq = np.asarray(rx_seq, dtype=float)
    ok = np.isfinite(seq) & (seq >= 0) & (seq < n_peer)
    index = np.where(ok, seq, 0).astype(np.int64)
    return ok, index


def _tracking(
    m: Mapping[str, np.ndarray], s: Mapping[str, np.ndarray], config: ScenarioConfig
) -> tuple[dict[str, Any], np.ndarray]:
    """The tracking and contact metrics (module docstring) and the tracking error."""
    n = len(m["t"])
    k_p, k_f = config.slave.position_scale, config.master.force_scale
    x_m, x_s = _vec(m, "x_m"), _vec(s, "x_s")
    f_h, f_e_delayed = _vec(m, "f_h"), _vec(m, "f_e_delayed")
    f_e_abs = _norm(_vec(s, "f_e"))
    contact = f_e_abs > CONTACT_THRESHOLD_N

    # Free motion: the slave against the master sample in force at the slave.
    has_m, m_row = _sample_in_force(s["rx_seq"], n)
    track_err = np.where(has_m, _norm(x_s - k_p * x_m[m_row]), 0.0)

    # Force in contact: what the operator feels against the slave force it was given.
    has_s, s_row = _sample_in_force(m["rx_seq"], n)
    m_contact = has_s & contact[s_row]

    window = max(1, round(DRIFT_WINDOW_S / config.period_s))
    offset = x_s[-window:, :2] - k_p * x_m[-window:, :2]  # along the plane: x, y
    metrics = {
        "free_rmse_m": _rms(track_err[has_m & ~contact]),
        "force_rmse_n": _rms(_norm(f_h - k_f * f_e_delayed)[m_contact]),
        "free_force_n": _rms(_norm(f_h)[has_s & ~contact[s_row]]),  # the feel of free motion
        "drift_m": float(np.mean(np.sqrt(np.sum(offset * offset, axis=1)))) if n else None,
        "peak_force_n": _max(f_e_abs),
        "penetration_m": max(0.0, _max(config.environment.plane_z_m - x_s[:, 2])),
    }
    return metrics, track_err


def cell_metrics(
    master: Mapping[str, np.ndarray],
    slave: Mapping[str, np.ndarray],
    config: ScenarioConfig,
    *,
    stopped: bool = False,
) -> dict[str, Any]:
    """The metrics of one cell (module docstring) and its verdict.

    ``stopped``: the run was ended early by :func:`early_stop`. Returns the
    :data:`METRICS` (float, or None where their set is empty), the
    :data:`VERDICT_COLUMNS`, ``stable`` (bool), ``unstable_reason`` (the verdict's
    reason, ``""`` when stable) and ``ticks``.
    """
    n = min(len(master["t"]), len(slave["t"]))
    m = {k: np.asarray(v)[:n] for k, v in master.items()}
    s = {k: np.asarray(v)[:n] for k, v in slave.items()}
    out, track_err = _tracking(m, s, config)

    power = np.asarray(m["p_port_w"], dtype=float) + np.asarray(s["p_port_w"], dtype=float)
    channel = np.cumsum(power) * config.period_s
    terminal = terminal_energy(m, s, config.slave.position_scale, config.master.force_scale)
    logged = [_vec(m, "x_m"), _vec(s, "x_s"), _vec(m, "f_h"), _vec(s, "f_e")]
    logged += [_vec(s, "xd_true_s"), channel, terminal.energy_j]
    finite = all(np.all(np.isfinite(v)) for v in logged)
    verdict = classify(m, s, config, bounds(m, s, config, track_err, stopped), finite=finite)
    osc = verdict.oscillation
    out.update(
        energy_min_j=terminal.min_j,
        energy_min_t_s=terminal.t_min_s,
        channel_energy_min_j=min(0.0, float(np.min(channel))) if n else 0.0,
        osc_amplitude=osc.amplitude if osc else None,
        osc_frequency_hz=osc.frequency_hz if osc else None,
    )
    out = {k: (v if v is None or math.isfinite(v) else None) for k, v in out.items()}
    out.update(
        verdict=verdict.kind,
        verdict_reason=verdict.reason,
        osc_signal=osc.signal if osc else "",
        stable=verdict.stable,
        unstable_reason=verdict.reason,
        ticks=int(n),
    )
    return out


def bounds(
    master: Mapping[str, np.ndarray],
    slave: Mapping[str, np.ndarray],
    config: ScenarioConfig,
    track_err: np.ndarray,
    stopped: bool = False,
) -> list[str]:
    """The divergence bounds (module docstring) a run crossed, as text; empty if none."""
    reasons: list[str] = []
    with np.errstate(invalid="ignore"):
        worst = _max(np.nan_to_num(track_err, nan=np.inf))
        if worst > TRACKING_BOUND_M:
            reasons.append(f"tracking error {worst:.4g} m > {TRACKING_BOUND_M:g} m")
        max_force = config.safety.max_force_n
        f_h_peak = _max(np.nan_to_num(_norm(_vec(master, "f_h")), nan=np.inf))
        f_e_peak = _max(np.nan_to_num(_norm(_vec(slave, "f_e")), nan=np.inf))
        if f_e_peak > max_force:
            reasons.append(f"|F_e| {f_e_peak:.3g} N > {max_force} N")
        if f_h_peak > max_force:
            reasons.append(f"|F_h| {f_h_peak:.3g} N > {max_force} N")
        speed_bound = SPEED_BOUND_FACTOR * config.safety.max_reference_velocity_m_per_s
        speed = _max(np.nan_to_num(_norm(_vec(slave, "xd_true_s")), nan=np.inf))
        if speed > speed_bound:
            reasons.append(f"slave speed {speed:.3g} m/s > {speed_bound} m/s")
    if stopped:
        reasons.append("stopped early")
    return reasons


def early_stop(config: ScenarioConfig) -> Callable[[tuple, tuple], bool]:
    """A ``stop`` for :func:`deploy.lockstep.run_lockstep`: True once a cell diverges.

    It reads each side's latest row and stops on criteria 1, 3, 4, 5 and 6 of
    ``stable`` (module docstring), criterion 4 against the slave station's own
    reference ``x_ref`` (k_p x_m(t - T1) while engaged; the still hold point in HOLD).
    """
    from master_station.node import COLUMNS as MASTER_COLUMNS
    from slave_station.node import COLUMNS as SLAVE_COLUMNS

    mi = {c: i for i, c in enumerate(MASTER_COLUMNS)}
    si = {c: i for i, c in enumerate(SLAVE_COLUMNS)}
    m_mode, s_mode = mi["mode"], si["mode"]
    x_m = [mi[c] for c in vector_columns("x_m")]
    f_h = [mi[c] for c in vector_columns("f_h")]
    x_s = [si[c] for c in vector_columns("x_s")]
    x_ref = [si[c] for c in vector_columns("x_ref")]
    f_e = [si[c] for c in vector_columns("f_e")]
    xd_s = [si[c] for c in vector_columns("xd_true_s")]
    ports = (mi["p_port_w"], si["p_port_w"])
    max_force = config.safety.max_force_n
    speed_bound = SPEED_BOUND_FACTOR * config.safety.max_reference_velocity_m_per_s
    fault = float(_FAULT)

    def norm(row: tuple, idx: list[int], minus: list[int] | None = None) -> float:
        if minus is None:
            return math.sqrt(sum(row[i] * row[i] for i in idx))
        return math.sqrt(sum((row[i] - row[j]) ** 2 for i, j in zip(idx, minus, strict=True)))

    def stop(master_row: tuple, slave_row: tuple) -> bool:
        if master_row[m_mode] == fault or slave_row[s_mode] == fault:
            return True
        values = (
            norm(master_row, x_m),
            norm(master_row, f_h),
            norm(slave_row, x_s),
            master_row[ports[0]],
            slave_row[ports[1]],
        )
        if not all(math.isfinite(v) for v in values):
            return True
        f_e_abs, speed = norm(slave_row, f_e), norm(slave_row, xd_s)
        if not (math.isfinite(f_e_abs) and math.isfinite(speed)):
            return True
        return (
            norm(slave_row, x_s, x_ref) > TRACKING_BOUND_M
            or f_e_abs > max_force
            or values[1] > max_force
            or speed > speed_bound
        )

    return stop
