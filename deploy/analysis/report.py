"""The paper's figures (Figs. 5-12) and a few diagnostic ones, drawn from a run directory.

Post-processing only, with matplotlib's Agg canvas (no pyplot, no display, no global
state): call :func:`make_figures` after a run, never from inside the loop. Long traces
are thinned to the first, min, max and last sample of each pixel column before drawing
(so chatter envelopes and spikes survive), and two forked processes draw where there
are two cores (:class:`FigureJob`).
"""

from __future__ import annotations

import gc
import math
import multiprocessing
import os
import signal
import tomllib
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from deploy.analysis.metrics import (
    MASTER_COLUMNS,
    SLAVE_COLUMNS,
    impedance_prediction,
    joints,
    stack,
    vec,
)
from deploy.run.parts import CHUNK_ROWS, LogSource
from deploy.run.tables import RunTableError, Table

MAX_POINTS = 20_000
"""Largest number of points drawn per line."""

DPI = 110

FIGURE_NAMES = (
    "paths_3d.png",
    "joint_tracking.png",
    "joint_error.png",
    "forces.png",
    "differentiator.png",
    "sliding.png",
    "torques.png",
    "cartesian_tracking.png",
    "delivery.png",
    "impedance.png",
)

REPORT_MASTER_COLUMNS: tuple[str, ...] = (
    *MASTER_COLUMNS,
    *vec("x_d"),
    *joints("tau_m"),
)
REPORT_SLAVE_COLUMNS: tuple[str, ...] = (
    *SLAVE_COLUMNS,
    *joints("q_s"),
    *joints("q_ref"),
)

AXIS_LABELS = ("x", "y", "z")


# --------------------------------------------------------------------------- run info


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, tomllib.TOMLDecodeError):
        return {}


def _get(data: dict[str, Any], dotted: str) -> Any:
    node: Any = data
    for key in dotted.split("."):
        if not isinstance(node, dict) or key not in node:
            return None
        node = node[key]
    return node


def _first(*values: Any) -> Any:
    return next((v for v in values if v is not None), None)


def _fmt_s(value: float) -> str:
    return f"{value:g}"


def _td_label(config: dict[str, Any]) -> str | None:
    """``"1 s"``; ``"0.5 s / 1 s"`` (m2s / s2m) when they differ; a range when unknown."""

    def link(name: str) -> str | None:
        model = _get(config, f"channel.{name}.model") or "constant"
        if model == "unknown":
            rng = _get(config, f"channel.{name}.range_s")
            if isinstance(rng, list) and len(rng) == 2:
                return f"U[{_fmt_s(rng[0])}, {_fmt_s(rng[1])}] s"
        delay = _get(config, f"channel.{name}.delay_s")
        if isinstance(delay, int | float):
            jitter = _get(config, f"channel.{name}.jitter_s")
            extra = f" + jitter {_fmt_s(jitter)}" if model == "varying" and jitter else ""
            return f"{_fmt_s(delay)}{extra} s"
        return None

    if not isinstance(config.get("channel"), dict):
        return None
    m2s, s2m = link("m2s") or "0 s", link("s2m") or "0 s"
    return m2s if m2s == s2m else f"{m2s} (m→s) / {s2m} (s→m)"


def run_info(run_dir: str | Path) -> dict[str, Any]:
    """Scenario name, T_d label, plane z_e, k_f, K_ez of a run, from its ``config.toml``.

    Missing entries are None; :func:`make_figures` falls back to its arguments and to
    what the tables show.
    """
    config = _read_toml(Path(run_dir) / "config.toml")
    return {
        "name": config.get("name"),
        "td": _td_label(config),
        "plane_z_m": _get(config, "environment.plane_z_m"),
        "force_scale": _get(config, "master.force_scale"),
        "stiffness_n_per_m": _get(config, "environment.stiffness_n_per_m"),
        "impedance": tuple(
            _get(config, f"slave.{k}")
            for k in ("mass_kg", "damping_n_s_per_m", "stiffness_n_per_m")
        ),
    }


def heading(run_dir: str | Path, title: str | None = None, info: dict | None = None) -> str:
    """The figures' heading: ``title`` if given, else "scenario, T_d = ..." of the run."""
    if title is not None:
        return title
    info = run_info(run_dir) if info is None else info
    name = info["name"] or Path(run_dir).name
    return f"{name}, $T_d$ = {info['td']}" if info["td"] else name


def infer_plane_z(slave: dict[str, np.ndarray]) -> float | None:
    """Plane height from contact samples: fit f_e_z = K (z_s - z_e), z_e = -intercept / K."""
    f = np.asarray(slave["f_e_z"], dtype=np.float64)
    z = np.asarray(slave["x_s_z"], dtype=np.float64)
    mask = (f != 0.0) & np.isfinite(f) & np.isfinite(z)
    if mask.sum() < 2 or np.ptp(z[mask]) <= 0:
        return None
    slope, intercept = np.polyfit(z[mask], f[mask], 1)
    if not slope > 0:
        return None
    z_e = -intercept / slope
    return float(z_e) if math.isfinite(z_e) else None


# --------------------------------------------------------------------------- decimation


