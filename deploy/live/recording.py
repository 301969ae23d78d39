"""Rerun recording of a run: columns of the per-cycle tables sent in batches.

Nothing here runs on the 1 ms path. A run's tables (or a chunk of rows, for live
streaming) are sent with ``send_columns`` on the ``sim_time`` timeline, one entity per
signal group, under ``/master``, ``/slave`` and ``/channel``; the 3D scene (plane, arm,
both tool paths, contact force) lives under ``/world``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Protocol

import numpy as np
import rerun as rr

from common.arm import ArmParameters, build_model
from common.telemetry import joint_columns, stack_columns, vector_columns


class Rates(Protocol):
    """How finely rows are sent live (:class:`deploy.live.stream.LiveRates`): rows per min/max
    pair of the series, rows per frame of the scene."""

    bucket: int
    scene_stride: int


LiveChunk = tuple[Mapping[str, np.ndarray], int, list | None]
"""Rows sent live: the table, the index of its first row in the run, the tool path the
chunk's points are appended to (None: no path kept)."""

TIMELINE = "sim_time"

MASTER_SERIES = ("x_m", "xd_hat_m", "xd_true_m", "xdd_hat_m", "f_h", "f_e_delayed", "x_d")
SLAVE_SERIES = ("x_s", "x_ref", "xd_hat_s", "xd_true_s", "xdd_hat_s", "f_e", "iq", "omega")
SCENE_STRIDE = 20  # 3D scene every 20 cycles (50 Hz) keeps the recording small
RECORDING_ROWS = 600_000
"""Rows of a station a recording.rrd holds at most (10 min at 1 kHz): a longer run's
series are sent as min/max pairs of buckets (:func:`decimate`: every spike stays
visible) and its scene at a stride as long; every cycle stays in the Parquet tables."""
LIVE_MASTER_SERIES = ("f_h", "f_e_delayed")
LIVE_SLAVE_SERIES = ("x_s", "x_ref", "xd_hat_s", "xd_true_s", "f_e", "iq", "omega")
"""What the live stream carries: what the layout shows (recording.rrd keeps everything).
Each entity is a chunk per batch the viewer must index: fewer is what keeps it live."""


def open_recording(path: str, application_id: str = "teleop") -> rr.RecordingStream:
    """A recording stream writing to ``path`` (.rrd), with the default layout."""
    rec = rr.RecordingStream(application_id)
    rec.save(path, default_blueprint=blueprint())
    return rec


SCENE_VIEW = "slave arm, plane, paths (master x k_p)"
SERIES_VIEWS = (
    ("slave x_s vs k_p x_m delayed (m)", ("/slave/x_s", "/slave/x_ref")),
    ("forces: F_h, F_e^Td, F_e (N)", ("/master/f_h", "/master/f_e_delayed", "/slave/f_e")),
    ("sliding variable I_q (N)", ("/slave/iq",)),
    ("extended error Omega (m/s)", ("/slave/omega",)),
    ("velocity: estimate vs truth (m/s)", ("/slave/xd_hat_s", "/slave/xd_true_s")),
    ("slave torques (N m)", ("/slave/tau",)),
    ("link delay: configured vs each sample's (s)", ("/channel/**", "/slave/rx_delay_s")),
    ("loop periods (ms)", ("/master/period_ms", "/slave/period_ms")),
    ("mode: 0 engaged, 1 hold, 2 fault", ("/master/mode", "/slave/mode")),
)
"""The curated layout's time-series views: title, entity paths."""


def view_names() -> list[str]:
    """The titles of the curated layout's views (what a viewer showing it lists)."""
    return [SCENE_VIEW, *(name for name, _ in SERIES_VIEWS)]


