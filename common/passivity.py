"""Passivity analysis of the delayed two-port, the paper's eq. (34)-(37), per Cartesian axis.

The channel with both impedance-controlled stations is the two-port

    [F_h, xd_s]^T = H(s) [xd_m, -F_e]^T,

    h11 = Mm s + Bm + Km / s          (master impedance, eq. 12)
    h12 = -kf e^{-Td s}               (force fed back to the master)
    h21 =  kp e^{-Td s}               (position sent to the slave)
    h22 = s / (Ms s^2 + Bs s + Ks)    (slave impedance, eq. 16)

and, by Theorem 2, it is passive iff H is positive real. Condition (c), the Hermitian part
being non-negative, gives on s = j w the paper's (34) Bm > 0, (35) Re h22 >= 0 and (36)

    4 Bm Bs w^2 / ((Ks - Ms w^2)^2 + (Bs w)^2) - kf^2 - kp^2 + 2 kf kp cos(2 Td w) >= 0,

which the paper replaces by the delay-free bound (37), lhs >= (kf + kp)^2 for all w >= 0.
This module evaluates each condition exactly as printed, and also evaluates condition (c)
directly from H, so the two can be compared.

What the mathematics gives (checked by ``tests/test_passivity.py``):

* (36) is the exact on-axis form of 4 Re h11 Re h22 >= |h12 + conj(h21)|^2. On s = j w the
  stiffness term Km / s = -j Km / w is purely imaginary, so Re h11 = Bm exactly and Km
  drops out; Mm drops out likewise. Off the axis, in the open right half-plane that
  Theorem 2 actually quantifies over, Re h11 = Bm + sigma (Mm + Km / |s|^2) >= Bm and
  |e^{-Td s}| = e^{-Td sigma} < 1, so the on-axis test is the binding one. The sign of
  h12 matters: with h12 = -kf e^{-Td s} (input -F_e), |h12 + conj h21|^2 =
  kf^2 + kp^2 - 2 kf kp cos(2 Td w), which is what (36) uses; at Td = 0 it is (kf - kp)^2.
* (37) is written "only if", but it is the *sufficient*, delay-independent bound (the
  worst case cos = -1); the necessary and sufficient condition for a given Td is (36).
* (37) "for all w >= 0" cannot hold for any gains with kf + kp > 0: its left side is 0 at
  w = 0 (for Ks > 0) and tends to 0 as w -> infinity. Its supremum is 4 Bm / Bs, reached at
  w* = sqrt(Ks / Ms) (divide numerator and denominator by w^2: the denominator
  (Ks / w - Ms w)^2 + Bs^2 is smallest, Bs^2, where Ks / w = Ms w). So
  :attr:`AxisPassivity.holds` (all w of the grid) is always false on a wide grid, while
  :attr:`AxisPassivity.peak_holds` (max_lhs >= required) says whether the peak even
  clears the bound.
* For any Td > 0 and kf, kp > 0, (36) fails at high frequency (lhs -> 0 while
  kf^2 + kp^2 - 2 kf kp cos(2 Td w) reaches (kf + kp)^2 every pi / Td rad/s): this
  two-port is never passive under a constant delay, whatever Bm.
* With the paper's gains (Bm = 1, Bs = 500/150/180, kf = 1, kp = 2.7) the peak of lhs is
  0.008/0.027/0.022 against (kf + kp)^2 = 13.69 and even against (kf - kp)^2 = 2.89, so
  (36) holds at no frequency, with or without delay: the design is not passive by the
  paper's own criterion.

Delay: h21 carries the master-to-slave delay T1 and h12 the slave-to-master delay T2.
Then |h12 + conj h21|^2 = kf^2 + kp^2 - 2 kf kp cos((T1 + T2) w), so (36) with Td the
*mean* (T1 + T2) / 2 is exact on the axis; :func:`analyse` uses that mean.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from common.config import LinkConfig, ScenarioConfig

AXES = ("x", "y", "z")

# Default grid: log-spaced over seven decades; with a delay, a linear grid fine enough to
# resolve cos(2 Td w) (16 points per period pi / Td) is merged in, capped in size.
_OMEGA_MIN_RAD_S = 1e-3
_OMEGA_MAX_RAD_S = 1e4
_LOG_POINTS = 6001
_POINTS_PER_DELAY_PERIOD = 16
_MAX_LINEAR_POINTS = 200_000
_BISECTION_STEPS = 80


# --------------------------------------------------------------------------- closed forms


def hybrid_matrix_s(
    s: np.ndarray, p: AxisParameters, td_s: float, td_s2m_s: float | None = None
) -> np.ndarray:
    """Hybrid matrix H(s) of one axis with parameters ``p`` at complex frequencies ``s``,
    shape (n, 2, 2).

    The paper's unnumbered Y_x(s) = H_x(s) U_x(s) between (33) and (34), from (12) and (16).

    ``td_s`` delays h21 (master to slave); ``td_s2m_s`` delays h12 (slave to master) and
    defaults to ``td_s``, the paper's symmetric case.
    """
    s = np.atleast_1d(np.asarray(s, dtype=complex))
    t_back = td_s if td_s2m_s is None else td_s2m_s
    h = np.empty(s.shape + (2, 2), dtype=complex)
    with np.errstate(divide="ignore", invalid="ignore"):
        h[..., 0, 0] = p.mm_kg * s + p.bm_n_s_per_m + p.km_n_per_m / s
        h[..., 0, 1] = -p.kf * np.exp(-t_back * s)
        h[..., 1, 0] = p.kp * np.exp(-td_s * s)
        h[..., 1, 1] = s / (p.ms_kg * s**2 + p.bs_n_s_per_m * s + p.ks_n_per_m)
    return h


def hybrid_matrix(
    omega_rad_s: np.ndarray, p: AxisParameters, td_s: float, td_s2m_s: float | None = None
) -> np.ndarray:
    """Hybrid matrix of one axis on the imaginary axis, s = j omega, shape (n, 2, 2)."""
    omega = np.atleast_1d(np.asarray(omega_rad_s, dtype=float))
    return hybrid_matrix_s(1j * omega, p, td_s, td_s2m_s)


def hermitian_minors(h: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Principal-minor terms of condition (c) from H: Re h11, Re h22 and the 2x2 margin.

    The unnumbered minors of the Definition, whose on-axis forms are (34)-(36).

    The margin is 4 Re h11 Re h22 - |h12 + conj(h21)|^2 (>= 0 where the Hermitian part
    (H + H^*) / 2 is non-negative definite, given Re h11, Re h22 >= 0).
    """
    re11 = h[..., 0, 0].real
    re22 = h[..., 1, 1].real
    off = h[..., 0, 1] + np.conj(h[..., 1, 0])
    return re11, re22, 4.0 * re11 * re22 - np.abs(off) ** 2


