"""The disk log writer: a low-priority child that streams a process's logs to Parquet.

Job ``log_writer`` of :mod:`deploy.run.child` (the protocol: start, ready, stop, summary),
started by :class:`LogWriter`. A real-time process logs into a shared-memory block
(:class:`deploy.live.stream.SharedBlock`: the station's cycle rows, its delivery audit and the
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
:func:`deploy.run.tables.write_table` writes -- so a crash loses at most the rows staged in
the log (64 cycles), never more than a second. After a parent's death it also leaves
``<role>.json`` with a ``crashed`` record (the parent writes its own summary only once
the log is closed).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from common.telemetry import STAGE_ROWS
from deploy.live.stream import WRITER_DONE, WRITER_READY, SharedBlock
from deploy.run.child import Child
from deploy.run.parts import part_path
from deploy.run.tables import PARQUET_OPTIONS, arrow_table

FINISH = 1
"""``WRITER_DONE`` value: the loop ended; write the rest and close the files."""
DISCARD = 2
"""``WRITER_DONE`` value: no run happened (no channel, stopped before the start)."""
INTERVAL_S = 1.0
STOP_TIMEOUT_S = 20.0
RESERVE_BYTES = 256 * 2**10
"""Free space a log leaves on its disk besides a row group's raw size: the footers and
the summaries written after it stops."""


class Source:
    """One log in the block and the Parquet file it goes to; :meth:`take` the new rows.

    ``capacity``: rows of the ring the loop writes row ``i`` into at ``i % capacity``
    (None: the block holds the whole run). ``margin``: rows the loop may be writing
    ahead of its count (a staged block). Rows the loop overwrote before they were taken
    (a writer too far behind) are left out and counted in :attr:`dropped`: the loop never
    waits for the writer.
    """

    def __init__(
        self, name: str, count: np.ndarray, capacity: int | None = None, margin: int = 1
    ) -> None:
        self.name = name
        self.count = count  # the loop's committed row count (one shared int64 cell)
        self.capacity = capacity
        self.margin = margin
        self.cursor = 0
        self.dropped = 0

    def committed(self) -> int:
        """Rows the loop has committed (complete, never written again)."""
        return int(self.count[0])

    def oldest(self, n: int) -> int:
        """The first row not yet taken that the loop cannot be overwriting (count ``n``)."""
        if self.capacity is None:
            return self.cursor
        return max(self.cursor, n + self.margin - self.capacity)

    def take(self, final: bool, clean: bool) -> dict[str, np.ndarray] | None:
        """The columns of the rows not yet taken, or None; ``final``: all of them (the
        loop has ended: nothing moves under the copy)."""
        n = self.committed()
        stop = max(self.cursor, n if final else self.ready(n))
        start = min(self.oldest(n), stop)
        table = self.columns(start, stop, final and not clean) if stop > start else None
        if table is not None and not final:
            floor = min(self.oldest(self.committed()), stop)  # overwritten during the copy
            if floor > start:
                table = {k: v[floor - start :] for k, v in table.items()}
                start = floor
        self.dropped += start - self.cursor
        self.cursor = max(self.cursor, stop)
        return table if table is not None and stop > start else None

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
        self,
        name: str,
        count: np.ndarray,
        columns: Sequence[str],
        block: SharedBlock,
        ring: bool = False,
    ) -> None:
        self.rows = block.arrays["rows"]
        self.audit = block.arrays["audit"]
        self.periods = block.arrays["period_ns"]
        cap = min(self.rows.shape[0], self.periods.shape[0]) if ring else None
        super().__init__(name, count, cap, margin=STAGE_ROWS + 1)
        self.names = list(columns)

    def ready(self, n: int) -> int:
        """All but the newest committed row: it may still lack its period."""
        # The runner stores a cycle's period after its tick returns.
        return n - 1

    def columns(self, start: int, stop: int, crashed: bool) -> dict[str, np.ndarray]:
        """Node columns, then ``period_ms`` (NaN on row 0) and the delivery audit."""
        idx = np.arange(start, stop)
        slot = idx % self.rows.shape[0]
        rows = self.rows
        out = {c: rows[slot, i] for i, c in enumerate(self.names)}
        period = self.periods[idx % self.periods.shape[0]] * 1e-6
        period[idx == 0] = np.nan  # cycle 0 has no previous cycle
        if crashed and period.size:
            period[-1] = np.nan  # the loop may have died before storing it
        out["period_ms"] = period
        audit = self.audit[slot]
        out["rx_newest_seq"] = audit[:, 0].copy()
        out["rx_accepted"] = audit[:, 1].copy()
        out["playout_hold_ms"] = audit[:, 2] * 1e-6
        return out

    def last_t_s(self) -> float | None:
        """``t`` of the last committed row."""
        n = self.committed()
        slot = (n - 1) % self.rows.shape[0]
        return float(self.rows[slot, self.names.index("t")]) if n else None


class DirectionSource(Source):
    """One channel direction's delay log: ``channel_<direction>.parquet``."""

    def __init__(
        self,
        name: str,
        count: np.ndarray,
        columns: Sequence[str],
        log: np.ndarray,
        ring: bool = False,
    ) -> None:
        super().__init__(name, count, log.shape[0] if ring else None, margin=1)
        self.names = list(columns)
        self.log = log

    def columns(self, start: int, stop: int, crashed: bool) -> dict[str, np.ndarray]:
        """The log's columns (``seq``, ``t_in_s``, ``t_out_s``, ``delay_s``)."""
        rows = self.log[np.arange(start, stop) % self.log.shape[0]]
        return {c: rows[:, i].copy() for i, c in enumerate(self.names)}

    def last_t_s(self) -> float | None:
        """``t_in_s`` of the last committed row."""
        n = self.committed()
        slot = (n - 1) % self.log.shape[0]
        return float(self.log[slot, self.names.index("t_in_s")]) if n else None


