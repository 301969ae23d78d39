"""What the three real-time processes share: arguments, signals, start-up waits, output.

The processes themselves are composed in :mod:`deploy.station` (master, slave) and
:mod:`deploy.channel_process`; ``teleop master|slave|channel`` and the launcher
(:mod:`deploy.realtime`) start them as ``python -m deploy.cli <role>``.
"""

from __future__ import annotations

import argparse
import dataclasses
import ipaddress
import math
import os
import shutil
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from common.config import ScenarioConfig
from common.errors import ConfigError
from deploy.run.parts import LOG_PART_S
from deploy.scenarios import resolve, scheme_args, with_overrides
from deploy.security import keys

DEFAULT_FIFO_PRIORITY = 50
"""Asked for by every real-time process; without root or CAP_SYS_NICE it is refused and
the loop runs under the normal scheduler (reported at start-up either way)."""

START_LEAD_S = 0.3
"""Time between the channel's start announcement and grid point 0."""

EXIT_CRASHED = 1
EXIT_BAD_INPUT = 2
EXIT_PEER_TIMEOUT = 3
MIN_FREE_OUT_BYTES = 2**20
"""Space ``--out`` must have at start: a few seconds of logs and the summaries. Less
than the run needs is said, not refused: the log stops when the disk is full, the loop
goes on (:class:`deploy.run.log_writer.Writer`)."""
LOG_BYTES_PER_S = {"master": 300_000, "slave": 380_000, "channel": 70_000}
"""What each process's Parquet logs take on disk, bytes a second of run (measured on
paper-td0, zstd: 230, 290 and 53 kB/s; a margin of about 1.3x): the start-up check's
expected log rate."""

PEER_TIMEOUT_S = 30.0
"""How long a process waits for its peers at start (``--peer-timeout``): a slow, busy
host takes seconds to import and open a session, and a second host is started by hand."""


def add_process_args(parser: argparse.ArgumentParser) -> None:
    """Arguments every real-time process takes."""
    _run_args(parser)
    for group in (_network_args, _loop_args, _live_args, _security_args):
        group(parser.add_argument)


def _run_args(parser: argparse.ArgumentParser) -> None:
    """The scenario, the pair's id, the run's length and scheme, the logs."""
    a = parser.add_argument
    scenario_arg(a)
    a(
        "--id",
        default="default",
        help="teleop id: the key prefix shared by one pair (default: %(default)s)",
    )
    duration_arg(a)
    scheme_args(parser)
    a(
        "--out",
        default=None,
        help="directory for this process's table and summary (default: nothing written)",
    )
    log_part_arg(a)


def scenario_arg(a: Callable[..., Any]) -> None:
    """``--scenario``: a shipped scenario's name or a TOML path."""
    a(
        "--scenario",
        default="paper-td0",
        help="shipped scenario name or a scenario TOML path (default: %(default)s)",
    )


def duration_arg(a: Callable[..., Any]) -> None:
    """``--duration``: seconds, or inf (until stopped)."""
    a(
        "--duration",
        type=duration,
        default=None,
        help="run length, s; inf: until SIGINT (Ctrl-C) or SIGTERM (default: the scenario's)",
    )


def log_part_arg(a: Callable[..., Any]) -> None:
    """``--log-part-s``: how often the Parquet logs roll into a new part."""
    a(
        "--log-part-s",
        type=positive,
        default=LOG_PART_S,
        help="roll the Parquet logs into a new part every this many seconds of rows "
        "(default: %(default)s)",
    )


def peer_timeout_arg(a: Callable[..., Any]) -> None:
    """``--peer-timeout``: how long a process waits for its peers at start."""
    a(
        "--peer-timeout",
        type=float,
        default=PEER_TIMEOUT_S,
        help="give up waiting for peers after this many seconds (default: %(default)s)",
    )


def live_rate_args(a: Callable[..., Any]) -> None:
    """How often and how finely the live telemetry is sent."""
    a(
        "--live-interval",
        type=positive,
        default=0.25,
        help="seconds between live telemetry batches (default: %(default)s)",
    )
    a(
        "--live-hz",
        type=positive,
        default=100.0,
        help="rate of the live time series, as min/max pairs (default: %(default)s Hz; "
        "the Parquet logs and recording.rrd keep every cycle)",
    )
    a(
        "--live-scene-hz",
        type=positive,
        default=30.0,
        help="frame rate of the live 3D scene (default: %(default)s Hz)",
    )


