"""The real-time runner: one owner of time for a 1 kHz loop, and the process scaffolding.

The scaffolding is what the three real-time processes share: arguments, scenario
loading, stop signals, start barrier, Parquet output.

Timing discipline (upkie's ``SynchronousClock``): deadlines are absolute points of a grid
``start + k * period`` on ``time.perf_counter_ns`` (CLOCK_MONOTONIC on Linux, so one grid
is shared by every process of a host). The loop sleeps until ``spin_us`` before the
deadline, then spins. After an overrun the loop does not burst to catch up: it resumes at
the first grid point after "now" (at most one period away) and counts the grid points it
skipped. Keeping to the grid, rather than re-arming from "now", keeps ``t`` a multiple of
the period and keeps the master's and the slave's clocks on the same grid, so the
``t_send_ns`` stamps of the messages stay comparable across processes.
"""

from __future__ import annotations

import argparse
import ctypes
import functools
import json
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from common.config import ScenarioConfig, load_toml

PR_SET_TIMERSLACK = 29
INBOX_DEPTH = 64  # samples the subscriber ring keeps between two cycles
_DEFAULT_CAPACITY = 600_000  # 10 min at 1 kHz of timing samples; older ones are overwritten

StopCondition = threading.Event | Callable[[], bool] | None


def _percentiles(values: np.ndarray, scale: float) -> dict[str, float | None]:
    if values.size == 0:
        return {"p50": None, "p99": None, "p999": None, "max": None}
    p = np.percentile(values, [50.0, 99.0, 99.9]) * scale
    return {
        "p50": float(p[0]),
        "p99": float(p[1]),
        "p999": float(p[2]),
        "max": float(values.max() * scale),
    }


def acquire_realtime(fifo_priority: int | None, cpu: int | None) -> dict[str, Any]:
    """Ask for 1 ns timer slack, SCHED_FIFO and CPU affinity for the calling thread.

    Each is skipped quietly where the OS refuses; the returned dict says what was granted
    (an int) or refused (a string), for the start-up report.
    """
    got: dict[str, Any] = {"timerslack_ns": None, "sched_fifo": None, "cpu": None}
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(1), 0, 0, 0) == 0:
            got["timerslack_ns"] = 1
    except (OSError, AttributeError):
        pass
    if fifo_priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo_priority))
            got["sched_fifo"] = fifo_priority
        except (OSError, AttributeError) as exc:
            got["sched_fifo"] = f"refused: {exc.__class__.__name__}"
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
            got["cpu"] = cpu
        except (OSError, AttributeError, ValueError) as exc:
            got["cpu"] = f"refused: {exc.__class__.__name__}"
    return got


def release_realtime(obtained: dict[str, Any]) -> None:
    """Undo SCHED_FIFO (if granted) and lower the priority, for the work after a loop.

    A process that keeps SCHED_FIFO while it writes its output would starve the other
    processes' threads on a small machine (the channel relaying its last samples).
    """
    if isinstance(obtained.get("sched_fifo"), int):
        try:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except OSError:
            pass
    try:
        os.nice(10)
    except OSError:
        pass