def condition_35(
    omega_rad_s: np.ndarray, ms_kg: float, bs_n_s_per_m: float, ks_n_per_m: float
) -> np.ndarray:
    """Left side of eq. (35), Bs w^2 / ((Ks - Ms w^2)^2 + (Bs w)^2) = Re h22(j w); holds >= 0."""
    w = np.asarray(omega_rad_s, dtype=float)
    return bs_n_s_per_m * w**2 / ((ks_n_per_m - ms_kg * w**2) ** 2 + (bs_n_s_per_m * w) ** 2)


def lhs_37(
    omega_rad_s: np.ndarray,
    bm_n_s_per_m: float,
    ms_kg: float,
    bs_n_s_per_m: float,
    ks_n_per_m: float,
) -> np.ndarray:
    """Left side of eq. (37), first term of (36): 4 Bm Bs w^2 / ((Ks - Ms w^2)^2 + (Bs w)^2)."""
    return 4.0 * bm_n_s_per_m * condition_35(omega_rad_s, ms_kg, bs_n_s_per_m, ks_n_per_m)


def required_37(kf: float, kp: float) -> float:
    """Right side of eq. (37), (kf + kp)^2."""
    return (kf + kp) ** 2


def peak_37(
    bm_n_s_per_m: float, ms_kg: float, bs_n_s_per_m: float, ks_n_per_m: float
) -> tuple[float, float]:
    """Supremum of :func:`lhs_37` over w >= 0 and where it is reached: (4 Bm / Bs, sqrt(Ks / Ms)).

    lhs = 4 Bm Bs / ((Ks / w - Ms w)^2 + Bs^2), largest where Ks / w = Ms w. With Ks = 0
    the supremum is approached as w -> 0 and the returned location is 0.
    """
    return 4.0 * bm_n_s_per_m / bs_n_s_per_m, math.sqrt(ks_n_per_m / ms_kg)