class ParquetSink:
    """One Parquet file written a row group at a time; renamed into place on close.

    ``part_rows``: roll into a new part after this many rows (None: one file). A log of
    one part is ``<name>``; one of several is ``<stem>.partNNNN.parquet`` (each a whole
    Parquet file, readable as soon as it is closed: :func:`deploy.run.parts.read_log`).
    """

    def __init__(self, path: Path, part_rows: int | None = None) -> None:
        self.path = path
        self.partial = path.with_name(f".{path.name}.{os.getpid()}.partial")
        self.part_rows = part_rows
        self.writer: Any = None
        self.rows = 0
        self.row_groups = 0
        self.parts: list[Path] = []  # closed parts
        self.part_rows_now = 0  # rows in the open part

    def write(self, columns: Mapping[str, np.ndarray]) -> None:
        """Append one row group (opens the file on the first); a part is rolled at
        exactly ``part_rows`` rows (rows past it go into the next part)."""
        import pyarrow.parquet as pq

        n = len(next(iter(columns.values()), ()))
        room = None if self.part_rows is None else self.part_rows - self.part_rows_now
        if room is not None and 0 < room < n:
            self.write({c: v[:room] for c, v in columns.items()})
            self.write({c: v[room:] for c, v in columns.items()})
            return
        table = arrow_table(columns)
        if self.writer is None:
            self.writer = pq.ParquetWriter(self.partial, table.schema, **PARQUET_OPTIONS)
        self.writer.write_table(table)
        self.rows += table.num_rows
        self.part_rows_now += table.num_rows
        self.row_groups += 1
        if self.part_rows is not None and self.part_rows_now >= self.part_rows:
            self._close_part(part_path(self.path, len(self.parts)))

    def _close_part(self, dest: Path) -> None:
        writer, self.writer = self.writer, None
        writer.close()
        os.replace(self.partial, dest)
        self.parts.append(dest)
        self.part_rows_now = 0

    def close(self, empty: dict[str, np.ndarray] | None) -> None:
        """Close and rename; ``empty``: the columns of a file with no rows, if none came."""
        if self.writer is None and empty is not None and not self.parts:
            self.write(empty)
        if self.writer is not None:
            one = not self.parts
            self._close_part(self.path if one else part_path(self.path, len(self.parts)))

    def abandon(self) -> int:
        """After a failed write: close the open part if its footer still fits, else
        remove it; the rows lost with it (0 when it closed)."""
        if self.writer is None:
            return 0
        try:
            self.close(None)
            return 0
        except Exception:
            self.writer = None
            with contextlib.suppress(OSError):
                self.partial.unlink()
            lost, self.part_rows_now = self.part_rows_now, 0
            self.rows -= lost
            return lost


def build_sources(cfg: dict[str, Any], block: SharedBlock) -> list[Source]:
    """The logs of the block named by ``cfg["feed"]`` (a station's, or the channel's);
    ``feed["ring"]``: the block's logs are rings (real time, any length)."""
    f = cfg["feed"]
    ring = bool(f.get("ring"))
    if f["kind"] == "station":
        name = f"{cfg['role']}.parquet"
        return [StationSource(name, block.count_cell(0), f["columns"], block, ring)]
    return [
        DirectionSource(
            f"channel_{d}.parquet",
            block.count_cell(i),
            f["columns"],
            block.arrays[f"log_{d}"],
            ring,
        )
        for i, d in enumerate(f["directions"])
    ]


def _time_column(cols: dict[str, np.ndarray]) -> np.ndarray | None:
    for name in ("t", "t_in_s"):
        if name in cols and cols[name].size:
            return cols[name]
    return None


