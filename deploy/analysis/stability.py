"""What a run did: stable, oscillating, diverging, or held by the safety layer.

A verdict from the logged station tables of one run, the same for every scheme
(:func:`classify`); the criteria, their thresholds and their sources are in
docs/SCHEMES.md ("How a run is judged"). In order of precedence:

1. **diverging** when a logged state is not finite;
2. **held** when the safety layer stopped the run: a FAULT on either station (its own
   state unusable), or a HOLD entered after the first engagement with samples rejected
   just before it (``rx_invalid`` grew in the ``peer_timeout_periods`` ticks before),
   named by the rule that rejected them (:func:`hold_rule`). A HOLD on lost samples
   alone is the channel's doing, not the scheme's, and is not a verdict;
3. **diverging** when a bound no task comes near was crossed (``bounds``: tracking
   error, |F_e|, |F_h|, slave speed) or the run was stopped early for it;
4. **oscillating** when a signal at a terminal keeps a regular oscillation to the end
   of the run (a limit cycle), with its amplitude and frequency; **diverging** when
   that oscillation keeps growing;
5. **stable** otherwise: the run converged, or stayed bounded with no sustained
   oscillation.

**Oscillation** (:func:`oscillation`). The signals are the forces at the two terminals
(F_e, F_h: a transparent teleoperator renders no oscillation the operator does not
make) and the slave's error against its own reference (x_s - x_ref), each axis alone.
A signal is averaged over blocks of :data:`BLOCK_S`, its slow part (the task's own
motion and its steps: contact made and broken) is taken out by a moving median over
:data:`TREND_WINDOW_S`, which keeps steps and removes oscillations faster than the
window. The rest has *events*: excursions past the signal's amplitude threshold (half
of it marks where an event begins and ends), as in Hägglund's (1995) detector, which
counts the half-cycles of the control error whose size exceeds an acceptable
amplitude. An oscillation is at least :data:`MIN_CYCLES` events of one sign whose
intervals are regular, their standard deviation at most a third of their mean (the
regularity test of Thornhill, Huang and Zhang 2003, r = T / (3 sigma_T) > 1), the last
one within two periods of the end and the last third of them no smaller than the third
before by :data:`GROWTH_RATIO` (sustained: a transient that decays has converged).
Its frequency is 1 / mean interval and its amplitude the median excursion. It grows
when the median of its last third of excursions exceeds :data:`GROWTH_RATIO` times
that of the third before, and a log-linear fit of all of them grows as much.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from common.config import ScenarioConfig
from common.safety import Mode
from common.telemetry import vector_columns

BLOCK_S = 0.01
"""Signals are block-averaged to 100 Hz before the oscillation test (up to 50 Hz)."""
TREND_WINDOW_S = 6.0
"""The moving median that takes the task's own motion out of a signal."""
OSCILLATION_FORCE_N = 0.5
"""Smallest force excursion counted (a fifth of the paper task's 2.5 N press)."""
OSCILLATION_POSITION_M = 0.001
"""Smallest excursion of x_s - x_ref counted (1 mm at the slave)."""
MIN_CYCLES = 3
"""Fewest regular excursions of one sign that make an oscillation."""
REGULARITY = 1.0 / 3.0
"""Largest std / mean of the intervals of an oscillation (Thornhill et al.'s r > 1)."""
GROWTH_RATIO = 1.5
"""An oscillation whose last third of excursions is this much larger grows."""
INTENT_RATIO = 2.0
"""A motion oscillation counts when the master moves this much more than meant at it."""
SIGNALS = (("f_e", "N"), ("f_h", "N"), ("x_err", "m"))
"""The terminal signals tested, with their units (module docstring)."""

_FAULT, _HOLD, _ENGAGED = int(Mode.FAULT), int(Mode.HOLD), int(Mode.ENGAGED)
KINDS = ("stable", "oscillating", "diverging", "held")


@dataclass(frozen=True)
class Oscillation:
    """A sustained oscillation of one signal."""

    signal: str  # e.g. "f_e_z"
    amplitude: float  # median excursion from the signal's slow part, in its unit
    unit: str
    frequency_hz: float
    cycles: int
    growing: bool

    def describe(self) -> str:
        """E.g. ``f_e_z 8.4 N at 0.21 Hz (5 cycles)``."""
        amp = f"{self.amplitude * 1e3:.3g} mm" if self.unit == "m" else f"{self.amplitude:.3g} N"
        grows = ", growing" if self.growing else ""
        return f"{self.signal} {amp} at {self.frequency_hz:.3g} Hz ({self.cycles} cycles{grows})"


