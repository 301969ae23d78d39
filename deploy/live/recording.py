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


def write_recording(
    path: str,
    master: Mapping[str, np.ndarray],
    slave: Mapping[str, np.ndarray],
    channel: Mapping[str, Mapping[str, np.ndarray]],
    slave_params: ArmParameters,
    position_scale: float,
    plane_z_m: float,
    most_rows: int = RECORDING_ROWS,
) -> None:
    """A whole run held in memory into one .rrd (:class:`RecordingWriter` fed once)."""
    writer = RecordingWriter(
        path, len(slave["t"]), slave_params, position_scale, plane_z_m, most_rows
    )
    writer.add("master", master)
    writer.add("slave", slave)
    for direction, log in channel.items():
        writer.add_channel(direction, log)
    writer.close()


class RecordingWriter:
    """A run into one .rrd, fed its rows a chunk at a time: /master, /slave, /channel
    series and the /world scene.

    Memory does not grow with the run: each chunk is flushed to the file before the
    next (rerun would otherwise hold ~1 kB per cycle), and what is kept is bounded by
    ``most_rows``. A run of more than ``most_rows`` rows (``rows``: the slave's, known
    up front) is sent decimated: series as min/max pairs of buckets
    (:func:`decimate`), the scene at a stride as long. Buckets and the stride follow
    the run's rows, not the chunks: rows short of a whole bucket wait for the next
    chunk, so the recording is the same however the run is cut.
    """

    def __init__(
        self,
        path: str,
        rows: int,
        slave_params: ArmParameters,
        position_scale: float,
        plane_z_m: float,
        most_rows: int = RECORDING_ROWS,
    ) -> None:
        self.rec = open_recording(path)
        self.bucket = recording_bucket(rows, most_rows)
        self.stride = SCENE_STRIDE * self.bucket
        self.slave_params = slave_params
        self.position_scale = position_scale
        self._rows = {"master": 0, "slave": 0}  # rows sent so far, per station
        self._waiting: dict[str, list[Mapping[str, np.ndarray]]] = {"master": [], "slave": []}
        self._paths: dict[str, list[np.ndarray]] = {"master": [], "slave": []}
        log_static_scene(self.rec, plane_z_m)

    def add(self, role: str, chunk: Mapping[str, np.ndarray]) -> None:
        """The next rows of station ``role`` ("master" or "slave"), in order."""
        table = _joined([*self._waiting[role], chunk])
        n = len(table["t"])
        whole = n - n % self.bucket
        self._waiting[role] = [{c: v[whole:] for c, v in table.items()}] if whole < n else []
        if whole:
            self._send(role, {c: v[:whole] for c, v in table.items()})

    def add_channel(self, direction: str, log: Mapping[str, np.ndarray]) -> None:
        """The next rows of a channel's log of one direction (``t_in_s``, ``delay_s``:
        NaN where not relayed), as min/max pairs where the run is decimated."""
        keep = np.isfinite(log["delay_s"])
        table = decimate({"t": log["t_in_s"][keep], "delay_s": log["delay_s"][keep]}, self.bucket)
        if len(table["t"]):
            send_scalar(self.rec, f"/channel/{direction}/delay_s", table["t"], table["delay_s"])
            self.rec.flush()

    def close(self) -> None:
        """Send the rows still waiting and the whole tool paths; close the file."""
        for role, waiting in self._waiting.items():
            if waiting:
                self._send(role, _joined(waiting))
        colors = {"master": [40, 120, 230], "slave": [230, 120, 40]}
        for role, name in (("slave", "/world/slave/path"), ("master", "/world/master/path_scaled")):
            points = np.concatenate(self._paths[role]) if self._paths[role] else np.empty((0, 3))
            self.rec.log(name, rr.LineStrips3D([points], colors=[colors[role]]), static=True)
        self.rec.flush()
        self.rec.disconnect()

    def _send(self, role: str, table: Mapping[str, np.ndarray]) -> None:
        """Rows of a whole number of buckets (the last chunk: what is left)."""
        first = self._rows[role]
        self._rows[role] += len(table["t"])
        rows = _stride_rows(first, len(table["t"]), self.stride)
        series = decimate(table, self.bucket)
        if role == "master":
            for group in MASTER_SERIES:
                send_series(self.rec, "/master", series, (group,))
            send_joint_series(self.rec, "/master/tau_m", series, "tau_m")
            send_scalar(self.rec, "/master/phase", series["t"], series["phase"])
            _send_optional(self.rec, "/master", series, ("rx_delay_s", "period_ms", "mode"))
            self._paths["master"].append(_master_scene(self.rec, table, rows, self.position_scale))
        else:
            for group in SLAVE_SERIES:
                send_series(self.rec, "/slave", series, (group,))
            send_joint_series(self.rec, "/slave/tau", series, "tau")
            send_joint_series(self.rec, "/slave/q_s", series, "q_s")
            _send_optional(self.rec, "/slave", series, ("rx_delay_s", "period_ms", "mode"))
            self._paths["slave"].append(_slave_scene(self.rec, table, rows, self.slave_params))
        self.rec.flush()


def _joined(tables: Sequence[Mapping[str, np.ndarray]]) -> Mapping[str, np.ndarray]:
    """Tables of the same columns, one after the other, as one."""
    if len(tables) == 1:
        return tables[0]
    return {c: np.concatenate([t[c] for t in tables]) for c in tables[0]}


def _master_scene(
    rec: rr.RecordingStream, table: Mapping[str, np.ndarray], rows: np.ndarray, scale: float
) -> np.ndarray:
    """The master's tool (scaled by k_p) on ``rows`` into /world; its points."""
    x_m = _vectors(table, "x_m")[rows] * scale
    if rows.size:
        rec.send_columns(
            "/world/master/tool_scaled",
            indexes=[rr.TimeColumn(TIMELINE, duration=table["t"][rows])],
            columns=rr.Points3D.columns(positions=x_m),
        )
    return x_m


def _slave_scene(
    rec: rr.RecordingStream,
    table: Mapping[str, np.ndarray],
    rows: np.ndarray,
    params: ArmParameters,
) -> np.ndarray:
    """The slave's arm, tool and contact force on ``rows`` into /world; the tool points."""
    x_s = _vectors(table, "x_s")[rows]
    if not rows.size:
        return x_s
    idx = [rr.TimeColumn(TIMELINE, duration=table["t"][rows])]
    pts = arm_points(params, _joints(table, "q_s")[rows])
    rec.send_columns(
        "/world/slave/arm", indexes=idx, columns=rr.LineStrips3D.columns(strips=list(pts))
    )
    rec.send_columns("/world/slave/tool", indexes=idx, columns=rr.Points3D.columns(positions=x_s))
    rec.send_columns(
        "/world/slave/contact_force",
        indexes=idx,
        columns=rr.Arrows3D.columns(origins=x_s, vectors=-_vectors(table, "f_e")[rows] * 0.01),
    )
    return x_s


def recording_bucket(rows: int, most: int = RECORDING_ROWS) -> int:
    """Rows per min/max pair that keep a run of ``rows`` rows within ``most`` (1: all)."""
    return 1 if rows <= most else -(-2 * rows // most)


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
    rows = _stride_rows(first_row, len(table["t"]), rates.scene_stride)
    x_m = _master_scene(rec, table, rows, position_scale)
    if path is not None and rows.size:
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
    rows = _stride_rows(first_row, len(table["t"]), rates.scene_stride)
    x_s = _slave_scene(rec, table, rows, slave_params)
    if path is not None and rows.size:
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
