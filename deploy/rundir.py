"""The run directory contract of DESIGN.md, written atomically.

``metrics.json``, ``master.parquet``, ``slave.parquet`` (every cycle), ``recording.rrd``,
``config.toml`` (the effective config) and ``figures/*.png``. Everything is written into
a sibling ``.partial`` directory first and renamed into place at the end, so a failed
or interrupted run never leaves a half-written run directory behind.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from common.arm import ik_yaw_pitch_pitch
from common.config import ScenarioConfig, to_toml
from common.recording import write_recording
from deploy.metrics import compute_metrics, slave_impedance
from deploy.report import make_figures
from deploy.tables import write_table
from slave_station.catalyst import CATALYST_5


def with_joint_reference(slave: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Slave table plus ``q_ref_1..3``: the joint reference from k_p x_m delayed (Fig. 6)."""
    x_ref = np.stack([slave[f"x_ref_{a}"] for a in "xyz"], axis=1)
    q_ref = ik_yaw_pitch_pitch(CATALYST_5, x_ref, elbow_up=True)
    out = dict(slave)
    for i in range(3):
        out[f"q_ref_{i + 1}"] = q_ref[:, i]
    return out


def write_run_dir(
    out_dir: str | Path,
    config: ScenarioConfig,
    master: Mapping[str, np.ndarray],
    slave: Mapping[str, np.ndarray],
    run_metrics: Mapping[str, Any],
    channel: Mapping[str, np.ndarray] | None = None,
    figures: bool = True,
) -> Path:
    """Write the whole run directory and return its path.

    ``run_metrics`` holds the run's own facts (scenario, mode, td_s, wall_s, ...); the
    data-derived blocks are added here.
    """
    final = Path(out_dir)
    partial = final.with_name(final.name + ".partial")
    if partial.exists():
        shutil.rmtree(partial)
    partial.mkdir(parents=True)
    try:
        slave = with_joint_reference(slave)
        write_table(partial / "master.parquet", master)
        write_table(partial / "slave.parquet", slave)
        pa.default_memory_pool().release_unused()  # the encoder's buffers, ~70 MB on 180 s
        (partial / "config.toml").write_text(to_toml(config), encoding="utf-8")
        metrics = dict(run_metrics)
        metrics.update(
            compute_metrics(
                master,
                slave,
                force_scale=config.master.force_scale,
                plane_z_m=config.environment.plane_z_m,
                period_s=config.period_s,
                impedance=slave_impedance(config),
            )
        )
        metrics["plane_z_m"] = config.environment.plane_z_m
        metrics["force_scale"] = config.master.force_scale
        text = json.dumps(metrics, indent=2) + "\n"
        (partial / "metrics.json").write_text(text, encoding="utf-8")
        write_recording(
            str(partial / "recording.rrd"),
            master,
            slave,
            channel or {},
            CATALYST_5,
            config.slave.position_scale,
            config.environment.plane_z_m,
        )
        if figures:
            make_figures(partial, tables=(master, slave))
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise
    if final.exists():
        shutil.rmtree(final)
    partial.rename(final)
    return final
