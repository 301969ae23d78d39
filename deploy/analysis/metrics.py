"""Scalar metrics of one run, computed from its ``master.parquet`` and ``slave.parquet``.

Post-processing only: nothing here runs inside the control loop. Every value is a plain
``float`` (or a list of them) or ``None`` where the set it is computed over is empty or
the data are not finite, so the result goes to ``metrics.json`` without NaN.

Column contract (one row per 1 ms cycle, vectors ``_x,_y,_z``, joints ``_1,_2,_3``):
see ``MASTER_COLUMNS`` / ``SLAVE_COLUMNS`` below and DESIGN.md "Run output (contract)".
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from common.errors import TeleopError
from common.telemetry import joint_columns, stack_columns, vector_columns
from deploy.run.parts import read_log

CHATTER_WINDOW_S = 0.021
"""Length of the centred moving average whose residual is the torque "chatter"."""

vec = vector_columns
joints = joint_columns
stack = stack_columns


# Columns compute_metrics needs; load_tables checks these by default.
MASTER_COLUMNS: tuple[str, ...] = (
    "t",
    *vec("x_m"),
    *vec("xd_hat_m"),
    *vec("xd_true_m"),
    *vec("f_h"),
    *vec("f_e_delayed"),
    "mode",
    "rx_invalid",
)
SLAVE_COLUMNS: tuple[str, ...] = (
    "t",
    *vec("x_s"),
    *vec("x_ref"),
    *vec("xd_hat_s"),
    *vec("xd_true_s"),
    *vec("f_e"),
    *vec("iq"),
    *vec("omega"),
    *joints("tau"),
    "mode",
    "rx_invalid",
)
_MODES = (("engaged", 0), ("hold", 1), ("fault", 2))  # common.safety.Mode


# --------------------------------------------------------------------------- loading


def load_tables(
    run_dir: str | Path,
    *,
    master_columns: Iterable[str] = MASTER_COLUMNS,
    slave_columns: Iterable[str] = SLAVE_COLUMNS,
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Load ``(master, slave)`` tables of a run directory.

    Raises :class:`RunTableError` (a :class:`TeleopError`) naming the file and the column
    when a file is absent or unreadable or a required column is missing.
    """
    run_dir = Path(run_dir)
    master = read_log(run_dir, "master.parquet", master_columns)
    slave = read_log(run_dir, "slave.parquet", slave_columns)
    return master, slave


# --------------------------------------------------------------------------- helpers


def _num(value: Any) -> float | None:
    """A finite float, or None (empty set, NaN or inf never reach metrics.json)."""
    if value is None:
        return None
    value = float(value)
    return value if math.isfinite(value) else None


def _rms(values: np.ndarray) -> float | None:
    return _num(np.sqrt(np.mean(np.square(values)))) if values.size else None


def _norm_rms(rows: np.ndarray) -> float | None:
    """RMS over rows of the Euclidean norm of each row (rows: (N, 3))."""
    return _num(np.sqrt(np.mean(np.sum(np.square(rows), axis=1)))) if len(rows) else None


def _period(t: np.ndarray, default: float = 1e-3) -> float:
    if len(t) < 2:
        return default
    dt = float(np.median(np.diff(np.asarray(t, dtype=np.float64))))
    return dt if math.isfinite(dt) and dt > 0 else default


# --------------------------------------------------------------------------- chatter


