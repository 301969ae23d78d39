"""The disk log writer: a low-priority child that streams a process's logs to Parquet.

Job ``log_writer`` of :mod:`deploy.child` (the protocol: start, ready, stop, summary),
started by :class:`LogWriter`. A real-time process logs into a shared-memory block
(:class:`common.live.SharedBlock`: the station's cycle rows, its delivery audit and the
runner's loop periods; the channel's two delay logs) and bumps a row count after each
row; this child, in its own interpreter (no GIL shared with the loop, no file I/O on
the 1 ms path), maps the block (then says ``WRITER_READY``: the parent's loop starts
only after that, or after a bound) and appends the rows committed since its last pass
as one Parquet row group every ``interval_s`` (1 s) to a hidden
``.<name>.<pid>.partial`` file under ``--out``. When the parent sets ``WRITER_DONE``
(the loop ended, cleanly or by an exception) or dies (its pid and start time, given at
the start, no longer name a live process: kill -9, a crash in C -- seen however late
the writer got going), it writes every row still committed, closes the file (footer)
and renames it to ``<name>`` -- the same file, columns and types
:func:`deploy.tables.write_table` writes -- so a crash loses at most the rows staged in
the log (64 cycles), never more than a second. After a parent's death it also leaves
``<role>.json`` with a ``crashed`` record (the parent writes its own summary only once
the log is closed).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from common.live import WRITER_DONE, WRITER_READY, SharedBlock
from deploy.child import Child

FINISH = 1
"""``WRITER_DONE`` value: the loop ended; write the rest and close the files."""
DISCARD = 2
"""``WRITER_DONE`` value: no run happened (no channel, stopped before the start)."""
INTERVAL_S = 1.0
STOP_TIMEOUT_S = 20.0


class Source:
    """One log in the block and the Parquet file it goes to; :meth:`take` the new rows."""

    def __init__(self, name: str, count: np.ndarray) -> None:
        self.name = name
        self.count = count  # the loop's committed row count (one shared int64 cell)
        self.cursor = 0

    def committed(self) -> int:
        """Rows the loop has committed (complete, never written again)."""
        return int(self.count[0])

    def take(self, final: bool, clean: bool) -> dict[str, np.ndarray] | None:
        """The columns of the rows not yet taken, or None; ``final``: all of them."""
        n = self.committed()
        stop = n if final else self.ready(n)
        if stop <= self.cursor:
            return None
        table = self.columns(self.cursor, stop, final and not clean)
        self.cursor = stop
        return table

    def ready(self, n: int) -> int:
        """Rows below this are complete while the loop runs."""
        return n

    def columns(self, start: int, stop: int, crashed: bool) -> dict[str, np.ndarray]:
        """Rows ``start:stop`` as named columns."""
        raise NotImplementedError

    def last_t_s(self) -> float | None:
        """Grid time (s) of the last committed row, for a crash record."""
        raise NotImplementedError


class StationSource(Source):
    """A station's cycle rows + ``period_ms`` + the delivery audit: ``<role>.parquet``."""

    def __init__(
        self, name: str, count: np.ndarray, columns: Sequence[str], block: SharedBlock
    ) -> None:
        super().__init__(name, count)
        self.names = list(columns)
        self.rows = block.arrays["rows"]
        self.audit = block.arrays["audit"]
        self.periods = block.arrays["period_ns"]

    def ready(self, n: int) -> int:
        """All but the newest committed row: it may still lack its period."""
        # The runner stores a cycle's period after its tick returns.
        return n - 1

    def columns(self, start: int, stop: int, crashed: bool) -> dict[str, np.ndarray]:
        """Node columns, then ``period_ms`` (NaN on row 0) and the delivery audit."""
        rows = self.rows
        out = {c: rows[start:stop, i] for i, c in enumerate(self.names)}
        idx = np.arange(start, stop)
        period = self.periods[idx % self.periods.shape[0]] * 1e-6
        period[idx == 0] = np.nan  # cycle 0 has no previous cycle
        if crashed:
            period[-1] = np.nan  # the loop may have died before storing it
        out["period_ms"] = period
        audit = self.audit[start:stop]
        out["rx_newest_seq"] = audit[:, 0].copy()
        out["rx_accepted"] = audit[:, 1].copy()
        out["playout_hold_ms"] = audit[:, 2] * 1e-6
        return out

    def last_t_s(self) -> float | None:
        """``t`` of the last committed row."""
        n = self.committed()
        return float(self.rows[n - 1, self.names.index("t")]) if n else None