@dataclass(frozen=True)
class Verdict:
    """What a run did (module docstring)."""

    kind: str  # one of KINDS
    reason: str  # "" when stable
    oscillation: Oscillation | None = None

    @property
    def stable(self) -> bool:
        """Whether the kind is ``stable``."""
        return self.kind == "stable"


# --------------------------------------------------------------------------- oscillation


def blocks(t_s: np.ndarray, y: np.ndarray, block_s: float = BLOCK_S) -> tuple[np.ndarray, ...]:
    """``(t, y)`` averaged over consecutive blocks of ``block_s`` (whole blocks only)."""
    t_s, y = np.asarray(t_s, dtype=float), np.asarray(y, dtype=float)
    if len(t_s) < 2:
        return t_s, y
    step = max(1, round(block_s / float(np.median(np.diff(t_s)))))
    n = len(y) // step * step
    return t_s[:n].reshape(-1, step).mean(axis=1), y[:n].reshape(-1, step).mean(axis=1)


def moving_median(y: np.ndarray, window: int) -> np.ndarray:
    """The median of each sample's centred window of ``window`` samples (edges held)."""
    half = max(1, window // 2)
    padded = np.pad(np.asarray(y, dtype=float), half, mode="edge")
    view = np.lib.stride_tricks.sliding_window_view(padded, 2 * half + 1)
    return np.median(view, axis=1)[: len(y)]


def excursions(r: np.ndarray, threshold: float) -> list[tuple[int, float]]:
    """``(index, signed peak)`` of each excursion of ``r`` past ``threshold``: a run of
    samples beyond ``threshold / 2`` of one sign whose peak passes ``threshold``."""
    out: list[tuple[int, float]] = []
    for sign in (1.0, -1.0):
        beyond = sign * r > threshold / 2.0
        edges = np.flatnonzero(np.diff(np.r_[0, beyond.astype(np.int8), 0]))
        for start, stop in zip(edges[::2], edges[1::2], strict=True):
            i = start + int(np.argmax(sign * r[start:stop]))
            if sign * r[i] >= threshold:
                out.append((i, float(r[i])))
    return sorted(out)


def _regular(times: np.ndarray) -> float | None:
    """The mean interval of event ``times`` when they are regular (module docstring)."""
    if len(times) < MIN_CYCLES:
        return None
    intervals = np.diff(times)
    mean = float(np.mean(intervals))
    if mean <= 0 or float(np.std(intervals)) > REGULARITY * mean:
        return None
    return mean


def fast_part(t_s: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(t, r)``: ``y`` block-averaged, less its moving median (module docstring)."""
    t, yb = blocks(t_s, y)
    return t, yb - moving_median(yb, round(TREND_WINDOW_S / BLOCK_S))


def less_lag(r: np.ndarray, rate: np.ndarray) -> np.ndarray:
    """``r`` less its least-squares multiple of ``rate``: a lag behind the reference
    (x_err = -tau xd_ref) is a soft law's tracking error, not an oscillation."""
    norm = float(np.dot(rate, rate))
    return r if norm == 0.0 else r - float(np.dot(r, rate)) / norm * rate


def oscillation(
    t: np.ndarray, r: np.ndarray, threshold: float, name: str, unit: str
) -> Oscillation | None:
    """The sustained oscillation in the fast part ``r`` of a signal (:func:`fast_part`),
    or None (module docstring)."""
    if len(t) < 4 or not np.all(np.isfinite(r)):
        return None
    events = excursions(r, threshold)
    best: Oscillation | None = None
    for sign in (1.0, -1.0):
        mine = [(i, p) for i, p in events if p * sign > 0]
        times = t[[i for i, _ in mine]]
        period = _regular(times)
        if period is None or times[-1] < t[-1] - 2.0 * period:
            continue
        peaks = np.abs([p for _, p in mine])
        if _shrinking(peaks):
            continue  # a ring that decays has converged
        found = Oscillation(
            name, float(np.median(peaks)), unit, 1.0 / period, len(mine), _growing(times, peaks)
        )
        if best is None or found.amplitude / threshold > best.amplitude / threshold:
            best = found
    return best


def _shrinking(peaks: np.ndarray) -> bool:
    """Whether excursions die out: the median of the last third of them below that of
    the third before by :data:`GROWTH_RATIO`."""
    k = max(1, len(peaks) // 3)
    return bool(GROWTH_RATIO * np.median(peaks[-k:]) < np.median(peaks[-2 * k : -k]))


def _growing(times: np.ndarray, peaks: np.ndarray) -> bool:
    """Whether excursions keep growing: the median of the last third of them
    :data:`GROWTH_RATIO` times that of the third before, and the log-linear fit over
    all of them as much over their span."""
    if len(peaks) < 4:
        return False
    k = max(1, len(peaks) // 3)
    if not np.median(peaks[-k:]) > GROWTH_RATIO * np.median(peaks[-2 * k : -k]):
        return False
    slope = np.polyfit(times, np.log(peaks), 1)[0]
    return bool(slope * (times[-1] - times[0]) > math.log(GROWTH_RATIO))


def _column(table: Mapping, name: str, axis: int) -> np.ndarray:
    return np.asarray(table[vector_columns(name)[axis]], dtype=float)


def _fast_signal(master: Mapping, slave: Mapping, name: str, axis: int) -> tuple[np.ndarray, ...]:
    """``(t, r)``: the fast part of one terminal signal (module docstring)."""
    if name == "f_e":
        return fast_part(np.asarray(slave["t"], dtype=float), _column(slave, "f_e", axis))
    if name == "f_h":
        t_m = np.asarray(master["t"], dtype=float)
        t, r = fast_part(t_m, _column(master, "f_h", axis))
        _, rate = fast_part(t_m, _column(master, "xd_true_m", axis))
        return t, less_lag(r, rate)
    t_s = np.asarray(slave["t"], dtype=float)
    t, r = fast_part(t_s, _column(slave, "x_s", axis) - _column(slave, "x_ref", axis))
    _, rate = fast_part(t_s, _column(slave, "xd_ref", axis))
    return t, less_lag(r, rate)


def amplitude_at(t: np.ndarray, r: np.ndarray, frequency_hz: float) -> float:
    """The amplitude of the sinusoid of ``frequency_hz`` in ``r`` (one DFT bin)."""
    phase = np.exp(-2j * np.pi * frequency_hz * t)
    return float(2.0 * abs(np.mean(r * phase)))


def self_excited(master: Mapping, osc: Oscillation, axis: int) -> bool:
    """Whether the master moves at ``osc``'s frequency far more than the operator means to.

    The operator's intended path (``x_d``, the hand's own reference) is the one input
    of the loop: a force or error that follows it at the task's own rhythm (a soft law's
    drag or lag along a circle) is the task, not a limit cycle.
    """
    t_m = np.asarray(master["t"], dtype=float)
    t, moved = fast_part(t_m, _column(master, "x_m", axis))
    _, meant = fast_part(t_m, _column(master, "x_d", axis))
    f = osc.frequency_hz
    return amplitude_at(t, moved, f) > INTENT_RATIO * amplitude_at(t, meant, f)


def strongest_oscillation(master: Mapping, slave: Mapping) -> Oscillation | None:
    """The sustained oscillation of the terminal signals furthest past its threshold."""
    best: Oscillation | None = None
    for name, unit in SIGNALS:
        threshold = OSCILLATION_POSITION_M if unit == "m" else OSCILLATION_FORCE_N
        for axis in range(3):
            t, r = _fast_signal(master, slave, name, axis)
            found = oscillation(t, r, threshold, f"{name}_{'xyz'[axis]}", unit)
            if found is not None and name != "f_e" and not self_excited(master, found, axis):
                found = None
            if found is not None and (
                best is None or found.amplitude / threshold > best.amplitude / _threshold(best)
            ):
                best = found
    return best


def _threshold(osc: Oscillation) -> float:
    return OSCILLATION_POSITION_M if osc.unit == "m" else OSCILLATION_FORCE_N


# --------------------------------------------------------------------------- the safety layer


def _hold_entries(table: Mapping[str, np.ndarray], window: int) -> list[int]:
    """The ticks a HOLD began after the first engagement with samples rejected just before."""
    mode = np.asarray(table["mode"], dtype=float)
    invalid = np.asarray(table["rx_invalid"], dtype=float)
    engaged = np.flatnonzero(mode == _ENGAGED)
    if not len(engaged):
        return []
    enters = np.flatnonzero((mode[1:] == _HOLD) & (mode[:-1] != _HOLD)) + 1
    return [int(i) for i in enters[enters > engaged[0]] if invalid[i] > invalid[max(0, i - window)]]


def _norm_rows(table: Mapping[str, np.ndarray], name: str, rows: np.ndarray) -> np.ndarray:
    cols = vector_columns(name)
    return np.sqrt(sum(np.asarray(table[c], dtype=float)[rows] ** 2 for c in cols))


def hold_rule(master: Mapping, slave: Mapping, config: ScenarioConfig, tick: int) -> str:
    """Which of the slave's checks the master samples rejected before the HOLD at ``tick``.

    The samples after the last good one (``rx_seq``), up to the station's timeout, are
    checked again against ``safety``: reference velocity, acceleration and speed of a
    step; a sample that passes all three was out of the arm's reach.
    """
    s, k_p = config.safety, config.slave.position_scale
    n = len(master["t"])
    seq = np.asarray(slave["rx_seq"], dtype=float)
    last = int(seq[tick]) if np.isfinite(seq[tick]) and seq[tick] >= 0 else 0
    rows = np.arange(last + 1, min(n, last + 1 + s.peer_timeout_periods))
    if not len(rows):
        return "rejected master samples"
    rules = []
    if np.any(k_p * _norm_rows(master, "xd_hat_m", rows) > s.max_reference_velocity_m_per_s):
        rules.append("reference velocity > max_reference_velocity_m_per_s")
    if np.any(k_p * _norm_rows(master, "xdd_hat_m", rows) > s.max_reference_acceleration_m_per_s2):
        rules.append("reference acceleration > max_reference_acceleration_m_per_s2")
    x = np.stack([np.asarray(master[c], dtype=float) for c in vector_columns("x_m")], axis=1)
    step = k_p * np.linalg.norm(x[rows] - x[last], axis=1) / ((rows - last) * config.period_s)
    if np.any(step > s.max_reference_speed_m_per_s):
        rules.append("reference step > max_reference_speed_m_per_s")
    return "; ".join(rules) if rules else "reference out of the arm's reach"


def held(master: Mapping, slave: Mapping, config: ScenarioConfig) -> str:
    """Why the safety layer stopped the run, ``""`` when it did not (module docstring)."""
    for side, table in (("master", master), ("slave", slave)):
        mode = np.asarray(table["mode"], dtype=float)
        if np.any(mode == _FAULT):
            t = float(np.asarray(table["t"])[np.argmax(mode == _FAULT)])
            return f"{side} FAULT at {t:.3g} s (its own state unusable)"
    window = config.safety.peer_timeout_periods
    entries = _hold_entries(slave, window)
    if entries:
        t = float(np.asarray(slave["t"])[entries[0]])
        return f"slave HOLD at {t:.3g} s: {hold_rule(master, slave, config, entries[0])}"
    entries = _hold_entries(master, window)
    if entries:
        t = float(np.asarray(master["t"])[entries[0]])
        return f"master HOLD at {t:.3g} s: slave force > max_force_n"
    return ""


# --------------------------------------------------------------------------- the verdict


def classify(
    master: Mapping[str, np.ndarray],
    slave: Mapping[str, np.ndarray],
    config: ScenarioConfig,
    bounds: list[str],
    *,
    finite: bool = True,
) -> Verdict:
    """The verdict of one run (module docstring).

    ``bounds``: the divergence bounds the run crossed, as text (``stopped early``
    among them when it was); ``finite``: every logged state is finite.
    """
    if not finite:
        return Verdict("diverging", "non-finite state")
    why = held(master, slave, config)
    if why:
        return Verdict("held", why)
    if bounds:
        return Verdict("diverging", "; ".join(bounds))
    osc = strongest_oscillation(master, slave)
    if osc is None:
        return Verdict("stable", "")
    kind = "diverging" if osc.growing else "oscillating"
    return Verdict(kind, osc.describe(), osc)


def finite_or_nan(value: float | None) -> float | None:
    """``value`` where finite, else None (a table cell)."""
    return value if value is not None and math.isfinite(value) else None