def condition_36(
    omega_rad_s: np.ndarray,
    bm_n_s_per_m: float,
    ms_kg: float,
    bs_n_s_per_m: float,
    ks_n_per_m: float,
    kf: float,
    kp: float,
    td_s: float,
) -> np.ndarray:
    """Left side of eq. (36) as printed: lhs_37 - kf^2 - kp^2 + 2 kf kp cos(2 Td w); holds >= 0."""
    w = np.asarray(omega_rad_s, dtype=float)
    return (
        lhs_37(w, bm_n_s_per_m, ms_kg, bs_n_s_per_m, ks_n_per_m)
        - kf**2
        - kp**2
        + 2.0 * kf * kp * np.cos(2.0 * td_s * w)
    )


# --------------------------------------------------------------------------- per axis


@dataclass(frozen=True)
class AxisParameters:
    """The impedance and scaling parameters of one Cartesian axis, SI units."""

    mm_kg: float
    bm_n_s_per_m: float
    km_n_per_m: float
    ms_kg: float
    bs_n_s_per_m: float
    ks_n_per_m: float
    kf: float
    kp: float


@dataclass(frozen=True)
class AxisPassivity:
    """Conditions (34)-(37) of one axis over a frequency grid, and the direct check of (c).

    ``holds`` is (37) as printed, "for all w": true only if lhs >= (kf + kp)^2 at every
    grid frequency. ``peak_holds`` is the weaker max_lhs >= required. ``max_lhs`` and
    ``argmax_rad_s`` are the closed-form supremum 4 Bm / Bs at sqrt(Ks / Ms);
    ``grid_max_lhs`` is the largest value actually sampled. ``band_rad_s`` lists the
    [lo, hi] intervals where (36) holds for ``td_s``; ``direct_band_rad_s`` the same for
    4 Re h11 Re h22 - |h12 + conj h21|^2 >= 0 computed from H; ``max_abs_difference`` is
    the largest gap between the two left sides on the grid.
    """

    axis: str
    bm_positive: bool
    cond35_holds: bool
    max_lhs: float
    argmax_rad_s: float
    required: float
    holds: bool
    band_rad_s: list[list[float]]
    margin: float
    peak_holds: bool = False
    grid_max_lhs: float = 0.0
    min_lhs: float = 0.0
    td_s: float = 0.0
    direct_band_rad_s: list[list[float]] = field(default_factory=list)
    max_abs_difference: float = 0.0
    omega_rad_s: np.ndarray = field(default_factory=lambda: np.empty(0), repr=False, compare=False)
    params: AxisParameters | None = field(default=None, repr=False)


def axis_parameters(config: ScenarioConfig, index: int) -> AxisParameters:
    """Parameters of axis ``index`` (0, 1, 2 for x, y, z) from a scenario."""
    m, s = config.master, config.slave
    return AxisParameters(
        mm_kg=m.mass_kg[index],
        bm_n_s_per_m=m.damping_n_s_per_m[index],
        km_n_per_m=m.stiffness_n_per_m[index],
        ms_kg=s.mass_kg[index],
        bs_n_s_per_m=s.damping_n_s_per_m[index],
        ks_n_per_m=s.stiffness_n_per_m[index],
        kf=m.force_scale,
        kp=s.position_scale,
    )


def link_delay_s(link: LinkConfig) -> float:
    """Constant delay the LTI analysis uses for one direction of the channel.

    ``constant``: ``delay_s``. ``unknown``: the midpoint of ``range_s`` (the drawn value is
    the channel's secret). ``varying``: the mean, ``delay_s + jitter_s / 2``; a
    time-varying delay is outside what (36) covers, so read that result as indicative.
    """
    if link.model == "unknown":
        return 0.5 * (link.range_s[0] + link.range_s[1])
    if link.model == "varying":
        return link.delay_s + 0.5 * link.jitter_s
    return link.delay_s


def scenario_delay_s(config: ScenarioConfig) -> float:
    """Td of eq. (36): the m2s delay, or the mean of m2s and s2m when they differ.

    The paper assumes a symmetric delay. The mean is not an approximation on s = j w:
    with T1 on h21 and T2 on h12 the cross term is 2 kf kp cos((T1 + T2) w).
    """
    t_m2s = link_delay_s(config.channel.m2s)
    t_s2m = link_delay_s(config.channel.s2m)
    return t_m2s if t_m2s == t_s2m else 0.5 * (t_m2s + t_s2m)