def _network_args(a: Callable[..., Any]) -> None:
    """Where the Zenoh session listens and connects."""
    a(
        "--listen",
        action="append",
        default=[],
        help="Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    a(
        "--connect",
        action="append",
        default=[],
        help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    a(
        "--zenoh-config",
        default=None,
        help="Zenoh JSON5 config file; the flags above and --keys apply over it",
    )


def _loop_args(a: Callable[..., Any]) -> None:
    """The loop: how long it waits for peers, its priority and CPU, its voice."""
    peer_timeout_arg(a)
    a(
        "--fifo",
        type=int,
        default=DEFAULT_FIFO_PRIORITY,
        help="SCHED_FIFO priority of the loop, requested and skipped where refused (0: off; "
        "default: %(default)s)",
    )
    a("--cpu", type=int, default=None, help="pin the loop to this CPU (default: not pinned)")
    a("--quiet", action="store_true", help="no status lines on stderr")
    a("--debug", action="store_true", help="print the traceback of a crash, not one line")


def _live_args(a: Callable[..., Any]) -> None:
    """Live telemetry to rerun."""
    a(
        "--rerun-url",
        default=None,
        help="stream live telemetry to this rerun gRPC URL or .rrd file (default: none)",
    )
    a(
        "--recording-id",
        default=None,
        help="rerun recording id shared by the three processes (default: teleop-<id>)",
    )
    live_rate_args(a)


def _security_args(a: Callable[..., Any]) -> None:
    """Mutual TLS and access rules, or plain TCP."""
    a(
        "--keys",
        default=None,
        help="key directory of `teleop keys init`: mutual TLS and access rules on every link "
        "(default: none: plain TCP, on loopback only unless --insecure)",
    )
    a(
        "--insecure",
        action="store_true",
        help="allow plain TCP to or from another host, without keys (not for a real robot)",
    )


def _loopback(endpoint: str) -> bool:
    host = endpoint.split("/", 1)[-1].rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def zenoh_security(args: argparse.Namespace, role: str) -> dict[str, Any] | None:
    """The Zenoh settings that secure this process, from ``--keys`` (None: plain).

    With keys every endpoint must be ``tls/``. Without keys a non-loopback endpoint is
    refused unless ``--insecure`` says so: on one host plain TCP stays on loopback.
    """
    endpoints = [*args.listen, *args.connect]
    if args.keys:
        keys.check(Path(args.keys), role)
        plain = [e for e in endpoints if not e.startswith("tls/")]
        if plain:
            raise ConfigError(plain[0], "--listen/--connect", "with --keys, endpoints are tls/...")
        return keys.zenoh_overrides(Path(args.keys), role)
    remote = [e for e in endpoints if not _loopback(e)]
    if remote and not args.insecure:
        raise ConfigError(
            remote[0],
            "--listen/--connect",
            "not loopback and no --keys: make keys with `teleop keys init DIR "
            "--host ADDRESS`, copy them to both hosts and pass --keys DIR "
            "(or --insecure, never for a real robot)",
        )
    return None


def duration(text: str) -> float:
    """An argparse type: a run length in s, > 0, or ``inf`` (until stopped)."""
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not value > 0:
        raise argparse.ArgumentTypeError(f"expected a number > 0 or inf, got {text!r}")
    return value


def run_length_s(args: argparse.Namespace, config: ScenarioConfig) -> float:
    """How long this process runs: ``--duration`` (inf: until stopped) or the scenario's."""
    return config.duration_s if args.duration is None else float(args.duration)


def process_config(args: argparse.Namespace, td_s: float | None = None) -> ScenarioConfig:
    """The scenario of ``--scenario`` with ``--duration`` (and the channel's ``--td``);
    ``--duration inf`` keeps the scenario's (finite) duration in the config: the run's
    length is :func:`run_length_s`."""
    finite = args.duration is not None and math.isfinite(args.duration)
    return with_overrides(
        resolve(args.scenario),
        td_s=td_s,
        duration_s=args.duration if finite else None,
        scheme=args.scheme,
        unsafe_gains=args.unsafe_gains,
        device=getattr(args, "device", None),
    )


def prepare(
    args: argparse.Namespace, role: str, td_s: float | None = None
) -> tuple[ScenarioConfig, Any, float]:
    """What every real-time process checks before anything starts (a
    :class:`~common.errors.TeleopError` if refused): its config (with ``--duration`` and
    the channel's ``td_s``), its Zenoh config (``--keys``, no SHM), its run length (s,
    inf: until stopped) and its ``--out`` against that length."""
    from common.transport import session_config

    config = process_config(args, td_s)
    zcfg = session_config(
        args.zenoh_config, args.listen, args.connect, overrides=zenoh_security(args, role)
    )
    length_s = run_length_s(args, config)
    check_out_dir(args.out, role, length_s, LOG_BYTES_PER_S[role])
    return config, zcfg, length_s


def check_out_dir(
    out: str | None, role: str = "", length_s: float = 0.0, bytes_per_s: float = 0.0
) -> str | None:
    """Before the loop: refuse an ``--out`` that cannot be written or has under
    :data:`MIN_FREE_OUT_BYTES`; say (stderr, and returned) where the run's logs, at
    ``bytes_per_s`` for ``length_s`` (inf: until stopped), need more than is free."""
    if out is None:
        return None
    path = Path(out)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(out, "--out", f"cannot create the directory: {exc.strerror}") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise ConfigError(out, "--out", "the directory is not writable")
    free = shutil.disk_usage(path).free
    if free < MIN_FREE_OUT_BYTES:
        raise ConfigError(out, "--out", f"only {free / 2**20:.1f} MiB free (need 1 MiB)")
    said = space_note(free, length_s, bytes_per_s, str(path))
    if said and role:
        log(False, role, said)
    return said


def space_note(free_b: float, length_s: float, bytes_per_s: float, where: str) -> str | None:
    """What the logs need against what ``where`` has free; None where it is plenty."""
    if bytes_per_s <= 0:
        return None
    lasts_s = free_b / bytes_per_s
    if math.isinf(length_s):
        return (
            f"the logs take about {bytes_per_s * 3600 / 2**20:.0f} MiB an hour; "
            f"{free_b / 2**20:.0f} MiB free in {where}: about {lasts_s / 3600:.1f} h of run"
        )
    need_b = length_s * bytes_per_s
    if need_b <= free_b:
        return None
    return (
        f"warning: the logs need about {need_b / 2**20:.1f} MiB for {length_s:g} s, "
        f"{free_b / 2**20:.1f} MiB free in {where}: the log will stop when the disk is full "
        f"(about {lasts_s:.0f} s in); the loops go on"
    )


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


def log(quiet: bool, role: str, text: str) -> None:
    """One status line on stderr (start-up and shutdown only, never in the loop)."""
    if not quiet:
        print(f"[{role}] {text}", file=sys.stderr, flush=True)


def open_block(args: argparse.Namespace, arrays: dict[str, Any]) -> Any:
    """The shared block the loop logs into, when a child reads it (``--out``, the log
    writer; ``--rerun-url``, the live sender); None otherwise. Refuses (ConfigError)
    where ``/dev/shm`` lacks the room: a full tmpfs would kill the process (SIGBUS) as
    the block's pages are touched.
    """
    if not (args.out or args.rerun_url):
        return None
    from deploy.live.stream import SharedBlock

    need = SharedBlock.layout(arrays)[1]
    shm = Path("/dev/shm")
    if shm.is_dir() and shutil.disk_usage(shm).free < need:
        free = shutil.disk_usage(shm).free
        raise ConfigError(
            str(shm),
            "shared memory",
            f"{free / 2**20:.0f} MiB free, the run's log rings need {need / 2**20:.0f} MiB",
        )
    return SharedBlock(arrays)


def nonnegative(text: str) -> float:
    """An argparse type: a finite number >= 0."""
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not (value >= 0 and value != float("inf")):
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}")
    return value