def torque_chatter(tau: np.ndarray, period_s: float) -> dict[str, Any]:
    """High-frequency content of joint torques.

    Per joint, the residual of ``tau`` after a centred moving average over
    ``CHATTER_WINDOW_S`` (21 ms: 21 samples at 1 ms, made odd; first zero of its response
    at 1/21 ms ~ 48 Hz, so the residual is the content above ~50 Hz), evaluated where the
    full window fits (edges excluded). Returns ``hf_rms_nm`` (RMS of that residual, N m),
    ``hf_ratio`` (the same over the joint's RMS torque over all samples) and
    ``definition``. Values are None when the run is shorter than one window (or a
    joint's RMS torque is zero, for its ratio).
    """
    tau = np.asarray(tau, dtype=np.float64)
    if tau.ndim == 1:
        tau = tau[:, None]
    if tau.ndim != 2:
        raise ValueError(f"tau must be (N, joints), got shape {tau.shape}")
    if not (period_s > 0 and math.isfinite(period_s)):
        raise ValueError(f"period_s must be positive, got {period_s!r}")
    n, n_joints = tau.shape
    half = max(1, int(round(CHATTER_WINDOW_S / period_s)) // 2)
    window = 2 * half + 1
    definition = (
        f"per joint RMS of tau minus its centred {window}-sample "
        f"({window * period_s * 1e3:.0f} ms) moving average, edges excluded "
        f"(content above ~{1.0 / (window * period_s):.0f} Hz), N m; ratio = that / RMS(tau)"
    )
    if n < window:
        return {"hf_rms_nm": None, "hf_ratio": None, "definition": definition}
    # Remove the mean first: the residual is unchanged and the running sum stays small.
    centred = tau - tau.mean(axis=0)
    csum = np.concatenate([np.zeros((1, n_joints)), np.cumsum(centred, axis=0)])
    moving = (csum[window:] - csum[:-window]) / window  # centred on samples half..n-half-1
    residual = centred[half : n - half] - moving
    hf = np.sqrt(np.mean(np.square(residual), axis=0))
    total = np.sqrt(np.mean(np.square(tau), axis=0))
    ratio = [(_num(h / r) if r > 0 else None) for h, r in zip(hf, total, strict=True)]
    return {
        "hf_rms_nm": [_num(h) for h in hf],
        "hf_ratio": ratio,
        "definition": definition,
    }


# --------------------------------------------------------------------------- impedance


def slave_impedance(config: Any) -> tuple[Sequence[float], Sequence[float], Sequence[float]]:
    """(Ms, Bs, Ks) of a scenario's slave: the target impedance (16)."""
    s = config.slave
    return s.mass_kg, s.damping_n_s_per_m, s.stiffness_n_per_m


def impedance_prediction(
    slave: dict[str, np.ndarray],
    mass_kg: Sequence[float],
    damping_n_s_per_m: Sequence[float],
    stiffness_n_per_m: Sequence[float],
    from_s: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """x~ that the target impedance (16) gives from ``from_s`` on, driven by the logged F_e.

    Per axis, Ms x~'' + Bs x~' + Ks x~ = -F_e (the sliding mode I_q = 0 with the vanishing
    term D(t) gone: e^(-kappa t) is 0.25 % at 1 s), from the logged x~ and the true x~'
    (xd_true_s - xd_ref) at ``from_s``, F_e held over each period, integrated exactly
    over it (the 2x2 transition matrix, once per distinct period). Returns the sample
    times and the predicted x~ (N, 3); the logged x~ is x_s - x_ref on the same rows.
    """
    t = np.asarray(slave["t"], dtype=np.float64)
    k0 = int(np.searchsorted(t, from_s))
    e = stack(slave, vec("x_s"))[k0:] - stack(slave, vec("x_ref"))[k0:]
    ed = stack(slave, vec("xd_true_s"))[k0:] - stack(slave, vec("xd_ref"))[k0:]
    f_e = stack(slave, vec("f_e"))[k0:]
    n = len(e)
    pred = np.empty((n, 3))
    if n == 0:
        return t[k0:], pred
    h = np.diff(t[k0:])
    for a in range(3):
        m, b, k = float(mass_kg[a]), float(damping_n_s_per_m[a]), float(stiffness_n_per_m[a])
        A = np.array([[0.0, 1.0], [-k / m, -b / m]])
        cache: dict[float, tuple[list, list]] = {}
        x, v = float(e[0, a]), float(ed[0, a])
        out = pred[:, a]
        out[0] = x
        fa = f_e[:, a].tolist()
        for i, hi in enumerate(h.tolist()):
            key = round(hi, 12)
            if key not in cache:
                phi = _expm2(A * hi)
                # Input response to a held unit force: A^-1 (Phi - I) [0, 1/m]^T.
                gam = np.linalg.solve(A, (phi - np.eye(2)) @ np.array([0.0, 1.0 / m]))
                cache[key] = (phi.tolist(), gam.tolist())
            (p00, p01), (p10, p11) = cache[key][0]
            g0, g1 = cache[key][1]
            u = -fa[i]
            x, v = p00 * x + p01 * v + g0 * u, p10 * x + p11 * v + g1 * u
            out[i + 1] = x
    return t[k0:], pred


def _expm2(a: np.ndarray) -> np.ndarray:
    """Matrix exponential of a 2x2 matrix (scaling and squaring of a Taylor series)."""
    norm = float(np.abs(a).sum(axis=1).max())
    squarings = max(0, int(math.ceil(math.log2(norm))) + 1) if norm > 0.5 else 0
    b = a / (2.0**squarings)
    out, term = np.eye(2), np.eye(2)
    for i in range(1, 18):
        term = term @ b / i
        out = out + term
    for _ in range(squarings):
        out = out @ out
    return out


# --------------------------------------------------------------------------- metrics


def _tracking_metrics(
    x_s: np.ndarray, x_ref: np.ndarray, f_e: np.ndarray, t_s: np.ndarray, settle_s: float
) -> dict[str, float | None]:
    """RMS and max of |x_s - x_ref| in free motion (f_e == 0 on all axes) after settling."""
    # Contact and the initial transient would swamp the tracking error of free motion.
    free = np.all(f_e == 0.0, axis=1) & (t_s > settle_s)
    err = np.linalg.norm(x_s[free] - x_ref[free], axis=1)
    return {
        "rmse_free_m": _rms(err),
        "max_free_m": _num(err.max()) if err.size else None,
    }


def _contact_metrics(
    x_s: np.ndarray, f_e: np.ndarray, t_s: np.ndarray, plane_z_m: float
) -> dict[str, float | None]:
    """Fraction of samples in contact (f_e_z != 0), mean |f_e| and max penetration there."""
    in_contact = f_e[:, 2] != 0.0
    n_contact = int(in_contact.sum())
    return {
        "fraction": _num(n_contact / len(t_s)) if len(t_s) else None,
        "mean_force_n": (
            _num(np.mean(np.linalg.norm(f_e[in_contact], axis=1))) if n_contact else None
        ),
        # Never touching is a real zero penetration, not an empty set.
        "max_penetration_m": (_num(np.max(plane_z_m - x_s[in_contact, 2])) if n_contact else 0.0),
    }


def _transparency_metrics(
    master: dict[str, np.ndarray], force_scale: float
) -> dict[str, float | None]:
    """RMS of |f_h - k_f f_e_delayed| where the operator is shown a contact force."""
    # What the operator pushes against what it is shown, only while something is shown.
    f_h, f_ed = stack(master, vec("f_h")), stack(master, vec("f_e_delayed"))
    felt = np.any(f_ed != 0.0, axis=1)
    return {"rmse_fh_minus_kf_fe_n": _norm_rms(f_h[felt] - force_scale * f_ed[felt])}


def _differentiator_metrics(
    master: dict[str, np.ndarray],
    slave: dict[str, np.ndarray],
    t_m: np.ndarray,
    t_s: np.ndarray,
    transient_s: float,
) -> dict[str, float | None]:
    """RMS of |xd_hat - xd_true| after the differentiator's transient, master and slave."""
    # The Levant differentiator's convergence transient is excluded: it says nothing of
    # the steady estimate the controllers run on.
    after_m, after_s = t_m > transient_s, t_s > transient_s
    return {
        "master_vel_rmse_mps": _norm_rms(
            stack(master, vec("xd_hat_m"))[after_m] - stack(master, vec("xd_true_m"))[after_m]
        ),
        "slave_vel_rmse_mps": _norm_rms(
            stack(slave, vec("xd_hat_s"))[after_s] - stack(slave, vec("xd_true_s"))[after_s]
        ),
    }


def _sliding_metrics(
    slave: dict[str, np.ndarray], t_s: np.ndarray, settle_s: float
) -> dict[str, list[float | None]]:
    """Per-axis RMS of I_q and Omega_r over the run, and of I_q once settled."""
    iq, omega = stack(slave, vec("iq")), stack(slave, vec("omega"))
    # The sliding mode I_q = 0 holds only once engaged: the settled RMS is the one to read.
    settled = t_s > settle_s
    return {
        "iq_rms": [_rms(iq[:, k]) for k in range(3)],
        "iq_rms_settled": [_rms(iq[settled, k]) for k in range(3)],
        "omega_rms": [_rms(omega[:, k]) for k in range(3)],
    }


def _impedance_metrics(
    slave: dict[str, np.ndarray],
    t_s: np.ndarray,
    x_s: np.ndarray,
    x_ref: np.ndarray,
    impedance: tuple[Sequence[float], Sequence[float], Sequence[float]],
    settle_s: float,
) -> dict[str, Any]:
    """Per-axis RMS of the logged x~ minus :func:`impedance_prediction` from ``settle_s``."""
    _, pred = impedance_prediction(slave, *impedance, from_s=settle_s)
    # The prediction starts at settle_s: align the logged x~ on its last rows.
    k0 = len(t_s) - len(pred)
    dev = (x_s - x_ref)[k0:] - pred
    return {
        "x_tilde_minus_model_rms_m": [_rms(dev[:, k]) for k in range(3)],
        "definition": "per axis RMS of x~ minus the solution of (16) driven by the "
        f"logged F_e, from t = {settle_s:g} s",
    }


def compute_metrics(
    master: dict[str, np.ndarray],
    slave: dict[str, np.ndarray],
    *,
    force_scale: float,
    plane_z_m: float,
    settle_s: float = 1.0,
    transient_s: float = 0.5,
    period_s: float | None = None,
    impedance: tuple[Sequence[float], Sequence[float], Sequence[float]] | None = None,
) -> dict[str, Any]:
    """Metrics blocks: tracking, contact, transparency, differentiator, sliding, chatter, safety.

    - tracking: RMS / max of |x_s - x_ref| over slave samples with f_e == 0 (all axes)
      and t > ``settle_s`` (free motion).
    - contact: fraction of slave samples with f_e_z != 0; mean |f_e| and the maximal
      penetration ``plane_z_m - z_s`` over them (penetration 0 if never in contact).
    - transparency: RMS of |f_h - force_scale * f_e_delayed| over master samples where
      f_e_delayed != 0 (the operator feels the contact).
    - differentiator: RMS of |xd_hat - xd_true| for t > ``transient_s``, master and slave.
    - sliding: per-axis RMS of I_q and Omega_r over the whole run, and of I_q from
      t = ``settle_s`` on (the sliding mode I_q = 0, once engaged and settled).
    - chatter: :func:`torque_chatter` of tau_1..3 (period from ``t`` unless given).
    - safety: per station, cycles per mode, peer losses, invalid samples dropped.
    - impedance (with ``impedance`` = (Ms, Bs, Ks)): per-axis RMS of the logged x~ minus
      :func:`impedance_prediction` from t = ``settle_s``: how closely the closed loop
      realises the target impedance (16).

    None marks an empty set; NaN never appears.
    """
    t_s = np.asarray(slave["t"], dtype=np.float64)
    t_m = np.asarray(master["t"], dtype=np.float64)
    x_s, x_ref = stack(slave, vec("x_s")), stack(slave, vec("x_ref"))
    f_e = stack(slave, vec("f_e"))
    out = {
        "tracking": _tracking_metrics(x_s, x_ref, f_e, t_s, settle_s),
        "contact": _contact_metrics(x_s, f_e, t_s, plane_z_m),
        "transparency": _transparency_metrics(master, force_scale),
        "differentiator": _differentiator_metrics(master, slave, t_m, t_s, transient_s),
        "sliding": _sliding_metrics(slave, t_s, settle_s),
        "chatter": torque_chatter(stack(slave, joints("tau")), period_s or _period(t_s)),
    }
    out["safety"] = {"master": _safety_metrics(master), "slave": _safety_metrics(slave)}
    if impedance is not None:
        out["impedance"] = _impedance_metrics(slave, t_s, x_s, x_ref, impedance, settle_s)
    return out


def _safety_metrics(table: dict[str, np.ndarray]) -> dict[str, Any]:
    """Cycles per mode (common.safety.Mode), losses of the peer, invalid samples, and the
    age of the peer sample in force on ENGAGED ticks (``rx_delay_s``: send to use)."""
    mode = np.asarray(table["mode"])
    return {
        "cycles": {name: int(np.count_nonzero(mode == m)) for name, m in _MODES},
        "peer_losses": int(np.count_nonzero((mode[1:] == 1) & (mode[:-1] == 0))),
        "invalid_samples": int(table["rx_invalid"][-1]) if mode.size else 0,
        "sample_age_engaged_ms": engaged_sample_age_ms(table),
    }


def engaged_sample_age_ms(table: dict[str, np.ndarray]) -> dict[str, float | None]:
    """p50 / p99 / max (ms) of the age of the peer sample in force on ENGAGED ticks
    (None each for a table without ``rx_delay_s`` or without such a tick)."""
    if "rx_delay_s" not in table:
        return {"p50": None, "p99": None, "max": None}
    age = np.asarray(table["rx_delay_s"], dtype=np.float64)[np.asarray(table["mode"]) == 0]
    age = age[np.isfinite(age)] * 1e3
    if not age.size:
        return {"p50": None, "p99": None, "max": None}
    p = np.percentile(age, [50, 99])
    return {"p50": float(p[0]), "p99": float(p[1]), "max": float(age.max())}


def main(argv: Sequence[str] | None = None) -> int:
    """Print a run's metrics: ``python -m deploy.analysis.metrics RUN_DIR [--force-scale K]
    [--plane-z Z]``."""
    import argparse
    import json

    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--force-scale", type=float, default=1.0)
    parser.add_argument("--plane-z", type=float, default=0.1)
    args = parser.parse_args(argv)
    try:
        master, slave = load_tables(args.run_dir)
    except TeleopError as exc:
        print(f"error: {exc}")
        return 2
    metrics = compute_metrics(master, slave, force_scale=args.force_scale, plane_z_m=args.plane_z)
    print(json.dumps(metrics, indent=2, allow_nan=False))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
