"""The run directory contract of DESIGN.md, written atomically.

``metrics.json``, ``master.parquet``, ``slave.parquet`` (every cycle), ``recording.rrd``,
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
from deploy.analysis.metrics import compute_metrics, slave_impedance
from deploy.analysis.report import FigureJob, start_figures
from deploy.run.parts import LOG_PART_S, write_log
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
    master: Mapping[str, np.ndarray],
    slave: Mapping[str, np.ndarray],
    run_metrics: Mapping[str, Any],
    channel: Mapping[str, np.ndarray] | None = None,
    figures: bool = True,
    timings: dict[str, float] | None = None,
) -> Path:
    """Write the whole run directory and return its path.

    ``run_metrics`` holds the run's own facts (scenario, mode, td_s, wall_s, ...); the
    data-derived blocks are added here. ``timings``, when given, receives the wall
    seconds of each stage (tables, metrics, recording, figures: the wait for them after
    the rest, which they overlap).
    """
    final = Path(out_dir)
    partial = final.with_name(final.name + ".partial")
    if partial.exists():
        shutil.rmtree(partial)
    partial.mkdir(parents=True)
    job: FigureJob | None = None
    try:
        slave = with_joint_reference(slave)
        # The figures read their heading and the plane from config.toml: it goes first.
        (partial / "config.toml").write_text(to_toml(config), encoding="utf-8")
        if figures:
            with _timed(timings, "figures"):
                job = start_figures(partial, tables=(master, slave))
        _write_data(partial, config, master, slave, run_metrics, channel or {}, timings)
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
    master: Mapping[str, np.ndarray],
    slave: Mapping[str, np.ndarray],
    run_metrics: Mapping[str, Any],
    channel: Mapping[str, np.ndarray],
    timings: dict[str, float] | None,
) -> None:
    """The tables, metrics.json and recording.rrd of a run directory."""
    with _timed(timings, "tables"):
        import pyarrow as pa

        # A long run's tables in parts of LOG_PART_S each: no file grows with the run.
        part_rows = max(1, round(LOG_PART_S / config.period_s))
        write_log(partial / "master.parquet", master, part_rows)
        write_log(partial / "slave.parquet", slave, part_rows)
        pa.default_memory_pool().release_unused()  # the encoder's buffers, ~70 MB on 180 s
    with _timed(timings, "metrics"):
        metrics = dict(run_metrics)
        metrics.update(
            compute_metrics(
                master,
                slave,
                force_scale=config.master.force_scale,
                plane_z_m=config.environment.plane_z_m,
                period_s=config.period_s,
                # the target impedance (16) is the paper's law's; other schemes have none
                impedance=slave_impedance(config) if _target_impedance(config) else None,
            )
        )
        metrics["scheme"] = config.scheme.name
        metrics["plane_z_m"] = config.environment.plane_z_m
        metrics["force_scale"] = config.master.force_scale
        text = json.dumps(metrics, indent=2) + "\n"
        (partial / "metrics.json").write_text(text, encoding="utf-8")
    with _timed(timings, "recording"):
        from deploy.live.recording import write_recording

        write_recording(
            str(partial / "recording.rrd"),
            master,
            slave,
            channel,
            CATALYST_5,
            config.slave.position_scale,
            config.environment.plane_z_m,
        )


def _target_impedance(config: ScenarioConfig) -> bool:
    """Whether the run's slave realises the target impedance (16) (its scheme says so)."""
    return schemes.traits(config.scheme.name).target_impedance
