"""Real-time slave process: the slave node on its own 1 kHz loop, over Zenoh."""

from __future__ import annotations

import sys

from common.messages import decode_master_state
from common.runner import run_station_process
from common.transport import SLAVE_FORCE, SLAVE_MASTER_STATE
from slave_station.node import COLUMNS, SlaveNode


def main(argv: list[str] | None = None) -> int:
    """``python -m slave_station``: receive the delayed eq. (6), publish eq. (7)."""
    return run_station_process(
        "slave", argv, SlaveNode, list(COLUMNS), SLAVE_FORCE, SLAVE_MASTER_STATE,
        decode_master_state,
    )  # fmt: skip


if __name__ == "__main__":
    sys.exit(main())
