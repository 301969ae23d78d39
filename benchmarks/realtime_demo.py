"""Real-time demo benchmark: three processes over loopback Zenoh for N seconds.

Prints, per station, the mean loop rate, period percentiles, the share of periods over
2 periods (late) and the step time, and the channel's added delay. Then the CPU, against
the targets of issue 19 (printed as met or not; nothing is asserted):

- **Each station's CPU per tick against its lockstep side's.** Real time: the process's
  own summary (``timing.cpu``: ``getrusage(RUSAGE_SELF)`` user + system over its loop,
  every thread: the loop with its sleep and spin, Zenoh's threads, the kernel's work for
  them) divided by its ``timing.cycles``. Lockstep: just before the demo and just
  after it, in this process, the same scenario (``--td`` as the channel's) is driven
  for ``--lockstep-s`` simulated seconds as ``teleop sim --one-process`` drives it
  (``deploy.lockstep``: two :class:`~common.side.Side` on in-process links), and each
  side's ``Side.step`` is timed alone with ``time.thread_time_ns`` (this thread's CPU:
  time spent waiting for a CPU does not count, unlike wall time); the cost of the two
  clock reads is measured and printed. A shared VM's speed drifts within minutes, so
  the ratio is to the mean of the two timings, and its range (to each) is printed. The
  lockstep side's tick is the same ``Side.step`` (playout, node, logging) with the
  in-process link instead of Zenoh and no runner. A split lockstep run
  (``run_lockstep(split=True)``) would not do: each of its processes spins while it
  waits for the other, so its CPU says nothing of a side's.
  Target: real time <= 2x lockstep ("including the wait").
- **The channel's CPU per relayed sample against the station's encode + decode of one
  sample.** Real time: its summary's ``timing.cpu`` divided by the samples it relayed
  (both directions); its loop starts ``START_LEAD_S`` before the grid and stops 1 s
  after the stations, so the same figure is also given over the stations' run only,
  from ``/proc/<pid>/stat`` sampled every 50 ms here (``steady``). The reference:
  ``common.messages.encode`` then ``decode_master_state`` / ``decode_slave_force`` of
  one sample, timed in a loop in this process (best of 5, before and after the demo as
  the lockstep sides), the mean of the two kinds (the channel relays one of each per
  period). The channel itself only decodes (it relays the bytes it got). Target: <= 1.5x.

The stations' CPU is also given over the steady window, as a check of the summaries.

    .venv/bin/python benchmarks/realtime_demo.py [--duration 60] [--td 0.0] [--fifo 0]
        [--no-live] [--lockstep-s 10]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from _bench import add_fifo_option  # the project on sys.path
from deploy.realtime import launch, terminate  # noqa: E402

ROLES = ("master", "slave", "channel")
TIMING_HEAD = (
    f"{'station':8} {'rate Hz':>9} {'p50 ms':>7} {'p99 ms':>7} {'p999 ms':>8} {'max ms':>7}"
    f" {'late %':>7} {'step p99 us':>11} {'overruns':>8}"
)
"""The column heads of :func:`print_table`'s stations."""
CPU_HEAD = (
    f"{'station':8} {'summary us/tick':>15} {'steady us/tick':>14} {'core %':>6} "
    f"{'lockstep us/tick (before, after)':>32} {'ratio':>6} {'range':>11}  target"
)
"""The column heads of :func:`print_cpu`'s stations."""


def print_table(info: dict, duration_s: float, td_s: float, url: str | None) -> None:
    """The timing table of one demo from the processes' summaries."""
    print(
        f"{duration_s:g} s, Td {td_s * 1e3:g} ms, live telemetry "
        f"{'off' if url is None else 'on -> ' + url}"
    )
    print(TIMING_HEAD)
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
    for r in ROLES:
        live = info[r].get("live")
        if live:
            print(
                f"telemetry {r}: sent {live['sent_rows']} rows in {live['batches']} batches, "
                f"dropped {live['dropped_rows']}, sender busy {live.get('busy_s', 0):.2f} s"
            )


STATION_CPU_TARGET = 2.0
"""Issue 19: a real-time station's CPU per tick, at most this many times its lockstep side's."""
CHANNEL_CPU_TARGET = 1.5
"""Issue 19: the channel's CPU per relayed sample, at most this many times encode + decode."""
_TICK_S = 1.0 / os.sysconf("SC_CLK_TCK")


