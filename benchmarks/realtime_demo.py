"""Real-time demo benchmark: three processes over loopback Zenoh for N seconds.

Prints, per station, the mean loop rate, period percentiles, the share of periods over
2 periods (late) and the step time, and the channel's added delay. Measures; asserts nothing.

    .venv/bin/python benchmarks/realtime_demo.py [--duration 60] [--td 0.0]
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from pathlib import Path

import _bench  # noqa: F401, E402 - the project on sys.path
from deploy.realtime import launch, terminate  # noqa: E402


def print_table(info: dict, duration_s: float, td_s: float, url: str | None) -> None:
    """The timing table of one demo from the processes' summaries."""
    print(
        f"{duration_s:g} s, Td {td_s * 1e3:g} ms, live telemetry "
        f"{'off' if url is None else 'on -> ' + url}"
    )
    print(
        f"{'station':8} {'rate Hz':>9} {'p50 ms':>7} {'p99 ms':>7} {'p999 ms':>8} {'max ms':>7}"
        f" {'late %':>7} {'step p99 us':>11} {'overruns':>8}"
    )
    for r in ("master", "slave"):
        t = info[r]["timing"]
        p = t["period_ms"]
        print(
            f"{r:8} {t['mean_rate_hz']:9.1f} {p['p50']:7.3f} {p['p99']:7.3f} {p['p999']:8.3f}"
            f" {p['max']:7.2f} {100 * t['late_fraction']:7.3f} {t['step_us']['p99']:11.0f}"
            f" {t['overruns']:8d}"
        )
    for d in ("m2s", "s2m"):
        link = info["channel"]["link"][d]
        m = link["measured_delay_ms"]
        print(
            f"channel {d}: configured {link['configured_delay_ms']:.3f} ms, added delay p50 "
            f"{m['p50']:.3f} p99 {m['p99']:.3f} max {m['max']:.3f} ms "
            f"(excess p99 {m['p99'] - link['configured_delay_ms']:.3f} ms), lost {link['lost']}"
        )
    for r in ("master", "slave", "channel"):
        live = info[r].get("live")
        if live:
            print(
                f"telemetry {r}: sent {live['sent_rows']} rows in {live['batches']} batches, "
                f"dropped {live['dropped_rows']}, sender busy {live.get('busy_s', 0):.2f} s"
            )


def main() -> int:
    """Run one demo and print its timing table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--td", type=float, default=0.0)
    parser.add_argument("--scenario", default="paper-td0")
    parser.add_argument(
        "--fifo",
        type=int,
        default=None,
        help="SCHED_FIFO priority of the three loops (default: theirs, 50; 0: off)",
    )
    parser.add_argument(
        "--no-live",
        action="store_true",
        help="no live telemetry (default: stream to a gRPC server here)",
    )
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="teleop-bench-"))
    url, server = None, None
    if not args.no_live:
        # The demo's --viewer web setup: a rerun gRPC server in this process.
        import rerun as rr

        from deploy.realtime import _free_port, new_recording_id

        rid = new_recording_id()
        server = rr.RecordingStream("teleop", recording_id=rid)
        url = server.serve_grpc(grpc_port=_free_port())
    fifo = ["--fifo", str(args.fifo)] if args.fifo is not None else []
    procs = launch(
        args.scenario,
        work,
        td_s=args.td,
        duration_s=args.duration,
        teleop_id="bench",
        rerun_url=url,
        recording_id=rid if url else None,
        extra={r: fifo for r in ("master", "slave", "channel")},
    )
    try:
        codes = {r: p.wait(args.duration + 30) for r, p in procs.items()}
    finally:
        codes = terminate(procs) if any(p.poll() is None for p in procs.values()) else codes
    if any(codes.values()):
        print(f"process failed: {codes}; logs in {work / 'logs'}")
        return 1
    info = {r: json.loads((work / f"{r}.json").read_text()) for r in ("master", "slave", "channel")}
    print_table(info, args.duration, args.td, url)
    shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