def decimate(t: np.ndarray, y: np.ndarray, max_points: int = MAX_POINTS) -> tuple:
    """``(t, y)`` reduced to at most ``max_points`` points: each bucket's min and max.

    ``y`` is 1-D or (N, k); every column is decimated on its own and returned as
    ``(t_k, y_k)`` pairs per column when 2-D (a list), or a single pair when 1-D. The
    first and last samples are always kept.
    """
    t = np.asarray(t, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if y.ndim == 2:
        return [decimate(t, y[:, k], max_points) for k in range(y.shape[1])]
    n = len(t)
    if n <= max_points:
        return t, y
    bucket = int(math.ceil(2 * n / max(2, max_points - 2)))
    nb = n // bucket
    body = y[: nb * bucket].reshape(nb, bucket)
    # NaN samples are passed over (they would not draw anyway); inf stays an extreme.
    nan = np.isnan(body)
    lo = np.argmin(np.where(nan, np.inf, body), axis=1)
    hi = np.argmax(np.where(nan, -np.inf, body), axis=1)
    first = np.minimum(lo, hi)
    second = np.maximum(lo, hi)
    base = np.arange(nb) * bucket
    idx = np.empty(2 * nb, dtype=np.int64)
    idx[0::2] = base + first
    idx[1::2] = base + second
    idx = np.unique(np.concatenate([[0], idx, [n - 1]]))  # ends kept, time order
    return t[idx], y[idx]


COLUMN_FACTOR = 8
"""A trace is thinned per pixel column only when it has this many points per column."""


def minmax_per_column(t: np.ndarray, y: np.ndarray, columns: int) -> tuple[np.ndarray, np.ndarray]:
    """``(t, y)`` thinned to each of ``columns`` time bins' first, min, max and last sample.

    The bins split ``[t[0], t[-1]]`` evenly, like the pixel columns the trace is drawn
    into, so every column keeps its vertical extent (a one-sample spike stays) and the
    joins to its neighbours; the kept samples stay in time order. NaN samples are
    passed over for the extremes, but each bin keeps its first one, so a gap stays a
    gap. A trace of fewer than ``COLUMN_FACTOR * columns`` points, or whose t is not
    increasing and finite, is returned as it is.
    """
    t = np.asarray(t, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    n = len(t)
    if columns < 1 or n < COLUMN_FACTOR * columns or y.shape != t.shape:
        return t, y
    span = t[-1] - t[0]
    if not (math.isfinite(span) and span > 0) or np.any(np.diff(t) < 0):
        return t, y
    col = np.minimum(((t - t[0]) * (columns / span)).astype(np.int64), columns - 1)
    starts = np.flatnonzero(np.r_[True, col[1:] != col[:-1]])  # t sorted: runs of one bin
    ends = np.r_[starts[1:], n] - 1
    keep = [starts, ends, _first_where(y, starts, np.fmin), _first_where(y, starts, np.fmax)]
    nan = np.flatnonzero(np.isnan(y))
    if nan.size:
        keep.append(nan[np.unique(col[nan], return_index=True)[1]])
    idx = np.unique(np.concatenate([k[k >= 0] for k in keep]))
    return t[idx], y[idx]


def _first_where(y: np.ndarray, starts: np.ndarray, reduce: np.ufunc) -> np.ndarray:
    """Per run of ``y`` starting at ``starts``: index of its first ``reduce`` extreme, or -1."""
    extreme = reduce.reduceat(y, starts)  # fmin/fmax: NaN only where a run is all NaN
    run = np.repeat(np.arange(len(starts)), np.diff(np.r_[starts, len(y)]))
    hits = np.flatnonzero(y == extreme[run])
    out = np.full(len(starts), -1, dtype=np.int64)
    first_run, first_hit = np.unique(run[hits], return_index=True)
    out[first_run] = hits[first_hit]
    return out


def _columns(ax) -> int:
    """Pixel columns of ``ax``'s plotting area (before any draw: from its position)."""
    fig = ax.get_figure()
    return int(ax.get_position().width * fig.get_figwidth() * fig.dpi)


def _stride(n: int, max_points: int = MAX_POINTS) -> slice:
    return slice(None, None, max(1, int(math.ceil(n / max_points))))


# --------------------------------------------------------------------------- drawing


def _warm_matplotlib() -> None:
    """Import matplotlib's Figure, Agg and 3-D Axes and draw one tiny figure, here.

    The first figure helper runs it before it forks the others, so that they inherit the
    modules, the fonts and the mathtext parser (~0.45 s) instead of loading them again.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from mpl_toolkits.mplot3d import Axes3D  # noqa: F401 - registers the "3d" projection

    fig = Figure(figsize=(1.0, 1.0), dpi=DPI)
    ax = fig.add_subplot()
    ax.plot([0.0, 1.0], [0.0, 1.0], label="$x_s$")
    ax.set_title("$x_s$ (m)")
    ax.legend()
    FigureCanvasAgg(fig).draw()


def _new_figure(figsize: tuple[float, float], **margins: float):
    """A bare Agg-ready Figure with fixed margins (constrained layout costs ~0.5 s each)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=DPI)
    fig.subplots_adjust(
        **{
            "left": 0.08,
            "right": 0.98,
            "bottom": 0.07,
            "top": 0.92,
            "wspace": 0.3,
            "hspace": 0.35,
            **margins,
        }
    )
    return fig


PNG_COMPRESS_LEVEL = 1
"""zlib level of the PNGs: Pillow's default 6 spends ~30 % more on encoding (~0.1 s for
the ten figures) for files ~8-12 % smaller; the pixels are the same."""


def _save(fig, path: Path) -> Path:
    """Render ``fig`` to the PNG ``path`` (titles pinned first, see :func:`_pin_titles`)."""
    # No fig.clear(): it clears every Axes first (milliseconds each); the figure's reference
    # cycles are freed by the gc.collect() that FigureJob runs after each figure.
    _pin_titles(fig)
    fig.savefig(path, dpi=DPI, pil_kwargs={"compress_level": PNG_COMPRESS_LEVEL})
    return path


def _pin_titles(fig) -> None:
    """Fix each 2-D Axes title at its default place where nothing can push it up.

    An automatically placed title costs its Axes a second tick layout at draw time
    (~10 ms each) only to find it needs no move: its x axis is at the bottom, so just
    a y offset text ("1e-3", "+0.1") could overlap it. A title is pinned (y = 1, the
    same pixels) unless the y formatter has an offset for the ticks it will draw.
    """
    for ax in fig.axes:
        if ax.name != "rectilinear" or not ax.get_title():
            continue
        if ax.xaxis.get_ticks_position() != "bottom" or ax.xaxis.get_label_position() != "bottom":
            continue
        formatter = ax.yaxis.get_major_formatter()
        formatter.set_locs(ax.yaxis.get_majorticklocs())  # as the draw will, from the limits
        if not formatter.get_offset():
            ax.set_title(ax.get_title(), y=1.0)


def _line(ax, t, y, **kw) -> None:
    # Agg draws a 16,000-point line in ~13 ms, its ~1,400 per-column extremes in under
    # 1 ms, to nearly the same pixels (tests/test_report.py compares them).
    td, yd = minmax_per_column(t, y, _columns(ax))
    ax.plot(td, yd, **kw)


def _suptitle(fig, what: str, head: str) -> None:
    fig.suptitle(f"{what} — {head}")


def _paths_3d(path, master, slave, head, plane_z):
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    fig = _new_figure((8.0, 7.0), left=0.0, right=0.95, bottom=0.02, top=0.93)
    ax = fig.add_subplot(projection="3d")
    x_m, x_s = stack(master, vec("x_m")), stack(slave, vec("x_s"))
    sm, ss = _stride(len(x_m)), _stride(len(x_s))
    ax.plot(*x_m[sm].T, color="tab:blue", lw=1.2, label="master $x_m$")
    ax.plot(*x_s[ss].T, color="tab:red", lw=1.2, label="slave $x_s$")
    for pts, color in ((x_m, "tab:blue"), (x_s, "tab:red")):
        if len(pts):
            ax.scatter(*pts[0], color=color, marker="o", s=25)
    f_z = np.asarray(slave["f_e_z"])
    touch = np.flatnonzero(f_z != 0.0)
    if touch.size:
        ax.scatter(*x_s[touch[0]], color="k", marker="x", s=40, label="first contact")
    if plane_z is not None and len(x_s):
        both = np.concatenate([x_m, x_s])
        finite = both[np.all(np.isfinite(both), axis=1)]
        if len(finite):
            lo, hi = finite[:, :2].min(axis=0), finite[:, :2].max(axis=0)
            pad = 0.1 * max(float(np.max(hi - lo)), 1e-3)
            (x0, y0), (x1, y1) = lo - pad, hi + pad
            quad = [[(x0, y0, plane_z), (x1, y0, plane_z), (x1, y1, plane_z), (x0, y1, plane_z)]]
            ax.add_collection3d(
                Poly3DCollection(quad, facecolor="tab:green", alpha=0.18, edgecolor="tab:green")
            )
            ax.plot(
                [],
                [],
                color="tab:green",
                alpha=0.4,
                lw=6,
                label=f"plane $z_e$ = {plane_z:g} m (slave frame)",
            )
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.legend(loc="upper left")
    _suptitle(fig, "Cartesian master and slave paths (paper Fig. 5/9)", head)
    return _save(fig, path)


def _stacked_joints(path, slave, head, error: bool):
    fig = _new_figure((10.0, 8.0), left=0.1, hspace=0.15)
    axes = fig.subplots(3, 1, sharex=True)
    t = slave["t"]
    for i, ax in enumerate(axes):
        q_s = np.asarray(slave[f"q_s_{i + 1}"], dtype=np.float64)
        q_ref = np.asarray(slave[f"q_ref_{i + 1}"], dtype=np.float64)
        if error:
            _line(
                ax,
                t,
                q_s - q_ref,
                color="tab:purple",
                lw=0.9,
                label=f"$q_{{s,{i + 1}}} - q_{{ref,{i + 1}}}$",
            )
            ax.axhline(0.0, color="0.5", lw=0.6)
            ax.set_ylabel(f"error joint {i + 1} (rad)")
        else:
            _line(ax, t, q_ref, color="tab:blue", lw=1.4, label=f"reference $q_{{ref,{i + 1}}}$")
            _line(ax, t, q_s, color="tab:red", lw=0.9, ls="--", label=f"slave $q_{{s,{i + 1}}}$")
            ax.set_ylabel(f"joint {i + 1} (rad)")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right")
    axes[-1].set_xlabel("t (s)")
    what = (
        "Joint position tracking error, slave (paper Fig. 7/11)"
        if error
        else "Joint position tracking, slave (paper Fig. 6/10)"
    )
    _suptitle(fig, what, head)
    return _save(fig, path)


def _forces(path, master, slave, head, k_f):
    fig = _new_figure((10.0, 7.0), left=0.09, hspace=0.12)
    top, bottom = fig.subplots(2, 1, sharex=True, height_ratios=(2, 1))
    t_m, t_s = master["t"], slave["t"]
    _line(
        top,
        t_m,
        master["f_h_z"],
        color="tab:blue",
        lw=1.2,
        label="$f_{h,z}$: human force, measured at the master",
    )
    _line(
        top,
        t_m,
        k_f * np.asarray(master["f_e_delayed_z"], dtype=np.float64),
        color="tab:red",
        lw=1.0,
        ls="--",
        label=f"$k_f f_{{e,z}}$ delayed: received at the master (k_f = {k_f:g})",
    )
    _line(
        top,
        t_s,
        slave["f_e_z"],
        color="tab:green",
        lw=0.9,
        alpha=0.8,
        label="$f_{e,z}$: environment force at the slave",
    )
    top.set_ylabel("force z (N)")
    top.grid(alpha=0.3)
    top.legend(loc="lower right")
    for axis, color in (("x", "tab:orange"), ("y", "tab:cyan")):
        _line(bottom, t_m, master[f"f_h_{axis}"], color=color, lw=0.9, label=f"$f_{{h,{axis}}}$")
    bottom.set_ylabel("human force x, y (N)")
    bottom.set_xlabel("t (s)")
    bottom.grid(alpha=0.3)
    bottom.legend(loc="upper right")
    _suptitle(fig, "Human force versus environment force (paper Fig. 8/12)", head)
    return _save(fig, path)


DELIVERY_COLUMNS = ("rx_delay_s", "rx_seq")


def _delivery(path, master, slave, head):
    """What each station was handed: the peer sample in force and its delay.

    Right: how far the seq in force moved each tick (1: one new sample; 0: none; 2 or
    more: some passed over). None, and no figure, for a run whose tables lack
    ``DELIVERY_COLUMNS`` (written before the stations logged them).
    """
    if any(c not in table for table in (master, slave) for c in DELIVERY_COLUMNS):
        return None
    fig = _new_figure((12.0, 6.5), left=0.07, top=0.88, hspace=0.45, wspace=0.25)
    axes = fig.subplots(2, 2, width_ratios=(3, 1))
    for row, (table, what) in enumerate(
        ((slave, "master to slave, at the slave"), (master, "slave to master, at the master"))
    ):
        t = np.asarray(table["t"], dtype=np.float64)
        left, right = axes[row]
        _line(
            left,
            t,
            np.asarray(table["rx_delay_s"], dtype=np.float64) * 1e3,
            color="tab:purple",
            lw=0.9,
        )
        left.set_ylabel("delay in force (ms)")
        left.set_title(f"{what}: send stamp to use")
        left.grid(alpha=0.3)
        seq = np.asarray(table["rx_seq"], dtype=np.float64)
        steps = np.diff(seq[seq >= 0]).astype(np.int64)
        labels = ["0", "1", "2", "3+"]
        counts = [
            int((steps == 0).sum()),
            int((steps == 1).sum()),
            int((steps == 2).sum()),
            int((steps >= 3).sum()),
        ]
        heights = [c if c > 0 else np.nan for c in counts]  # an empty class draws no bar
        bars = right.bar(range(len(labels)), heights, color="tab:gray", log=True)
        right.set_xticks(range(len(labels)), labels)
        right.set_xlim(-0.6, len(labels) - 0.4)
        right.set_ylim(0.5, max(2.0, 3.0 * max(counts)))
        for bar, c in zip(bars, counts, strict=True):
            right.annotate(
                str(c),
                (bar.get_x() + bar.get_width() / 2, max(c, 0.6)),
                ha="center",
                va="bottom",
                fontsize=8,
            )
        right.set_title("seq advance per tick")
        right.set_ylabel("ticks")
    axes[1, 0].set_xlabel("t (s)")
    axes[1, 1].set_xlabel("samples the seq moved by")
    _suptitle(fig, "Delivery: what the playout buffer handed each station", head)
    return _save(fig, path)


def _differentiator(path, master, slave, head, transient_s):
    fig = _new_figure((14.0, 12.0), left=0.06, bottom=0.05, top=0.93, hspace=0.5, wspace=0.28)
    axes = fig.subplots(4, 3)
    rows = (
        ("master", master, "xd_hat_m", "xd_true_m"),
        ("slave", slave, "xd_hat_s", "xd_true_s"),
    )
    for r, (side, table, hat, true) in enumerate(rows):
        t = np.asarray(table["t"], dtype=np.float64)
        early = (t - t[0] <= transient_s) if len(t) else np.zeros(0, dtype=bool)
        for k, axis in enumerate(AXIS_LABELS):
            y_hat = np.asarray(table[f"{hat}_{axis}"], dtype=np.float64)
            y_true = np.asarray(table[f"{true}_{axis}"], dtype=np.float64)
            full, zoom = axes[2 * r, k], axes[2 * r + 1, k]
            _line(full, t, y_true, color="tab:blue", lw=1.3, label="true")
            _line(full, t, y_hat, color="tab:red", lw=0.8, ls="--", label="Levant estimate")
            zoom.plot(t[early], y_true[early], color="tab:blue", lw=1.3, label="true")
            zoom.plot(
                t[early], y_hat[early], color="tab:red", lw=0.8, ls="--", label="Levant estimate"
            )
            # The transient has its own row: scale the full-run panel to what follows it.
            steady = np.concatenate([y_hat[~early], y_true[~early]])
            steady = steady[np.isfinite(steady)]
            if steady.size:
                lo, hi = float(steady.min()), float(steady.max())
                pad = 0.08 * (hi - lo) or 1e-6
                full.set_ylim(lo - pad, hi + pad)
            full.set_title(f"{side} velocity {axis} (scaled to t > {transient_s:g} s)")
            zoom.set_title(f"{side} velocity {axis}, first {transient_s:g} s")
            for ax in (full, zoom):
                ax.set_xlabel("t (s)")
                ax.set_ylabel(f"$\\dot x_{axis}$ (m/s)")
                ax.grid(alpha=0.3)
            if k == 0:
                full.legend(loc="upper right")
    _suptitle(fig, "Differentiator: estimated vs true velocity", head)
    return _save(fig, path)


def _grid_2x3(path, rows, head, what):
    """rows: [(table, [(column, label, kwargs)...] per axis/joint, ylabel fmt, title fmt)]."""
    fig = _new_figure((14.0, 7.5), left=0.06, top=0.89, wspace=0.28, hspace=0.3)
    axes = fig.subplots(len(rows), 3, sharex=True)
    for r, (table, series, ylabel, title) in enumerate(rows):
        t = table["t"]
        for k in range(3):
            ax = axes[r, k]
            for fmt, label, kw in series:
                _line(
                    ax,
                    t,
                    table[fmt.format(k=k, a=AXIS_LABELS[k], j=k + 1)],
                    label=label.format(k=k, a=AXIS_LABELS[k], j=k + 1),
                    **kw,
                )
            ax.set_ylabel(ylabel.format(a=AXIS_LABELS[k], j=k + 1))
            ax.set_title(title.format(a=AXIS_LABELS[k], j=k + 1))
            ax.grid(alpha=0.3)
            ax.legend(loc="upper right")
            if r == len(rows) - 1:
                ax.set_xlabel("t (s)")
    _suptitle(fig, what, head)
    return _save(fig, path)


def _impedance(path, slave, head, gains, from_s: float = 1.0):
    """x~ against the target impedance (16) driven by the logged F_e, and their difference.

    Left out (None) for a run without ``xd_ref`` or the slave's gains in its config.
    """
    if any(g is None for g in gains) or "xd_ref_x" not in slave:
        return None
    t, pred = impedance_prediction(slave, *gains, from_s=from_s)
    k0 = len(slave["t"]) - len(t)
    table: dict[str, np.ndarray] = {"t": t}
    for k, a in enumerate(AXIS_LABELS):
        logged = slave[f"x_s_{a}"][k0:] - slave[f"x_ref_{a}"][k0:]
        table[f"logged_{a}"] = logged * 1e3
        table[f"model_{a}"] = pred[:, k] * 1e3
        table[f"dev_{a}"] = (logged - pred[:, k]) * 1e3
    return _grid_2x3(
        path,
        [
            (
                table,
                [
                    ("model_{a}", "(16) driven by $F_e$", {"color": "tab:blue", "lw": 1.6}),
                    ("logged_{a}", "logged", {"color": "tab:red", "lw": 0.8, "ls": "--"}),
                ],
                "$\\tilde x_{a}$ (mm)",
                "$\\tilde x_{a} = x_s - k_p x_m^{{T_d}}$",
            ),
            (
                table,
                [("dev_{a}", "logged - (16)", {"color": "tab:purple", "lw": 0.8})],
                "(mm)",
                "deviation from the impedance model, {a}",
            ),
        ],
        head,
        f"Realised impedance: $M_s \\ddot{{\\tilde x}} + B_s \\dot{{\\tilde x}} + K_s \\tilde x"
        f" = -F_e$ from t = {from_s:g} s",
    )


PLOT_ROWS = 200_000
"""Rows a figure draws at most: a longer run is drawn from every k-th row (a one-hour
run's 3.6 M rows as 200 k: far past a figure's pixels, and under a minute to draw)."""


def thin_for_plots(table: dict[str, np.ndarray], rows: int = PLOT_ROWS) -> dict[str, np.ndarray]:
    """``table`` with every k-th row where it has more than ``rows`` (views, no copy);
    rows stay whole (a path's x, y and z from one cycle), so a figure relates columns."""
    n = len(next(iter(table.values()), ()))
    if n <= rows:
        return table
    k = -(-n // rows)
    return {c: v[::k] for c, v in table.items()}


def thin_log(log: LogSource | Table, rows: int = PLOT_ROWS, chunk_rows: int = CHUNK_ROWS) -> Table:
    """:func:`thin_for_plots` of a log of any length, read ``chunk_rows`` at a time: the
    same rows (every k-th of the run), in the memory of one chunk and the thinned rows."""
    log = LogSource.of(log)
    if log.table is not None:
        return thin_for_plots(dict(log.table), rows)
    k = max(1, -(-log.rows // rows))
    kept: list[Table] = []
    first = 0
    for chunk in log.chunks(chunk_rows):
        n = len(chunk["t"])
        kept.append({c: v[(-first) % k :: k].copy() for c, v in chunk.items()})
        first += n
    if len(kept) == 1:
        return kept[0]
    return {c: np.concatenate([t[c] for t in kept]) for c in kept[0]} if kept else {}


def _report_tables(
    run_dir: Path, tables: tuple[LogSource | Table, LogSource | Table] | None
) -> tuple[Table, Table]:
    """The run's (master, slave) tables thinned for plots, checked for the report's
    columns (naming the file): ``tables`` (held or on disk), or the run directory's."""
    if tables is None:
        tables = (
            LogSource(directory=run_dir, name="master.parquet"),
            LogSource(directory=run_dir, name="slave.parquet"),
        )
    thinned = []
    for name, log, needed in (
        ("master", tables[0], REPORT_MASTER_COLUMNS),
        ("slave", tables[1], REPORT_SLAVE_COLUMNS),
    ):
        have = set(LogSource.of(log).columns())
        missing = [c for c in needed if c not in have]
        if missing:
            raise RunTableError(
                run_dir / f"{name}.parquet",
                f"missing required column(s): {', '.join(missing)}",
                columns=missing,
            )
        thinned.append(thin_log(log))
    return thinned[0], thinned[1]


def _sliding(path: Path, slave: dict[str, np.ndarray], head: str) -> Path:
    """The slave's sliding variable I_q (top row) and extended error Omega_r, per axis."""
    iq = ("iq_{a}", "$I_{{q,{a}}}$", {"color": "tab:blue", "lw": 0.9})
    omega = ("omega_{a}", "$\\Omega_{{r,{a}}}$", {"color": "tab:red", "lw": 0.9})
    top = (slave, [iq], "$I_{{q,{a}}}$ (N)", "sliding variable $I_q$, {a}")
    bottom = (slave, [omega], "$\\Omega_{{r,{a}}}$ (m/s)", "extended error $\\Omega_r$, {a}")
    return _grid_2x3(path, [top, bottom], head, "Sliding surfaces, slave")


def _torques(
    path: Path, master: dict[str, np.ndarray], slave: dict[str, np.ndarray], head: str
) -> Path:
    """Joint torques of the slave (top row) and the master, per joint."""
    rows = [
        (
            table,
            [(f"{column}_{{j}}", f"{role} {tau}", {"color": color, "lw": 0.7})],
            f"{tau} (N m)",
            f"{role} joint {{j}} torque",
        )
        for role, table, column, tau, color in (
            ("slave", slave, "tau", "$\\tau_{{{j}}}$", "tab:red"),
            ("master", master, "tau_m", "$\\tau_{{m,{j}}}$", "tab:blue"),
        )
    ]
    return _grid_2x3(path, rows, head, "Joint torques (min/max envelope when decimated)")


def _cartesian_tracking(
    path: Path, master: dict[str, np.ndarray], slave: dict[str, np.ndarray], head: str
) -> Path:
    """Slave x_s against x_ref (top row) and master x_m against the operator's x_d."""
    return _grid_2x3(
        path,
        [
            (
                slave,
                [
                    (
                        "x_ref_{a}",
                        "$x_{{ref,{a}}} = k_p x_m$ delayed",
                        {"color": "tab:blue", "lw": 1.4},
                    ),
                    (
                        "x_s_{a}",
                        "slave $x_{{s,{a}}}$",
                        {"color": "tab:red", "lw": 0.9, "ls": "--"},
                    ),
                ],
                "{a} (m)",
                "slave {a}: $x_s$ vs $x_{{ref}}$",
            ),
            (
                master,
                [
                    ("x_d_{a}", "intended $x_{{d,{a}}}$", {"color": "tab:green", "lw": 1.4}),
                    (
                        "x_m_{a}",
                        "master $x_{{m,{a}}}$",
                        {"color": "tab:purple", "lw": 0.9, "ls": "--"},
                    ),
                ],
                "{a} (m)",
                "master {a}: $x_m$ vs operator's $x_d$",
            ),
        ],
        head,
        "Cartesian tracking",
    )


DRAW_ORDER = (
    "differentiator.png",
    "cartesian_tracking.png",
    "impedance.png",
    "sliding.png",
    "torques.png",
    "delivery.png",
    "joint_tracking.png",
    "joint_error.png",
    "paths_3d.png",
    "forces.png",
)
"""FIGURE_NAMES, costliest first: the order the drawing processes take them in."""

Draw = Callable[[], Path | None]


class FigureJob:
    """A run's figures, drawn by forked helpers while the caller works on.

    With ``workers`` > 1 one helper is forked at once: it runs ``warm`` (matplotlib's
    import, its fonts and mathtext parser, ~0.45 s, while the caller writes the rest
    of the run) and then forks the other ``workers - 1``, which inherit all of it
    instead of loading it again. Each helper takes the next undrawn figure of
    DRAW_ORDER (costliest first), so they balance; :meth:`finish` waits for them and
    raises what any of them failed with. With one worker (or where no fork is
    possible) :meth:`finish` draws every figure here.
    """

    def __init__(
        self, draws: dict[str, Draw], workers: int, warm: Callable[[], None] | None = None
    ) -> None:
        self._draws = draws
        self._order = [n for n in DRAW_ORDER if n in draws]
        self._warm = warm if warm is not None else (lambda: None)
        self._helper: Any = None
        self._recvs: list[Any] = []
        self._taken = 0
        # The collector skips every object alive now (~90,000: the modules, the tables):
        # each gc.collect() after a figure walks that figure's objects only, and a
        # forked helper does not copy the parent's pages by touching their gc headers.
        gc.freeze()
        try:
            if workers > 1 and len(self._order) > 1 and _can_fork():
                self._fork(min(workers, len(self._order)))
        except BaseException:
            gc.unfreeze()
            raise

    def _fork(self, workers: int) -> None:
        """The first helper, with one result pipe per helper it will be and will fork."""
        ctx = multiprocessing.get_context("fork")  # the tables are shared, not pickled
        self._next = ctx.Value("i", 0)
        pipes = [ctx.Pipe(duplex=False) for _ in range(workers)]
        self._recvs = [recv for recv, _ in pipes]
        sends = [send for _, send in pipes]
        self._helper = ctx.Process(target=self._helper_main, args=(sends,), daemon=True)
        self._helper.start()
        for send in sends:
            send.close()

    def _take(self) -> str | None:
        """The next figure nobody has taken yet, or None."""
        if self._helper is None:
            i, self._taken = self._taken, self._taken + 1
        else:
            with self._next.get_lock():
                i = self._next.value
                self._next.value = i + 1
        return self._order[i] if i < len(self._order) else None

    def _draw_share(self) -> dict[str, Path | None]:
        done: dict[str, Path | None] = {}
        while (name := self._take()) is not None:
            done[name] = self._draws[name]()
            # A figure's artists hold reference cycles, freed only when the collector
            # runs (before decimation per pixel column, eight figures left to it raised
            # the peak of a 180 s run by ~90 MB).
            gc.collect()
        return done

    def _serve(self, send: Any) -> None:
        """Draw figures until none is left; send back their paths or the failure."""
        try:
            result: tuple[str, Any] = ("ok", self._draw_share())
        except BaseException as exc:  # sent back, raised by finish() in the parent
            result = _failure(exc)
        send.send(result)

    def _helper_main(self, sends: list[Any]) -> None:
        """The first helper: warm up, fork the others, draw; then reap the others."""
        pids: list[int] = []

        def stop(_signum: int, _frame: Any) -> None:  # cancel(): the others go too
            for pid in pids:
                os.kill(pid, signal.SIGKILL)
            os._exit(1)

        # Not the caller's SIGTERM handler (a station's stop flag): cancel() must not wait.
        signal.signal(signal.SIGTERM, stop)
        try:
            self._warm()
            gc.freeze()  # what warm() loaded, like the parent's objects before the fork
            for send in sends[1:]:
                pids.append(_fork_call(lambda s=send: self._serve(s), keep=send, close=sends))
                send.close()
        except BaseException as exc:
            sends[0].send(_failure(exc))
        else:
            self._serve(sends[0])
        for pid in pids:
            os.waitpid(pid, 0)

    def finish(self) -> list[Path]:
        """Wait for the helpers (or draw here); the paths in FIGURE_NAMES order."""
        try:
            done = self._draw_share() if self._helper is None else self._helper_results()
        finally:
            self.cancel()
        return [p for n in FIGURE_NAMES if (p := done.get(n)) is not None]

    def _helper_results(self) -> dict[str, Path | None]:
        """What the helpers drew, once they have exited; raises what one failed with."""
        results = []
        for recv in self._recvs:
            try:
                results.append(recv.recv())
            except EOFError:  # died before sending (killed, crashed)
                results.append(("died", None))
        self._helper.join()  # it exits once it has reaped the others
        errors = [payload for status, payload in results if status == "error"]
        if errors:
            raise RuntimeError(errors[0])
        if any(status != "ok" for status, _ in results):
            raise RuntimeError(f"figure helper died (exit code {self._helper.exitcode})")
        done: dict[str, Path | None] = {}
        for _, payload in results:
            done.update(payload)
        return done

    def cancel(self) -> None:
        """Stop the helpers if they still run (a failed run); safe to call twice."""
        if self._helper is not None:
            if self._helper.is_alive():
                self._helper.terminate()  # which kills the helpers it forked
                self._helper.join(5.0)
                if self._helper.is_alive():
                    self._helper.kill()
            self._helper.join()
            for recv in self._recvs:
                recv.close()
            self._helper = None
        gc.unfreeze()


def _failure(exc: BaseException) -> tuple[str, str]:
    """The message a helper sends back for ``exc``: its traceback, for finish() to raise."""
    return ("error", "figure helper failed:\n" + "".join(traceback.format_exception(exc)))


def _fork_call(target: Callable[[], None], keep: Any, close: Sequence[Any]) -> int:
    """Fork a process that runs ``target`` and exits; its pid.

    The child closes the pipe ends in ``close`` but ``keep`` (so that the parent reads
    EOF from a helper that died) and leaves by ``os._exit``, skipping its parent's
    exit handlers (multiprocessing's, which would run a second time).
    """
    pid = os.fork()
    if pid:
        return pid
    code = 1
    try:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        for conn in close:
            if conn is not keep:
                conn.close()
        target()
        code = 0
    except BaseException:
        traceback.print_exc()
    finally:
        os._exit(code)


def _can_fork() -> bool:
    """Whether a helper can be forked here (POSIX, not from a daemonic process)."""
    return (
        "fork" in multiprocessing.get_all_start_methods()
        and not multiprocessing.current_process().daemon
    )


def start_figures(
    run_dir: str | Path,
    *,
    title: str | None = None,
    plane_z_m: float | None = None,
    force_scale: float | None = None,
    transient_s: float = 0.5,
    tables: tuple[LogSource | Table, LogSource | Table] | None = None,
    workers: int | None = None,
) -> FigureJob:
    """Start drawing the figures of :func:`make_figures`; ``.finish()`` returns the paths.

    With ``workers`` > 1 (default: 2 where there are two cores) that many forked
    helpers draw while the caller does other work (writing the rest of a run
    directory); the caller itself draws only where it cannot fork (see FigureJob).
    """
    run_dir = Path(run_dir)
    master, slave = _report_tables(run_dir, tables)
    info = run_info(run_dir)
    head = heading(run_dir, title, info)
    plane = _first(plane_z_m, info["plane_z_m"])
    if plane is None:
        plane = infer_plane_z(slave)
    k_f = float(_first(force_scale, info["force_scale"], 1.0))
    out = run_dir / "figures"
    out.mkdir(parents=True, exist_ok=True)
    m, s = master, slave
    draws: dict[str, Draw] = {
        "paths_3d.png": lambda: _paths_3d(out / "paths_3d.png", m, s, head, plane),
        "joint_tracking.png": lambda: _stacked_joints(
            out / "joint_tracking.png", s, head, error=False
        ),
        "joint_error.png": lambda: _stacked_joints(out / "joint_error.png", s, head, error=True),
        "forces.png": lambda: _forces(out / "forces.png", m, s, head, k_f),
        "differentiator.png": lambda: _differentiator(
            out / "differentiator.png", m, s, head, transient_s
        ),
        "sliding.png": lambda: _sliding(out / "sliding.png", s, head),
        "torques.png": lambda: _torques(out / "torques.png", m, s, head),
        "cartesian_tracking.png": lambda: _cartesian_tracking(
            out / "cartesian_tracking.png", m, s, head
        ),
        "delivery.png": lambda: _delivery(out / "delivery.png", m, s, head),
        "impedance.png": lambda: _impedance(out / "impedance.png", s, head, info["impedance"]),
    }
    if workers is None:
        workers = min(2, os.cpu_count() or 1)
    return FigureJob(draws, workers, warm=_warm_matplotlib)


def make_figures(run_dir: str | Path, **options: Any) -> list[Path]:
    """Draw the run's figures into ``run_dir/figures/`` and return their paths.

    ``delivery.png`` is left out for a run without the delivery columns, and
    ``impedance.png`` (x~ against the target impedance (16)) for one without ``xd_ref``
    or the slave's gains in ``config.toml``.

    ``tables`` (master, slave) are the run's tables, held or as :class:`LogSource`
    (a run writing its own directory: not read back from it). Either way a run of any
    length is drawn from every k-th row (:data:`PLOT_ROWS` at most), read a chunk at a
    time.

    ``options`` are :func:`start_figures`'s: ``title`` replaces the "scenario, T_d"
    heading otherwise built from metrics.json /
    config.toml. ``plane_z_m`` and ``force_scale`` default to the run's config, then to
    a fit of the contact samples and to 1.0. ``workers``: processes drawing (default 2
    where there are two cores; 1 draws here only). Raises :class:`RunTableError`
    naming the file and column when a table or a column the figures need is missing.
    """
    return start_figures(run_dir, **options).finish()


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m deploy.analysis.report RUN_DIR [--title T]``: (re)draw a run's figures."""
    import argparse

    from common.errors import TeleopError

    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--title", default=None)
    parser.add_argument("--plane-z", type=float, default=None)
    args = parser.parse_args(argv)
    try:
        for p in make_figures(args.run_dir, title=args.title, plane_z_m=args.plane_z):
            print(p)
    except TeleopError as exc:
        print(f"error: {exc}")
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
