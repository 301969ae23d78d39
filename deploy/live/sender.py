"""The live sender's work over a process's shared block: what its child runs.

:class:`SenderJob` is the job ``live_sender`` of :mod:`deploy.run.child` (which knows the
process: start, ready flag, stop, summary); here only the feed over the block's arrays
and the sends: new rows every ``interval_s``, decimated (:class:`deploy.live.stream.LiveRates`),
then the rest, a flush and the summary. Rows count as sent once a flush confirms them; a
lost sink's rows are counted as dropped (:class:`deploy.live.stream.LiveTelemetry`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from common.arm import ArmParameters
from common.telemetry import CycleLog
from deploy.live.stream import (
    ChannelFeed,
    DirectionLog,
    LiveRates,
    LiveTelemetry,
    SharedBlock,
    StationFeed,
)


def build_feed(cfg: dict[str, Any], block: SharedBlock) -> tuple[Any, Callable[[], None]]:
    """The feed over the shared arrays, and a function that loads the loop's row counts."""
    f = cfg["feed"]
    hdr = block.header
    rates = LiveRates(**f.get("rates", {}))
    if f["kind"] == "station":
        rows = block.arrays["rows"]
        log = CycleLog(f["columns"], rows.shape[0], buffer=rows, ring=bool(f.get("ring")))
        arm = ArmParameters.from_dict(f["arm"]) if f.get("arm") else None
        feed = StationFeed(
            cfg["role"],
            log,
            f["kp"],
            f["plane_z_m"],
            periods_ns=block.arrays.get("period_ns"),
            arm=arm,
            rates=rates,
        )

        def refresh() -> None:
            log.size = int(hdr[1])

        return feed, refresh
    ring = bool(f.get("ring"))
    dirs = [DirectionLog(name, block.arrays[f"log_{name}"], ring=ring) for name in f["directions"]]

    def refresh_dirs() -> None:
        for i, d in enumerate(dirs):
            d.n_log = int(hdr[1 + i])

    return ChannelFeed(dirs, f.get("configured_delay_s"), rates.bucket), refresh_dirs


class SenderJob:
    """The sender in its child: the stream is open once built (then the child is ready)."""

    def __init__(self, cfg: dict[str, Any], block: SharedBlock) -> None:
        feed, refresh = build_feed(cfg, block)
        self.interval_s = float(cfg["interval_s"])
        self.sender = LiveTelemetry(
            cfg["role"],
            cfg["url"],
            cfg["recording_id"],
            feed,
            interval_s=self.interval_s,
            refresh=refresh,
        ).open()

    def step(self) -> None:
        """One pass: the rows appended since the last."""
        self.sender.once()

    def finish(self, code: int) -> dict[str, Any]:
        """Send the rest (the loop ended, or the parent died: ``code`` 0), flush; the summary."""
        return self.sender.finish()
