"""A station as a real-time process: its :class:`~common.side.Side` over Zenoh, on its runner.

``teleop master`` / ``teleop slave`` (``python -m deploy.cli master|slave``). The process
waits for the channel's start announcement, then steps the side on the announced grid
until the duration ends or SIGINT/SIGTERM comes. Exit 0 then, 1 when the loop raised
(safe torque commanded, the log and a ``crashed`` record written, one line on stderr),
2 on bad input, 3 when the channel does not show up within ``--peer-timeout``. A station
asks for the grid until the channel answers, so one started or restarted mid-run joins
the running grid. With ``--out`` a child writes the log to disk every second
(:mod:`deploy.run.log_writer`): a kill -9 loses at most the last second.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.arm import ArmParameters
from common.bounded import ring_rows
from common.config import ScenarioConfig
from common.errors import TeleopError
from common.messages import decode_master_state, decode_slave_force, decode_start
from common.playout import station_playout
from common.runner import DEFAULT_SPIN_US, RealtimeRunner, start_origin_ns
from common.side import Side
from common.transport import (
    INBOX_DEPTH,
    LatestSubscriber,
    ZenohInbound,
    ZenohOutbound,
    control_publisher,
)
from deploy import topology
from deploy.analysis.summary import add_json_arg, emit
from deploy.run.overload import OverloadNotice
from deploy.run.process import (
    EXIT_BAD_INPUT,
    EXIT_CRASHED,
    EXIT_PEER_TIMEOUT,
    Children,
    add_process_args,
    crash_record,
    log,
    nonnegative,
    open_block,
    prepare,
    say_crashed,
    start_children,
    stop_event_on_signals,
    wait_until,
)
from deploy.run.realtime_os import acquire_realtime, release_realtime
from deploy.run.tables import write_json
from deploy.scenarios import device_arg
from master_station.node import COLUMNS as MASTER_COLUMNS
from master_station.node import MasterNode
from slave_station.catalyst import CATALYST_5
from slave_station.node import COLUMNS as SLAVE_COLUMNS
from slave_station.node import SlaveNode


@dataclass(frozen=True)
class StationKind:
    """What differs between the two stations: the node, its columns, the peer's decoder."""

    make_node: Callable[[ScenarioConfig], Any]
    columns: tuple[str, ...]
    decode: Callable[[bytes], Any]
    drawn_arm: ArmParameters | None  # the arm the live 3D scene draws, if any


REQUEST_EVERY_S = 0.05
"""How often a station waiting for the grid asks the channel for it."""

STATIONS = {
    "master": StationKind(MasterNode, tuple(MASTER_COLUMNS), decode_slave_force, None),
    "slave": StationKind(SlaveNode, tuple(SLAVE_COLUMNS), decode_master_state, CATALYST_5),
}


def build_parser(role: str) -> argparse.ArgumentParser:
    """The arguments of ``teleop <role>``: those of every process, and ``--json``."""
    parser = argparse.ArgumentParser(prog=f"teleop {role}", description=__doc__.splitlines()[0])
    add_process_args(parser)
    if role == "master":
        device_arg(parser)
    parser.add_argument(
        "--spin-us",
        type=nonnegative,
        default=DEFAULT_SPIN_US,
        help="spin this long before each deadline instead of sleeping, us (default: %(default)s)",
    )
    add_json_arg(parser)
    return parser