def positive(text: str) -> float:
    """An argparse type: a finite number > 0."""
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not (value > 0 and value != float("inf")):
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}")
    return value


def start_live(args: argparse.Namespace, role: str, feed: dict[str, Any], block: Any) -> Any:
    """The live telemetry sender child of one process (:class:`deploy.run.child.LiveSender`),
    or None without ``--rerun-url``."""
    if not args.rerun_url:
        return None
    from deploy.live.stream import LiveRates
    from deploy.run.child import LiveSender

    rid = args.recording_id or f"teleop-{args.id}"
    rates = LiveRates.from_hz(feed["period_s"], args.live_hz, args.live_scene_hz)
    feed = {**feed, "rates": dataclasses.asdict(rates)}
    return LiveSender(role, args.rerun_url, rid, feed, block, args.live_interval).start()


def start_writer(args: argparse.Namespace, role: str, feed: dict[str, Any], block: Any) -> Any:
    """The disk log writer child of one process (:mod:`deploy.run.log_writer`), or None
    without ``--out``."""
    if not args.out:
        return None
    from deploy.run.log_writer import LogWriter

    period_s = float(feed.get("period_s", 1e-3))
    part_rows = max(1, round(args.log_part_s / period_s))
    return LogWriter(role, args.out, block, feed, part_rows=part_rows).start()