def default_grid(td_s: float = 0.0) -> np.ndarray:
    """Logspace 1e-3..1e4 rad/s, merged with a linear grid resolving cos(2 Td w) if Td > 0."""
    omega = np.logspace(math.log10(_OMEGA_MIN_RAD_S), math.log10(_OMEGA_MAX_RAD_S), _LOG_POINTS)
    if td_s > 0:
        step = math.pi / td_s / _POINTS_PER_DELAY_PERIOD
        n = min(int(_OMEGA_MAX_RAD_S / step) + 1, _MAX_LINEAR_POINTS)
        linear = np.linspace(_OMEGA_MIN_RAD_S, _OMEGA_MAX_RAD_S, n)
        omega = np.union1d(omega, linear)
    return omega


def bands(omega_rad_s: np.ndarray, func: Callable[[np.ndarray], np.ndarray]) -> list[list[float]]:
    """Intervals [lo, hi] of the grid where ``func >= 0``, edges refined by bisection.

    An interval touching an end of the grid keeps that grid end as its edge. A sign change
    faster than the grid spacing is not seen.
    """
    omega = np.asarray(omega_rad_s, dtype=float)
    ok = func(omega) >= 0.0
    if not ok.any():
        return []
    padded = np.concatenate(([False], ok, [False])).astype(np.int8)
    change = np.diff(padded)
    starts = np.flatnonzero(change == 1)  # first index that holds
    ends = np.flatnonzero(change == -1) - 1  # last index that holds
    lo = omega[starts].copy()
    hi = omega[ends].copy()
    rise = starts > 0
    if rise.any():
        lo[rise] = _bisect(func, omega[starts[rise] - 1], omega[starts[rise]])
    fall = ends < omega.size - 1
    if fall.any():
        hi[fall] = _bisect(func, omega[ends[fall] + 1], omega[ends[fall]])
    return [[float(a), float(b)] for a, b in zip(lo, hi, strict=True)]


def _bisect(
    func: Callable[[np.ndarray], np.ndarray], bad: np.ndarray, good: np.ndarray
) -> np.ndarray:
    """Vectorised bisection between points where ``func < 0`` (bad) and ``>= 0`` (good)."""
    bad, good = bad.astype(float).copy(), good.astype(float).copy()
    for _ in range(_BISECTION_STEPS):
        mid = 0.5 * (bad + good)
        holds = func(mid) >= 0.0
        good = np.where(holds, mid, good)
        bad = np.where(holds, bad, mid)
    return good


def analyse_axis(
    axis: str, p: AxisParameters, omega_rad_s: np.ndarray, td_s: float
) -> AxisPassivity:
    """Evaluate (34)-(37) and the direct condition (c) for one axis over ``omega_rad_s``."""
    omega = np.asarray(omega_rad_s, dtype=float)
    lhs = lhs_37(omega, p.bm_n_s_per_m, p.ms_kg, p.bs_n_s_per_m, p.ks_n_per_m)
    required = required_37(p.kf, p.kp)
    peak, at = peak_37(p.bm_n_s_per_m, p.ms_kg, p.bs_n_s_per_m, p.ks_n_per_m)

    def printed(w: np.ndarray) -> np.ndarray:
        return condition_36(
            w, p.bm_n_s_per_m, p.ms_kg, p.bs_n_s_per_m, p.ks_n_per_m, p.kf, p.kp, td_s
        )

    def direct(w: np.ndarray) -> np.ndarray:
        return hermitian_minors(hybrid_matrix(w, p, td_s))[2]

    return AxisPassivity(
        axis=axis,
        bm_positive=p.bm_n_s_per_m > 0,  # eq. (34)
        # eq. (35)
        cond35_holds=bool(np.all(condition_35(omega, p.ms_kg, p.bs_n_s_per_m, p.ks_n_per_m) >= 0)),
        max_lhs=peak,
        argmax_rad_s=at,
        required=required,
        holds=bool(np.all(lhs >= required)),  # eq. (37) as printed, for all grid w
        band_rad_s=bands(omega, printed),  # eq. (36)
        margin=peak - required,
        peak_holds=peak >= required,
        grid_max_lhs=float(lhs.max()),
        min_lhs=float(lhs.min()),
        td_s=td_s,
        direct_band_rad_s=bands(omega, direct),
        max_abs_difference=float(np.max(np.abs(printed(omega) - direct(omega)))),
        omega_rad_s=omega,
        params=p,
    )


def analyse(config: ScenarioConfig, omega_rad_s: np.ndarray | None = None) -> list[AxisPassivity]:
    """Conditions (34)-(37) for axes x, y, z of a scenario, Td from :func:`scenario_delay_s`.

    Without ``omega_rad_s`` the grid is :func:`default_grid` for that Td.
    """
    td = scenario_delay_s(config)
    omega = default_grid(td) if omega_rad_s is None else np.asarray(omega_rad_s, dtype=float)
    return [analyse_axis(a, axis_parameters(config, i), omega, td) for i, a in enumerate(AXES)]


