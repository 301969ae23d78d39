"""Live telemetry sender child: ``python -m common.live_sender CONFIG_JSON``.

Started by :class:`common.live.LiveProcess`; runs in its own interpreter, attaches to the parent's shared block, sends new rows every ``interval_s``
(decimated: :class:`common.live.LiveRates`) until the parent sets ``done`` (or goes
away), then sends the rest, flushes and prints its summary on one
``LIVE_SUMMARY {json}`` line. Rows count as sent once a flush confirms them; a lost
sink's rows are counted as dropped (:class:`common.live.LiveTelemetry`).
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Callable
from typing import Any

from common.arm import ArmParameters
from common.live import (
    DONE,
    LIVE_READY,
    SUMMARY_PREFIX,
    ChannelFeed,
    DirectionLog,
    LiveRates,
    LiveTelemetry,
    SharedBlock,
    StationFeed,
)
from common.telemetry import CycleLog


def build_feed(cfg: dict[str, Any], block: SharedBlock) -> tuple[Any, Callable[[], None]]:
    """The feed over the shared arrays, and a function that loads the loop's row counts."""
    f = cfg["feed"]
    hdr = block.header
    rates = LiveRates(**f.get("rates", {}))
    if f["kind"] == "station":
        rows = block.arrays["rows"]
        log = CycleLog(f["columns"], rows.shape[0], buffer=rows)
        arm = ArmParameters.from_dict(f["arm"]) if f.get("arm") else None
        feed = StationFeed(cfg["role"], log, f["kp"], f["plane_z_m"],
                           periods_ns=block.arrays.get("period_ns"), arm=arm,
                           rates=rates)  # fmt: skip

        def refresh() -> None:
            log.size = int(hdr[1])

        return feed, refresh
    dirs = [DirectionLog(name, block.arrays[f"log_{name}"]) for name in f["directions"]]

    def refresh_dirs() -> None:
        for i, d in enumerate(dirs):
            d.n_log = int(hdr[1 + i])

    return ChannelFeed(dirs, f.get("configured_delay_s"), rates.bucket), refresh_dirs


def main(argv: list[str] | None = None) -> int:
    """Attach, stream until done, print the summary; exit 0."""
    cfg = json.loads((sys.argv[1:] if argv is None else argv)[0])
    # At the default priority, not nice 10 or SCHED_IDLE: a browser on the same machine
    # (the common case; Chromium's GPU process runs at nice -8) starved a lower-priority
    # sender for the whole run. The loops run SCHED_FIFO where granted, and a decimated
    # stream costs about 3 % of a core (benchmarks/live_viewer.py).
    parent_pid = os.getppid()
    block = SharedBlock(cfg["arrays"], name=cfg["shm"])
    feed, refresh = build_feed(cfg, block)
    interval_s = float(cfg["interval_s"])
    sender = LiveTelemetry(cfg["role"], cfg["url"], cfg["recording_id"], feed,
                           interval_s=interval_s, refresh=refresh).open()  # fmt: skip
    block.header[LIVE_READY] = 1  # the parent may start its loop
    while not block.header[DONE] and os.getppid() == parent_pid:
        time.sleep(interval_s)
        sender.once()
    summary = sender.finish()
    try:
        print(SUMMARY_PREFIX + json.dumps(summary), flush=True)
    except BrokenPipeError:  # the parent is gone (killed): nobody reads it
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