class ProcCpu:
    """Samples each process's CPU (``/proc/<pid>/stat`` utime + stime, every thread,
    ``SC_CLK_TCK`` resolution) every ``every_s`` on ``perf_counter_ns``, the stations'
    grid clock, so that the CPU of any window of the run can be read afterwards."""

    def __init__(self, pids: dict[str, int], every_s: float = 0.05) -> None:
        self.pids, self.every_s = pids, every_s
        self.samples: dict[str, list[tuple[int, float]]] = {r: [] for r in pids}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            for role, pid in self.pids.items():
                try:
                    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
                except OSError:
                    continue
                cpu = (int(fields[11]) + int(fields[12])) * _TICK_S
                self.samples[role].append((time.perf_counter_ns(), cpu))
            self._stop.wait(self.every_s)

    def stop(self) -> None:
        """Stop sampling."""
        self._stop.set()
        self._thread.join()

    def cpu_s(self, role: str, t0_ns: int, t1_ns: int) -> float | None:
        """CPU seconds of ``role`` between two ``perf_counter_ns`` times (interpolated)."""
        import numpy as np

        rows = self.samples[role]
        if len(rows) < 2 or not rows[0][0] <= t0_ns < t1_ns <= rows[-1][0]:
            return None
        t, c = np.array([r[0] for r in rows], dtype=float), np.array([r[1] for r in rows])
        return float(np.interp(t1_ns, t, c) - np.interp(t0_ns, t, c))


def lockstep_side_cpu_us(scenario: str, td_s: float, duration_s: float) -> dict[str, float]:
    """CPU (us) of each side's ``Side.step`` per tick in a one-process lockstep run.

    The sides and links are built as ``deploy.lockstep._run_single`` builds them, and
    driven in its order (master then slave at each tick), each step between two
    ``time.thread_time_ns`` reads; ``clock_us``: the cost of one such pair of reads.
    """
    from common.side import Side
    from deploy.lockstep import _grid, _links, _playout
    from deploy.scenarios import resolve, with_overrides
    from master_station.node import COLUMNS as MASTER_COLUMNS
    from master_station.node import MasterNode
    from slave_station.node import COLUMNS as SLAVE_COLUMNS
    from slave_station.node import SlaveNode

    config = with_overrides(resolve(scenario), td_s=td_s, duration_s=duration_s)
    period_ns, n = _grid(config)
    m2s, s2m = _links(config, n)
    master = Side(MasterNode(config), MASTER_COLUMNS, n, s2m, m2s, _playout(config))
    slave = Side(SlaveNode(config), SLAVE_COLUMNS, n, m2s, s2m, _playout(config))
    clock, m_step, s_step = time.thread_time_ns, master.step, slave.step
    m_ns = s_ns = 0
    for k in range(n):
        t = k * period_ns
        t0 = clock()
        m_step(t)
        t1 = clock()
        s_step(t)
        t2 = clock()
        m_ns += t1 - t0
        s_ns += t2 - t1
    t0 = clock()
    for _ in range(n):
        clock()
    clock_ns = (clock() - t0) / n
    return {"master": m_ns / n * 1e-3, "slave": s_ns / n * 1e-3, "clock_us": clock_ns * 1e-3}


def codec_us(n: int = 20_000, repeat: int = 5) -> dict[str, float]:
    """Encode + decode of one sample (us), per kind (best of ``repeat`` loops of ``n``)."""
    from common.messages import (
        MasterState,
        SlaveForce,
        decode_master_state,
        decode_slave_force,
        encode,
    )

    cases = {
        "master_state": (
            MasterState(12345, 12_345_000, (0.1, -0.2, 0.3), (0.01, 0.0, -0.03), (1.0, 2.0, 9.0)),
            decode_master_state,
        ),
        "slave_force": (SlaveForce(12345, 12_345_000_000, (1.5, -2.5, 3.5)), decode_slave_force),
    }
    out = {}
    for name, (msg, decode) in cases.items():
        best = float("inf")
        for _ in range(repeat):
            t0 = time.perf_counter_ns()
            for _ in range(n):
                decode(encode(msg))
            best = min(best, (time.perf_counter_ns() - t0) / n)
        out[name] = best * 1e-3
    out["mean"] = (out["master_state"] + out["slave_force"]) / 2
    return out


def _met(ratio: float, target: float) -> str:
    return f"{'met' if ratio <= target else 'NOT met'} (target <= {target:g}x)"