class Writer:
    """The child's work: sources to sinks, every pass, and the close.

    A log whose disk cannot take its next row group (free space under the rows' raw
    size plus :data:`RESERVE_BYTES`, checked before every write, or a write that fails)
    stops: its file is closed (valid Parquet, with every row written until then), the
    stop is said once on stderr and in the summary, and the rows after it are counted
    as lost. The loop never knows: it goes on, its safety unharmed.
    """

    def __init__(
        self, out: Path, sources: list[Source], part_rows: int | None = None, role: str = ""
    ) -> None:
        self.out = out
        self.role = role
        self.sources = sources
        self.sinks = {s.name: ParquetSink(out / s.name, part_rows) for s in sources}
        self.errors: list[str] = []
        self.failed: set[str] = set()
        self.stopped: dict[str, dict[str, Any]] = {}
        self.lost: dict[str, int] = {s.name: 0 for s in sources}
        self.last_t: dict[str, float] = {}

    def write(self, final: bool = False, clean: bool = True) -> None:
        """Append what each source has new (a log that stopped once stays stopped)."""
        for src in self.sources:
            if src.name in self.failed:
                continue
            cols = None
            try:
                cols = src.take(final, clean)
                if cols is not None:
                    self._write(src, cols)
            except Exception as exc:  # disk full, ...: the log stops, the loop goes on
                self._stop(src, f"{type(exc).__name__}: {exc}"[:200], cols)

    def _write(self, src: Source, cols: dict[str, np.ndarray]) -> None:
        need = sum(v.nbytes for v in cols.values()) + RESERVE_BYTES
        free = shutil.disk_usage(self.out).free
        if free < need:
            self._stop(src, f"disk full: {free / 2**20:.2f} MiB free in {self.out}", cols)
            return
        self.sinks[src.name].write(cols)
        t = _time_column(cols)
        if t is not None:
            self.last_t[src.name] = float(t[-1])

    def _stop(self, src: Source, reason: str, pending: dict[str, np.ndarray] | None) -> None:
        """Stop ``src``'s log: close what fits, count the rows not written, say it."""
        self.failed.add(src.name)
        self.errors.append(f"{src.name}: {reason}"[:200])
        sink = self.sinks[src.name]
        lost = sink.abandon()
        t = _time_column(pending) if pending else None
        self.lost[src.name] += lost + (int(t.size) if t is not None else 0)
        t_s = self.last_t.get(src.name)
        self.stopped[src.name] = {"t_s": t_s, "reason": reason, "lost_with_part": lost}
        at = "before its first row" if t_s is None else f"at t = {t_s:.1f} s"
        print(
            f"[{self.role}] log {src.name} stopped {at}: {reason}; the loop goes on, its "
            f"rows from here are not logged; what was written stays in {self.out}",
            file=sys.stderr,
            flush=True,
        )

    def close(self, clean: bool) -> None:
        """Write the rest and close every file (a clean end leaves a file even if empty)."""
        self.write(final=True, clean=clean)
        for src in self.sources:
            if src.name in self.failed:
                self.lost[src.name] += max(0, src.committed() - src.cursor)
                src.cursor = src.committed()
                continue
            try:
                self.sinks[src.name].close(src.columns(0, 0, False) if clean else None)
            except Exception as exc:
                self._stop(src, f"close: {type(exc).__name__}: {exc}", None)

    def summary(self) -> dict[str, Any]:
        """Rows, row groups and parts per file, rows dropped (the ring overran) or lost
        (after a stop), the logs stopped, the errors."""
        files = {
            n: {
                "rows": s.rows,
                "row_groups": s.row_groups,
                "parts": len(s.parts),
                "dropped": src.dropped,
                "lost": self.lost[n],
            }
            for (n, s), src in zip(self.sinks.items(), self.sources, strict=True)
        }
        return {
            "files": files,
            "dropped_rows": sum(f["dropped"] + f["lost"] for f in files.values()),
            "stopped": self.stopped,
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
    from deploy.run.tables import write_json

    write_json(out / f"{role}.json", stub)


class WriterJob:
    """The writer in its child: sources to sinks every pass; the end by the parent's code."""

    def __init__(self, cfg: dict[str, Any], block: SharedBlock) -> None:
        self.out = Path(cfg["out"])
        self.role = cfg["role"]
        part_rows = cfg.get("part_rows")
        self.writer = Writer(self.out, build_sources(cfg, block), part_rows, self.role)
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
        part_rows: int | None = None,
    ) -> None:
        cfg = {"role": role, "out": str(out), "feed": feed, "interval_s": interval_s}
        super().__init__(
            "log_writer",
            "writer",
            block,
            (WRITER_READY, WRITER_DONE),
            {**cfg, "part_rows": part_rows},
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
            got = {"files": {}, "failed": [], "errors": [], "stopped": {}, "dropped_rows": 0}
        got["errors"] = list(got["errors"]) + errors
        got["ok"] = not got["failed"] and not errors
        self.result = got
        return got
