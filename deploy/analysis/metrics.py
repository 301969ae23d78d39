"""Scalar metrics of one run, computed from its ``master.parquet`` and ``slave.parquet``.

Post-processing only: nothing here runs inside the control loop. Every value is a plain
``float`` (or a list of them) or ``None`` where the set it is computed over is empty or
the data are not finite, so the result goes to ``metrics.json`` without NaN.

Column contract (one row per 1 ms cycle, vectors ``_x,_y,_z``, joints ``_1,_2,_3``):
see ``MASTER_COLUMNS`` / ``SLAVE_COLUMNS`` below and DESIGN.md "Run output (contract)".

:class:`RunMetrics` takes the tables in chunks, in bounded memory (a run of any length,
read with :func:`deploy.run.parts.iter_log`); :func:`compute_metrics` feeds it whole tables.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from common.bounded import Quantiles
from common.errors import TeleopError
from common.telemetry import joint_columns, stack_columns, vector_columns
from deploy.run.parts import iter_log, read_log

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
IMPEDANCE_COLUMNS: tuple[str, ...] = (*vec("xd_ref"),)
"""Slave columns the impedance block needs besides ``SLAVE_COLUMNS``."""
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


def _period(t: np.ndarray, default: float = 1e-3) -> float:
    if len(t) < 2:
        return default
    dt = float(np.median(np.diff(np.asarray(t, dtype=np.float64))))
    return dt if math.isfinite(dt) and dt > 0 else default


# --------------------------------------------------------------------------- streams


class _Sum:
    """Count and sum of a stream of values, fed in batches: their mean, or the RMS of
    what was squared before it was fed (one batch: numpy's ``mean``, bit for bit)."""

    __slots__ = ("n", "total")

    def __init__(self) -> None:
        self.n = 0
        self.total = 0.0

    def add(self, values: np.ndarray) -> None:
        """Add a batch (1-D)."""
        if values.size:
            self.total += float(np.sum(values))
            self.n += int(values.size)

    def mean(self) -> float | None:
        """The mean of every value fed, or None (none fed, or not finite)."""
        return _num(self.total / self.n) if self.n else None

    def rms(self) -> float | None:
        """The square root of :meth:`mean`: the RMS where squares were fed."""
        return _num(math.sqrt(self.total / self.n)) if self.n else None


def _peak(current: float, values: np.ndarray) -> float:
    """The larger of ``current`` and the largest of ``values`` (NaN wins, as in numpy)."""
    return float(np.maximum(current, values.max())) if values.size else current


# --------------------------------------------------------------------------- chatter


class _Chatter:
    """:func:`torque_chatter` of torque rows fed in order, in chunks of any length.

    The centred moving average of a residual sample needs ``half`` rows on either side:
    the last ``2 * half`` rows of each chunk are carried into the next, and each chunk's
    running sum starts afresh (nothing grows with the run, nor does the running sum).
    The torques are offset by the first chunk's mean per joint first (the residual does
    not depend on the offset; fed once, it is the run's mean, as before); the RMS of the
    torques comes from their sum of squares.
    """

    def __init__(self, period_s: float) -> None:
        if not (period_s > 0 and math.isfinite(period_s)):
            raise ValueError(f"period_s must be positive, got {period_s!r}")
        self.period_s = period_s
        self.half = max(1, int(round(CHATTER_WINDOW_S / period_s)) // 2)
        self.window = 2 * self.half + 1
        self._offset: np.ndarray | None = None
        self._carry = np.empty((0, 0))
        self._residual_sq: np.ndarray | float = 0.0
        self._tau_sq: np.ndarray | float = 0.0
        self._n = 0
        self._n_residual = 0

    def add(self, tau: np.ndarray) -> None:
        """Add the next rows, (N, joints)."""
        if not len(tau):
            return
        if self._offset is None:
            self._offset = tau.mean(axis=0)
            self._carry = tau[:0]
        centred = tau - self._offset
        buf = np.concatenate([self._carry, centred]) if len(self._carry) else centred
        self._tau_sq = self._tau_sq + np.sum(np.square(tau), axis=0)
        self._n += len(tau)
        w, half = self.window, self.half
        if len(buf) >= w:
            csum = np.concatenate([np.zeros((1, buf.shape[1])), np.cumsum(buf, axis=0)])
            moving = (csum[w:] - csum[:-w]) / w  # centred on rows half..len-half-1 of buf
            residual = buf[half : len(buf) - half] - moving
            self._residual_sq = self._residual_sq + np.sum(np.square(residual), axis=0)
            self._n_residual += len(residual)
        self._carry = buf[-2 * half :].copy()

    def result(self) -> dict[str, Any]:
        """The block :func:`torque_chatter` returns, of every row fed."""
        window, period_s = self.window, self.period_s
        definition = (
            f"per joint RMS of tau minus its centred {window}-sample "
            f"({window * period_s * 1e3:.0f} ms) moving average, edges excluded "
            f"(content above ~{1.0 / (window * period_s):.0f} Hz), N m; "
            "ratio = that / RMS(tau)"
        )
        if not self._n_residual:
            return {"hf_rms_nm": None, "hf_ratio": None, "definition": definition}
        hf = np.sqrt(self._residual_sq / self._n_residual)
        total = np.sqrt(self._tau_sq / self._n)
        ratio = [(_num(h / r) if r > 0 else None) for h, r in zip(hf, total, strict=True)]
        return {"hf_rms_nm": [_num(h) for h in hf], "hf_ratio": ratio, "definition": definition}


def torque_chatter(tau: np.ndarray, period_s: float) -> dict[str, Any]:
    """High-frequency content of joint torques.

    Per joint, the residual of ``tau`` after a centred moving average over
    ``CHATTER_WINDOW_S`` (21 ms: 21 samples at 1 ms, made odd; first zero of its response
    at 1/21 ms ~ 48 Hz, so the residual is the content above ~50 Hz), evaluated where the
    full window fits (edges excluded). Returns ``hf_rms_nm`` (RMS of that residual, N m),
    ``hf_ratio`` (the same over the joint's RMS torque over all samples) and
    ``definition``. Values are None when the run is shorter than one window (or a
    joint's RMS torque is zero, for its ratio). :class:`RunMetrics` computes the same
    from a run fed in chunks.
    """
    tau = np.asarray(tau, dtype=np.float64)
    if tau.ndim == 1:
        tau = tau[:, None]
    if tau.ndim != 2:
        raise ValueError(f"tau must be (N, joints), got shape {tau.shape}")
    chatter = _Chatter(period_s)
    chatter.add(tau)
    return chatter.result()


# --------------------------------------------------------------------------- impedance


def slave_impedance(config: Any) -> tuple[Sequence[float], Sequence[float], Sequence[float]]:
    """(Ms, Bs, Ks) of a scenario's slave: the target impedance (16)."""
    s = config.slave
    return s.mass_kg, s.damping_n_s_per_m, s.stiffness_n_per_m


_CACHE_ENTRIES = 4096
"""Transition matrices an impedance integration keeps (distinct periods: a handful)."""


class _Impedance:
    """The target impedance (16) integrated along slave rows fed in order, in chunks.

    Per axis, Ms x~'' + Bs x~' + Ks x~ = -F_e from the first row at or after ``from_s``
    (see :func:`impedance_prediction`). The state (x~, x~') per axis, the last time and
    the last F_e are carried across chunks, so chunks give the whole table's prediction
    bit for bit. The exact transition over a period comes from a cache keyed by the
    period rounded to 1e-12 s (made from the first period of that key), looked up through
    a cache keyed by the exact period; each is emptied past ``_CACHE_ENTRIES`` entries.
    """

    def __init__(
        self,
        impedance: tuple[Sequence[float], Sequence[float], Sequence[float]],
        from_s: float,
    ) -> None:
        mass, damping, stiffness = impedance
        self._gains = [(float(mass[a]), float(damping[a]), float(stiffness[a])) for a in range(3)]
        self.from_s = from_s
        self._by_key: dict[float, tuple] = {}
        self._by_period: dict[float, tuple] = {}
        self._state: list[float] | None = None  # x~ then x~' per axis, once started
        self._t_last = 0.0
        self._f_last = np.zeros(3)
        self.deviation = [_Sum() for _ in range(3)]

    def predict(
        self, t: np.ndarray, e: np.ndarray, ed: np.ndarray, f_e: np.ndarray
    ) -> tuple[int, np.ndarray]:
        """``(k0, x~ predicted on rows k0:)`` of the next chunk: time, logged x~ and x~'
        (N, 3), F_e (N, 3); k0 is 0 once the integration has started."""
        k0 = 0
        if self._state is None:
            k0 = int(np.searchsorted(t, self.from_s))
            if k0 == len(t):
                return k0, np.empty((0, 3))
            self._state = [float(v) for v in (*e[k0], *ed[k0])]
            h, u = np.diff(t[k0:]), -f_e[k0:-1]
        else:
            h = np.diff(t, prepend=self._t_last)
            u = -np.concatenate([self._f_last[None], f_e[:-1]])
        pred = np.empty((len(t) - k0, 3))
        first = len(pred) - len(h)  # the starting row is the initial state itself
        pred[:first] = self._state[:3]
        for a, x in enumerate(self._run(h.tolist(), u)):
            pred[first:, a] = x
        self._t_last, self._f_last = float(t[-1]), f_e[-1].copy()
        return k0, pred

    def add(self, t: np.ndarray, e: np.ndarray, ed: np.ndarray, f_e: np.ndarray) -> None:
        """Integrate the next chunk and add its deviation x~ - prediction per axis."""
        if not len(t):
            return
        k0, pred = self.predict(t, e, ed, f_e)
        dev = e[k0:] - pred
        for a in range(3):
            self.deviation[a].add(np.square(dev[:, a]))

    def _run(self, h: list[float], u: np.ndarray) -> tuple[list[float], ...]:
        """Step the state over periods ``h`` with ``u`` = -F_e (len(h), 3) held over
        each; x~ per axis after each step (plain floats: the loop is per sample)."""
        x0, x1, x2, v0, v1, v2 = self._state  # set by predict
        o0: list[float] = []
        o1: list[float] = []
        o2: list[float] = []
        by_period, current = self._by_period, None
        a00 = a01 = a10 = a11 = ag0 = ag1 = b00 = b01 = b10 = b11 = bg0 = bg1 = 0.0
        c00 = c01 = c10 = c11 = cg0 = cg1 = 0.0
        for hi, u0, u1, u2 in zip(h, *u.T.tolist(), strict=True):
            c = by_period.get(hi)
            if c is None:
                c = self._transition(hi)
            if c is not current:
                current = c
                (a00, a01, a10, a11, ag0, ag1), (b00, b01, b10, b11, bg0, bg1) = c[0], c[1]
                c00, c01, c10, c11, cg0, cg1 = c[2]
            x0, v0 = a00 * x0 + a01 * v0 + ag0 * u0, a10 * x0 + a11 * v0 + ag1 * u0
            x1, v1 = b00 * x1 + b01 * v1 + bg0 * u1, b10 * x1 + b11 * v1 + bg1 * u1
            x2, v2 = c00 * x2 + c01 * v2 + cg0 * u2, c10 * x2 + c11 * v2 + cg1 * u2
            o0.append(x0)
            o1.append(x1)
            o2.append(x2)
        self._state = [x0, x1, x2, v0, v1, v2]
        return o0, o1, o2

    def _transition(self, h: float) -> tuple:
        """(Phi, Gamma) per axis over a period ``h`` with the force held, flattened:
        ``(p00, p01, p10, p11, g0, g1)`` for each of the three axes."""
        key = round(h, 12)
        got = self._by_key.get(key)
        if got is None:
            axes = []
            for m, b, k in self._gains:
                A = np.array([[0.0, 1.0], [-k / m, -b / m]])
                phi = _expm2(A * h)
                # Input response to a held unit force: A^-1 (Phi - I) [0, 1/m]^T.
                gam = np.linalg.solve(A, (phi - np.eye(2)) @ np.array([0.0, 1.0 / m]))
                axes.append((*phi.ravel().tolist(), *gam.tolist()))
            got = tuple(axes)
            if len(self._by_key) >= _CACHE_ENTRIES:
                self._by_key.clear()
            self._by_key[key] = got
        if len(self._by_period) >= _CACHE_ENTRIES:
            self._by_period.clear()
        self._by_period[h] = got
        return got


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
    :class:`RunMetrics` integrates the same along a run fed in chunks.
    """
    t = np.asarray(slave["t"], dtype=np.float64)
    e = stack(slave, vec("x_s")) - stack(slave, vec("x_ref"))
    ed = stack(slave, vec("xd_true_s")) - stack(slave, vec("xd_ref"))
    stream = _Impedance((mass_kg, damping_n_s_per_m, stiffness_n_per_m), from_s)
    k0, pred = stream.predict(t, e, ed, stack(slave, vec("f_e")))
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


# --------------------------------------------------------------------------- safety


def _engaged_ages_ms(table: dict[str, np.ndarray]) -> np.ndarray | None:
    """Finite ages (ms) of the peer sample in force on the ENGAGED ticks of ``table``, or
    None for a table without ``rx_delay_s``."""
    if "rx_delay_s" not in table:
        return None
    age = np.asarray(table["rx_delay_s"], dtype=np.float64)[np.asarray(table["mode"]) == 0]
    return age[np.isfinite(age)] * 1e3


def _age_summary(ages: Quantiles | None) -> dict[str, float | None]:
    """p50 / p99 / max of ``ages`` (None each where absent or empty)."""
    if ages is None or not ages.n:
        return {"p50": None, "p99": None, "max": None}
    return {"p50": ages.percentile(50.0), "p99": ages.percentile(99.0), "max": ages.max}


class _Safety:
    """The safety block of one station, fed its rows in order (see :func:`_safety_metrics`).

    Counts only, the last mode (an ENGAGED -> HOLD transition across two chunks is a peer
    loss too), the last ``rx_invalid``, and the sample ages in a :class:`Quantiles`.
    """

    def __init__(self) -> None:
        self.cycles = {name: 0 for name, _ in _MODES}
        self.peer_losses = 0
        self.invalid_samples = 0
        self._last_mode: float | None = None
        self._ages: Quantiles | None = None

    def add(self, table: dict[str, np.ndarray]) -> None:
        """Add the next rows of the station's table."""
        mode = np.asarray(table["mode"])
        ages = _engaged_ages_ms(table)
        if ages is not None:
            self._ages = self._ages or Quantiles()
            self._ages.add(ages)
        if not mode.size:
            return
        for name, m in _MODES:
            self.cycles[name] += int(np.count_nonzero(mode == m))
        self.peer_losses += int(np.count_nonzero((mode[1:] == 1) & (mode[:-1] == 0)))
        self.peer_losses += int(self._last_mode == 0 and mode[0] == 1)
        self._last_mode = float(mode[-1])
        self.invalid_samples = int(table["rx_invalid"][-1])

    def result(self) -> dict[str, Any]:
        """Cycles per mode, peer losses, invalid samples, sample age on ENGAGED ticks."""
        return {
            "cycles": dict(self.cycles),
            "peer_losses": self.peer_losses,
            "invalid_samples": self.invalid_samples,
            "sample_age_engaged_ms": _age_summary(self._ages),
        }


def _safety_metrics(table: dict[str, np.ndarray]) -> dict[str, Any]:
    """Cycles per mode (common.safety.Mode), losses of the peer, invalid samples, and the
    age of the peer sample in force on ENGAGED ticks (``rx_delay_s``: send to use)."""
    safety = _Safety()
    safety.add(table)
    return safety.result()


def engaged_sample_age_ms(table: dict[str, np.ndarray]) -> dict[str, float | None]:
    """p50 / p99 / max (ms) of the age of the peer sample in force on ENGAGED ticks
    (None each for a table without ``rx_delay_s`` or without such a tick); exact up to
    ``common.bounded.EXACT_VALUES`` such ticks, within 0.3 % past that."""
    ages = _engaged_ages_ms(table)
    if ages is None:
        return _age_summary(None)
    quantiles = Quantiles()
    quantiles.add(ages)
    return _age_summary(quantiles)


# --------------------------------------------------------------------------- metrics


class RunMetrics:
    """The metrics of :func:`compute_metrics`, of a run fed in chunks, in bounded memory.

    Feed each station's rows in order, in chunks of any length (none, one row, a
    :func:`deploy.run.parts.iter_log` chunk), master and slave independently and in any
    interleaving; :meth:`result` is then what :func:`compute_metrics` gives on the whole
    tables: RMS and means to rounding (the sums are added chunk by chunk), counts, maxima
    and percentiles exactly. Nothing kept grows with the run: sums, counts and maxima, the
    last ``2 * half`` torque rows of the chatter average, the impedance integration's
    state, and the sample ages in a :class:`common.bounded.Quantiles` (exact up to 2 M
    ENGAGED ticks per station, within 0.3 % past that).

    The chatter's period is ``period_s`` if given, else the median step of ``t`` over the
    first slave rows up to the chunk that makes them two or more (fed whole: over the
    whole table, as before); those first rows are held until then. With ``impedance``
    the slave chunks need ``xd_ref_x/y/z`` too (:data:`IMPEDANCE_COLUMNS`).
    """

    def __init__(
        self,
        *,
        force_scale: float,
        plane_z_m: float,
        settle_s: float = 1.0,
        transient_s: float = 0.5,
        period_s: float | None = None,
        impedance: tuple[Sequence[float], Sequence[float], Sequence[float]] | None = None,
    ) -> None:
        self.force_scale, self.plane_z_m = force_scale, plane_z_m
        self.settle_s, self.transient_s = settle_s, transient_s
        self._free, self._free_peak = _Sum(), -math.inf
        self._n_slave, self._contact_force = 0, _Sum()
        self._penetration = -math.inf
        self._felt, self._vel_m, self._vel_s = _Sum(), _Sum(), _Sum()
        self._iq = [_Sum() for _ in range(3)]
        self._iq_settled = [_Sum() for _ in range(3)]
        self._omega = [_Sum() for _ in range(3)]
        self._chatter = _Chatter(period_s) if period_s else None
        self._held: list[tuple[np.ndarray, np.ndarray]] = []  # (t, tau) until a period
        self._impedance = None if impedance is None else _Impedance(impedance, settle_s)
        self._safety = {"master": _Safety(), "slave": _Safety()}

    def add_master(self, chunk: dict[str, np.ndarray]) -> None:
        """Add the next rows of the master's table (``MASTER_COLUMNS``)."""
        t = np.asarray(chunk["t"], dtype=np.float64)
        # What the operator pushes against what it is shown, only while something is shown.
        f_h, f_ed = stack(chunk, vec("f_h")), stack(chunk, vec("f_e_delayed"))
        felt = np.any(f_ed != 0.0, axis=1)
        self._felt.add(_squared_norms(f_h[felt] - self.force_scale * f_ed[felt]))
        # The Levant differentiator's convergence transient is excluded: it says nothing of
        # the steady estimate the controllers run on.
        after = t > self.transient_s
        xd_hat, xd_true = stack(chunk, vec("xd_hat_m")), stack(chunk, vec("xd_true_m"))
        self._vel_m.add(_squared_norms(xd_hat[after] - xd_true[after]))
        self._safety["master"].add(chunk)

    def add_slave(self, chunk: dict[str, np.ndarray]) -> None:
        """Add the next rows of the slave's table (``SLAVE_COLUMNS``, and
        :data:`IMPEDANCE_COLUMNS` with ``impedance``)."""
        t = np.asarray(chunk["t"], dtype=np.float64)
        x_s, x_ref = stack(chunk, vec("x_s")), stack(chunk, vec("x_ref"))
        f_e = stack(chunk, vec("f_e"))
        # Contact and the initial transient would swamp the tracking error of free motion.
        free = np.all(f_e == 0.0, axis=1) & (t > self.settle_s)
        err = np.linalg.norm(x_s[free] - x_ref[free], axis=1)
        self._free.add(np.square(err))
        self._free_peak = _peak(self._free_peak, err)
        in_contact = f_e[:, 2] != 0.0
        self._n_slave += len(t)
        self._contact_force.add(np.linalg.norm(f_e[in_contact], axis=1))
        self._penetration = _peak(self._penetration, self.plane_z_m - x_s[in_contact, 2])
        after = t > self.transient_s
        xd_hat, xd_true = stack(chunk, vec("xd_hat_s")), stack(chunk, vec("xd_true_s"))
        self._vel_s.add(_squared_norms(xd_hat[after] - xd_true[after]))
        self._add_sliding(chunk, t)
        self._add_chatter(t, stack(chunk, joints("tau")))
        if self._impedance is not None:
            ed = stack(chunk, vec("xd_true_s")) - stack(chunk, vec("xd_ref"))
            self._impedance.add(t, x_s - x_ref, ed, f_e)
        self._safety["slave"].add(chunk)

    def _add_sliding(self, chunk: dict[str, np.ndarray], t: np.ndarray) -> None:
        """Per-axis sums of squares of I_q and Omega_r, and of I_q once settled."""
        iq, omega = stack(chunk, vec("iq")), stack(chunk, vec("omega"))
        # The sliding mode I_q = 0 holds only once engaged: the settled RMS is the one to read.
        settled = t > self.settle_s
        for k in range(3):
            self._iq[k].add(np.square(iq[:, k]))
            self._iq_settled[k].add(np.square(iq[settled, k]))
            self._omega[k].add(np.square(omega[:, k]))

    def _add_chatter(self, t: np.ndarray, tau: np.ndarray) -> None:
        """Feed the chatter average; the first rows wait for the period if none given."""
        if self._chatter is None:
            self._held.append((t, tau))
            if sum(len(held_t) for held_t, _ in self._held) < 2:
                return
            t_held = np.concatenate([held_t for held_t, _ in self._held])
            tau = np.concatenate([held_tau for _, held_tau in self._held])
            self._held = []
            self._chatter = _Chatter(_period(t_held))
        self._chatter.add(tau)

    def _chatter_result(self) -> dict[str, Any]:
        """The chatter block; a run of under two slave rows has the default period."""
        if self._chatter is not None:
            return self._chatter.result()
        chatter = _Chatter(_period(np.concatenate([t for t, _ in self._held] or [[]])))
        for _, tau in self._held:
            chatter.add(tau)
        return chatter.result()

    def result(self) -> dict[str, Any]:
        """The metrics of the rows fed so far: :func:`compute_metrics`'s blocks."""
        n_contact = self._contact_force.n
        out = {
            "tracking": {
                "rmse_free_m": self._free.rms(),
                "max_free_m": _num(self._free_peak) if self._free.n else None,
            },
            "contact": {
                "fraction": _num(n_contact / self._n_slave) if self._n_slave else None,
                "mean_force_n": self._contact_force.mean(),
                # Never touching is a real zero penetration, not an empty set.
                "max_penetration_m": _num(self._penetration) if n_contact else 0.0,
            },
            "transparency": {"rmse_fh_minus_kf_fe_n": self._felt.rms()},
            "differentiator": {
                "master_vel_rmse_mps": self._vel_m.rms(),
                "slave_vel_rmse_mps": self._vel_s.rms(),
            },
            "sliding": {
                "iq_rms": [s.rms() for s in self._iq],
                "iq_rms_settled": [s.rms() for s in self._iq_settled],
                "omega_rms": [s.rms() for s in self._omega],
            },
            "chatter": self._chatter_result(),
            "safety": {role: safety.result() for role, safety in self._safety.items()},
        }
        if self._impedance is not None:
            out["impedance"] = {
                "x_tilde_minus_model_rms_m": [s.rms() for s in self._impedance.deviation],
                "definition": "per axis RMS of x~ minus the solution of (16) driven by the "
                f"logged F_e, from t = {self.settle_s:g} s",
            }
        return out


def _squared_norms(rows: np.ndarray) -> np.ndarray:
    """Squared Euclidean norm of each row (rows: (N, 3))."""
    return np.sum(np.square(rows), axis=1)


def compute_metrics(
    master: dict[str, np.ndarray], slave: dict[str, np.ndarray], **options: Any
) -> dict[str, Any]:
    """Metrics blocks: tracking, contact, transparency, differentiator, sliding, chatter, safety.

    ``options`` are :class:`RunMetrics`'s: ``force_scale`` and ``plane_z_m`` (required),
    ``settle_s`` (1.0), ``transient_s`` (0.5), ``period_s`` (None: from ``t``) and
    ``impedance`` (None, or (Ms, Bs, Ks)).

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

    None marks an empty set; NaN never appears. The tables are fed once to a
    :class:`RunMetrics`, which computes the same from chunks.
    """
    metrics = RunMetrics(**options)
    metrics.add_master(master)
    metrics.add_slave(slave)
    return metrics.result()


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
    metrics = RunMetrics(force_scale=args.force_scale, plane_z_m=args.plane_z)
    try:  # a chunk at a time: a run of any length
        for name, add, needed in (
            ("master.parquet", metrics.add_master, MASTER_COLUMNS),
            ("slave.parquet", metrics.add_slave, SLAVE_COLUMNS),
        ):
            for chunk in iter_log(args.run_dir, name, required=needed):
                add(chunk)
    except TeleopError as exc:
        print(f"error: {exc}")
        return 2
    print(json.dumps(metrics.result(), indent=2, allow_nan=False))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