class DirectionSource(Source):
    """One channel direction's delay log: ``channel_<direction>.parquet``."""

    def __init__(
        self, name: str, count: np.ndarray, columns: Sequence[str], log: np.ndarray
    ) -> None:
        super().__init__(name, count)
        self.names = list(columns)
        self.log = log

    def columns(self, start: int, stop: int, crashed: bool) -> dict[str, np.ndarray]:
        """The log's columns (``seq``, ``t_in_s``, ``t_out_s``, ``delay_s``)."""
        rows = self.log[start:stop]
        return {c: rows[:, i].copy() for i, c in enumerate(self.names)}

    def last_t_s(self) -> float | None:
        """``t_in_s`` of the last committed row."""
        n = self.committed()
        return float(self.log[n - 1, self.names.index("t_in_s")]) if n else None


class ParquetSink:
    """One Parquet file written a row group at a time; renamed into place on close."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.partial = path.with_name(f".{path.name}.{os.getpid()}.partial")
        self.writer: Any = None
        self.rows = 0
        self.row_groups = 0

    def write(self, columns: dict[str, np.ndarray]) -> None:
        """Append one row group (opens the file on the first)."""
        import pyarrow.parquet as pq

        table = _arrow_table(columns)
        if self.writer is None:
            self.writer = pq.ParquetWriter(self.partial, table.schema, compression="zstd")
        self.writer.write_table(table)
        self.rows += table.num_rows
        self.row_groups += 1

    def close(self, empty: dict[str, np.ndarray] | None) -> None:
        """Close and rename; ``empty``: the columns of a file with no rows, if none came."""
        if self.writer is None and empty is not None:
            self.write(empty)
        if self.writer is not None:
            self.writer.close()
            os.replace(self.partial, self.path)


def _arrow_table(columns: dict[str, np.ndarray]) -> Any:
    import pyarrow as pa

    # As deploy.tables.write_table: ``phase`` is an integer column, the rest as they are.
    return pa.table(
        {
            name: (v.astype(np.int8) if name == "phase" else np.ascontiguousarray(v))
            for name, v in columns.items()
        }
    )


def build_sources(cfg: dict[str, Any], block: SharedBlock) -> list[Source]:
    """The logs of the block named by ``cfg["feed"]`` (a station's, or the channel's)."""
    f = cfg["feed"]
    if f["kind"] == "station":
        name = f"{cfg['role']}.parquet"
        return [StationSource(name, block.count_cell(0), f["columns"], block)]
    return [
        DirectionSource(
            f"channel_{d}.parquet", block.count_cell(i), f["columns"], block.arrays[f"log_{d}"]
        )
        for i, d in enumerate(f["directions"])
    ]


class Writer:
    """The child's work: sources to sinks, every pass, and the close."""

    def __init__(self, out: Path, sources: list[Source]) -> None:
        self.out = out
        self.sources = sources
        self.sinks = {s.name: ParquetSink(out / s.name) for s in sources}
        self.errors: list[str] = []
        self.failed: set[str] = set()

    def write(self, final: bool = False, clean: bool = True) -> None:
        """Append what each source has new (a sink that failed once is given up)."""
        for src in self.sources:
            if src.name in self.failed:
                continue
            try:
                cols = src.take(final, clean)
                if cols is not None:
                    self.sinks[src.name].write(cols)
            except Exception as exc:  # disk full, ...: the parent writes the table itself
                self.failed.add(src.name)
                self.errors.append(f"{src.name}: {exc!r}"[:200])

    def close(self, clean: bool) -> None:
        """Write the rest and close every file (a clean end leaves a file even if empty)."""
        self.write(final=True, clean=clean)
        for src in self.sources:
            if src.name in self.failed:
                continue
            try:
                self.sinks[src.name].close(src.columns(0, 0, False) if clean else None)
            except Exception as exc:
                self.failed.add(src.name)
                self.errors.append(f"{src.name}: close: {exc!r}"[:200])

    def summary(self) -> dict[str, Any]:
        """Rows and row groups per file, the files given up, the errors."""
        return {
            "files": {
                n: {"rows": s.rows, "row_groups": s.row_groups} for n, s in self.sinks.items()
            },
            "failed": sorted(self.failed),
            "errors": self.errors,
        }


