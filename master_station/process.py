"""Real-time master process: the master node on its own 1 kHz loop, over Zenoh."""

from __future__ import annotations

import sys

from common.messages import decode_slave_force
from common.runner import run_station_process
from common.transport import MASTER_SLAVE_FORCE, MASTER_STATE
from master_station.node import COLUMNS, MasterNode


def main(argv: list[str] | None = None) -> int:
    """``python -m master_station``: publish eq. (6), receive the delayed eq. (7)."""
    return run_station_process(
        "master", argv, MasterNode, list(COLUMNS), MASTER_STATE, MASTER_SLAVE_FORCE,
        decode_slave_force,
    )  # fmt: skip


if __name__ == "__main__":
    sys.exit(main())
