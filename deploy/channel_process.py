"""The channel as a real-time process: the relay between the stations, and the start.

``teleop channel`` (``python -m deploy.cli channel``). It subscribes to each station's
output, holds every sample for its model delay and publishes it on the other station's
input (:mod:`channel.relay`). Once both stations subscribe it announces a common grid
origin on the start key, so that both loops tick on one grid, and it answers every start
request with that grid for the whole run (a station restarted mid-run joins it). Exit 0
at the end of the duration (plus the longest delay and a second) or on SIGINT/SIGTERM,
1 when the relay loop raised (logs and a ``crashed`` record written), 2 on bad input,
3 when a station does not show up within ``--peer-timeout``.
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time
from pathlib import Path
from typing import Any

from channel.relay import LOG_COLUMNS, RING_DEPTH, Direction, RelayLoop
from common.bounded import ring_rows
from common.config import ScenarioConfig
from common.errors import TeleopError
from common.messages import decode_master_state, decode_slave_force, encode_start
from common.runner import host_clock_id
from common.transport import LatestSubscriber, control_publisher
from deploy import topology
from deploy.analysis.summary import add_json_arg, emit
from deploy.run import process as proc
from deploy.run.overload import LateNotice
from deploy.run.realtime_os import acquire_realtime, release_realtime
from deploy.run.tables import write_json

DECODERS = {"m2s": decode_master_state, "s2m": decode_slave_force}
"""What each direction validates before it relays (bad samples are counted, not sent)."""
ANNOUNCE_FOR_S = 1.0
ANNOUNCE_EVERY_NS = 5_000_000


CHANNEL_FIFO_PRIORITY = proc.DEFAULT_FIFO_PRIORITY + 5
"""Above the stations' loops: the channel is the network, whose few microseconds a sample
should not wait behind a station's step."""


def build_parser() -> argparse.ArgumentParser:
    """The arguments of ``teleop channel``: those of every process, its own, ``--json``."""
    parser = argparse.ArgumentParser(prog="teleop channel", description=__doc__.splitlines()[0])
    proc.add_process_args(parser)
    parser.add_argument(
        "--td",
        type=float,
        default=None,
        help="constant one-way delay in both directions, s (default: the scenario's)",
    )
    parser.add_argument(
        "--spin-us",
        type=proc.nonnegative,
        default=60.0,
        help="spin this long before a due release instead of sleeping, us (default: %(default)s)",
    )
    parser.add_argument(
        "--poll-us",
        type=proc.positive,
        default=500.0,
        help="drain the stations' samples at least this often, us (default: %(default)s)",
    )
    add_json_arg(parser)
    parser.set_defaults(fifo=CHANNEL_FIFO_PRIORITY)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the channel process; returns its exit status."""
    args = build_parser().parse_args(argv)
    stop = proc.stop_event_on_signals()
    try:
        config, zcfg, length_s = proc.prepare(args, "channel", td_s=args.td)
        topo = topology.load()
        # A ring of a few seconds per direction (about one row a period each), however
        # long the run: the log writer drains it.
        capacity = ring_rows(config.period_s)
        dirs = tuple(
            Direction(d.name, config, DECODERS[d.name], capacity, ring=True)
            for d in topo.directions
        )
        children = _start_children(args, dirs, capacity)
    except TeleopError as exc:
        print(f"[channel] error: {exc}", file=sys.stderr)
        return proc.EXIT_BAD_INPUT
    import zenoh

    with zenoh.open(zcfg) as session:
        subs = []
        for d, spec in zip(dirs, topo.directions, strict=True):
            source, sink = topo.relay_keys(args.id, spec)
            # A ring Zenoh fills without the GIL; the relay loop drains it (channel.relay).
            d.source = session.declare_subscriber(source, zenoh.handlers.RingChannel(RING_DEPTH))
            subs.append(d.source)
            d.pub = control_publisher(session, sink)
        start_pub = session.declare_publisher(topo.start_key(args.id))
        requests = LatestSubscriber(session, topo.start_request_key(args.id), depth=8)
        children.wait_ready("channel", args.quiet, stop)  # the stations' senders start meanwhile
        code = _wait_for_stations(args, dirs, stop)
        if code is not None:
            children.discard()
            return code
        announcer = Announcer(start_pub, requests)
        loop, crashed = _relay(config, length_s, args, dirs, announcer, stop)
        live_summary = children.finish()
        requests.close()
        for s in subs:
            s.undeclare()
    info = _report(args, dirs, loop, children, live_summary, crashed)
    emit("channel", info, args.out, as_json=args.json)
    if crashed is not None:
        proc.say_crashed("channel", crashed.pop("exception"), args.debug)
        return proc.EXIT_CRASHED
    return 0


def _start_children(
    args: argparse.Namespace, dirs: tuple[Direction, ...], capacity: int
) -> proc.Children:
    """The log writer and live sender, reading each direction's delay log from shared memory."""
    spec = {"shape": [capacity, len(LOG_COLUMNS)], "dtype": "float64", "fill": float("nan")}
    block = proc.open_block(args, {f"log_{d.name}": spec for d in dirs})
    if block is None:
        return proc.Children(None, None, None)
    for i, d in enumerate(dirs):
        d.share_log(block.arrays[f"log_{d.name}"], block.count_cell(i))
    names = [d.name for d in dirs]
    writer_feed = {
        "kind": "channel",
        "directions": names,
        "columns": list(LOG_COLUMNS),
        "ring": True,
        "period_s": dirs[0].period_s,
    }
    live_feed = {
        "kind": "channel",
        "ring": True,
        "directions": names,
        "period_s": dirs[0].period_s,
        "configured_delay_s": {d.name: d.model.nominal_delay_s for d in dirs},
    }
    return proc.start_children(args, "channel", block, writer_feed, live_feed)