def print_cpu(info: dict, probe: ProcCpu, before: tuple, after: tuple) -> None:
    """Each process's CPU against its issue 19 reference, and whether each target is met.

    ``before``, ``after``: ``(lockstep_side_cpu_us, codec_us)`` timed before and after the
    demo; each ratio is to their mean, its range (to each of the two) is printed too.
    """
    lockstep = {k: (before[0][k] + after[0][k]) / 2 for k in before[0]}
    codec = {k: (before[1][k] + after[1][k]) / 2 for k in before[1]}
    print(
        f"\nCPU (user + system, every thread of the process) against lockstep, issue 19; "
        f"lockstep: Side.step timed alone, clock pair {lockstep['clock_us']:.2f} us included"
    )
    # The steady window: the stations' grid, less half a second at each end.
    origin = info["master"]["timing"]["origin_ns"]
    ticks = min(info[r]["timing"]["cycles"] for r in ("master", "slave"))
    t0, t1 = origin + 500_000_000, origin + (ticks - 500) * 1_000_000
    steady_ms = (t1 - t0) * 1e-6
    print(CPU_HEAD)
    for r in ("master", "slave"):
        t = info[r]["timing"]
        cpu = t["cpu"]["user_s"] + t["cpu"]["system_s"]
        per_tick = cpu / t["cycles"] * 1e6
        steady = probe.cpu_s(r, t0, t1)
        steady_txt = f"{steady / steady_ms * 1e6:14.1f}" if steady is not None else f"{'-':>14}"
        ratio = per_tick / lockstep[r]
        lo, hi = sorted(per_tick / x[0][r] for x in (before, after))
        print(
            f"{r:8} {per_tick:15.1f} {steady_txt} {100 * t['cpu']['core_share']:6.1f} "
            f"{lockstep[r]:12.1f} ({before[0][r]:.1f}, {after[0][r]:.1f}){'':>6} {ratio:5.2f}x"
            f" {lo:4.2f}-{hi:4.2f}x  {_met(ratio, STATION_CPU_TARGET)}"
        )
    ch = info["channel"]
    cpu = ch["timing"]["cpu"]["user_s"] + ch["timing"]["cpu"]["system_s"]
    relayed = sum(ch["link"][d]["relayed"] for d in ("m2s", "s2m"))
    per_sample = cpu / relayed * 1e6 if relayed else float("nan")
    steady = probe.cpu_s("channel", t0, t1)
    # Two samples a period (one per direction) over the steady window.
    steady_txt = f"{steady / (2 * steady_ms) * 1e6:.1f}" if steady is not None else "-"
    ratio = per_sample / codec["mean"]
    lo, hi = sorted(per_sample / x[1]["mean"] for x in (before, after))
    print(
        f"channel: {per_sample:.1f} us CPU per relayed sample ({relayed} relayed, "
        f"{cpu:.2f} s CPU over its {ch['timing']['wall_s']:.1f} s loop, "
        f"{100 * ch['timing']['cpu']['core_share']:.1f} % of a core; steady: {steady_txt} us); "
        f"encode + decode of one sample {codec['mean']:.2f} us (MasterState "
        f"{codec['master_state']:.2f}, SlaveForce {codec['slave_force']:.2f}; before "
        f"{before[1]['mean']:.2f}, after {after[1]['mean']:.2f}); ratio {ratio:.1f}x "
        f"({lo:.1f}-{hi:.1f}x)  {_met(ratio, CHANNEL_CPU_TARGET)}"
    )


def serve_live() -> tuple[Any, str, str]:
    """The demo's ``--viewer web`` setup, a rerun gRPC server in this process:
    ``(the server, its URL, the recording id)``."""
    import rerun as rr

    from deploy.realtime import _free_port, new_recording_id

    rid = new_recording_id()
    server = rr.RecordingStream("teleop", recording_id=rid)
    return server, server.serve_grpc(grpc_port=_free_port()), rid


def run_demo(
    args: argparse.Namespace, work: Path, url: str | None, rid: str | None
) -> tuple[dict | None, ProcCpu]:
    """The three processes for ``--duration`` s in ``work``, their CPU sampled here:
    ``(their summaries, None where one failed; the sampler)``."""
    fifo = ["--fifo", str(args.fifo)] if args.fifo is not None else []
    procs = launch(
        args.scenario,
        work,
        td_s=args.td,
        duration_s=args.duration,
        teleop_id="bench",
        rerun_url=url,
        recording_id=rid,
        extra={r: fifo for r in ROLES},
    )
    probe = ProcCpu({r: p.pid for r, p in procs.items()})
    try:
        codes = {r: p.wait(args.duration + 30) for r, p in procs.items()}
    finally:
        probe.stop()
        codes = terminate(procs) if any(p.poll() is None for p in procs.values()) else codes
    if any(codes.values()):
        print(f"process failed: {codes}; logs in {work / 'logs'}")
        return None, probe
    return {r: json.loads((work / f"{r}.json").read_text()) for r in ROLES}, probe


def main() -> int:
    """Run one demo and print its timing table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--td", type=float, default=0.0)
    parser.add_argument("--scenario", default="paper-td0")
    add_fifo_option(parser, "--fifo", None, "the three loops (default: theirs, 50; 0: off)")
    parser.add_argument(
        "--no-live",
        action="store_true",
        help="no live telemetry (default: stream to a gRPC server here)",
    )
    parser.add_argument(
        "--lockstep-s",
        type=float,
        default=10.0,
        help="simulated seconds of the lockstep run the stations are compared with",
    )
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="teleop-bench-"))
    # ``server`` is held until main returns: it takes the live telemetry.
    server, url, rid = serve_live() if not args.no_live else (None, None, None)
    # The references are timed before the demo and after it: a shared machine's speed
    # drifts, and the ratios use their mean (both are printed).
    before = lockstep_side_cpu_us(args.scenario, args.td, args.lockstep_s), codec_us()
    info, probe = run_demo(args, work, url, rid)
    if info is None:
        return 1
    print_table(info, args.duration, args.td, url)
    after = lockstep_side_cpu_us(args.scenario, args.td, args.lockstep_s), codec_us()
    print_cpu(info, probe, before, after)
    shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
