"""Live telemetry: what a process's live sender streams to rerun, and the block it reads.

The loop's logs live in one shared-memory block per process (:class:`SharedBlock`): an
int64 header (``done`` flag, then each log's row count, one aligned store by the loop
after each append) and the arrays themselves (a station's :class:`~common.telemetry.CycleLog`
rows and the runner's loop periods; the channel's two delay logs). The sender child
(started by :mod:`deploy.run.child`; its work is :mod:`deploy.live.sender`, its own
interpreter and GIL) maps the block, and every ``interval_s`` (100 ms) sends the rows
appended since its last pass (rows below a count are complete: the loop writes a row
before it bumps the count) with ``send_columns`` -- one call per entity per batch, never
``rr.log`` per cycle, nothing on the loop's interpreter. All three processes open a
stream with application id ``teleop`` and the same ``recording_id`` (given by the demo),
so the viewer sees one recording with ``/master``, ``/slave``, ``/channel`` and
``/world`` entities.

The sink is a rerun gRPC URL (``rerun+http://host:port/proxy``, a viewer or a server)
or, for tests and offline use, a file (``file:///path.rrd`` or a path ending ``.rrd``;
``{role}`` in it is replaced by the process's role, one file each).
Rows count as sent only once a flush confirms they left: rerun never raises on a send,
only on a flush (``gRPC connection severed`` once the sink is gone). A batch that fails,
or that a severed sink lost, is counted in :attr:`LiveTelemetry.dropped` (rows), and so
is every row after the sink is lost; the loop is never told and never waits. At exit the
parent sets ``done``; the sender sends the rest, flushes and reports
(:meth:`LiveTelemetry.finish`). The same block feeds the disk log writer
(:mod:`deploy.run.log_writer`), which has its own ``done`` and ready slots.
"""

from __future__ import annotations

import _posixshmem  # what multiprocessing.shared_memory uses: shm_open / shm_unlink
import mmap
import os
import secrets
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from common.bounded import ring_take

PATH_EVERY_S = 1.0
"""How often the growing tool paths are re-sent (as one strip each)."""
MAX_LAGS = 100_000
"""Lag samples a sender keeps (one per pass: 10 a second, hours of run)."""
PATH_POINTS = 1800
"""Points of the live tool path kept and re-sent (a minute at 30 Hz): a trail, bounded
however long the run (the whole path is in recording.rrd)."""
RING_MARGIN = 128
"""Rows behind a ring's newest that a live reader keeps off (the loop may be writing
them): a reader further behind skips ahead and counts the rows as dropped."""

HEADER_SLOTS = 16
"""int64 slots at the start of a shared block: ``DONE``, one row count per log (slots 1
to :data:`MAX_LOGS`), then ``WRITER_DONE``, ``LIVE_READY`` and ``WRITER_READY``; the rest
spare."""
DONE = 0
"""Set by the parent for the live sender: 1 = the loop ended, send the rest and exit."""
MAX_LOGS = 5
WRITER_DONE = 6
"""Set by the parent for the log writer: 1 = the loop ended, write the rest and close;
2 = no run happened, write nothing."""
LIVE_READY = 7
"""Set to 1 by the live sender once its stream is open (rerun imported, sink connected)."""
WRITER_READY = 8
"""Set to 1 by the log writer once it has mapped the block (it can finish the log)."""
READY_TIMEOUT_S = 20.0
"""How long a process waits, before its loop starts, for its children to be ready."""
SHM_PREFIX = "teleop_"
"""Name prefix of every block in ``/dev/shm``."""
_ALIGN = 64

ArraySpec = dict[str, Any]
"""``{"shape": [...], "dtype": "float64", "order": "F"|"C", "fill": float|None}``."""


def open_stream(url: str, recording_id: str, application_id: str = "teleop") -> Any:
    """A rerun recording stream for one process, connected to ``url`` (gRPC or file)."""
    import rerun as rr

    from deploy.live.recording import blueprint

    rec = rr.RecordingStream(application_id, recording_id=recording_id)
    if url.startswith("file://"):
        rec.save(url[len("file://") :], default_blueprint=blueprint())
    elif url.endswith(".rrd"):
        rec.save(url, default_blueprint=blueprint())
    else:
        rec.connect_grpc(url, default_blueprint=blueprint())
    return rec


