"""The run directory contract of DESIGN.md, written atomically.

``metrics.json``, ``master.parquet``, ``slave.parquet`` (every cycle; a long run's in
parts, :mod:`deploy.run.parts`), ``recording.rrd``,
``config.toml`` (the effective config) and ``figures/*.png``. Everything is written into
a sibling ``.partial`` directory first and renamed into place at the end, so a failed
or interrupted run never leaves a half-written run directory behind.
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from common import schemes
from common.arm import ik_yaw_pitch_pitch
from common.config import ScenarioConfig, to_toml
from deploy.analysis.metrics import RunMetrics, slave_impedance
from deploy.analysis.report import FigureJob, start_figures, thin_log
from deploy.run.log_writer import ParquetSink
from deploy.run.parts import CHUNK_ROWS, LOG_PART_S, LogSource
from slave_station.catalyst import CATALYST_5

# pyarrow and rerun (deploy.live.recording) are imported where used: ~0.4 s that a forked
# figure helper, started first, overlaps, instead of the CLI paying it before the loop.


def with_joint_reference(slave: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Slave table plus ``q_ref_1..3``: the joint reference from k_p x_m delayed (Fig. 6)."""
    x_ref = np.stack([slave[f"x_ref_{a}"] for a in "xyz"], axis=1)
    q_ref = ik_yaw_pitch_pitch(CATALYST_5, x_ref, elbow_up=True)
    out = dict(slave)
    for i in range(3):
        out[f"q_ref_{i + 1}"] = q_ref[:, i]
    return out


@contextmanager
def _timed(timings: dict[str, float] | None, stage: str) -> Iterator[None]:
    """Add the wall time of the block to ``timings[stage]`` (when timings is given)."""
    t0 = time.perf_counter()
    try:
        yield
    finally:
        if timings is not None:
            timings[stage] = timings.get(stage, 0.0) + time.perf_counter() - t0


def write_run_dir(
    out_dir: str | Path,
    config: ScenarioConfig,
    master: LogSource | Mapping[str, np.ndarray],
    slave: LogSource | Mapping[str, np.ndarray],
    run_metrics: Mapping[str, Any],
    channel: Mapping[str, LogSource | Mapping[str, np.ndarray]] | None = None,
    figures: bool = True,
    timings: dict[str, float] | None = None,
    part_s: float = LOG_PART_S,
    chunk_rows: int = CHUNK_ROWS,
) -> Path:
    """Write the whole run directory and return its path.

    ``master`` and ``slave``: the stations' tables, held or on disk (a real-time run's
    logs, in parts); ``channel``: per direction the channel's log (``t_in_s``,
    ``delay_s``). Everything is made in one pass over ``chunk_rows`` rows at a time
    (the tables, in parts of ``part_s`` of rows; the metrics; the recording), the
    figures from every k-th row: the memory of a run of any length is that of a chunk.
    ``run_metrics`` holds the run's own facts (scenario, mode, td_s, wall_s, ...); the
    data-derived blocks are added here.
    ``timings``, when given, receives the wall seconds of each stage (tables, metrics,
    recording, figures: the wait for them after the rest, which they overlap).
    """
    final = Path(out_dir)
    partial = final.with_name(final.name + ".partial")
    if partial.exists():
        shutil.rmtree(partial)
    partial.mkdir(parents=True)
    master, slave = LogSource.of(master), LogSource.of(slave)
    job: FigureJob | None = None
    try:
        # The figures read their heading and the plane from config.toml: it goes first.
        (partial / "config.toml").write_text(to_toml(config), encoding="utf-8")
        if figures:
            with _timed(timings, "figures"):
                thinned = (thin_log(master), with_joint_reference(thin_log(slave)))
                job = start_figures(partial, tables=thinned)
        rows = (chunk_rows, max(1, round(part_s / config.period_s)))
        _write_data(partial, config, (master, slave), run_metrics, channel or {}, rows, timings)
        if job is not None:
            with _timed(timings, "figures"):
                job.finish()
    except BaseException:
        if job is not None:
            job.cancel()
        shutil.rmtree(partial, ignore_errors=True)
        raise
    if final.exists():
        shutil.rmtree(final)
    partial.rename(final)
    return final


def _write_data(
    partial: Path,
    config: ScenarioConfig,
    stations: tuple[LogSource, LogSource],
    run_metrics: Mapping[str, Any],
    channel: Mapping[str, LogSource | Mapping[str, np.ndarray]],
    rows: tuple[int, int],
    timings: dict[str, float] | None,
) -> None:
    """The tables, metrics.json and recording.rrd of a run directory, in one pass over
    ``rows`` = (chunk_rows, part_rows): read a chunk at a time, the tables in parts."""
    import pyarrow as pa

    from deploy.live.recording import RecordingWriter

    master, slave = stations
    chunk_rows, part_rows = rows
    metrics = RunMetrics(
        force_scale=config.master.force_scale,
        plane_z_m=config.environment.plane_z_m,
        period_s=config.period_s,
        # the target impedance (16) is the paper's law's; other schemes have none
        impedance=slave_impedance(config) if _target_impedance(config) else None,
    )
    with _timed(timings, "recording"):
        recording = RecordingWriter(
            str(partial / "recording.rrd"),
            slave.rows,
            CATALYST_5,
            config.slave.position_scale,
            config.environment.plane_z_m,
        )
    for role, log, add in (
        ("master", master, metrics.add_master),
        ("slave", slave, metrics.add_slave),
    ):
        table = ParquetSink(partial / f"{role}.parquet", part_rows)
        for chunk in log.chunks(chunk_rows):
            if role == "slave":
                chunk = with_joint_reference(chunk)
            with _timed(timings, "tables"):
                table.write(chunk)
            with _timed(timings, "metrics"):
                add(chunk)
            with _timed(timings, "recording"):
                recording.add(role, chunk)
        with _timed(timings, "tables"):
            table.close({c: np.empty(0) for c in log.columns()})
    pa.default_memory_pool().release_unused()  # the encoder's buffers, ~70 MB on 180 s
    with _timed(timings, "recording"):
        for direction, log in channel.items():
            for chunk in LogSource.of(log).chunks(chunk_rows, columns=("t_in_s", "delay_s")):
                recording.add_channel(direction, chunk)
        recording.close()
    with _timed(timings, "metrics"):
        _write_metrics(partial, config, run_metrics, metrics.result())


def _write_metrics(
    partial: Path, config: ScenarioConfig, run_metrics: Mapping[str, Any], derived: dict
) -> None:
    """metrics.json: the run's own facts, the data-derived blocks, what the run was."""
    metrics = {**run_metrics, **derived}
    metrics["scheme"] = config.scheme.name
    metrics["plane_z_m"] = config.environment.plane_z_m
    metrics["force_scale"] = config.master.force_scale
    text = json.dumps(metrics, indent=2) + "\n"
    (partial / "metrics.json").write_text(text, encoding="utf-8")


def _target_impedance(config: ScenarioConfig) -> bool:
    """Whether the run's slave realises the target impedance (16) (its scheme says so)."""
    return schemes.traits(config.scheme.name).target_impedance
