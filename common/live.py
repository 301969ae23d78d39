"""Live telemetry: a background thread per process that streams new rows to rerun.

Every ``interval_s`` (100 ms) the thread takes the rows appended since its last pass
(rows below a log's ``size`` / ``n_log`` are complete: the loop writes a row before it
bumps the count) and sends them with ``send_columns`` -- one call per entity per batch,
never ``rr.log`` per cycle, never anything on the loop's thread. All three processes
open a stream with application id ``teleop`` and the same ``recording_id`` (given by
the demo), so the viewer sees one recording with ``/master``, ``/slave``, ``/channel``
and ``/world`` entities.

The sink is a rerun gRPC URL (``rerun+http://host:port/proxy``, a viewer or a server)
or, for tests and offline use, a file (``file:///path.rrd`` or a path ending ``.rrd``;
``{role}`` in it is replaced by the process's role, one file each).
A batch that fails to send is counted in :attr:`LiveTelemetry.dropped` (rows) and
skipped; the loop is never told and never waits.
"""

from __future__ import annotations

import sys
import threading
import time
from typing import Any

import numpy as np

ENV_SWITCH_INTERVAL_S = 0.0002
"""GIL switch interval while streaming: bounds how long the sender can hold up the loop."""

PATH_EVERY_S = 1.0
"""How often the growing tool paths are re-sent (as one strip each)."""


def open_stream(url: str, recording_id: str, application_id: str = "teleop") -> Any:
    """A rerun recording stream for one process, connected to ``url`` (gRPC or file)."""
    import rerun as rr

    from common.recording import blueprint

    rec = rr.RecordingStream(application_id, recording_id=recording_id)
    if url.startswith("file://"):
        rec.save(url[len("file://") :], default_blueprint=blueprint())
    elif url.endswith(".rrd"):
        rec.save(url, default_blueprint=blueprint())
    else:
        rec.connect_grpc(url, default_blueprint=blueprint())
    return rec


class StationFeed:
    """New rows of a station's :class:`~common.telemetry.CycleLog` (+ loop periods)."""

    def __init__(self, role: str, cycle_log: Any, config: Any, runner: Any = None) -> None:
        self.role = role
        self.log = cycle_log
        self.runner = runner  # set before the loop starts; periods are streamed when set
        self.kp = float(config.slave.position_scale)
        self.plane_z_m = float(config.environment.plane_z_m)
        self.cursor = 0
        self.period_cursor = 1  # cycle 0 has no period (placeholder)
        self.path: list[np.ndarray] = []
        self.next_path_t = 0.0
        self.started = False
        self._params: Any = None

    def pending(self) -> int:
        """Rows logged but not yet sent."""
        return self.log.size - self.cursor

    def skip(self) -> int:
        """Give up on the pending rows (after a failed send); returns how many."""
        n = self.log.size
        skipped, self.cursor = n - self.cursor, n
        self.period_cursor = max(self.period_cursor, n - 1)
        return skipped

    def poll(self, rec: Any) -> int:
        """Send the rows appended since the last call; returns rows sent."""
        from common import recording as R

        if not self.started:
            self.started = True
            if self.role == "slave":
                R.log_static_scene(rec, self.plane_z_m)
        n = self.log.size
        a = self.cursor
        sent = 0
        if n > a:
            rows = self.log.rows(a, n)
            table = {c: rows[:, i] for i, c in enumerate(self.log.columns)}
            self.cursor = n
            if self.role == "master":
                R.send_master_rows(rec, table, self.kp, first_row=a, path=self.path)
            else:
                if self._params is None:
                    from slave_station.catalyst import CATALYST_5

                    self._params = CATALYST_5
                R.send_slave_rows(rec, table, self._params, first_row=a, path=self.path)
            t_last = float(table["t"][-1])
            if t_last >= self.next_path_t and self.path:
                self.next_path_t = t_last + PATH_EVERY_S
                R.send_path(rec, self.role, t_last, np.concatenate(self.path), self.kp)
            sent = n - a
        self._send_periods(rec, n)
        return sent

    def _send_periods(self, rec: Any, n: int) -> None:
        # The period of cycle j is stored after tick j returns, so only cycles < n - 1 are
        # certain to be written when the log holds n rows.
        runner = self.runner
        b = n - 1
        a = self.period_cursor
        if runner is None or b <= a:
            return
        from common import recording as R

        buf = runner._period
        idx = np.arange(a, b) % buf.shape[0]
        t = self.log.column("t", a, b)
        R.send_scalar(rec, f"/{self.role}/period_ms", t, buf[idx] * 1e-6)
        self.period_cursor = b


