"""Run tables and summaries on disk: the one Parquet writer and reader, the JSON writer.

Every file is written atomically (a temporary file renamed into place), so a reader
never sees half a table.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from common.errors import TeleopError

Table = dict[str, np.ndarray]


class RunTableError(TeleopError):
    """A run table is missing, unreadable, or lacks a column; names the file and columns."""

    def __init__(self, path: str | Path, problem: str, columns: Sequence[str] = ()) -> None:
        self.path = str(path)
        self.columns = tuple(columns)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


PARQUET_OPTIONS = {"compression": "zstd", "use_dictionary": False}
"""How every table is written: zstd, no dictionary pages (the columns are floats that
rarely repeat: pyarrow's dictionary attempt cost 4x the time of the write and made the
file 30 % larger; measured on 60 000 slave rows: 231 ms and 17.3 MB with it, 55 ms and
13.4 MB without)."""


def arrow_table(table: Mapping[str, np.ndarray]) -> Any:
    """A table as pyarrow writes it: ``phase`` an integer column, the rest as they are
    (contiguous float64 columns, as CycleLog's column-major ones, wrapped, not copied)."""
    import pyarrow as pa

    return pa.table(
        {
            name: (v.astype(np.int8) if name == "phase" else np.ascontiguousarray(v))
            for name, v in table.items()
        }
    )


def write_table(path: Path, table: Mapping[str, np.ndarray]) -> None:
    """One Parquet file (:data:`PARQUET_OPTIONS`); ``phase`` stays an integer column."""
    import pyarrow.parquet as pq

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    pq.write_table(arrow_table(table), tmp, **PARQUET_OPTIONS)
    os.replace(tmp, path)


def read_table(path: str | Path, required: Iterable[str] = ()) -> Table:
    """Read one Parquet file into ``{column: 1-D numpy array}``, checking ``required``."""
    import pyarrow.parquet as pq

    path = Path(path)
    if not path.is_file():
        raise RunTableError(path, "run table not found")
    try:
        names = pq.read_schema(path).names
    except Exception as exc:  # pyarrow raises several types for a corrupt file
        raise RunTableError(path, f"cannot read parquet: {exc}") from None
    missing = [c for c in required if c not in names]
    if missing:
        raise RunTableError(
            path, f"missing required column(s): {', '.join(missing)}", columns=missing
        )
    try:
        parquet = pq.ParquetFile(path)
        # One column at a time: peak memory is the table plus one column, not twice it.
        return {name: parquet.read(columns=[name]).column(0).to_numpy() for name in names}
    except Exception as exc:
        raise RunTableError(path, f"cannot read parquet: {exc}") from None


def json_clean(v: Any) -> Any:
    """``v`` as JSON can hold it: keys as strings, tuples as lists, non-finite floats as
    None, numpy scalars as Python numbers."""
    if isinstance(v, dict):
        return {str(k): json_clean(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [json_clean(x) for x in v]
    if isinstance(v, float | np.floating):
        return float(v) if math.isfinite(v) else None
    if isinstance(v, np.integer):
        return int(v)
    return v


def write_json(path: Path, data: Mapping[str, Any]) -> None:
    """Write JSON (NaN and inf become null), atomically."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(json_clean(dict(data)), indent=2) + "\n")
    os.replace(tmp, path)