def crash_record(exc: BaseException, cycle: int, t_s: float | None) -> dict[str, Any]:
    """The ``crashed`` record of a summary: why, at which cycle, when on the grid."""
    return {"reason": f"{type(exc).__name__}: {exc}", "cycle": cycle, "t_s": t_s}


def say_crashed(role: str, exc: BaseException, debug: bool) -> None:
    """One line on stderr, ``[<role>] crashed: <reason>``; the traceback with ``--debug``."""
    if debug:
        import traceback

        traceback.print_exception(exc, file=sys.stderr)
    reason = str(exc).splitlines()[0] if str(exc) else ""
    print(f"[{role}] crashed: {type(exc).__name__}: {reason}", file=sys.stderr, flush=True)


def start_children(
    args: argparse.Namespace, role: str, block: Any, writer_feed: dict, live_feed: dict
) -> Children:
    """The log writer and the live sender of one process over its ``block``, started
    before its loop (either None where not asked for: no ``--out``, no ``--rerun-url``)."""
    return Children(
        start_writer(args, role, writer_feed, block),
        start_live(args, role, live_feed, block),
        block,
    )


class Children:
    """A process's log writer and live sender (either may be None) over one shared block.

    Both are started before this is built; from then on they hold the block by the
    descriptor they inherited, so its name is unlinked at once: nothing is left in
    ``/dev/shm`` whatever later kills the process (the children unlink it too, should the
    process die before it gets here).
    """

    def __init__(self, writer: Any, live: Any, block: Any) -> None:
        self.writer = writer
        self.live = live
        self.block = block
        self._release()

    def discard(self) -> None:
        """No run happened: stop both, write no file, unlink the block."""
        from deploy.run.log_writer import DISCARD

        if self.writer is not None:
            self.writer.stop(DISCARD)
        if self.live is not None:
            self.live.stop()
        self._release()

    def wait_ready(self, role: str, quiet: bool, stop: threading.Event | None = None) -> None:
        """Before the loop: wait, bounded, for the writer to have mapped the block and the
        live sender's stream to be open. A child not ready by then is said on stderr and
        the loop starts without it (the writer still maps the block when it gets there;
        a sender streams late). ``stop`` set (SIGINT, SIGTERM) ends the wait at once."""
        from deploy.live.stream import READY_TIMEOUT_S
        from deploy.run.child import wait_ready

        names = {"writer": "log writer", "sender": "live telemetry"}
        children = [c for c in (self.writer, self.live) if c is not None]
        late = wait_ready(children, READY_TIMEOUT_S, stop.is_set if stop else None)
        if stop is not None and stop.is_set():
            return
        for c in late:
            why = "exited" if c.exited() else f"not ready after {READY_TIMEOUT_S:g} s"
            log(quiet, role, f"{names[c.what]} {why}; the loop starts without waiting")

    def finish(self) -> dict[str, Any] | None:
        """The loop ended: the writer starts on the rest (not waited for here), the live
        sender sends its rest; returns the live sender's summary."""
        if self.writer is not None:
            self.writer.finish()
        return self.live.stop() if self.live is not None else None

    def close(self) -> dict[str, Any] | None:
        """Wait for the writer's files, unlink the block; the writer's summary."""
        got = self.writer.stop() if self.writer is not None else None
        self._release()
        return got

    def _release(self) -> None:
        if self.block is not None:
            self.block.release()
