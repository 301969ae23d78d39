"""A station as a real-time process: its :class:`~common.side.Side` over Zenoh, on its runner.

``teleop master`` / ``teleop slave`` (``python -m deploy.cli master|slave``). The process
waits for the channel's start announcement, then steps the side on the announced grid
until the duration ends or SIGINT/SIGTERM comes. Exit 0 then, 2 on bad input, 3 when the
channel does not show up within ``--peer-timeout``.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.arm import ArmParameters
from common.config import ScenarioConfig
from common.errors import TeleopError
from common.messages import decode_master_state, decode_slave_force, decode_start
from common.playout import PlayoutBuffer
from common.runner import DEFAULT_CAPACITY, RealtimeRunner, start_origin_ns
from common.side import Side
from common.transport import (
    INBOX_DEPTH,
    LatestSubscriber,
    ZenohInbound,
    ZenohOutbound,
    control_publisher,
    session_config,
)
from deploy import topology
from deploy.process import (
    EXIT_BAD_INPUT,
    EXIT_PEER_TIMEOUT,
    add_process_args,
    check_out_dir,
    log,
    process_config,
    start_live,
    stop_event_on_signals,
    wait_until,
)
from deploy.tables import write_json, write_table
from master_station.node import COLUMNS as MASTER_COLUMNS
from master_station.node import MasterNode
from slave_station.node import COLUMNS as SLAVE_COLUMNS
from slave_station.catalyst import CATALYST_5
from slave_station.node import SlaveNode


@dataclass(frozen=True)
class StationKind:
    """What differs between the two stations: the node, its columns, the peer's decoder."""

    make_node: Callable[[ScenarioConfig], Any]
    columns: tuple[str, ...]
    decode: Callable[[bytes], Any]
    drawn_arm: ArmParameters | None  # the arm the live 3D scene draws, if any


STATIONS = {
    "master": StationKind(MasterNode, tuple(MASTER_COLUMNS), decode_slave_force, None),
    "slave": StationKind(SlaveNode, tuple(SLAVE_COLUMNS), decode_master_state, CATALYST_5),
}