class RealtimeRunner:
    """Calls ``tick(t_ns)`` on an absolute grid of ``period_s`` deadlines.

    ``t_ns`` is the scheduled time relative to the grid origin (0, 1e6, 2e6, ... at
    1 kHz, as in lockstep). ``fifo_priority`` and ``cpu`` are requested at :meth:`run`
    and quietly skipped where the OS refuses; :attr:`obtained` says what was granted.
    ``clock`` (ns) and ``sleep`` (s) are the only sources of time: injected, a fake pair
    drives the loop deterministically (tests/test_runner.py).
    """

    def __init__(
        self,
        period_s: float,
        tick: Callable[[int], None],
        *,
        spin_us: float = 200.0,
        fifo_priority: int | None = None,
        cpu: int | None = None,
        capacity: int = _DEFAULT_CAPACITY,
        name: str = "loop",
        period_ns_buffer: np.ndarray | None = None,
        clock: Callable[[], int] = time.perf_counter_ns,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        if not period_s > 0:
            raise ValueError(f"period_s must be > 0, got {period_s!r}")
        self.period_ns = round(period_s * 1e9)
        self.tick = tick
        self.clock = clock
        self.sleep = sleep
        self.spin_ns = round(spin_us * 1e3)
        self.fifo_priority = fifo_priority
        self.cpu = cpu
        self.name = name
        # ``period_ns_buffer``: optional int64 ring to record periods into (e.g. shared).
        # Filled now: every page is faulted in before the loop, not during it.
        self._period = (
            np.full(max(1, capacity), 0, dtype=np.int64)
            if period_ns_buffer is None
            else period_ns_buffer
        )
        self._step = np.full(max(1, capacity), 0, dtype=np.int64)
        self.cycles = 0
        self.overruns = 0
        self.skipped = 0
        self.first_index = 0
        self.last_index = -1
        self.obtained: dict[str, Any] = {}
        self.wall_s = 0.0

    def setup_os(self) -> dict[str, Any]:
        """Ask for 1 ns timer slack, SCHED_FIFO and CPU affinity; return what was granted."""
        self.obtained = acquire_realtime(self.fifo_priority, self.cpu)
        return self.obtained

    def release_os(self) -> None:
        """Leave SCHED_FIFO and lower the priority: for the work after the loop."""
        release_realtime(self.obtained)

    def run(
        self,
        stop: StopCondition = None,
        max_cycles: int | None = None,
        start_ns: int | None = None,
    ) -> int:
        """Run until ``stop`` is set/true or grid index ``max_cycles`` is reached.

        ``start_ns`` is the absolute ``perf_counter_ns`` of grid point 0 (default: now).
        A start in the past joins the grid at its next point. Returns cycles run.
        """
        if isinstance(stop, threading.Event):
            should_stop: Callable[[], bool] = stop.is_set
        elif stop is None:

            def should_stop() -> bool:
                return False
        else:
            should_stop = stop
        limit = max_cycles if max_cycles is not None else 2**62
        period, spin = self.period_ns, self.spin_ns
        clock, sleep, tick = self.clock, self.sleep, self.tick
        per_buf, step_buf = self._period, self._step
        cap = per_buf.shape[0]

        now = clock()
        origin = now if start_ns is None else start_ns
        k = 0 if now <= origin else -(-(now - origin) // period)
        self.first_index = k
        deadline = origin + k * period
        prev_start = 0
        n = 0
        t_wall = clock()
        while k < limit and not should_stop():
            remaining = deadline - clock()
            if remaining > spin:
                sleep((remaining - spin) * 1e-9)
            while clock() < deadline:
                pass
            t0 = clock()
            tick(deadline - origin)
            t1 = clock()
            i = n % cap
            per_buf[i] = t0 - prev_start if n else period
            step_buf[i] = t1 - t0
            prev_start = t0
            n += 1
            self.last_index = k
            k += 1
            deadline += period
            if t1 > deadline:
                # Missed the next deadline: join the grid again after now, no burst.
                behind = (t1 - deadline) // period + 1
                self.overruns += 1
                self.skipped += behind
                k += behind
                deadline += behind * period
        self.wall_s = (clock() - t_wall) * 1e-9
        self.cycles = n
        return n

    def timing_summary(self) -> dict[str, Any]:
        """Measured periods (ms), tick durations (us), overruns, from the recorded cycles."""
        n = min(self.cycles, self._period.shape[0])
        # The first period is a placeholder (no previous cycle).
        per = self._period[1:n] if n > 1 else self._period[:0]
        step = self._step[:n]
        over = int(np.count_nonzero(per > 2_000_000))
        return {
            "cycles": int(self.cycles),
            "period_ms": _percentiles(per, 1e-6),
            "mean_rate_hz": float(1e9 / per.mean()) if per.size else None,
            "over_2ms": over,
            "over_2ms_fraction": over / per.size if per.size else 0.0,
            "step_us": {
                "p50": float(np.percentile(step, 50) / 1e3) if n else None,
                "p99": float(np.percentile(step, 99) / 1e3) if n else None,
                "max": float(step.max() / 1e3) if n else None,
            },
            "overruns": int(self.overruns),
            "skipped": int(self.skipped),
            "first_index": int(self.first_index),
            "wall_s": self.wall_s,
            "os": self.obtained,
        }


# ----------------------------------------------------------------- process scaffolding

DEFAULT_FIFO_PRIORITY = 50
"""Asked for by every real-time process; without root or CAP_SYS_NICE it is refused and
the loop runs under the normal scheduler (reported at start-up either way)."""

START_KEY = "control/start"
"""Channel -> stations: ``[1, 99, remaining_ns, period_ns]`` = start the grid in remaining_ns."""
_START_KIND = 99
START_LEAD_S = 0.3


def add_process_args(parser: argparse.ArgumentParser) -> None:
    """Arguments every real-time process takes."""
    parser.add_argument("--scenario", default="paper-td0", help="name or TOML path")
    parser.add_argument("--id", default="default", help="teleop id (key prefix)")
    parser.add_argument("--listen", action="append", default=[], help="Zenoh listen endpoint")
    parser.add_argument("--connect", action="append", default=[], help="Zenoh endpoint")
    parser.add_argument("--zenoh-config", default=None, help="Zenoh JSON5 config file")
    parser.add_argument("--duration", type=float, default=None, help="run length (s)")
    parser.add_argument("--out", default=None, help="write this process's output here")
    parser.add_argument("--peer-timeout", type=float, default=10.0, help="seconds")
    parser.add_argument(
        "--fifo",
        type=int,
        default=DEFAULT_FIFO_PRIORITY,
        help="SCHED_FIFO priority of the loop, requested and skipped where refused (0: off)",
    )
    parser.add_argument("--cpu", type=int, default=None, help="pin the loop to this CPU")
    parser.add_argument("--quiet", action="store_true")
    parser.add_argument(
        "--rerun-url",
        default=None,
        help="stream live telemetry to this rerun gRPC URL (or a .rrd file)",
    )
    parser.add_argument(
        "--recording-id", default=None, help="rerun recording id shared by the three processes"
    )
    parser.add_argument(
        "--live-interval", type=float, default=0.1, help="seconds between live telemetry batches"
    )


def start_live(
    args: argparse.Namespace, role: str, feed: dict[str, Any], arrays: dict[str, Any]
) -> Any:
    """The live telemetry sender child of one process, or None without ``--rerun-url``."""
    if not args.rerun_url:
        return None
    from common.live import LiveProcess

    rid = args.recording_id or f"teleop-{args.id}"
    return LiveProcess(role, args.rerun_url, rid, feed, arrays, args.live_interval).start()


def period_column(runner: RealtimeRunner, n_rows: int) -> np.ndarray:
    """Per-row loop period (ms) for a station table of ``n_rows`` rows (row j = cycle j).

    Row 0 has no previous cycle: NaN. Rows beyond the recorded periods are NaN too.
    """
    out = np.full(n_rows, np.nan)
    n = min(n_rows, runner.cycles, runner._period.shape[0])
    if n > 1:
        out[1:n] = runner._period[1:n] * 1e-6
    return out


def load_scenario(name_or_path: str) -> ScenarioConfig:
    """A shipped scenario by name, or a TOML file; ``paper-td0`` falls back to defaults."""
    try:
        from deploy import scenarios  # type: ignore[attr-defined]

        resolve = getattr(scenarios, "resolve", None)
    except ImportError:
        resolve = None
    if resolve is not None:
        return resolve(name_or_path)
    path = Path(name_or_path)
    if path.suffix == ".toml" or path.exists():
        return load_toml(path)
    shipped = Path(__file__).resolve().parent.parent / "deploy" / "scenarios"
    candidate = shipped / f"{name_or_path}.toml"
    if candidate.exists():
        return load_toml(candidate)
    if name_or_path == ScenarioConfig().name:
        return ScenarioConfig()
    from common.errors import ConfigError

    raise ConfigError(name_or_path, "<scenario>", "no such scenario name or file")


def wait_until(
    ready: Callable[[], bool], timeout_s: float, stop: threading.Event, poll_s: float
) -> str:
    """Poll ``ready`` until it holds: ``"ready"``, ``"stopped"`` or ``"timeout"``.

    Start-up only: it sleeps ``poll_s`` between polls.
    """
    deadline = time.monotonic() + timeout_s
    while not ready():
        if stop.is_set():
            return "stopped"
        if time.monotonic() > deadline:
            return "timeout"
        time.sleep(poll_s)
    return "ready"


def stop_event_on_signals() -> threading.Event:
    """An event set by SIGINT or SIGTERM (the loop polls it every cycle)."""
    stop = threading.Event()

    def handler(_signum: int, _frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return stop


def exit_ignoring_late_signals(code: int) -> None:
    """Exit with ``code``; a SIGINT or SIGTERM that comes once the work is done (outputs
    written, sessions closed) no longer turns a clean exit into a death by signal. A
    launcher that stops everything at the end of a run races with exactly that: with the
    stop handler still installed, a SIGINT during the interpreter's shutdown killed the
    process (tests/test_runner.py).
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    sys.exit(code)


@functools.cache
def host_clock_id() -> str:
    """Identifies this host's CLOCK_MONOTONIC: the kernel's boot id ('' where unknown).

    Processes that report the same id read the same monotonic clock (network namespaces
    included), so they can share a grid origin exactly instead of through a message.
    """
    try:
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip()[:64]
    except OSError:
        return ""


def encode_start(origin_ns: int, period_ns: int, now_ns: int | None = None) -> bytes:
    """Start announcement of the grid origin ``origin_ns`` (this host's ``perf_counter_ns``).

    It carries the origin twice: absolute, for a station on the same clock (same
    :func:`host_clock_id`), and as the time remaining at sending, for a station on another
    host, which is then late by the message's one-way latency.
    """
    now = time.perf_counter_ns() if now_ns is None else now_ns
    return msgpack.packb(
        [1, _START_KIND, int(origin_ns - now), int(period_ns), int(origin_ns), host_clock_id()]
    )


def decode_start(buf: bytes) -> tuple[int, int, int, str] | None:
    """``(remaining_ns, period_ns, origin_ns, clock_id)`` of a start announcement, or None."""
    try:
        arr = msgpack.unpackb(buf, max_array_len=8, max_str_len=64, max_bin_len=0, max_map_len=0)
    except Exception:  # garbage on the control key: ignore it
        return None
    if (
        isinstance(arr, list)
        and len(arr) == 6
        and arr[:2] == [1, _START_KIND]
        and all(type(v) is int for v in arr[2:5])
        and -(10**10) < arr[2] < 10**10
        and arr[3] > 0
        and isinstance(arr[5], str)
    ):
        return arr[2], arr[3], arr[4], arr[5]
    return None


def start_origin_ns(announcement: tuple[int, int, int, str], received_ns: int) -> int:
    """Grid point 0 on this process's ``perf_counter_ns``, from a decoded announcement."""
    remaining_ns, _, origin_ns, clock_id = announcement
    if clock_id and clock_id == host_clock_id():
        return origin_ns
    return received_ns + remaining_ns


def log(quiet: bool, role: str, text: str) -> None:
    """One status line on stderr (start-up and shutdown only, never in the loop)."""
    if not quiet:
        print(f"[{role}] {text}", file=sys.stderr, flush=True)


def write_parquet(path: Path, table: dict[str, np.ndarray]) -> None:
    """Write one column table as Parquet (atomically: temp file then rename)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    pq.write_table(pa.table({k: np.ascontiguousarray(v) for k, v in table.items()}), tmp)
    os.replace(tmp, path)


def write_json(path: Path, data: dict[str, Any]) -> None:
    """Write JSON (NaN/inf become null), atomically."""

    def clean(v: Any) -> Any:
        if isinstance(v, dict):
            return {str(k): clean(x) for k, x in v.items()}
        if isinstance(v, list | tuple):
            return [clean(x) for x in v]
        if isinstance(v, float | np.floating):
            return float(v) if math.isfinite(v) else None
        if isinstance(v, np.integer):
            return int(v)
        return v

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(clean(data), indent=2))
    os.replace(tmp, path)


# ------------------------------------------------------------------ station process

EXIT_PEER_TIMEOUT = 3


def run_station_process(
    role: str,
    argv: list[str] | None,
    make_node: Callable[[ScenarioConfig], Any],
    columns: list[str],
    out_name: str,
    in_name: str,
    decode: Callable[[bytes], Any],
) -> int:
    """Entry point body shared by both stations: one node, one loop, one Zenoh session.

    Drains ``in_name`` every cycle into the station's playout buffer and publishes on
    ``out_name``. A message that fails ``decode`` (``DecodeError``) or is older than the
    last accepted one is counted and dropped; the last good one stays in force. Exit 0 on
    SIGINT/SIGTERM or at the end of the duration, 3 when the channel does not show up
    within --peer-timeout.
    """
    import zenoh

    from common.errors import DecodeError, TeleopError
    from common.messages import encode
    from common.playout import PlayoutBuffer
    from common.telemetry import CycleLog
    from common.transport import LatestSubscriber, control_publisher, key, session_config

    parser = argparse.ArgumentParser(prog=f"python -m {role}_station", description=__doc__)
    add_process_args(parser)
    args = parser.parse_args(argv)
    stop = stop_event_on_signals()
    try:
        config = load_scenario(args.scenario)
        zcfg = session_config(args.zenoh_config, args.listen, args.connect)
        out_key, in_key, start_key = (key(args.id, n) for n in (out_name, in_name, START_KEY))
    except TeleopError as exc:
        print(f"[{role}] error: {exc}", file=sys.stderr)
        return 2
    duration_s = args.duration if args.duration is not None else config.duration_s
    n_cycles = max(1, round(duration_s / config.period_s))
    node = make_node(config)
    counters = {"received": 0, "accepted": 0, "rejected": 0, "published": 0}
    reasons: dict[str, int] = {}

    # Live telemetry: the log and loop periods live in shared memory, read by a sender
    # child that opens its stream now, not inside the short start lead.
    live = start_live(
        args,
        role,
        {"kind": "station", "columns": list(columns), "kp": float(config.slave.position_scale),
         "plane_z_m": float(config.environment.plane_z_m)},
        {"rows": {"shape": [n_cycles, len(columns)], "dtype": "float64", "order": "F"},
         "period_ns": {"shape": [_DEFAULT_CAPACITY], "dtype": "int64"}},
    )  # fmt: skip
    cycle_log = CycleLog(columns, n_cycles, buffer=live.array("rows") if live else None)
    size_cell = live.block.count_cell(0) if live is not None else None

    with zenoh.open(zcfg) as session:
        start_sub = LatestSubscriber(session, start_key)
        sub = LatestSubscriber(session, in_key, depth=INBOX_DEPTH)
        pub = control_publisher(session, out_key)
        log(args.quiet, role, f"waiting for the channel on {out_key} / {in_key}")
        origin: list[int] = []

        def started() -> bool:
            buf = start_sub.try_take()
            got = decode_start(buf) if buf is not None else None
            if got is not None and pub.matching_status.matching:
                origin.append(start_origin_ns(got, time.perf_counter_ns()))
            return bool(origin)

        outcome = wait_until(started, args.peer_timeout, stop, poll_s=0.001)
        if outcome != "ready":
            if live is not None:
                live.stop()
            if outcome == "stopped":
                return 0
            print(
                f"[{role}] error: no channel within {args.peer_timeout:g} s "
                f"(publisher {out_key} unmatched={not pub.matching_status.matching}); "
                "is `python -m channel` running with matching --id and endpoints?",
                file=sys.stderr,
            )
            return EXIT_PEER_TIMEOUT
        origin_ns = origin[0]
        start_sub.close()

        playout: PlayoutBuffer = PlayoutBuffer(round(config.playout.max_extra_s * 1e9))
        # Per tick, what the playout buffer knew when it chose (audited from the logs by
        # the tests): the newest seq and the count accepted so far, the hold in force.
        newest_seq = np.full(n_cycles, -1, dtype=np.int64)
        accepted = np.zeros(n_cycles, dtype=np.int64)
        hold_ns = np.zeros(n_cycles, dtype=np.int64)

        half_period_ns = round(config.period_s * 1e9) // 2

        def tick(t_ns: int) -> None:
            raw = sub.try_take()
            while raw is not None:
                # A sample is stamped with this tick's grid time, unless it is taken
                # late: then with the time it was taken, read per sample, so that one
                # that came during a stalled drain (sent after the grid point) never
                # passes for an early one and lowers the playout hold.
                late_ns = time.perf_counter_ns() - origin_ns - t_ns
                arrival_ns = t_ns + late_ns if late_ns > half_period_ns else t_ns
                counters["received"] += 1
                try:
                    msg = decode(raw)
                except DecodeError as exc:
                    counters["rejected"] += 1
                    r = exc.reason.split(":")[0][:60]
                    reasons[r] = reasons.get(r, 0) + 1
                else:
                    if playout.push(arrival_ns, msg):
                        counters["accepted"] += 1
                raw = sub.try_take()
            i = cycle_log.size
            if i < n_cycles:
                newest_seq[i] = playout.newest_seq
                accepted[i] = counters["accepted"]
                hold_ns[i] = playout.hold_ns
            inbox = playout.pop(t_ns)
            out = node.tick(t_ns, inbox)
            pub.put(encode(out))
            counters["published"] += 1
            cycle_log.append(node.record)
            if size_cell is not None:
                size_cell[0] = cycle_log.committed

        runner = RealtimeRunner(
            config.period_s, tick, fifo_priority=args.fifo or None, cpu=args.cpu, name=role,
            period_ns_buffer=live.array("period_ns") if live is not None else None,
        )  # fmt: skip
        got = runner.setup_os()
        wait_ms = (origin_ns - time.perf_counter_ns()) / 1e6
        log(args.quiet, role, f"start in {wait_ms:.0f} ms, {n_cycles} cycles, os={got}")
        runner.run(stop, n_cycles, start_ns=origin_ns)
        # The last rows are still staged: commit them, so the live sender sends them too.
        cycle_log.flush()
        if size_cell is not None:
            size_cell[0] = cycle_log.committed
        live_summary = live.stop() if live is not None else None
        # The channel may still be relaying in real time: write the output at a lower
        # priority so that this burst of work does not delay its releases.
        runner.release_os()
        sub.close()
        pub.undeclare()
    summary = runner.timing_summary()
    log(
        args.quiet,
        role,
        f"stopped after {runner.cycles} cycles: period p99 "
        f"{summary['period_ms']['p99']} ms, overruns {runner.overruns}, "
        f"rejected {counters['rejected']}",
    )
    if args.out:
        out_dir = Path(args.out)
        table = dict(cycle_log.table())
        table["period_ms"] = period_column(runner, cycle_log.size)
        table["rx_newest_seq"] = newest_seq[: cycle_log.size]
        table["rx_accepted"] = accepted[: cycle_log.size]
        table["playout_hold_ms"] = hold_ns[: cycle_log.size] * 1e-6
        write_parquet(out_dir / f"{role}.parquet", table)
        write_json(
            out_dir / f"{role}.json",
            {
                "role": role,
                "timing": summary,
                "link": {
                    **counters,
                    "stale": playout.stale,
                    "superseded": playout.superseded,
                    "playout_hold_ms": playout.hold_ns / 1e6,
                    "reject_reasons": reasons,
                },
                "telemetry_dropped": cycle_log.dropped
                + (live_summary["dropped_rows"] if live_summary else 0),
                "live": live_summary,
                "cycles": runner.cycles,
            },
        )
    return 0
