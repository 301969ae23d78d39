"""The channel as a real-time process: the relay between the stations, and the start.

``teleop channel`` (``python -m deploy.cli channel``). It subscribes to each station's
output, holds every sample for its model delay and publishes it on the other station's
input (:mod:`channel.relay`). Once both stations subscribe it announces a common grid
origin on the start key, so that both loops tick on one grid. Exit 0 at the end of the
duration (plus the longest delay and a second) or on SIGINT/SIGTERM, 2 on bad input,
3 when a station does not show up within ``--peer-timeout``.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from pathlib import Path
from typing import Any

from channel.relay import LOG_COLUMNS, Direction, RelayLoop
from common.config import ScenarioConfig
from common.errors import TeleopError
from common.messages import decode_master_state, decode_slave_force, encode_start
from common.runner import acquire_realtime, host_clock_id, release_realtime
from common.transport import control_publisher, session_config
from deploy import topology
from deploy.process import (
    EXIT_BAD_INPUT,
    EXIT_PEER_TIMEOUT,
    START_LEAD_S,
    add_process_args,
    check_out_dir,
    log,
    process_config,
    start_live,
    stop_event_on_signals,
    wait_until,
)
from deploy.tables import write_json, write_table

DECODERS = {"m2s": decode_master_state, "s2m": decode_slave_force}
"""What each direction validates before it relays (bad samples are counted, not sent)."""
ANNOUNCE_FOR_S = 1.0
ANNOUNCE_EVERY_NS = 5_000_000


def main(argv: list[str] | None = None) -> int:
    """Run the channel process; returns its exit status."""
    parser = argparse.ArgumentParser(prog="teleop channel", description=__doc__.splitlines()[0])
    add_process_args(parser)
    parser.add_argument("--td", type=float, default=None,
                        help="constant one-way delay in both directions, s")  # fmt: skip
    parser.add_argument("--spin-us", type=float, default=60.0,
                        help="spin this long before a due release instead of sleeping, us")  # fmt: skip
    args = parser.parse_args(argv)
    stop = stop_event_on_signals()
    try:
        config = process_config(args, td_s=args.td)
        zcfg = session_config(args.zenoh_config, args.listen, args.connect)
        topo = topology.load()
        check_out_dir(args.out)
    except TeleopError as exc:
        print(f"[channel] error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    capacity = round(config.duration_s / config.period_s) + 10_000
    dirs = tuple(Direction(d.name, config, DECODERS[d.name], capacity) for d in topo.directions)
    live = _start_live(args, dirs, capacity)
    import zenoh

    with zenoh.open(zcfg) as session:
        subs = []
        for d, spec in zip(dirs, topo.directions, strict=True):
            source, sink = topo.relay_keys(args.id, spec)
            subs.append(session.declare_subscriber(source, d.on_sample))
            d.pub = control_publisher(session, sink)
        start_pub = session.declare_publisher(topo.start_key(args.id))
        code = _wait_for_stations(args, dirs, stop)
        if code is not None:
            if live is not None:
                live.stop()
            return code
        loop = _relay(config, args, dirs, start_pub, stop)
        live_summary = live.stop() if live is not None else None
        for s in subs:
            s.undeclare()
    _report(args, dirs, loop, live_summary)
    return 0


def _start_live(args: argparse.Namespace, dirs: tuple[Direction, ...], capacity: int) -> Any:
    """The live sender child, reading each direction's delay log from shared memory."""
    if not args.rerun_url:
        return None
    spec = {"shape": [capacity, len(LOG_COLUMNS)], "dtype": "float64", "fill": float("nan")}
    feed = {"kind": "channel", "directions": [d.name for d in dirs]}
    live = start_live(args, "channel", feed, {f"log_{d.name}": spec for d in dirs})
    for i, d in enumerate(dirs):
        d.share_log(live.array(f"log_{d.name}"), live.block.count_cell(i))
    return live


def _wait_for_stations(
    args: argparse.Namespace, dirs: tuple[Direction, ...], stop: threading.Event
) -> int | None:
    """None once both stations subscribe; else the exit status (stopped, timed out)."""
    log(args.quiet, "channel", f"waiting for both stations (id {args.id!r})")
    outcome = wait_until(lambda: all(d.pub.matching_status.matching for d in dirs),
                         args.peer_timeout, stop, poll_s=0.005)  # fmt: skip
    if outcome == "ready":
        return None
    if outcome == "stopped":
        return 0
    topo = topology.load()
    receivers = {d.name: topo.ends(d)[1] for d in topo.directions}
    missing = [receivers[d.name] for d in dirs if not d.pub.matching_status.matching]
    print(f"[channel] error: no {' and no '.join(missing)} station within "
          f"{args.peer_timeout:g} s", file=sys.stderr)  # fmt: skip
    return EXIT_PEER_TIMEOUT


def _relay(
    config: ScenarioConfig,
    args: argparse.Namespace,
    dirs: tuple[Direction, ...],
    start_pub: Any,
    stop: threading.Event,
) -> RelayLoop:
    """Announce the grid for a second and relay until the run's end or ``stop``."""
    origin = time.perf_counter_ns() + round(START_LEAD_S * 1e9)
    period_ns = round(config.period_s * 1e9)
    announce_until = origin + round(ANNOUNCE_FOR_S * 1e9)
    longest_s = max(d.model.max_delay_s for d in dirs)
    end_ns = origin + round((config.duration_s + longest_s + 1.0) * 1e9)
    next_announce = [0]

    def announce() -> None:
        now = time.perf_counter_ns()
        if next_announce[0] <= now < announce_until:
            start_pub.put(encode_start(origin, period_ns, now, host_clock_id()))
            next_announce[0] = now + ANNOUNCE_EVERY_NS

    loop = RelayLoop(dirs, origin, spin_us=args.spin_us, housekeeping=announce)
    got = acquire_realtime(args.fifo or None, args.cpu)
    delays = ", ".join(f"{d.name} {d.model.nominal_delay_s * 1e3:g} ms" for d in dirs)
    log(args.quiet, "channel", f"stations present; {delays}, os={got}")
    loop.run(lambda: stop.is_set() or time.perf_counter_ns() > end_ns)
    release_realtime(got)
    return loop


def _report(
    args: argparse.Namespace, dirs: tuple[Direction, ...], loop: RelayLoop, live: dict | None
) -> None:
    """The closing status line, and the per-direction logs + ``channel.json`` under --out."""
    link = {d.name: d.summary() for d in dirs}
    summary = {"role": "channel", "timing": loop.timing_summary(), "link": link, "live": live,
               "telemetry_dropped": live["dropped_rows"] if live else 0}  # fmt: skip
    log(args.quiet, "channel", "stopped: " + ", ".join(
        f"{n} p99 {b['measured_delay_ms']['p99']} ms" for n, b in link.items()))  # fmt: skip
    if not args.out:
        return
    out = Path(args.out)
    for d in dirs:
        rows = d.log[: d.n_log]
        write_table(out / f"channel_{d.name}.parquet",
                    {c: rows[:, i] for i, c in enumerate(LOG_COLUMNS)})  # fmt: skip
    write_json(out / "channel.json", summary)