def main(role: str, argv: list[str] | None = None) -> int:
    """Run one station process (``role``: master or slave); returns its exit status."""
    parser = argparse.ArgumentParser(prog=f"teleop {role}", description=__doc__.splitlines()[0])
    add_process_args(parser)
    args = parser.parse_args(argv)
    stop = stop_event_on_signals()
    kind = STATIONS[role]
    try:
        config = process_config(args)
        zcfg = session_config(args.zenoh_config, args.listen, args.connect)
        out_key, in_key = topology.load().station_keys(args.id, role)
        check_out_dir(args.out)
    except TeleopError as exc:
        print(f"[{role}] error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    n_cycles = max(1, round(config.duration_s / config.period_s))
    # The live sender child starts now, so that it opens its stream while we wait for
    # the channel, not inside the short lead before grid point 0.
    live = start_live(args, role, _live_feed(config, kind), _live_arrays(kind, n_cycles))
    import zenoh

    with zenoh.open(zcfg) as session:
        pub = control_publisher(session, out_key)
        sub = LatestSubscriber(session, in_key, depth=INBOX_DEPTH)
        outcome, origin_ns = _await_start(session, args, role, pub, stop)
        if outcome != "ready":
            if live is not None:
                live.stop()
            return 0 if outcome == "stopped" else _no_channel(args, role, out_key, pub)
        inbound = ZenohInbound(sub, kind.decode, round(config.period_s * 1e9))
        inbound.origin_ns = origin_ns
        outbound = ZenohOutbound(pub)
        side = Side(
            kind.make_node(config), kind.columns, n_cycles, inbound, outbound,
            PlayoutBuffer(round(config.playout.max_extra_s * 1e9)),
            log_buffer=live.array("rows") if live else None,
            committed_cell=live.block.count_cell(0) if live else None, audit=True,
        )  # fmt: skip
        runner = _run(config, args, role, side, live, origin_ns, stop)
        live_summary = live.stop() if live is not None else None
        # The channel may still be relaying in real time: do the rest at a lower priority
        # so that this burst of work does not delay its releases.
        runner.release_os()
        sub.close()
        pub.undeclare()
    _report(args, role, side, runner, inbound, outbound, live_summary)
    return 0


def _await_start(
    session: Any, args: argparse.Namespace, role: str, pub: Any, stop: threading.Event
) -> tuple[str, int]:
    """``("ready", grid point 0)`` once the channel announced it and subscribes to us;
    else ``("stopped" | "timeout", 0)``."""
    start = LatestSubscriber(session, topology.load().start_key(args.id))
    log(args.quiet, role, f"waiting for the channel (id {args.id!r})")
    origin: list[int] = []

    def started() -> bool:
        buf = start.try_take()
        got = decode_start(buf) if buf is not None else None
        if got is not None and pub.matching_status.matching:
            origin.append(start_origin_ns(got, time.perf_counter_ns()))
        return bool(origin)

    outcome = wait_until(started, args.peer_timeout, stop, poll_s=0.001)
    start.close()
    return outcome, origin[0] if origin else 0


def _no_channel(args: argparse.Namespace, role: str, out_key: str, pub: Any) -> int:
    print(
        f"[{role}] error: no channel within {args.peer_timeout:g} s "
        f"(publisher {out_key} unmatched={not pub.matching_status.matching}); "
        "is `teleop channel` running with matching --id and endpoints?",
        file=sys.stderr,
    )
    return EXIT_PEER_TIMEOUT


def _run(
    config: ScenarioConfig,
    args: argparse.Namespace,
    role: str,
    side: Side,
    live: Any,
    origin_ns: int,
    stop: threading.Event,
) -> RealtimeRunner:
    """Step ``side`` on the runner's grid from ``origin_ns`` until the end or ``stop``."""
    runner = RealtimeRunner(
        config.period_s, side.step, fifo_priority=args.fifo or None, cpu=args.cpu, name=role,
        period_ns_buffer=live.array("period_ns") if live else None,
    )  # fmt: skip
    got = runner.setup_os()
    wait_ms = (origin_ns - time.perf_counter_ns()) / 1e6
    n_cycles = side.log.capacity
    log(args.quiet, role, f"start in {wait_ms:.0f} ms, {n_cycles} cycles, os={got}")
    runner.run(stop, n_cycles, start_ns=origin_ns)
    side.flush()  # the last rows were staged: the live sender sends them too
    return runner


def _live_feed(config: ScenarioConfig, kind: StationKind) -> dict[str, Any]:
    arm = dataclasses.asdict(kind.drawn_arm) if kind.drawn_arm is not None else None
    return {"kind": "station", "columns": list(kind.columns),
            "kp": float(config.slave.position_scale),
            "plane_z_m": float(config.environment.plane_z_m), "arm": arm}  # fmt: skip


def _live_arrays(kind: StationKind, n_cycles: int) -> dict[str, Any]:
    return {"rows": {"shape": [n_cycles, len(kind.columns)], "dtype": "float64", "order": "F"},
            "period_ns": {"shape": [DEFAULT_CAPACITY], "dtype": "int64"}}  # fmt: skip


def _report(
    args: argparse.Namespace,
    role: str,
    side: Side,
    runner: RealtimeRunner,
    inbound: ZenohInbound,
    outbound: ZenohOutbound,
    live_summary: dict | None,
) -> None:
    """The closing status line, and ``<role>.parquet`` + ``<role>.json`` under ``--out``."""
    timing = runner.timing_summary()
    log(args.quiet, role, f"stopped after {runner.cycles} cycles: period p99 "
        f"{timing['period_ms']['p99']} ms, overruns {runner.overruns}, "
        f"rejected {inbound.rejected}")  # fmt: skip
    if not args.out:
        return
    out = Path(args.out)
    n = side.log.size
    write_table(out / f"{role}.parquet", {**side.table(), "period_ms": runner.period_column_ms(n),
                                          **side.delivery_table()})  # fmt: skip
    playout = side.playout
    link = {"received": inbound.received, "accepted": side.playout.accepted,
            "rejected": inbound.rejected, "published": outbound.published,
            "stale": playout.stale, "superseded": playout.superseded,
            "playout_hold_ms": playout.hold_ns / 1e6, "reject_reasons": inbound.reasons}  # fmt: skip
    dropped = side.log.dropped + (live_summary["dropped_rows"] if live_summary else 0)
    write_json(out / f"{role}.json", {"role": role, "timing": timing, "link": link,
                                      "telemetry_dropped": dropped, "live": live_summary,
                                      "cycles": runner.cycles})  # fmt: skip