class Announcer:
    """The start announcement: every 5 ms in the grid's first second, then on request.

    A station waiting for the grid asks on the start-request key; every request is
    answered with the current grid (same origin) for the whole run, so a station that
    starts or restarts late joins the running grid.
    """

    def __init__(self, pub: Any, requests: LatestSubscriber) -> None:
        self.pub = pub
        self.requests = requests
        self.origin_ns = 0
        self.period_ns = 0
        self.next_ns = 0
        self.until_ns = 0
        self.answered = 0

    def set_grid(self, origin_ns: int, period_ns: int) -> None:
        """The grid to announce, from now on."""
        self.origin_ns, self.period_ns = origin_ns, period_ns
        self.until_ns = origin_ns + round(ANNOUNCE_FOR_S * 1e9)

    def __call__(self, now: int | None = None) -> None:
        """Housekeeping of the relay loop: announce when due or asked."""
        now = time.perf_counter_ns() if now is None else now
        asked = False
        while self.requests.try_take() is not None:  # drained: one answer per pass
            asked = True
        if asked:
            self.answered += 1
        if asked or self.next_ns <= now < self.until_ns:
            self.pub.put(encode_start(self.origin_ns, self.period_ns, now, host_clock_id()))
            self.next_ns = now + ANNOUNCE_EVERY_NS


def _wait_for_stations(
    args: argparse.Namespace, dirs: tuple[Direction, ...], stop: threading.Event
) -> int | None:
    """None once both stations subscribe; else the exit status (stopped, timed out)."""
    proc.log(args.quiet, "channel", f"waiting for both stations (id {args.id!r})")
    outcome = proc.wait_until(
        lambda: all(d.pub.matching_status.matching for d in dirs),
        args.peer_timeout,
        stop,
        poll_s=0.005,
    )
    if outcome == "ready":
        return None
    if outcome == "stopped":
        return 0
    topo = topology.load()
    receivers = {d.name: topo.ends(d)[1] for d in topo.directions}
    missing = [receivers[d.name] for d in dirs if not d.pub.matching_status.matching]
    print(
        f"[channel] error: no {' and no '.join(missing)} station within {args.peer_timeout:g} s",
        file=sys.stderr,
    )
    return proc.EXIT_PEER_TIMEOUT


def _relay(
    config: ScenarioConfig,
    length_s: float,
    args: argparse.Namespace,
    dirs: tuple[Direction, ...],
    announcer: Announcer,
    stop: threading.Event,
) -> tuple[RelayLoop, dict[str, Any] | None]:
    """Announce the grid and relay until the run's end (``length_s``, inf: none) or
    ``stop``; the loop and, if it raised, the ``crashed`` record."""
    origin = time.perf_counter_ns() + round(proc.START_LEAD_S * 1e9)
    period_ns = round(config.period_s * 1e9)
    announcer.set_grid(origin, period_ns)
    longest_s = max(d.model.max_delay_s for d in dirs)
    end_ns = 2**63 if math.isinf(length_s) else origin + round((length_s + longest_s + 1.0) * 1e9)
    notice = LateNotice(args.quiet)

    def housekeeping() -> None:
        now = time.perf_counter_ns()
        announcer(now)
        notice.check(now, origin, sum(d.late for d in dirs))

    loop = RelayLoop(
        dirs, origin, spin_us=args.spin_us, poll_us=args.poll_us, housekeeping=housekeeping
    )
    got = acquire_realtime(args.fifo or None, args.cpu)
    delays = ", ".join(f"{d.name} {d.model.nominal_delay_s * 1e3:g} ms" for d in dirs)
    proc.log(args.quiet, "channel", f"stations present; {delays}, os={got}")
    crashed = None
    try:
        loop.run(lambda: stop.is_set() or time.perf_counter_ns() > end_ns)
    except Exception as exc:
        k = (time.perf_counter_ns() - origin) // period_ns
        crashed = {**proc.crash_record(exc, loop.cycles, k * period_ns * 1e-9), "exception": exc}
    release_realtime(got)
    return loop, crashed


def _report(
    args: argparse.Namespace,
    dirs: tuple[Direction, ...],
    loop: RelayLoop,
    children: proc.Children,
    live: dict | None,
    crashed: dict[str, Any] | None,
) -> dict[str, Any]:
    """The closing status line, and the per-direction logs + ``channel.json`` under --out
    (the logs by the log writer child; here only where it failed); returns that summary."""
    link = {d.name: d.summary() for d in dirs}
    summary = {
        "role": "channel",
        "timing": loop.timing_summary(),
        "link": link,
        "live": live,
        "telemetry_dropped": live["dropped_rows"] if live else 0,
    }
    if crashed is None:
        proc.log(
            args.quiet,
            "channel",
            "stopped: "
            + ", ".join(f"{n} p99 {b['measured_delay_ms']['p99']} ms" for n, b in link.items()),
        )
    else:
        summary["crashed"] = {k: v for k, v in crashed.items() if k != "exception"}
    if summary["timing"]["overload"]["said"]:
        proc.log(args.quiet, "channel", summary["timing"]["overload"]["said"])
    # The logs are rings: only the writer child could write them; what it could not is
    # said in ``log``.
    summary["log"] = writer = children.close()
    summary["log_dropped"] = writer.get("dropped_rows", 0) if writer else 0
    if args.out:
        write_json(Path(args.out) / "channel.json", summary)
    return summary
