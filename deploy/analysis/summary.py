"""The end-of-run summary of every ``teleop`` command: a short aligned table, or JSON.

``teleop sim|demo|master|slave|channel|replay`` end with :func:`emit`: a table of at
most :data:`MAX_LINES` lines on stdout, picked from the metrics the run already computed
(``metrics.json`` of a run directory, the ``<role>.json`` summary of a real-time process,
the comparison of a replay), or with ``--json`` (:func:`add_json_arg`) those metrics in
full. The table functions are pure: a metrics dict in, a list of lines out; a value the
dict lacks (or holds as None, NaN, a wrong type) prints as :data:`MISSING`.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, TextIO

from common import schemes

MISSING = "-"
"""What a value the metrics lack prints as."""
MAX_LINES = 15
"""The longest table, title included."""
STATIONS = ("master", "slave")
DIRECTIONS = ("m2s", "s2m")
"""Used where a metrics dict names no direction of its own."""

Rows = list[tuple[str, str]]


# --------------------------------------------------------------------------- helpers


def get(metrics: Any, path: str) -> Any:
    """``metrics["a"]["b"]...`` for the dotted ``path`` "a.b...", or None where any step
    is missing or not a mapping."""
    value = metrics
    for key in path.split("."):
        if not isinstance(value, Mapping) or key not in value:
            return None
        value = value[key]
    return value


def num(value: Any, unit: str = "", scale: float = 1.0, fmt: str = ".3g") -> str:
    """``value * scale`` in ``fmt`` with ``unit``; :data:`MISSING` (with the unit) unless
    a finite number."""
    suffix = f" {unit}" if unit else ""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return MISSING + suffix
    if not math.isfinite(value):
        return MISSING + suffix
    value = value * scale if scale != 1.0 else value
    if fmt == "d" and isinstance(value, float):  # a count JSON gave as a float
        value, fmt = (int(value), "d") if value.is_integer() else (value, ".3g")
    return f"{value:{fmt}}{suffix}"


def per(
    metrics: Any,
    names: Sequence[str],
    path: str,
    unit: str = "",
    scale: float = 1.0,
    fmt: str = ".3g",
) -> str:
    """One value per name, "m2s 1.09 ms, s2m 1.07 ms": ``path`` below each ``name`` (the
    name's own value where ``path`` is empty)."""
    return ", ".join(
        f"{n} {num(get(metrics, f'{n}.{path}' if path else n), unit, scale, fmt)}" for n in names
    )


def directions(metrics: Any) -> tuple[str, ...]:
    """The link directions a metrics dict holds (its ``link`` keys), else m2s and s2m."""
    link = get(metrics, "link")
    names = (
        tuple(k for k, v in link.items() if isinstance(v, Mapping))
        if isinstance(link, Mapping)
        else ()
    )
    return names or DIRECTIONS


def pairs(link: Any, names: Sequence[str], a: str, b: str, sep: str) -> str:
    """Two counts per direction, "m2s 3 / 0, s2m 1 / 0": ``a`` and ``b`` of each."""
    return ", ".join(
        f"{d} {num(get(link, f'{d}.{a}'), fmt='d')}{sep}{num(get(link, f'{d}.{b}'), fmt='d')}"
        for d in names
    )


def text(value: Any) -> str:
    """A path or a word, or :data:`MISSING`."""
    return MISSING if value is None or value == "" else str(value)


def table(title: str, rows: Rows) -> list[str]:
    """``title``, then one line per row, labels aligned; at most :data:`MAX_LINES` lines."""
    width = max((len(label) for label, _ in rows), default=0)
    lines = [title, *(f"  {label:<{width}}  {value}" for label, value in rows)]
    return lines[:MAX_LINES]


# --------------------------------------------------------------------------- blocks


def control_rows(metrics: Any) -> Rows:
    """How well the pair did: tracking, contact force, transparency, I_q (metrics.json)."""
    iq = get(metrics, "sliding.iq_rms_settled")
    iq_text = (
        ", ".join(f"{a} {num(v)}" for a, v in zip("xyz", iq, strict=False))
        if isinstance(iq, list) and iq
        else MISSING
    )
    return [
        (
            "tracking error",
            f"RMS {num(get(metrics, 'tracking.rmse_free_m'), 'mm', 1e3)}, max "
            f"{num(get(metrics, 'tracking.max_free_m'), 'mm', 1e3)} (free motion)",
        ),
        (
            "contact force",
            f"mean {num(get(metrics, 'contact.mean_force_n'), 'N')}, in contact "
            f"{num(get(metrics, 'contact.fraction'), '%', 100.0)}",
        ),
        (
            "transparency",
            "RMS |f_h - k_f f_e| " + num(get(metrics, "transparency.rmse_fh_minus_kf_fe_n"), "N"),
        ),
    ] + ([("I_q RMS settled", iq_text)] if _sliding(get(metrics, "scheme")) else [])


def _sliding(scheme: Any) -> bool:
    """Whether a run of ``scheme`` has the slave's I_q to report (the default's does)."""
    return scheme is None or (scheme in schemes.NAMES and schemes.traits(scheme).target_impedance)


def crash_rows(metrics: Any) -> Rows:
    """A ``crashed`` record, where a process's loop raised."""
    crashed = get(metrics, "crashed")
    if not isinstance(crashed, Mapping):
        return []
    return [("crashed", f"{text(crashed.get('reason'))} at t = {num(crashed.get('t_s'), 's')}")]


def _title(command: str, metrics: Any, what: str) -> str:
    scheme = get(metrics, "scheme")
    named = f" ({text(scheme)} scheme)" if scheme not in (None, schemes.DEFAULT) else ""
    return f"teleop {command}: {text(get(metrics, 'scenario'))}{named}, {what}"


# --------------------------------------------------------------------------- tables


def sim_lines(metrics: Any, out: str | Path | None = None) -> list[str]:
    """The table of ``teleop sim``, from its ``metrics.json``."""
    names = directions(metrics)
    what = (
        f"{num(get(metrics, 'duration_s'), 's', fmt='g')} lockstep, "
        f"{num(get(metrics, 'realtime_factor'), fmt='.3g')}x real time"
    )
    lost = pairs(get(metrics, "link"), names, "lost", "sent", " of ")
    return table(
        _title("sim", metrics, what),
        [
            *control_rows(metrics),
            ("link delay", per(get(metrics, "td_s"), names, "", "ms", 1e3, "g") + " (configured)"),
            ("lost samples", lost),
            ("run directory", text(out)),
        ],
    )


def demo_lines(metrics: Any, out: str | Path | None = None) -> list[str]:
    """The table of ``teleop demo``, from its ``metrics.json`` (mode realtime)."""
    names = directions(metrics)
    link = get(metrics, "link")
    timing = get(metrics, "timing")
    configured = " / ".join(num(get(link, f"{d}.configured_delay_ms"), fmt="g") for d in names)
    loss = pairs(link, names, "lost", "rejected", " / ")
    what = f"{num(get(metrics, 'duration_s'), 's', fmt='g')} real time"
    return table(
        _title("demo", metrics, what),
        [
            *control_rows(metrics),
            ("loop period p99", per(timing, STATIONS, "period_ms.p99", "ms")),
            ("overruns", per(timing, STATIONS, "overruns", fmt="d")),
            (
                "link delay p99",
                f"{per(link, names, 'measured_delay_ms.p99', 'ms')} (configured {configured} ms)",
            ),
            (
                "sample age p99",
                per(get(metrics, "safety"), ("slave", "master"), "sample_age_engaged_ms.p99", "ms")
                + " (ENGAGED ticks)",
            ),
            (
                "dropped as late",
                pairs(link, names, "late", "late_at_station", " / ") + " (channel / station)",
            ),
            ("lost / rejected", loss),
            *overload_rows(metrics),
            ("run directory", text(out)),
        ],
    )


def overload_rows(metrics: Any) -> Rows:
    """Which processes could not keep up, and what to do about it (a demo's metrics)."""
    overloaded = get(metrics, "overloaded")
    if not isinstance(overloaded, Mapping):
        return []
    if not overloaded:
        return [("overloaded", "no process")]
    return [
        ("overloaded", "; ".join(f"{role}: {said}" for role, said in overloaded.items())),
        ("hint", text(get(metrics, "overload_hint"))),
    ]


def station_lines(
    summary: Any, out: str | Path | None = None, role: str | None = None
) -> list[str]:
    """The table of ``teleop master|slave``, from the summary it writes as ``<role>.json``."""
    role = role or text(get(summary, "role"))
    period = get(summary, "timing.period_ms")
    title = (
        f"teleop {role}: {num(get(summary, 'cycles'), fmt='d')} cycles, "
        f"{num(get(summary, 'timing.wall_s'), 's')}"
    )
    return table(
        title,
        [
            (
                "loop period",
                ", ".join(f"{q} {num(get(period, q), 'ms')}" for q in ("p50", "p99", "max")),
            ),
            (
                "overruns",
                f"{num(get(summary, 'timing.overruns'), fmt='d')} (late "
                f"{num(get(summary, 'timing.late'), fmt='d')}, skipped "
                f"{num(get(summary, 'timing.skipped'), fmt='d')})",
            ),
            (
                "received",
                f"{num(get(summary, 'link.received'), fmt='d')}: rejected "
                f"{num(get(summary, 'link.rejected'), fmt='d')}, stale "
                f"{num(get(summary, 'link.stale'), fmt='d')}",
            ),
            ("published", num(get(summary, "link.published"), fmt="d")),
            ("telemetry dropped", num(get(summary, "telemetry_dropped"), fmt="d")),
            *crash_rows(summary),
            ("output directory", text(out)),
        ],
    )


def channel_lines(summary: Any, out: str | Path | None = None) -> list[str]:
    """The table of ``teleop channel``, from the summary it writes as ``channel.json``."""
    names = directions(summary)
    link = get(summary, "link")
    relayed = pairs(link, names, "relayed", "received", " of ")
    loss = pairs(link, names, "lost", "rejected", " / ")
    title = (
        f"teleop channel: {num(get(summary, 'timing.cycles'), fmt='d')} cycles, "
        f"{num(get(summary, 'timing.wall_s'), 's')}"
    )
    return table(
        title,
        [
            ("link delay p99", per(link, names, "measured_delay_ms.p99", "ms")),
            ("configured delay", per(link, names, "configured_delay_ms", "ms", fmt="g")),
            ("relayed", relayed),
            ("lost / rejected", loss),
            ("step p99", num(get(summary, "timing.step_us.p99"), "us")),
            ("telemetry dropped", num(get(summary, "telemetry_dropped"), fmt="d")),
            *crash_rows(summary),
            ("output directory", text(out)),
        ],
    )


def replay_lines(result: Any, out: str | Path | None = None) -> list[str]:
    """The table of ``teleop replay``, from :func:`deploy.analysis.replay.compare`'s dict."""
    rows = []
    for role in STATIONS:
        worst = get(result, f"{role}.largest")
        value = get(worst, "deviation")
        shown = f"{value:.3g}" if isinstance(value, float) else num(value)
        rows.append(
            (
                role,
                f"{num(get(result, f'{role}.cycles'), fmt='d')} cycles, "
                f"{num(get(result, f'{role}.columns'), fmt='d')} columns, largest "
                f"deviation {shown} ({text(get(worst, 'column'))})",
            )
        )
    verdict = get(result, "reproduced")
    result_text = (
        MISSING
        if verdict is None
        else "reproduced: the run is its stations' code on this schedule"
        if verdict
        else "not reproduced: deviation above tolerance"
    )
    rows += [
        ("tolerance", num(get(result, "tolerance"), fmt="g")),
        ("result", result_text),
        ("run directory", text(out)),
    ]
    return table("teleop replay: recorded tables against their replay", rows)


# --------------------------------------------------------------------------- commands


def lines(command: str, metrics: Any, out: str | Path | None = None) -> list[str]:
    """The table of ``teleop <command>`` (sim, demo, master, slave, channel, replay)."""
    if command in STATIONS:
        return station_lines(metrics, out, role=command)
    make: dict[str, Callable[[Any, Any], list[str]]] = {
        "sim": sim_lines,
        "demo": demo_lines,
        "channel": channel_lines,
        "replay": replay_lines,
    }
    if command not in make:
        raise ValueError(f"no summary table for teleop {command}")
    return make[command](metrics, out)


def add_json_arg(parser: argparse.ArgumentParser) -> None:
    """``--json``: the full metrics on stdout instead of the table."""
    parser.add_argument(
        "--json",
        action="store_true",
        help="print the full metrics as JSON on stdout instead of the summary table",
    )


def to_json(metrics: Any) -> str:
    """The metrics as JSON text (NaN and inf as null, as in the files they come from)."""
    from deploy.run.tables import json_clean  # numpy: not loaded before a table is printed

    return json.dumps(json_clean(metrics), indent=2)


def emit(
    command: str,
    metrics: Any,
    out: str | Path | None = None,
    as_json: bool = False,
    stream: TextIO | None = None,
) -> None:
    """Print the end-of-run summary of ``teleop <command>``: the table, or the JSON."""
    stream = stream or sys.stdout
    body = to_json(metrics) if as_json else "\n".join(lines(command, metrics, out))
    print(body, file=stream, flush=True)
