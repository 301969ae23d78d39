"""A log rolled into parts, read as one table.

A long run's logs are rolled into Parquet parts (``master.part0000.parquet``,
``master.part0001.parquet``, ...), so that no single file grows with the run: the
processes' logs and the run directory's tables are both written a row group at a time
by :class:`deploy.run.log_writer.ParquetSink`; :func:`write_log` writes a table held
whole the same way. A log of one part is ``master.parquet`` as before. :func:`iter_log`
(and :class:`LogSource`) read a log of any length a chunk at a time, :func:`read_log`
whole; :func:`log_files` lists the files.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping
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


CHUNK_ROWS = 60_000
"""Rows a log is read in by :func:`iter_log` (1 min at 1 kHz, ~45 MB of a station)."""


def log_rows(directory: str | Path, name: str) -> int:
    """Rows of log ``name`` of ``directory`` (from the Parquet footers: nothing is read)."""
    import pyarrow.parquet as pq

    return sum(pq.ParquetFile(f).metadata.num_rows for f in log_files(directory, name))


def log_columns(directory: str | Path, name: str) -> list[str]:
    """The columns of log ``name`` (of its first part); raises if it has no file."""
    import pyarrow.parquet as pq

    files = log_files(directory, name)
    if not files:
        raise RunTableError(Path(directory) / name, "run table not found (nor its parts)")
    try:
        return list(pq.read_schema(files[0]).names)
    except Exception as exc:  # pyarrow raises several types for a corrupt file
        raise RunTableError(files[0], f"cannot read parquet: {exc}") from None


def iter_log(
    directory: str | Path,
    name: str,
    rows: int = CHUNK_ROWS,
    columns: Iterable[str] | None = None,
    required: Iterable[str] = (),
) -> Iterator[Table]:
    """Log ``name`` of ``directory`` in chunks of exactly ``rows`` rows (the last one
    shorter; none for an empty log), across its parts: a run of any length read in the
    memory of one chunk. ``columns``: those to read (default all); ``required`` are
    checked first, naming the file."""
    import pyarrow.parquet as pq

    have = log_columns(directory, name)
    missing = [c for c in required if c not in have]
    if missing:
        raise RunTableError(
            log_files(directory, name)[0],
            f"missing required column(s): {', '.join(missing)}",
            columns=missing,
        )
    names = have if columns is None else [c for c in columns if c in have]
    held: list[Table] = []
    n_held = 0
    for f in log_files(directory, name):
        try:
            batches = pq.ParquetFile(f).iter_batches(batch_size=rows, columns=names)
            for batch in batches:
                held.append({c: batch.column(i).to_numpy() for i, c in enumerate(names)})
                n_held += batch.num_rows
                while n_held >= rows:
                    chunk, held, n_held = _split(held, rows)
                    yield chunk
        except Exception as exc:  # pyarrow raises several types for a corrupt part
            raise RunTableError(f, f"cannot read parquet: {exc}") from None
    if n_held:
        yield _split(held, n_held)[0]


class LogSource:
    """One log read in chunks: a table held in memory, or a log on disk (a file or parts).

    What post-processing takes, so that a lockstep run's tables (held) and a real-time
    run of any length (on disk, read :data:`CHUNK_ROWS` at a time) go the same way.
    """

    def __init__(
        self,
        table: Mapping[str, np.ndarray] | None = None,
        directory: str | Path | None = None,
        name: str = "",
    ) -> None:
        if (table is None) == (directory is None):
            raise ValueError("a LogSource is a table or a directory and a name, not both")
        self.table = table
        self.directory = None if directory is None else Path(directory)
        self.name = name

    @classmethod
    def of(cls, log: LogSource | Mapping[str, np.ndarray]) -> LogSource:
        """``log`` itself, or a held table as a LogSource."""
        return log if isinstance(log, LogSource) else cls(table=log)

    @property
    def rows(self) -> int:
        """Rows of the log (from the footers, for one on disk)."""
        if self.table is not None:
            return len(next(iter(self.table.values()), ()))
        return log_rows(self.directory, self.name)

    def columns(self) -> list[str]:
        """The log's columns."""
        if self.table is not None:
            return list(self.table)
        return log_columns(self.directory, self.name)

    def chunks(
        self, rows: int = CHUNK_ROWS, columns: Iterable[str] | None = None
    ) -> Iterator[Table]:
        """The log in chunks of ``rows`` rows (views of a held table; read from disk)."""
        if self.table is None:
            yield from iter_log(self.directory, self.name, rows, columns)
            return
        names = list(self.table) if columns is None else [c for c in columns if c in self.table]
        for a in range(0, self.rows, rows):
            yield {c: np.asarray(self.table[c])[a : a + rows] for c in names}

    def __repr__(self) -> str:
        where = "held" if self.table is not None else str(self.directory / self.name)
        return f"LogSource({where})"


def _split(held: list[Table], rows: int) -> tuple[Table, list[Table], int]:
    """The first ``rows`` rows of the tables ``held`` as one, and what is left."""
    whole = held[0]
    if len(held) > 1:
        whole = {c: np.concatenate([t[c] for t in held]) for c in held[0]}
    n = len(next(iter(whole.values())))
    chunk = {c: v[:rows] for c, v in whole.items()}
    rest = [{c: v[rows:] for c, v in whole.items()}] if n > rows else []
    return chunk, rest, n - rows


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