def blueprint():
    """The viewer layout: the 3D scene on the left, the signals that matter on the right."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(name=SCENE_VIEW, origin="/world"),
            rrb.Grid(
                *(
                    rrb.TimeSeriesView(name=name, origin="/", contents=list(paths))
                    for name, paths in SERIES_VIEWS
                ),
                grid_columns=2,
            ),
            column_shares=[2, 3],
        ),
        collapse_panels=True,
    )


def log_static_scene(rec: rr.RecordingStream, plane_z_m: float) -> None:
    """The virtual plane, a translucent slab under z = plane_z_m."""
    rec.log(
        "/world/plane",
        rr.Boxes3D(
            centers=[[0.3, 0.0, plane_z_m - 0.005]],
            half_sizes=[[0.25, 0.25, 0.005]],
            colors=[[120, 160, 220, 80]],
        ),
        static=True,
    )


def _vectors(table: Mapping[str, np.ndarray], name: str) -> np.ndarray:
    return stack_columns(table, vector_columns(name))


def _joints(table: Mapping[str, np.ndarray], name: str) -> np.ndarray:
    return stack_columns(table, joint_columns(name))


def decimate(table: Mapping[str, np.ndarray], bucket: int) -> dict[str, np.ndarray]:
    """Two rows per ``bucket`` rows: each column's min and max over the bucket.

    The pair is stamped at the bucket's first and last time, in the order the column went
    (min first where it rose, max first where it fell), so a smooth signal keeps its shape
    and a one-cycle spike stays visible at a tenth of the rows (``bucket`` 10). NaNs are
    ignored (a bucket of NaN stays NaN). A last partial bucket counts as one bucket;
    ``bucket`` <= 1 returns the table as it is.
    """
    n = len(table["t"])
    if bucket <= 1 or n == 0:
        return dict(table)
    starts = np.arange(0, n, bucket)
    ends = np.minimum(starts + bucket, n) - 1
    out: dict[str, np.ndarray] = {}
    for name, col in table.items():
        col = np.asarray(col, dtype=float)
        if name == "t":
            out[name] = np.column_stack([col[starts], col[ends]]).ravel()
            continue
        with np.errstate(invalid="ignore"):
            lo, hi = np.fmin.reduceat(col, starts), np.fmax.reduceat(col, starts)
        rising = col[ends] >= col[starts]
        first, second = np.where(rising, lo, hi), np.where(rising, hi, lo)
        out[name] = np.column_stack([first, second]).ravel()
    return out


def send_series(
    rec: rr.RecordingStream, prefix: str, table: Mapping[str, np.ndarray], groups: Sequence[str]
) -> None:
    """Send each 3-vector group (``name_x/_y/_z``) as a 3-series Scalars entity."""
    index = [rr.TimeColumn(TIMELINE, duration=table["t"])]
    for name in groups:
        if f"{name}_x" in table:
            rec.send_columns(
                f"{prefix}/{name}",
                indexes=index,
                columns=rr.Scalars.columns(scalars=_vectors(table, name)),
            )


def send_joint_series(
    rec: rr.RecordingStream, path: str, table: Mapping[str, np.ndarray], name: str
) -> None:
    """Send joint quantities ``name_1..3`` as a 3-series Scalars entity."""
    index = [rr.TimeColumn(TIMELINE, duration=table["t"])]
    rec.send_columns(path, indexes=index, columns=rr.Scalars.columns(scalars=_joints(table, name)))


def send_scalar(rec: rr.RecordingStream, path: str, t: np.ndarray, values: np.ndarray) -> None:
    """One scalar series."""
    rec.send_columns(
        path,
        indexes=[rr.TimeColumn(TIMELINE, duration=t)],
        columns=rr.Scalars.columns(scalars=values),
    )


def arm_points(params: ArmParameters, q: np.ndarray) -> np.ndarray:
    """Base, shoulder, elbow and tool positions for joint angles ``q`` (N, 3) -> (N, 4, 3)."""
    import pinocchio as pin

    model, tool = build_model(params)
    data = model.createData()
    out = np.empty((len(q), 4, 3))
    for i, qi in enumerate(q):
        pin.forwardKinematics(model, data, qi)
        pin.updateFramePlacement(model, data, tool)
        out[i, 0] = data.oMi[1].translation
        out[i, 1] = data.oMi[2].translation
        out[i, 2] = data.oMi[3].translation
        out[i, 3] = data.oMf[tool].translation
    return out


def send_scene(
    rec: rr.RecordingStream,
    master: Mapping[str, np.ndarray],
    slave: Mapping[str, np.ndarray],
    slave_params: ArmParameters,
    position_scale: float,
    stride: int = SCENE_STRIDE,
) -> None:
    """3D scene: slave arm, both tool paths (master scaled by k_p) and the contact force,
    every ``stride`` cycles."""
    s = slice(None, None, stride)
    t_s = slave["t"][s]
    idx = [rr.TimeColumn(TIMELINE, duration=t_s)]
    pts = arm_points(slave_params, _joints(slave, "q_s")[s])
    rec.send_columns(
        "/world/slave/arm", indexes=idx, columns=rr.LineStrips3D.columns(strips=list(pts))
    )
    rec.send_columns(
        "/world/slave/tool",
        indexes=idx,
        columns=rr.Points3D.columns(positions=_vectors(slave, "x_s")[s]),
    )
    x_m = _vectors(master, "x_m")[s] * position_scale
    master_index = [rr.TimeColumn(TIMELINE, duration=master["t"][s])]
    rec.send_columns(
        "/world/master/tool_scaled",
        indexes=master_index,
        columns=rr.Points3D.columns(positions=x_m),
    )
    rec.send_columns(
        "/world/slave/contact_force",
        indexes=idx,
        columns=rr.Arrows3D.columns(
            origins=_vectors(slave, "x_s")[s], vectors=-_vectors(slave, "f_e")[s] * 0.01
        ),
    )
    # Whole paths, static, for the overview.
    slave_path = rr.LineStrips3D([_vectors(slave, "x_s")[s]], colors=[[230, 120, 40]])
    rec.log("/world/slave/path", slave_path, static=True)
    master_path = rr.LineStrips3D([x_m], colors=[[40, 120, 230]])
    rec.log("/world/master/path_scaled", master_path, static=True)


def write_recording(
    path: str,
    master: Mapping[str, np.ndarray],
    slave: Mapping[str, np.ndarray],
    channel: Mapping[str, np.ndarray],
    slave_params: ArmParameters,
    position_scale: float,
    plane_z_m: float,
    most_rows: int = RECORDING_ROWS,
) -> None:
    """A whole run into one .rrd: /master, /slave, /channel series and the /world scene.

    Each group is flushed to the file before the next is sent, so that a long run does
    not hold the whole recording in rerun's buffers (it would add ~1 kB per cycle). A
    run of more than ``most_rows`` rows is sent decimated (a one-hour run in
    a sixth of the time, and a sixth of the file).
    """
    rec = open_recording(path)
    bucket = recording_bucket(len(slave["t"]), most_rows)
    whole = (master, slave)  # the scene: rows at a stride, not min/max pairs
    master, slave = decimate(master, bucket), decimate(slave, bucket)
    steps = [
        lambda: log_static_scene(rec, plane_z_m),
        *(lambda g=g: send_series(rec, "/master", master, (g,)) for g in MASTER_SERIES),
        lambda: send_joint_series(rec, "/master/tau_m", master, "tau_m"),
        lambda: send_scalar(rec, "/master/phase", master["t"], master["phase"]),
        *(lambda g=g: send_series(rec, "/slave", slave, (g,)) for g in SLAVE_SERIES),
        lambda: send_joint_series(rec, "/slave/tau", slave, "tau"),
        lambda: send_joint_series(rec, "/slave/q_s", slave, "q_s"),
        *(
            lambda p=p, t=t: _send_optional(rec, p, t, ("rx_delay_s", "period_ms", "mode"))
            for p, t in (("/master", master), ("/slave", slave))
        ),
        *(lambda d=d: _send_channel(rec, channel, d) for d in ("m2s", "s2m")),
        lambda: send_scene(rec, *whole, slave_params, position_scale, SCENE_STRIDE * bucket),
    ]
    for step in steps:
        step()
        rec.flush()
    rec.disconnect()


def recording_bucket(rows: int, most: int = RECORDING_ROWS) -> int:
    """Rows per min/max pair that keep a run of ``rows`` rows within ``most`` (1: all)."""
    return 1 if rows <= most else -(-2 * rows // most)


def _send_channel(
    rec: rr.RecordingStream, channel: Mapping[str, np.ndarray], direction: str
) -> None:
    t = channel.get(f"{direction}_t")
    if t is not None and len(t):
        send_scalar(rec, f"/channel/{direction}/delay_s", t, channel[f"{direction}_delay_s"])


# ----------------------------------------------------------- live (chunks of rows)


def _send_optional(
    rec: rr.RecordingStream, prefix: str, table: Mapping[str, np.ndarray], names: Sequence[str]
) -> None:
    """Scalar columns sent only when the table has them (e.g. ``period_ms`` in real time)."""
    for name in names:
        values = table.get(name)
        if values is not None and len(values):
            keep = np.isfinite(values)
            if keep.any():
                send_scalar(rec, f"{prefix}/{name}", table["t"][keep], values[keep])


def _stride_rows(first_row: int, n: int, stride: int = SCENE_STRIDE) -> np.ndarray:
    """Indices (into a chunk starting at global row ``first_row``) on the scene stride."""
    start = (-first_row) % stride
    return np.arange(start, n, stride)


def send_master_rows(
    rec: rr.RecordingStream, chunk: LiveChunk, rates: Rates, position_scale: float
) -> None:
    """A chunk of master rows: the shown /master series (decimated), the tool in /world."""
    table, first_row, path = chunk
    series = decimate(table, rates.bucket)
    send_series(rec, "/master", series, LIVE_MASTER_SERIES)
    _send_optional(rec, "/master", series, ("mode",))
    s = _stride_rows(first_row, len(table["t"]), rates.scene_stride)
    if s.size:
        x_m = _vectors(table, "x_m")[s] * position_scale
        rec.send_columns(
            "/world/master/tool_scaled",
            indexes=[rr.TimeColumn(TIMELINE, duration=table["t"][s])],
            columns=rr.Points3D.columns(positions=x_m),
        )
        if path is not None:
            path.append(x_m)


def send_slave_rows(
    rec: rr.RecordingStream, chunk: LiveChunk, rates: Rates, slave_params: ArmParameters
) -> None:
    """A chunk of slave rows: the shown /slave series (decimated); arm, tool, force in
    /world."""
    table, first_row, path = chunk
    series = decimate(table, rates.bucket)
    send_series(rec, "/slave", series, LIVE_SLAVE_SERIES)
    send_joint_series(rec, "/slave/tau", series, "tau")
    _send_optional(rec, "/slave", series, ("rx_delay_s", "mode"))
    s = _stride_rows(first_row, len(table["t"]), rates.scene_stride)
    if s.size:
        idx = [rr.TimeColumn(TIMELINE, duration=table["t"][s])]
        pts = arm_points(slave_params, _joints(table, "q_s")[s])
        x_s = _vectors(table, "x_s")[s]
        rec.send_columns(
            "/world/slave/arm", indexes=idx, columns=rr.LineStrips3D.columns(strips=list(pts))
        )
        rec.send_columns(
            "/world/slave/tool", indexes=idx, columns=rr.Points3D.columns(positions=x_s)
        )
        rec.send_columns(
            "/world/slave/contact_force",
            indexes=idx,
            columns=rr.Arrows3D.columns(origins=x_s, vectors=-_vectors(table, "f_e")[s] * 0.01),
        )
        if path is not None:
            path.append(x_s)


def send_path(
    rec: rr.RecordingStream, role: str, t: float, points: np.ndarray, position_scale: float = 1.0
) -> None:
    """The tool path so far as one strip at time ``t`` (live overview of the paths)."""
    name, color = (
        ("/world/master/path_scaled", [40, 120, 230])
        if role == "master"
        else ("/world/slave/path", [230, 120, 40])
    )
    rec.set_time(TIMELINE, duration=t)
    rec.log(name, rr.LineStrips3D([points], colors=[color]))