class ChannelFeed:
    """New per-sample log rows of the channel's two directions: the delay each got."""

    def __init__(self, directions: list[Any]) -> None:
        self.dirs = directions
        self.cursors = [0 for _ in directions]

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
        from common import recording as R

        sent = 0
        for i, d in enumerate(self.dirs):
            n, a = d.n_log, self.cursors[i]
            if n <= a:
                continue
            rows = d.log[a:n].copy()
            self.cursors[i] = n
            keep = np.isfinite(rows[:, 3])
            if keep.any():
                R.send_scalar(rec, f"/channel/{d.name}/delay_s", rows[keep, 1], rows[keep, 3])
            lost = ~keep
            if lost.any():
                R.send_scalar(rec, f"/channel/{d.name}/lost", rows[lost, 1],
                              np.ones(int(lost.sum())))  # fmt: skip
            sent += n - a
        return sent


class LiveTelemetry:
    """Background sender: polls ``feed`` every ``interval_s`` until :meth:`stop`.

    Never blocks the caller: :meth:`start` and :meth:`stop` only touch the thread, and
    ``stop`` joins with a timeout. ``sent`` and ``dropped`` count rows.
    """

    def __init__(self, role: str, url: str, recording_id: str, feed: Any,
                 interval_s: float = 0.1, flush_timeout_s: float = 3.0) -> None:  # fmt: skip
        self.role = role
        self.url = url
        self.recording_id = recording_id
        self.feed = feed
        self.interval_s = interval_s
        self.flush_timeout_s = flush_timeout_s
        self.sent = 0
        self.dropped = 0
        self.batches = 0
        self.busy_s = 0.0
        self.errors: list[str] = []
        self.rec: Any = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"live-{role}", daemon=True)

    def start(self) -> LiveTelemetry:
        """Open the stream (before the loop starts) and start the thread."""
        try:
            self.rec = open_stream(self.url.replace("{role}", self.role), self.recording_id)
        except Exception as exc:  # no sink: run without live telemetry, count drops
            self.errors.append(f"open: {exc!r}"[:200])
            self.rec = None
        sys.setswitchinterval(ENV_SWITCH_INTERVAL_S)
        self._thread.start()
        return self

    def _once(self) -> None:
        if self.rec is None:
            self.dropped += self.feed.skip()
            return
        t0 = time.perf_counter()
        try:
            self.sent += self.feed.poll(self.rec)
            self.batches += 1
            self.busy_s += time.perf_counter() - t0
        except Exception as exc:
            if len(self.errors) < 10:
                self.errors.append(repr(exc)[:200])
            self.dropped += self.feed.skip()

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            self._once()

    def stop(self) -> dict[str, Any]:
        """Stop the thread, send what is left, flush; returns the counters."""
        self._stop.set()
        self._thread.join(timeout=5.0)
        self._once()
        if self.rec is not None:
            try:
                self.rec.flush(timeout_sec=self.flush_timeout_s)
                self.rec.disconnect()
            except Exception as exc:
                self.errors.append(f"flush: {exc!r}"[:200])
        return self.summary()

    def summary(self) -> dict[str, Any]:
        """What this sender did: where, how much, what it dropped, its errors."""
        return {
            "url": self.url,
            "recording_id": self.recording_id,
            "sent_rows": self.sent,
            "dropped_rows": self.dropped,
            "batches": self.batches,
            "busy_s": self.busy_s,
            "errors": self.errors,
        }
