"""A log rolled into parts, read as one table.

A long run's logs are rolled into Parquet parts (``master.part0000.parquet``,
``master.part0001.parquet``, ...), so that no single file grows with the run: the
processes' logs as they are written (:class:`deploy.run.log_writer.ParquetSink`), the run
directory's tables when they are gathered (:func:`write_log`). A log of one part is
``master.parquet`` as before. :func:`read_log` reads either as one table, :func:`log_files`
lists the files.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np

from deploy.run.tables import RunTableError, Table, read_table, write_table

LOG_PART_S = 600.0
"""A log is rolled into a new part every this many seconds of rows (``--log-part-s``)."""


def part_path(path: Path, k: int) -> Path:
    """Part ``k`` of a log rolled into parts: ``master.part0000.parquet``, ..."""
    return path.with_name(f"{path.stem}.part{k:04d}{path.suffix}")


def log_files(directory: str | Path, name: str) -> list[Path]:
    """The files of log ``name`` (``master.parquet``) in ``directory``, in order."""
    directory = Path(directory)
    one = directory / name
    if one.is_file():
        return [one]
    stem, suffix = Path(name).stem, Path(name).suffix
    return sorted(directory.glob(f"{stem}.part[0-9][0-9][0-9][0-9]{suffix}"))


def read_log(directory: str | Path, name: str, required: Iterable[str] = ()) -> Table:
    """Log ``name`` of ``directory`` as one table, whether one file or parts."""
    files = log_files(directory, name)
    if not files:
        raise RunTableError(Path(directory) / name, "run table not found (nor its parts)")
    tables = [read_table(f, required) for f in files]
    if len(tables) == 1:
        return tables[0]
    return {c: np.concatenate([t[c] for t in tables]) for c in tables[0]}


def write_log(path: Path, table: Mapping[str, np.ndarray], part_rows: int) -> list[Path]:
    """``table`` as ``path`` if it has at most ``part_rows`` rows, else as parts of
    ``part_rows`` rows each (views of the columns, no copy); the files written."""
    n = len(next(iter(table.values()), ()))
    if n <= part_rows:
        write_table(path, table)
        return [path]
    files = []
    for k, a in enumerate(range(0, n, part_rows)):
        files.append(part_path(path, k))
        write_table(files[-1], {c: v[a : a + part_rows] for c, v in table.items()})
    return files