def _crash_stub(out: Path, role: str, writer: Writer) -> None:
    """``<role>.json`` after the parent died before the end (it writes its own only after
    the log is closed): what the log shows."""
    times = [t for t in (s.last_t_s() for s in writer.sources) if t is not None]
    # ``cycle``: the first row not in the log; ``t_s``: the last row's time (a lower bound).
    stub = {
        "role": role,
        "crashed": {
            "reason": "the process died without closing its log",
            "cycle": writer.sources[0].committed(),
            "t_s": max(times) if times else None,
        },
        "log": writer.summary(),
    }
    from deploy.tables import write_json

    write_json(out / f"{role}.json", stub)


class WriterJob:
    """The writer in its child: sources to sinks every pass; the end by the parent's code."""

    def __init__(self, cfg: dict[str, Any], block: SharedBlock) -> None:
        self.out = Path(cfg["out"])
        self.role = cfg["role"]
        self.writer = Writer(self.out, build_sources(cfg, block))
        self.interval_s = float(cfg.get("interval_s", INTERVAL_S))

    def step(self) -> None:
        """Append the rows committed since the last pass."""
        self.writer.write()

    def finish(self, code: int) -> dict[str, Any]:
        """``FINISH``: the rest, close; ``DISCARD``: nothing; else (the parent died) the
        rest, close, and the crash record. The summary."""
        if code != DISCARD:
            self.writer.close(clean=code == FINISH)
            if code != FINISH:
                _crash_stub(self.out, self.role, self.writer)
        return self.writer.summary()


class LogWriter(Child):
    """Parent side: starts the writer child over ``block``; never blocks the loop.

    ``feed``: ``{"kind": "station", "columns": [...]}`` (block arrays ``rows``, ``audit``,
    ``period_ns``, row count in log slot 0) or ``{"kind": "channel", "directions":
    [...], "columns": [...]}`` (arrays ``log_<direction>``, counts in slots 0, 1, ...).
    Nice 10 once it is ready: below the loops and their Zenoh threads, but not SCHED_IDLE:
    it must get a turn.
    """

    def __init__(
        self,
        role: str,
        out: str | Path,
        block: SharedBlock,
        feed: dict[str, Any],
        interval_s: float = INTERVAL_S,
    ) -> None:
        super().__init__(
            "log_writer",
            "writer",
            block,
            (WRITER_READY, WRITER_DONE),
            {"role": role, "out": str(out), "feed": feed, "interval_s": interval_s},
            STOP_TIMEOUT_S,
            nice=10,
        )
        self.result: dict[str, Any] | None = None

    def finish(self, mode: int = FINISH) -> None:
        """Tell the child to write the rest and close (or, ``DISCARD``, to write nothing)."""
        self.signal(mode)

    def stop(self, mode: int = FINISH) -> dict[str, Any]:
        """:meth:`finish`, wait for the child (then kill it); its summary.

        ``ok`` is False when a file may be missing: the caller then writes it itself.
        """
        if self.result is not None:
            return self.result
        self.finish(mode)
        got, errors = self.wait()
        if got is None:
            got = {"files": {}, "failed": [], "errors": []}
        got["errors"] = list(got["errors"]) + errors
        got["ok"] = not got["failed"] and not errors
        self.result = got
        return got