@dataclass(frozen=True)
class LiveRates:
    """How much of a 1 kHz log the live stream carries: a person, not the record.

    ``bucket``: rows per min/max pair of the time series (10: 100 Hz); ``scene_stride``:
    rows per frame of the arm, tool and force in the 3D scene (33: 30 Hz).
    """

    bucket: int = 10
    scene_stride: int = 33

    @classmethod
    def from_hz(cls, period_s: float, series_hz: float, scene_hz: float) -> LiveRates:
        """Rates in Hz, for a loop of ``period_s``, as row counts (at least 1)."""
        if series_hz <= 0 or scene_hz <= 0:
            raise ValueError(f"live rates must be > 0 Hz, got {series_hz:g} and {scene_hz:g}")
        return cls(
            max(1, round(1.0 / (series_hz * period_s))), max(1, round(1.0 / (scene_hz * period_s)))
        )


class StationFeed:
    """New rows of a station's :class:`~common.telemetry.CycleLog` (+ loop periods).

    ``arm``: the parameters of the arm drawn in the 3D scene, for the station that
    drives one (the slave); a station without one (the master) is drawn as its scaled
    tool point.
    """

    def __init__(
        self,
        role: str,
        cycle_log: Any,
        kp: float,
        plane_z_m: float,
        periods_ns: np.ndarray | None = None,
        arm: Any = None,
        rates: Any = None,
    ) -> None:
        self.role = role
        self.rates = rates if rates is not None else LiveRates()
        self.arm = arm
        self.log = cycle_log
        self.periods_ns = periods_ns  # the runner's ring of loop periods; streamed when set
        self.kp = float(kp)
        self.plane_z_m = float(plane_z_m)
        self.cursor = 0
        self.period_cursor = 1  # cycle 0 has no period (placeholder)
        self.final = False  # set once the loop has ended: every period is then written
        self.path: list[np.ndarray] = []
        self.next_path_t = 0.0
        self.started = False
        self.missed = 0  # rows the ring overwrote before they were sent

    def pending(self) -> int:
        """Rows logged but not yet sent."""
        return self.log.size - self.cursor

    def skip(self) -> int:
        """Give up on the pending rows (after a failed send); returns how many."""
        n = self.log.size
        skipped, self.cursor = n - self.cursor, n
        self.period_cursor = max(self.period_cursor, n - 1)
        return skipped

    def lag_s(self) -> float | None:
        """How far the stream is behind the loop: the loop's newest row's time minus the
        newest sent row's (s); None before anything was sent."""
        n, c = self.log.size, self.cursor
        if c == 0 or n == 0:
            return None
        return float(self.log.column("t", n - 1, n)[0] - self.log.column("t", c - 1, c)[0])

    def _catch_up(self) -> None:
        """On a ring, skip the rows the loop may have overwritten (counted in ``missed``)."""
        if not self.log.ring:
            return
        oldest = self.log.size - self.log.capacity + RING_MARGIN
        if self.cursor < oldest:
            self.missed += oldest - self.cursor
            self.cursor = oldest
            self.period_cursor = max(self.period_cursor, oldest)

    def poll(self, rec: Any) -> int:
        """Send the rows appended since the last call, in whole buckets (the rest too once
        the loop has ended); returns rows sent."""
        from deploy.live import recording as R

        self._catch_up()
        if not self.started:
            self.started = True
            if self.arm is not None:
                R.log_static_scene(rec, self.plane_z_m)
        a, bucket = self.cursor, self.rates.bucket
        n = self.log.size if self.final else a + (self.log.size - a) // bucket * bucket
        sent = 0
        if n > a:
            rows = self.log.rows(a, n)
            table = {c: rows[:, i] for i, c in enumerate(self.log.columns)}
            self.cursor = n
            chunk = (table, a, self.path)
            if self.arm is None:
                R.send_master_rows(rec, chunk, self.rates, self.kp)
            else:
                R.send_slave_rows(rec, chunk, self.rates, self.arm)
            t_last = float(table["t"][-1])
            self.path = _trail(self.path, PATH_POINTS)
            if t_last >= self.next_path_t and self.path:
                self.next_path_t = t_last + PATH_EVERY_S
                R.send_path(rec, self.role, t_last, np.concatenate(self.path), self.kp)
            sent = n - a
        self._send_periods(rec, n)
        return sent

    def _send_periods(self, rec: Any, n: int) -> None:
        # The period of cycle j is stored after tick j returns, so only cycles < n - 1 are
        # certain to be written when the log holds n rows, until the loop has ended.
        buf = self.periods_ns
        b = n if self.final else n - 1
        a = self.period_cursor
        if buf is None or b <= a:
            return
        from deploy.live import recording as R

        idx = np.arange(a, b) % buf.shape[0]
        t = self.log.column("t", a, b)
        # Decimated like the series: the longest period of each bucket stays visible.
        d = R.decimate({"t": t, "p": buf[idx] * 1e-6}, self.rates.bucket)
        R.send_scalar(rec, f"/{self.role}/period_ms", d["t"], d["p"])
        self.period_cursor = b


