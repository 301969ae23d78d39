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


GATHER_FACTOR = 3.0
"""Memory a run's gather takes per byte of its tables in memory: the tables, the run
directory's copy of a column at a time, the metrics' and the recording's work arrays
(measured on a one-hour demo: about 2.2 GB of tables, under 7 GB at the peak)."""


def table_bytes(directory: str | Path, name: str) -> int:
    """Bytes log ``name`` of ``directory`` takes in memory, float64 columns (from the
    Parquet footers: nothing is read)."""
    import pyarrow.parquet as pq

    total = 0
    for f in log_files(directory, name):
        meta = pq.ParquetFile(f).metadata
        total += meta.num_rows * meta.num_columns * 8
    return total


def available_memory_bytes() -> int | None:
    """``MemAvailable`` of ``/proc/meminfo`` (None where there is none)."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def gather_problem(
    directory: str | Path, names: Iterable[str], available_b: int | None = None
) -> str | None:
    """Why the logs ``names`` of ``directory`` cannot be gathered in this machine's
    memory (None: they can). A run longer than memory allows keeps its logs, in parts,
    readable one part at a time, rather than being killed half-way through its gather."""
    need = GATHER_FACTOR * sum(table_bytes(directory, n) for n in names)
    free = available_memory_bytes() if available_b is None else available_b
    if free is None or need <= free:
        return None
    return (
        f"gathering its tables needs about {need / 2**30:.1f} GiB of memory, "
        f"{free / 2**30:.1f} GiB is available (each part reads alone: deploy.run.parts)"
    )
