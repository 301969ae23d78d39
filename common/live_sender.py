"""Live telemetry sender child: ``python -m common.live_sender CONFIG_JSON``.

Started by :class:`common.live.LiveProcess`; runs at ``nice`` 10 and, once rerun is
imported, ``SCHED_IDLE`` (where granted) in its own interpreter, attaches to the
parent's shared block, sends new rows every ``interval_s`` until the parent sets
``done`` (or goes away), then sends the rest, flushes and prints its summary on one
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
    SUMMARY_PREFIX,
    ChannelFeed,
    DirectionLog,
    LiveTelemetry,
    SharedBlock,
    StationFeed,
)
from common.telemetry import CycleLog


def build_feed(cfg: dict[str, Any], block: SharedBlock) -> tuple[Any, Callable[[], None]]:
    """The feed over the shared arrays, and a function that loads the loop's row counts."""
    f = cfg["feed"]
    hdr = block.header
    if f["kind"] == "station":
        rows = block.arrays["rows"]
        log = CycleLog(f["columns"], rows.shape[0], buffer=rows)
        arm = ArmParameters.from_dict(f["arm"]) if f.get("arm") else None
        feed = StationFeed(cfg["role"], log, f["kp"], f["plane_z_m"],
                           periods_ns=block.arrays.get("period_ns"), arm=arm)  # fmt: skip

        def refresh() -> None:
            log.size = int(hdr[1])

        return feed, refresh
    dirs = [DirectionLog(name, block.arrays[f"log_{name}"]) for name in f["directions"]]

    def refresh_dirs() -> None:
        for i, d in enumerate(dirs):
            d.n_log = int(hdr[1 + i])

    return ChannelFeed(dirs), refresh_dirs


def main(argv: list[str] | None = None) -> int:
    """Attach, stream until done, print the summary; exit 0."""
    cfg = json.loads((sys.argv[1:] if argv is None else argv)[0])
    try:
        os.nice(10)
    except OSError:
        pass
    # Loaded at nice 10, while the loop waits for its peers: at SCHED_IDLE the import
    # alone (seconds of CPU) could wait the whole run on a busy host.
    import rerun  # noqa: F401

    try:  # before rerun starts its threads (at open), so that they inherit it
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    except (OSError, AttributeError):
        pass
    parent_pid = os.getppid()
    block = SharedBlock(cfg["arrays"], name=cfg["shm"])
    feed, refresh = build_feed(cfg, block)
    interval_s = float(cfg["interval_s"])
    sender = LiveTelemetry(cfg["role"], cfg["url"], cfg["recording_id"], feed,
                           interval_s=interval_s).open()  # fmt: skip
    while not block.header[DONE] and os.getppid() == parent_pid:
        time.sleep(interval_s)
        refresh()
        sender.once()
    refresh()
    summary = sender.finish()
    try:
        print(SUMMARY_PREFIX + json.dumps(summary), flush=True)
    except BrokenPipeError:  # the parent is gone (killed): nobody reads it
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