# --------------------------------------------------------------------------- output


def to_json(results: Sequence[AxisPassivity]) -> dict[str, dict[str, object]]:
    """Plain dict per axis: max_lhs, required, holds, band_rad_s, argmax_rad_s, margin, extras."""
    return {
        r.axis: {
            "max_lhs": float(r.max_lhs),
            "required": float(r.required),
            "holds": bool(r.holds),
            "band_rad_s": [[float(a), float(b)] for a, b in r.band_rad_s],
            "argmax_rad_s": float(r.argmax_rad_s),
            "margin": float(r.margin),
            "peak_holds": bool(r.peak_holds),
            "td_s": float(r.td_s),
            "direct_band_rad_s": [[float(a), float(b)] for a, b in r.direct_band_rad_s],
        }
        for r in results
    }


def _format_bands(intervals: list[list[float]], limit: int = 3) -> str:
    if not intervals:
        return "none"
    shown = ", ".join(f"[{a:.4g}, {b:.4g}]" for a, b in intervals[:limit])
    more = len(intervals) - limit
    return shown + (f" (+{more} more)" if more > 0 else "")


def format_table(results: Sequence[AxisPassivity]) -> str:
    """Fixed-width table: axis, max lhs of (37), where, required, holds, margin, (36) band."""
    header = (
        f"{'axis':<4} {'max lhs(37)':>12} {'at rad/s':>10} {'required':>10} "
        f"{'holds(37)':>9} {'margin':>12}  band where (36) holds [rad/s]"
    )
    lines = [header, "-" * len(header)]
    for r in results:
        lines.append(
            f"{r.axis:<4} {r.max_lhs:>12.5g} {r.argmax_rad_s:>10.4g} {r.required:>10.5g} "
            f"{'yes' if r.holds else 'no':>9} {r.margin:>12.5g}  {_format_bands(r.band_rad_s)}"
        )
    if results:
        lines.append(f"Td = {results[0].td_s:g} s; holds(37) means for every grid frequency.")
    return "\n".join(lines)


def plot(results: Sequence[AxisPassivity], config: ScenarioConfig, path: str | Path) -> Path:
    """Write a PNG: per axis, lhs of (37), the level (kf + kp)^2 and the (36) left side."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(
        len(results), 1, figsize=(8, 2.8 * len(results)), sharex=True, squeeze=False
    )
    for ax, r in zip(axes[:, 0], results, strict=True):
        p = r.params if r.params is not None else axis_parameters(config, AXES.index(r.axis))
        w = r.omega_rad_s if r.omega_rad_s.size else default_grid(r.td_s)
        lhs = lhs_37(w, p.bm_n_s_per_m, p.ms_kg, p.bs_n_s_per_m, p.ks_n_per_m)
        c36 = condition_36(
            w, p.bm_n_s_per_m, p.ms_kg, p.bs_n_s_per_m, p.ks_n_per_m, p.kf, p.kp, r.td_s
        )
        ax.plot(w, lhs, label="lhs of (37)", color="C0")
        ax.axhline(r.required, color="C3", ls="--", label=f"(kf+kp)$^2$ = {r.required:.4g}")
        ax.plot([r.argmax_rad_s], [r.max_lhs], "o", color="C0", ms=4)
        ax.set_xscale("log")
        ax.set_yscale("log")
        top = max(r.max_lhs, r.required)
        ax.set_ylim(1e-6 * top, 10.0 * top)
        ax.set_ylabel(f"{r.axis}: lhs (37) [-]")
        ax.grid(True, which="both", alpha=0.3)
        right = ax.twinx()
        right.plot(w, c36, color="C2", lw=0.6, label=f"left side of (36), Td = {r.td_s:g} s")
        right.axhline(0.0, color="C2", lw=0.5, ls=":")
        right.set_ylabel("(36) left side [-]", color="C2")
        for lo, hi in r.band_rad_s:
            ax.axvspan(lo, hi, color="C2", alpha=0.15)
        handles = ax.get_legend_handles_labels()
        more = right.get_legend_handles_labels()
        ax.legend(handles[0] + more[0], handles[1] + more[1], loc="lower left", fontsize=7)
    axes[-1, 0].set_xlabel("frequency omega [rad/s]")
    fig.suptitle(f"Passivity conditions (36)-(37), scenario '{config.name}'")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