def _trail(chunks: list[np.ndarray], points: int) -> list[np.ndarray]:
    """The newest ``points`` points of a path kept as chunks (one array when trimmed)."""
    if sum(len(c) for c in chunks) <= points:
        return chunks
    return [np.concatenate(chunks)[-points:]]


@dataclass
class DirectionLog:
    """What :class:`ChannelFeed` reads of a channel direction: name, log rows, row count."""

    name: str
    log: np.ndarray
    n_log: int = 0
    ring: bool = False  # row i at i % len(log), overwritten as the loop goes on


class ChannelFeed:
    """New per-sample log rows of the channel's two directions: the delay each got
    (min/max per ``bucket`` samples), each lost sample, and the configured delay."""

    def __init__(
        self, directions: list[Any], configured_s: dict[str, float] | None = None, bucket: int = 10
    ) -> None:
        self.dirs = directions
        self.cursors = [0 for _ in directions]
        self.configured_s = configured_s or {}
        self.bucket = bucket
        self.final = False
        self.missed = 0  # rows the rings overwrote before they were sent

    def lag_s(self) -> float | None:
        """The newest arrival's time minus the newest sent one's, over both directions."""
        lags = [
            float(d.log[(d.n_log - 1) % len(d.log), 1] - d.log[(c - 1) % len(d.log), 1])
            for d, c in zip(self.dirs, self.cursors, strict=True)
            if c > 0
        ]
        return max(lags) if lags else None

    def pending(self) -> int:
        """Delay-log rows not sent yet, over both directions."""
        return sum(d.n_log - c for d, c in zip(self.dirs, self.cursors, strict=True))

    def skip(self) -> int:
        """Give up the pending rows (counted as dropped by the caller); return how many."""
        n = self.pending()
        self.cursors = [d.n_log for d in self.dirs]
        return n

    def poll(self, rec: Any) -> int:
        """Send the new delay-log rows of both directions; return how many were sent."""
        from deploy.live import recording as R

        sent = 0
        for i, d in enumerate(self.dirs):
            a = self.cursors[i]
            oldest = d.n_log - len(d.log) + RING_MARGIN  # a ring: what the loop may overwrite
            if d.ring and a < oldest:
                self.missed += oldest - a
                a = oldest
            n = d.n_log if self.final else a + (d.n_log - a) // self.bucket * self.bucket
            if n <= a:
                self.cursors[i] = a
                continue
            rows = ring_take(d.log, a, n)
            self.cursors[i] = n
            keep = np.isfinite(rows[:, 3])
            if keep.any():
                got = R.decimate({"t": rows[keep, 1], "d": rows[keep, 3]}, self.bucket)
                R.send_scalar(rec, f"/channel/{d.name}/delay_s", got["t"], got["d"])
            if d.name in self.configured_s:
                R.send_scalar(
                    rec,
                    f"/channel/{d.name}/configured_delay_s",
                    rows[[0, -1], 1],
                    np.full(2, self.configured_s[d.name]),
                )
            lost = ~keep
            if lost.any():
                R.send_scalar(
                    rec, f"/channel/{d.name}/lost", rows[lost, 1], np.ones(int(lost.sum()))
                )
            sent += n - a
        return sent