def main(role: str, argv: list[str] | None = None) -> int:
    """Run one station process (``role``: master or slave); returns its exit status."""
    args = build_parser(role).parse_args(argv)
    stop = stop_event_on_signals()
    try:
        setup = _setup(args, role)
    except TeleopError as exc:
        print(f"[{role}] error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    children = _start_children(args, role, setup, stop)
    if children is None:  # stopped during start-up: no run, nothing written, nothing left
        return 0
    import zenoh

    with zenoh.open(setup.zcfg) as session:
        got = _session(session, args, role, setup, children, stop)
    if isinstance(got, int):
        return got
    info = _report(args, role, *got)
    emit(role, info, args.out, as_json=args.json)
    crashed = got[-1]
    if crashed is not None:
        say_crashed(role, crashed.pop("exception"), args.debug)
        return EXIT_CRASHED
    return 0


@dataclasses.dataclass(frozen=True)
class Setup:
    """What a station has made before anything starts: its config, Zenoh config and
    keys, its node, its run length (cycles, None: until stopped), its log rings."""

    kind: StationKind
    config: ScenarioConfig
    zcfg: Any
    out_key: str
    in_key: str
    node: Any
    n_cycles: int | None
    ring: int
    block: Any


def _setup(args: argparse.Namespace, role: str) -> Setup:
    """Check everything that can be refused (:class:`TeleopError`) before anything runs."""
    kind = STATIONS[role]
    config, zcfg, length_s = prepare(args, role)
    out_key, in_key = topology.load().station_keys(args.id, role)
    node = kind.make_node(config)  # a scenario the node refuses fails here, not in the loop
    # None: until SIGINT/SIGTERM. The logs are rings of a few seconds either way.
    n_cycles = None if math.isinf(length_s) else max(1, round(length_s / config.period_s))
    ring = ring_rows(config.period_s)
    block = open_block(args, _shared_arrays(kind, ring))
    return Setup(kind, config, zcfg, out_key, in_key, node, n_cycles, ring, block)


def _start_children(
    args: argparse.Namespace, role: str, setup: Setup, stop: threading.Event
) -> Children | None:
    """The log writer and the live sender, started before the channel can see us (their
    start-up must not compete with the loops) and waited for, bounded; None if stopped."""
    kind, config, block = setup.kind, setup.config, setup.block
    writer_feed = {"kind": "station", "columns": list(kind.columns), "ring": True}
    writer_feed["period_s"] = config.period_s
    children = start_children(args, role, block, writer_feed, _live_feed(config, kind))
    children.wait_ready(role, args.quiet, stop)
    if not stop.is_set():
        return children
    children.discard()
    log(args.quiet, role, "stopped before the run began")
    return None


def _session(
    session: Any,
    args: argparse.Namespace,
    role: str,
    setup: Setup,
    children: Children,
    stop: threading.Event,
) -> int | tuple[Any, ...]:
    """Wait for the channel's grid, run the loop; what :func:`_report` needs, or the exit
    status where no run happened."""
    kind, config = setup.kind, setup.config
    pub = control_publisher(session, setup.out_key)
    sub = LatestSubscriber(session, setup.in_key, depth=INBOX_DEPTH)
    outcome, origin_ns, heard = _await_start(session, args, role, pub, stop)
    if outcome != "ready":
        children.discard()
        if outcome == "stopped":
            log(args.quiet, role, "stopped before the run began")
        return 0 if outcome == "stopped" else _no_channel(args, role, setup.out_key, pub, heard)
    inbound = ZenohInbound(sub, kind.decode, round(config.period_s * 1e9))
    inbound.origin_ns = origin_ns
    outbound = ZenohOutbound(pub)
    side = _side(setup.node, kind, config, setup.ring, inbound, outbound, setup.block)
    runner, crashed = _run(config, args, role, side, setup.block, origin_ns, stop, setup.n_cycles)
    _close_device(setup.node)
    live_summary = children.finish()
    # The channel may still be relaying in real time: do the rest at a lower priority
    # so that this burst of work does not delay its releases.
    release_realtime(runner.obtained)
    sub.close()
    pub.undeclare()
    return side, runner, inbound, outbound, children, live_summary, crashed


def _side(
    node: Any,
    kind: StationKind,
    config: ScenarioConfig,
    ring: int,
    inbound: ZenohInbound,
    outbound: ZenohOutbound,
    block: Any,
) -> Side:
    """The station's side, logging into rings of ``ring`` rows (the shared block's, where
    there is one: the writer drains them; else its own, overwritten as they fill)."""
    return Side(
        node,
        kind.columns,
        ring,
        inbound,
        outbound,
        station_playout(config.playout.max_extra_s, config.safety.max_lateness_s),
        log_buffer=block.arrays["rows"] if block else None,
        committed_cell=block.count_cell(0) if block else None,
        audit=True,
        audit_buffer=block.arrays["audit"] if block else None,
        ring=True,
    )


def _await_start(
    session: Any, args: argparse.Namespace, role: str, pub: Any, stop: threading.Event
) -> tuple[str, int, bool]:
    """``("ready", grid point 0, True)`` once the channel announced the grid and subscribes
    to us; else ``("stopped" | "timeout", 0, whether an announcement came)``.

    The grid is asked for every :data:`REQUEST_EVERY_S` on the start-request key: the
    channel answers each request for the whole run, so a late or restarted station joins.
    """
    topo = topology.load()
    start = LatestSubscriber(session, topo.start_key(args.id))
    ask = session.declare_publisher(topo.start_request_key(args.id))
    log(args.quiet, role, f"waiting for the channel (id {args.id!r})")
    origin: list[int] = []
    heard = [False]
    next_ask = [0.0]

    def started() -> bool:
        """Ask when due; True once an announcement came and the channel subscribes."""
        now = time.monotonic()
        if now >= next_ask[0]:
            ask.put(role.encode())
            next_ask[0] = now + REQUEST_EVERY_S
        buf = start.try_take()
        got = decode_start(buf) if buf is not None else None
        if got is not None:
            heard[0] = True
            if pub.matching_status.matching:
                origin.append(start_origin_ns(got, time.perf_counter_ns()))
        return bool(origin)

    outcome = wait_until(started, args.peer_timeout, stop, poll_s=0.001)
    start.close()
    ask.undeclare()
    return outcome, origin[0] if origin else 0, heard[0]


def _no_channel(args: argparse.Namespace, role: str, out_key: str, pub: Any, heard: bool) -> int:
    """Say what was missing after ``--peer-timeout``: the announcement, the subscriber."""
    matched = bool(pub.matching_status.matching)
    request_key = topology.load().start_request_key(args.id)
    if not heard and not matched:
        what = (
            f"no start announcement and no subscriber on {out_key}; is `teleop channel` "
            "running with matching --id and endpoints?"
        )
    elif not heard:
        what = (
            f"{out_key} has a subscriber but no start announcement answered the requests "
            f"on {request_key} (the channel's run is over?)"
        )
    else:
        what = (
            f"a start announcement came but nothing subscribes to {out_key} "
            "(the channel's topology or --id differs?)"
        )
    print(f"[{role}] error: no channel within {args.peer_timeout:g} s: {what}", file=sys.stderr)
    return EXIT_PEER_TIMEOUT


def _run(
    config: ScenarioConfig,
    args: argparse.Namespace,
    role: str,
    side: Side,
    block: Any,
    origin_ns: int,
    stop: threading.Event,
    n_cycles: int | None,
) -> tuple[RealtimeRunner, dict[str, Any] | None]:
    """Step ``side`` on the runner's grid from ``origin_ns`` until grid index ``n_cycles``
    (None: no end) or ``stop``; returns the runner and, if the loop raised, the
    ``crashed`` record (safe torque set).
    """
    runner = RealtimeRunner(
        config.period_s,
        side.step,
        spin_us=args.spin_us,
        name=role,
        period_ns_buffer=block.arrays["period_ns"] if block else None,
        on_overload=OverloadNotice(role, config.period_s, args.quiet),
    )
    runner.obtained = got = acquire_realtime(args.fifo or None, args.cpu)
    now = time.perf_counter_ns()
    wait_ms = (origin_ns - now) / 1e6
    joining = "" if wait_ms >= 0 else f", joining the running grid at t = {-wait_ms / 1e3:.3f} s"
    length = "until stopped" if n_cycles is None else f"{n_cycles} cycles"
    log(args.quiet, role, f"start in {wait_ms:.0f} ms{joining}, {length}, os={got}")
    crashed = None
    try:
        runner.run(stop, n_cycles, start_ns=origin_ns)
    except Exception as exc:
        side.node.halt()  # the safe torque, before anything else
        runner.cycles = side.log.size  # run() raised before it stored its count
        k = (time.perf_counter_ns() - origin_ns) // runner.period_ns
        crashed = {
            **crash_record(exc, side.log.size, k * runner.period_ns * 1e-9),
            "exception": exc,
        }
    side.flush()  # the last rows were staged: the children write them too
    return runner, crashed


def _close_device(node: Any) -> None:
    """A real device released as the loop ends (forces off), before the slower work."""
    close = getattr(node, "close", None)
    if close is not None:
        close()


def _live_feed(config: ScenarioConfig, kind: StationKind) -> dict[str, Any]:
    arm = dataclasses.asdict(kind.drawn_arm) if kind.drawn_arm is not None else None
    return {
        "kind": "station",
        "columns": list(kind.columns),
        "ring": True,
        "period_s": config.period_s,
        "kp": float(config.slave.position_scale),
        "plane_z_m": float(config.environment.plane_z_m),
        "arm": arm,
    }


def _shared_arrays(kind: StationKind, ring: int) -> dict[str, Any]:
    """The loop's logs in the shared block, rings of ``ring`` rows (a few seconds, however
    long the run): cycle rows, delivery audit, loop periods (row ``i`` at ``i % ring``)."""
    return {
        "rows": {"shape": [ring, len(kind.columns)], "dtype": "float64", "order": "F"},
        "audit": {"shape": [ring, 3], "dtype": "int64", "fill": -1},
        "period_ns": {"shape": [ring], "dtype": "int64"},
    }


def _report(
    args: argparse.Namespace,
    role: str,
    side: Side,
    runner: RealtimeRunner,
    inbound: ZenohInbound,
    outbound: ZenohOutbound,
    children: Children,
    live_summary: dict | None,
    crashed: dict[str, Any] | None,
) -> dict[str, Any]:
    """The closing status line, and ``<role>.parquet`` + ``<role>.json`` under ``--out``;
    returns that summary (built with or without ``--out``).

    The log writer child has written the table (the loop's logs are rings: nothing here
    could write it again); what it could not write is said in ``log``.
    """
    timing = runner.timing_summary()
    if crashed is None:
        log(
            args.quiet,
            role,
            f"stopped after {runner.cycles} cycles: period p99 "
            f"{timing['period_ms']['p99']} ms, overruns {runner.overruns}, "
            f"rejected {inbound.rejected}, late {side.playout.late}",
        )
    if timing["overload"]["said"]:
        log(args.quiet, role, timing["overload"]["said"])
    writer_summary = children.close()
    link = _link_summary(side, inbound, outbound)
    log_dropped = writer_summary.get("dropped_rows", 0) if writer_summary else 0
    dropped = log_dropped + (live_summary["dropped_rows"] if live_summary else 0)
    summary = {
        "role": role,
        "scheme": side.node.config.scheme.name,
        "timing": timing,
        "link": link,
        "telemetry_dropped": dropped,
        "log_dropped": log_dropped,
        "live": live_summary,
        "cycles": runner.cycles,
        "log": writer_summary,
    }
    if crashed is not None:
        summary["crashed"] = {k: v for k, v in crashed.items() if k != "exception"}
    device = getattr(side.node, "device_summary", lambda: None)()
    if device is not None:
        summary["device"] = device
        log(args.quiet, role, f"device: {device}")
    if args.out:
        write_json(Path(args.out) / f"{role}.json", summary)
    return summary


def _link_summary(side: Side, inbound: ZenohInbound, outbound: ZenohOutbound) -> dict[str, Any]:
    """What the station's link ends and playout buffer counted over the run."""
    playout = side.playout
    return {
        "received": inbound.received,
        "accepted": playout.accepted,
        "rejected": inbound.rejected,
        "published": outbound.published,
        "stale": playout.stale,
        "superseded": playout.superseded,
        "late": playout.late,
        "playout_hold_ms": playout.hold_ns / 1e6,
        "reject_reasons": inbound.reasons,
    }