class LiveTelemetry:
    """The sender (run in the child): :meth:`once` sends what ``feed`` has new.

    ``sent`` and ``dropped`` count rows; a failed batch is skipped and counted. After
    each pass it measures its lag (:meth:`_measure_lag`): the loop's newest row's time
    minus the newest row it sent, reported as p50/p99/max in :meth:`summary`.
    """

    def __init__(
        self,
        role: str,
        url: str,
        recording_id: str,
        feed: Any,
        interval_s: float = 0.1,
        flush_timeout_s: float = 3.0,
        refresh: Any = None,
    ) -> None:
        self.role = role
        self.refresh = refresh  # loads the loop's row counts into the feed (each pass)
        self.url = url
        self.recording_id = recording_id
        self.feed = feed
        self.interval_s = interval_s
        self.flush_timeout_s = flush_timeout_s
        self.sent = 0
        self.dropped = 0
        self.unconfirmed = 0  # rows handed to rerun, not yet confirmed by a flush
        self.sink_lost = False
        self.batches = 0
        self.busy_s = 0.0  # wall time in passes (waits on a slow sink included)
        self._opened = (time.perf_counter(), time.process_time())
        self.lags_s: list[float] = []  # after each send: the loop's newest row's age in it
        self.errors: list[str] = []
        self.rec: Any = None

    def open(self) -> LiveTelemetry:
        """Open the stream; without a sink, run on and count every row as dropped."""
        self._opened = (time.perf_counter(), time.process_time())
        try:
            self.rec = open_stream(self.url.replace("{role}", self.role), self.recording_id)
        except Exception as exc:
            self.errors.append(f"open: {exc!r}"[:200])
            self.rec = None
        return self

    def once(self, confirm_timeout_s: float | None = None) -> None:
        """Send the feed's new rows (or skip them as dropped), then confirm them."""
        if self.refresh is not None:
            self.refresh()
        if self.rec is None:
            self.dropped += self.feed.skip()
            return
        t0 = time.perf_counter()
        try:
            self.unconfirmed += self.feed.poll(self.rec)
            self.batches += 1
            missed, self.feed.missed = getattr(self.feed, "missed", 0), 0
            self.dropped += missed
        except Exception as exc:
            self._error(repr(exc))
            self.dropped += self.feed.skip()
        # A short wait: a slow sink keeps its rows unconfirmed until a later pass.
        wait = self.interval_s / 2 if confirm_timeout_s is None else confirm_timeout_s
        self.confirm(wait, final=confirm_timeout_s is not None)
        self.busy_s += time.perf_counter() - t0
        self._measure_lag()

    def _measure_lag(self) -> None:
        """The loop's newest row (counts loaded again now) against the newest sent."""
        if self.refresh is not None:
            self.refresh()
        lag = self.feed.lag_s()
        if lag is not None and len(self.lags_s) < MAX_LAGS:
            self.lags_s.append(lag)

    def confirm(self, timeout_s: float, final: bool = False) -> None:
        """Flush: rows that left count as sent; a severed sink drops them, and every row
        after it (the stream is dropped). ``final``: a timeout drops them too."""
        if self.rec is None or not self.unconfirmed:
            return
        try:
            self.rec.flush(timeout_sec=timeout_s)
        except Exception as exc:
            timed_out = "timed out" in str(exc)
            if timed_out and not final:
                return
            self._error(f"flush: {exc!r}")
            self.dropped += self.unconfirmed
            self.unconfirmed = 0
            if not timed_out:
                self._lose_sink()
            return
        self.sent += self.unconfirmed
        self.unconfirmed = 0

    def _lose_sink(self) -> None:
        # rerun does not reconnect a severed gRPC sink: stop sending into it.
        self.sink_lost = True
        rec, self.rec = self.rec, None
        try:
            rec.disconnect()
        except Exception:
            pass

    def _error(self, text: str) -> None:
        if len(self.errors) < 10:
            self.errors.append(text[:200])

    def finish(self) -> dict[str, Any]:
        """Send what is left, flush (rows it cannot confirm are dropped), disconnect."""
        self.feed.final = True
        self.once(confirm_timeout_s=self.flush_timeout_s)
        if self.rec is not None:
            try:
                self.rec.flush(timeout_sec=self.flush_timeout_s)
                self.rec.disconnect()
            except Exception as exc:
                self._error(f"flush: {exc!r}")
        return self.summary()

    def summary(self) -> dict[str, Any]:
        """What this sender did: where, how much, what it dropped, its errors."""
        return {
            "url": self.url,
            "recording_id": self.recording_id,
            "sent_rows": self.sent,
            "dropped_rows": self.dropped,
            "sink_lost": self.sink_lost,
            "batches": self.batches,
            "busy_s": self.busy_s,
            # CPU of the whole sender (rerun's threads too) since open, against wall time
            "cpu_s": time.process_time() - self._opened[1],
            "wall_s": time.perf_counter() - self._opened[0],
            "lag_s": lag_percentiles(self.lags_s),
            "errors": self.errors,
        }


def lag_percentiles(lags_s: list[float]) -> dict[str, float | None]:
    """p50, p99 and max of a sender's lags (s); None where it never sent."""
    if not lags_s:
        return {"p50": None, "p99": None, "max": None, "passes": 0}
    a = np.asarray(lags_s)
    p50, p99 = np.percentile(a, [50, 99])
    return {"p50": float(p50), "p99": float(p99), "max": float(a.max()), "passes": int(a.size)}


class SharedBlock:
    """One POSIX shared-memory block: an int64 header, then named arrays laid out from ``spec``.

    ``SharedBlock(spec)`` creates it under a fresh name (zeroed, then ``fill`` applied) and
    keeps its descriptor (:attr:`fd`) for the children; ``fd=`` maps such a descriptor
    inherited from the creator (``name``: what :meth:`release` unlinks). A child maps the
    descriptor, never the name, so nothing that unlinks the name can fail its start. The
    block is not registered with multiprocessing's resource tracker: the tracker of a
    process killed with -9 unlinked the block while its slow children were starting, and
    its start is one more interpreter. Whoever ends last unlinks it (:meth:`release`,
    idempotent). The mapping is never unmapped by hand: numpy views do not pin it, so
    closing it under them would crash; it lives until the process exits.
    """

    def __init__(
        self, spec: dict[str, ArraySpec], fd: int | None = None, name: str | None = None
    ) -> None:
        self.spec = spec
        layout, size_bytes = self.layout(spec)
        create = fd is None
        if fd is None:
            name, fd = _create(size_bytes)
        self.name = name
        self.fd = fd
        self._map = mmap.mmap(fd, size_bytes)
        self.header = np.ndarray((HEADER_SLOTS,), dtype=np.int64, buffer=self._map, offset=0)
        self.arrays: dict[str, np.ndarray] = {}
        for key, off in layout:
            a = spec[key]
            arr = np.ndarray(
                tuple(a["shape"]),
                dtype=a["dtype"],
                buffer=self._map,
                offset=off,
                order=a.get("order", "C"),
            )
            if create:  # the creator faults every page in now, not in the loop
                arr[...] = a["fill"] if a.get("fill") is not None else 0
            self.arrays[key] = arr

    @staticmethod
    def layout(spec: dict[str, ArraySpec]) -> tuple[list[tuple[str, int]], int]:
        """Each array's byte offset (aligned) and the block's size in bytes."""
        layout: list[tuple[str, int]] = []
        off_bytes = HEADER_SLOTS * 8
        for key, a in spec.items():
            off_bytes = -(-off_bytes // _ALIGN) * _ALIGN
            layout.append((key, off_bytes))
            off_bytes += int(np.prod(a["shape"])) * np.dtype(a["dtype"]).itemsize
        return layout, max(off_bytes, 1)

    def count_cell(self, i: int) -> np.ndarray:
        """A one-slot view of header slot ``1 + i``: the row count of log ``i``."""
        if not 0 <= i < MAX_LOGS:
            raise IndexError(f"log index {i} outside 0..{MAX_LOGS - 1}")
        return self.header[1 + i : 2 + i]

    def release(self) -> None:
        """Unlink the name, if it is still there; every mapping and descriptor stays valid."""
        if self.name is None:
            return
        try:
            _posixshmem.shm_unlink("/" + self.name)
        except FileNotFoundError:
            pass


def _create(size_bytes: int) -> tuple[str, int]:
    """A new shared-memory object of ``size_bytes`` (zeroed): its name and descriptor
    (close-on-exec: a child gets it only where it is passed)."""
    while True:
        name = f"{SHM_PREFIX}{secrets.token_hex(6)}"
        try:
            fd = _posixshmem.shm_open("/" + name, os.O_CREAT | os.O_EXCL | os.O_RDWR, mode=0o600)
        except FileExistsError:
            continue
        try:
            os.ftruncate(fd, size_bytes)
        except OSError:
            os.close(fd)
            _posixshmem.shm_unlink("/" + name)
            raise
        return name, fd
