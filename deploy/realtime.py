"""``teleop demo``: master, channel and slave as three OS processes over loopback Zenoh.

The channel listens on a free loopback TCP port, the stations connect to it; each
process runs its own real-time loop, streams its log to disk as it runs (a child process,
:mod:`deploy.run.log_writer`) and writes its summary at exit. This module then gathers those
outputs into one run directory (see DESIGN.md, "Run output") and adds the real-time facts
to ``metrics.json``: ``mode: "realtime"``, per-station ``timing``, per direction ``link``
(measured one-way delay vs configured, lost, reordered, rejected) and
``telemetry_dropped``. The processes die with the launcher (``PR_SET_PDEATHSIG``: they
get SIGTERM, stop and write); SIGINT or SIGTERM of ``teleop demo`` stops them and writes
the run from what they left.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from common.bounded import Quantiles
from common.config import SafetyConfig, ScenarioConfig
from common.errors import TeleopError
from common.transport import free_tcp_endpoint
from deploy import topology
from deploy.analysis.delivery_audit import audit_delivery_stream
from deploy.analysis.summary import add_json_arg, emit
from deploy.live.stream import READY_TIMEOUT_S
from deploy.run.child import Parent, die_with_parent
from deploy.run.log_writer import STOP_TIMEOUT_S
from deploy.run.overload import HINT, overloaded_processes
from deploy.run.parts import CHUNK_ROWS, LOG_PART_S, LogSource, iter_log, read_log
from deploy.run.process import (
    LOG_BYTES_PER_S,
    PEER_TIMEOUT_S,
    check_out_dir,
    duration_arg,
    live_rate_args,
    log_part_arg,
    peer_timeout_arg,
    scenario_arg,
    space_note,
)
from deploy.run.progress import Progress
from deploy.run.rundir import write_run_dir
from deploy.scenarios import device_arg, resolve, scheme_args, with_overrides

ROLES = topology.ROLES


def process_command(role: str, *args: str) -> list[str]:
    """Command line that starts one real-time process with this interpreter."""
    return [sys.executable, "-m", "deploy.cli", role, *args]


def spawn(
    role: str, args: list[str], log_dir: Path, prefix: list[str] | None = None
) -> subprocess.Popen:
    """Start one process; its stdout+stderr go to ``log_dir/<role>.log``; it gets SIGTERM
    when the launcher's thread that started it dies (``PR_SET_PDEATHSIG``). ``prefix``:
    a command it runs under (``["taskset", "-c", "0"]``: the whole process on CPU 0)."""
    log_dir.mkdir(parents=True, exist_ok=True)
    log = open(log_dir / f"{role}.log", "wb")  # noqa: SIM115 - closed with the process
    root = Path(__file__).resolve().parent.parent
    return subprocess.Popen(
        [*(prefix or []), *process_command(role, *args)],
        stdout=log,
        stderr=subprocess.STDOUT,
        cwd=root,
        preexec_fn=functools.partial(die_with_parent, Parent.me()),
        # Its own process group: a terminal's Ctrl-C reaches the launcher alone, which
        # then stops every process in order (SIGTERM: quiet even during its imports).
        process_group=0,
    )


def launch(
    scenario: str,
    work_dir: Path,
    *,
    td_s: float | None = None,
    duration_s: float | None = None,
    teleop_id: str = "demo",
    order: tuple[str, ...] = ROLES,
    peer_timeout_s: float = PEER_TIMEOUT_S,
    endpoint: str | None = None,
    extra: dict[str, list[str]] | None = None,
    rerun_url: str | None = None,
    recording_id: str | None = None,
    keys_dir: Path | None = None,
    prefix: dict[str, list[str]] | None = None,
    scheme: str | None = None,
    unsafe_gains: bool = False,
) -> dict[str, subprocess.Popen]:
    """Start the three processes (in ``order``) writing into ``work_dir``.

    ``extra``: more arguments per role; ``prefix``: a command per role to run it under
    (:func:`spawn`).
    With ``rerun_url`` every process streams live telemetry there, all under one
    ``recording_id`` (generated when not given). With ``keys_dir`` (``teleop keys init``)
    every link is mutual TLS under the access rules, on a ``tls/localhost`` endpoint
    unless ``endpoint`` says otherwise.
    """
    endpoint = endpoint or _local_endpoint(keys_dir is not None)
    given = {
        "--scenario": scenario,
        "--id": teleop_id,
        "--out": work_dir,
        "--peer-timeout": peer_timeout_s,
        "--keys": keys_dir,
        "--duration": duration_s,
        "--scheme": scheme,
    }
    if rerun_url:
        given["--rerun-url"] = rerun_url
        given["--recording-id"] = recording_id or new_recording_id()
    common = [x for k, v in given.items() if v is not None for x in (k, str(v))]
    common += ["--unsafe-gains"] if unsafe_gains else []
    listener = topology.load().listener
    per_role = {r: ["--listen" if r == listener else "--connect", endpoint] for r in ROLES}
    if td_s is not None:
        per_role["channel"] += ["--td", str(td_s)]
    procs: dict[str, subprocess.Popen] = {}
    try:
        for role in order:
            procs[role] = spawn(
                role,
                common + per_role[role] + (extra or {}).get(role, []),
                work_dir / "logs",
                (prefix or {}).get(role),
            )
    except BaseException:
        terminate(procs)
        raise
    return procs


def _local_endpoint(tls: bool) -> str:
    """A free loopback endpoint for the channel: TCP, or TLS on ``localhost`` (its
    certificate's name)."""
    endpoint = free_tcp_endpoint()
    return "tls/localhost:" + endpoint.rsplit(":", 1)[1] if tls else endpoint


def new_recording_id() -> str:
    """A fresh rerun recording id for one demo run (shared by its three processes)."""
    import uuid

    return f"teleop-{uuid.uuid4()}"


def _port_open(host: str, port: int) -> bool:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.settimeout(0.2)
        return sock.connect_ex((host, port)) == 0


def _free_port() -> int:
    return int(free_tcp_endpoint().rsplit(":", 1)[1])


class ViewerError(RuntimeError):
    """The requested viewer could not be started."""


def start_viewer(kind: str, bind: str = "127.0.0.1") -> tuple[str | None, object]:
    """Start the live sink for ``--viewer``: returns ``(rerun_url, handle)``.

    ``web``: rerun's gRPC server and web viewer in a child process (``handle``) bound to
    ``bind`` (loopback by default); prints the viewer's URL.
    ``native``: spawns the desktop viewer and connects to its proxy (the topology's
    ``viewer_port``); raises :class:`ViewerError` when no ``rerun`` viewer can run here.
    """
    if kind == "none":
        return None, None
    if kind == "web":
        return _serve_web(bind)
    # native: the desktop viewer, its proxy bound to ``bind`` too
    exe_path = _rerun_binary()
    port = topology.load().viewer_port
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    if _port_open("127.0.0.1", port):
        return url, None  # a viewer is already there
    proc = subprocess.Popen(
        [exe_path, "--bind", bind, "--port", str(port)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    deadline = time.monotonic() + 8.0
    while time.monotonic() < deadline and proc.poll() is None:
        if _port_open("127.0.0.1", port):
            return url, None  # the desktop viewer outlives the demo, as a user expects
        time.sleep(0.2)
    proc.kill()
    raise ViewerError(
        f"the rerun viewer did not come up on port {port} (no display? try --viewer web)"
    )


def _rerun_binary() -> str:
    exe = Path(sys.executable).with_name("rerun")
    exe_path = str(exe) if exe.exists() else shutil.which("rerun")
    if exe_path is None:
        raise ViewerError("no `rerun` viewer binary found (pip install rerun-sdk provides it)")
    return exe_path


def serve_web(bind: str = "127.0.0.1") -> tuple[str, str, subprocess.Popen]:
    """rerun's gRPC proxy and web viewer, bound to ``bind``, in their own process group:
    ``(grpc_url, page_url, process)``; the page opens the proxy's stream."""
    exe_path = _rerun_binary()
    grpc_port, web_port = _free_port(), _free_port()
    proc = subprocess.Popen(
        [
            exe_path,
            "--serve-web",
            "--bind",
            bind,
            "--port",
            str(grpc_port),
            "--web-viewer-port",
            str(web_port),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    host = "127.0.0.1" if bind in ("0.0.0.0", "::") else bind
    deadline = time.monotonic() + 15.0
    while not (_port_open(host, grpc_port) and _port_open(host, web_port)):
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            raise ViewerError(f"the rerun web viewer did not come up on {bind}")
        time.sleep(0.1)
    from urllib.parse import quote

    url = f"rerun+http://{host}:{grpc_port}/proxy"
    return url, f"http://{host}:{web_port}/?url={quote(url, safe='')}", proc


def _serve_web(bind: str) -> tuple[str, subprocess.Popen]:
    url, page, proc = serve_web(bind)
    print(f"teleop demo: web viewer at {page}  (gRPC {url})", file=sys.stderr, flush=True)
    return url, proc


def terminate(
    procs: dict[str, subprocess.Popen], timeout_s: float = STOP_TIMEOUT_S + 10.0
) -> dict[str, int]:
    """SIGTERM every live process, wait, SIGKILL what is left; returns exit codes.

    SIGTERM, not SIGINT: a process stops on either once its handler is set, but one still
    importing dies of SIGTERM quietly (no KeyboardInterrupt traceback, nothing made yet).
    The default wait is longer than a process may take to finish its log
    (:data:`deploy.run.log_writer.STOP_TIMEOUT_S`), so a run is never cut short of its record."""
    for p in procs.values():
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    codes = {}
    deadline = time.monotonic() + timeout_s
    for role, p in procs.items():
        try:
            codes[role] = p.wait(max(0.01, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            codes[role] = p.wait()
    return codes


def effective_config(
    scenario: str,
    td_s: float | None,
    duration_s: float | None,
    scheme: str | None = None,
    unsafe_gains: bool = False,
    device: str | None = None,
) -> ScenarioConfig:
    """The scenario with the demo's overrides, as the processes apply them (``inf``: the
    scenario's duration stays in the config, the run has no end)."""
    finite = duration_s is not None and math.isfinite(duration_s)
    return with_overrides(
        resolve(scenario),
        td_s=td_s,
        duration_s=duration_s if finite else None,
        scheme=scheme,
        unsafe_gains=unsafe_gains,
        device=device,
    )


def gather(work_dir: Path, max_late_s: float = SafetyConfig().max_lateness_s) -> dict[str, Any]:
    """The processes' tables, held in memory, and :func:`realtime_metrics` (a short
    run's look at its outputs, for tests and benchmarks; a run directory is written
    from the logs on disk, a chunk at a time, by :func:`write_outputs`)."""
    master = read_log(work_dir, "master.parquet")
    slave = read_log(work_dir, "slave.parquet")
    period_s = float(np.min(np.diff(master["t"])))  # the grid period: skips only widen
    return {
        "master": master,
        "slave": slave,
        "metrics": realtime_metrics(work_dir, period_s, max_late_s),
    }


def realtime_metrics(
    work_dir: Path, period_s: float, max_late_s: float, chunk_rows: int = CHUNK_ROWS
) -> dict[str, Any]:
    """The real-time metrics block of a run from its processes' outputs in ``work_dir``:
    timing, per direction the link (with the delivery audit against the stations'
    ``[safety] max_lateness_s``), what each log kept. The logs are read ``chunk_rows``
    at a time: the memory of a run of any length is that of a chunk."""
    info = {r: json.loads((work_dir / f"{r}.json").read_text()) for r in ROLES}
    logs = log_record(info)
    topo = topology.load()
    link = {
        d.name: _link_block(
            work_dir, info, d.name, topo.ends(d), logs["complete"], period_s, max_late_s, chunk_rows
        )
        for d in topo.directions
    }
    timing = {r: info[r]["timing"] for r in ROLES}
    overloaded = overloaded_processes(timing)
    return {
        "mode": "realtime",
        "timing": timing,
        "overloaded": overloaded,
        "overload_hint": HINT if overloaded else None,
        "link": link,
        "telemetry_dropped": {r: info[r]["telemetry_dropped"] for r in ROLES},
        "live": {r: info[r]["live"] for r in ROLES},
        "cycles": {r: info[r]["cycles"] for r in ("master", "slave")},
        "log": logs,
    }


AUDIT_COLUMNS = {
    "sender": ("t",),
    "receiver": ("t", "rx_seq", "rx_newest_seq", "playout_hold_ms", "rx_delay_s"),
    "channel": ("seq", "t_out_s"),
}
"""What the delivery audit reads of each log."""


def _link_block(
    work_dir: Path,
    info: dict[str, dict[str, Any]],
    direction: str,
    ends: tuple[str, str],
    complete: bool,
    period_s: float,
    max_late_s: float,
    chunk_rows: int,
) -> dict[str, Any]:
    """One direction's link block: the channel's counts, the receiver's, its delays."""
    sender, receiver = ends
    rx = info[receiver]["link"]
    block = dict(info["channel"]["link"][direction])
    block["rejected_by_channel"] = block.pop("rejected")
    block["rejected_by_station"] = rx["rejected"]
    block["rejected"] = block["rejected_by_channel"] + block["rejected_by_station"]
    block["stale_at_station"] = rx["stale"]
    # Past its time at the station (older than the hold plus max_lateness): not used.
    block["late_at_station"] = rx.get("late", 0)
    # The receiving station's playout buffer: the hold it settled on (smallest delay
    # seen plus the extra) and the samples it passed over when two fell due at once.
    block["playout_hold_ms"] = rx["playout_hold_ms"]
    block["superseded_at_station"] = rx["superseded"]

    def log(role: str, name: str) -> Any:
        return iter_log(work_dir, name, chunk_rows, columns=AUDIT_COLUMNS[role])

    # Station stamp to station use: network + channel + waiting for the next tick.
    block["end_to_end_delay_ms"] = _e2e(
        c["rx_delay_s"]
        for c in iter_log(work_dir, f"{receiver}.parquet", chunk_rows, ["rx_delay_s"])
    )
    # The playout rule, audited tick by tick; it matches every row of both ends and the
    # channel: not on partial logs, nor where the link reorders (the rule's "newest due"
    # assumes the channel relays in seq order).
    block["delivery"], block["delivery_not_audited"] = None, "the logs are not complete"
    if complete:
        try:
            block["delivery"] = audit_delivery_stream(
                log("sender", f"{sender}.parquet"),
                log("receiver", f"{receiver}.parquet"),
                log("channel", f"channel_{direction}.parquet"),
                round(period_s * 1e9),
                (block["measured_delay_ms"]["min"] or 0.0) * 1e-3,
                max_late_s,
            )
            block["delivery_not_audited"] = None
        except ValueError as exc:
            block["delivery_not_audited"] = str(exc)
    return block


def _e2e(delays_s: Iterable[np.ndarray]) -> dict[str, float | None]:
    """p50, p99 and max (ms) of the finite delays, fed in chunks."""
    q = Quantiles()
    for d in delays_s:
        q.add(np.asarray(d) * 1e3)
    return {"p50": q.percentile(50), "p99": q.percentile(99), "max": q.max}


def log_record(info: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """What each process's log kept: rows dropped (the writer fell behind its ring) or
    lost (after the log stopped: disk full), where it stopped; ``complete`` if nothing."""
    per = {}
    for role, got in info.items():
        log = got.get("log") or {}
        per[role] = {"dropped_rows": log.get("dropped_rows", 0), "stopped": log.get("stopped", {})}
    complete = all(not b["dropped_rows"] and not b["stopped"] for b in per.values())
    return {"complete": complete, **per}


def write_outputs(
    out: Path,
    config: ScenarioConfig,
    work_dir: Path,
    figures: bool,
    interrupted: bool = False,
    part_s: float = LOG_PART_S,
    chunk_rows: int = CHUNK_ROWS,
) -> Path:
    """Write the run directory ``out`` (its tables in parts of ``part_s`` of rows) from
    the processes' outputs in ``work_dir``, read ``chunk_rows`` rows at a time: the
    memory of a run of any length is that of a chunk. The processes' own files are then
    moved (same disk: renamed, not copied) to ``out/processes``."""
    limits = (config.period_s, config.safety.max_lateness_s, chunk_rows)
    facts = realtime_metrics(work_dir, *limits)
    master = LogSource(directory=work_dir, name="master.parquet")
    ran_s = _ran_s(master, config.period_s)
    if ran_s is not None:  # the config of the run directory says how long it ran
        config = dataclasses.replace(config, duration_s=ran_s)
    run_metrics = {
        "scenario": config.name,
        "td_s": {"m2s": config.channel.m2s.delay_s, "s2m": config.channel.s2m.delay_s},
        "duration_s": config.duration_s,
        "interrupted": interrupted,
        **facts,
    }
    channel = {
        d.name: LogSource(directory=work_dir, name=f"channel_{d.name}.parquet")
        for d in topology.load().directions
    }
    write_run_dir(
        out,
        config,
        master,
        LogSource(directory=work_dir, name="slave.parquet"),
        run_metrics,
        channel=channel,
        figures=figures,
        part_s=part_s,
        chunk_rows=chunk_rows,
    )
    os.replace(work_dir, out / "processes")
    return out


def _ran_s(master: LogSource, period_s: float) -> float | None:
    """How long the master's log spans (s), one period per row included."""
    first = last = None
    for chunk in master.chunks(columns=["t"]):
        if chunk["t"].size:
            first = chunk["t"][0] if first is None else first
            last = chunk["t"][-1]
    return None if first is None else float(last - first + period_s)


def save_run(
    out: Path, config: ScenarioConfig, work_dir: Path, figures: bool, **options: Any
) -> str | None:
    """:func:`write_outputs` (``options``: its ``interrupted``, ``part_s``,
    ``chunk_rows``); None, or why it could not (the processes' files then stay where
    they are, in ``work_dir``: nothing is copied onto a full disk)."""
    try:
        write_outputs(out, config, work_dir, figures, **options)
        return None
    except (TeleopError, OSError, KeyError, ValueError, IndexError) as exc:
        return f"{type(exc).__name__}: {exc}"


def demo_parser() -> argparse.ArgumentParser:
    """The arguments of ``teleop demo``."""
    parser = argparse.ArgumentParser(prog="teleop demo", description=__doc__.splitlines()[0])
    a = parser.add_argument
    scenario_arg(a)
    a(
        "--td",
        type=float,
        default=None,
        help="constant one-way delay in both directions, s (default: the scenario's)",
    )
    duration_arg(a)
    scheme_args(parser)
    device_arg(parser)
    a("--out", default=None, help="run directory (default: runs/demo-<time>)")
    a(
        "--fifo",
        type=int,
        default=None,
        help="SCHED_FIFO priority of the loops (0: off, for a shared host; default: each "
        "process's own)",
    )
    log_part_arg(a)
    a("--id", default="demo", help="teleop id: the key prefix of this pair (default: %(default)s)")
    a(
        "--no-figures",
        action="store_true",
        help="skip drawing the figures (the tables, metrics and recording are written)",
    )
    peer_timeout_arg(a)
    a(
        "--keys",
        default=None,
        help="key directory (`teleop keys init`); default: made on first use in "
        "~/.local/share/teleop/keys",
    )
    a("--insecure", action="store_true", help="plain TCP on loopback, no keys")
    _viewer_args(a)
    add_json_arg(parser)
    return parser


def _viewer_args(a: Any) -> None:
    """The live view: which viewer, where it listens, how long it stays."""
    a(
        "--viewer",
        choices=("none", "web", "native"),
        default="none",
        help="live view: none, the web viewer (prints its URL) or the desktop viewer "
        "(default: %(default)s)",
    )
    a(
        "--rerun-url",
        default=None,
        help="stream live telemetry to this rerun gRPC URL (overrides --viewer)",
    )
    a(
        "--linger",
        type=float,
        default=0.0,
        help="with --viewer web: keep serving this many seconds after the run (-1: until Ctrl-C; "
        "default: %(default)s)",
    )
    a(
        "--viewer-bind",
        default="127.0.0.1",
        help="address the web viewer listens on (default: %(default)s, loopback only)",
    )
    live_rate_args(a)


def _demo_keys(args: argparse.Namespace) -> Path | None:
    """The demo's key directory: ``--keys``, or the per-user one (made on first use)."""
    if args.insecure:
        return None
    if args.keys:
        return Path(args.keys)
    from deploy.security import keys

    d = keys.default_dir()
    if not (d / "ca.pem").exists():
        keys.init(d)
        print(f"teleop demo: made keys for this user in {d}", file=sys.stderr)
    return d


def _live_sink(args: argparse.Namespace, recording_id: str) -> tuple[str | None, object]:
    """``(rerun_url, viewer handle)`` for the demo; raises :class:`ViewerError`."""
    if args.rerun_url is not None or args.viewer == "none":
        return args.rerun_url, None
    try:
        return start_viewer(args.viewer, bind=args.viewer_bind)
    except ViewerError:
        raise
    except Exception as exc:  # web server failed: the demo still runs, no live view
        print(
            f"teleop demo: warning: viewer not started ({exc}); running without it", file=sys.stderr
        )
        return None, None


def _supervise(procs: dict[str, subprocess.Popen], length_s: float, slack_s: float) -> bool:
    """Show progress until both stations exit (``length_s`` inf: until stopped); stop
    everything; True if interrupted."""
    try:
        t0 = time.monotonic()
        progress = Progress("demo", unit="run")
        while any(procs[r].poll() is None for r in ("master", "slave")):
            elapsed = time.monotonic() - t0
            if elapsed > length_s + slack_s:
                print("teleop demo: stations did not stop in time", file=sys.stderr)
                break
            progress(min(elapsed, length_s), length_s)
            time.sleep(0.25)
        if math.isfinite(length_s):
            progress(length_s, length_s)
        return False
    except KeyboardInterrupt:
        return True


def stop_viewer(server: subprocess.Popen, timeout_s: float = 5.0) -> None:
    """Stop the web viewer's process group: SIGTERM, then SIGKILL what outlives
    ``timeout_s`` (a loaded host can take longer than that to let go of its sockets)."""
    with contextlib.suppress(ProcessLookupError):
        os.killpg(server.pid, signal.SIGTERM)
    try:
        server.wait(timeout_s)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(server.pid, signal.SIGKILL)
        server.wait(timeout_s)


def _linger(seconds: float) -> None:
    """Keep serving the web viewer (the run is written): SIGINT or SIGTERM end it."""
    for sig in (signal.SIGINT, signal.SIGTERM):  # ignored while the run was written
        signal.signal(sig, _Interrupt())
    print(
        "teleop demo: still serving the web viewer"
        + (" (Ctrl-C to stop)" if seconds < 0 else f" for {seconds:g} s"),
        file=sys.stderr,
    )
    try:
        end = time.monotonic() + (seconds if seconds > 0 else 1e12)
        while time.monotonic() < end:
            time.sleep(0.2)
    except KeyboardInterrupt:
        pass


class _Interrupt:
    """A SIGINT/SIGTERM handler that raises KeyboardInterrupt once: the signals that
    follow (``timeout`` signals the process and then its group; a second Ctrl-C) are
    ignored, so the stop and the record are never cut short by a traceback."""

    def __init__(self) -> None:
        self.raised = False

    def __call__(self, _signum: int, _frame: object) -> None:
        if not self.raised:
            self.raised = True
            raise KeyboardInterrupt


def main_demo(argv: list[str] | None = None) -> int:
    """``teleop demo``: run the three processes locally, write one run directory."""
    args = demo_parser().parse_args(argv)
    try:
        return _main_demo(args)
    except KeyboardInterrupt:  # before the processes started: nothing made yet
        print("teleop demo: stopped before the run began; nothing written", file=sys.stderr)
        return EXIT_STOPPED


def _main_demo(args: argparse.Namespace) -> int:
    """Config, disk check, keys and viewer, then :func:`_run_demo`."""
    try:
        config = effective_config(
            args.scenario, args.td, args.duration, args.scheme, args.unsafe_gains, args.device
        )
        length_s = config.duration_s if args.duration is None else args.duration
        out = Path(args.out or f"runs/demo-{time.strftime('%Y%m%d-%H%M%S')}")
        # The processes write next to the run directory, on its disk: the run directory
        # is then made by renaming, never by copying onto another disk.
        work = out.parent / f"{out.name}.processes"
        check_out_dir(str(out.parent))
    except TeleopError as exc:
        print(f"teleop demo: error: {exc}", file=sys.stderr)
        return 2
    length = "until Ctrl-C or SIGTERM" if math.isinf(length_s) else f"{length_s:g} s real time"
    print(
        f"teleop demo: {config.name}, {length}, Td m2s "
        f"{config.channel.m2s.delay_s:g} s / s2m {config.channel.s2m.delay_s:g} s, "
        f"out {out}",
        file=sys.stderr,
    )
    rate = sum(LOG_BYTES_PER_S.values()) * RUN_DIR_FACTOR
    said = space_note(shutil.disk_usage(out.parent).free, length_s, rate, str(out.parent))
    if said:
        print(f"teleop demo: {said}", file=sys.stderr)
    recording_id = new_recording_id()
    try:
        keys_dir = _demo_keys(args)
        rerun_url, viewer_handle = _live_sink(args, recording_id)
    except TeleopError as exc:
        print(f"teleop demo: error: {exc}", file=sys.stderr)
        return 2
    except ViewerError as exc:
        print(f"teleop demo: error: --viewer {args.viewer}: {exc}", file=sys.stderr)
        return 1
    run = DemoRun(args, config, length_s, out, work, recording_id)
    try:
        return _run_demo(run, rerun_url, keys_dir, viewer_handle)
    finally:
        if isinstance(viewer_handle, subprocess.Popen):
            stop_viewer(viewer_handle)


EXIT_STOPPED = 130
"""``teleop demo`` stopped (SIGINT, SIGTERM) before the run began: nothing written."""
RUN_DIR_FACTOR = 3.5
"""Disk a demo needs per byte of process logs: the logs, the run directory's tables
and recording.rrd (measured on a 60 s paper-td0 demo: 111.6 MB in all for 31.8 MB of
logs. Past 10 minutes the recording stops growing (``recording.RECORDING_ROWS``), so a
long run needs about 2x: the estimate errs on the safe side)."""


@dataclasses.dataclass(frozen=True)
class DemoRun:
    """One demo: its arguments, config, length (s, inf: none) and directories."""

    args: argparse.Namespace
    config: ScenarioConfig
    length_s: float
    out: Path
    work: Path
    recording_id: str


def _launch_demo(run: DemoRun, rerun_url: str | None, keys_dir: Path | None) -> dict:
    """The three processes of ``run``, writing into ``run.work``."""
    args = run.args
    extra = [
        "--live-hz",
        f"{args.live_hz:g}",
        "--live-scene-hz",
        f"{args.live_scene_hz:g}",
        "--live-interval",
        f"{args.live_interval:g}",
        "--log-part-s",
        f"{args.log_part_s:g}",
    ]
    if args.fifo is not None:
        extra += ["--fifo", str(args.fifo)]
    device = ["--device", args.device] if args.device else []
    return launch(
        args.scenario,
        run.work,
        td_s=args.td,
        duration_s=run.length_s,
        teleop_id=args.id,
        peer_timeout_s=args.peer_timeout,
        rerun_url=rerun_url,
        recording_id=run.recording_id,
        keys_dir=keys_dir,
        extra={r: extra + (device if r == "master" else []) for r in ROLES},
        scheme=args.scheme,
        unsafe_gains=args.unsafe_gains,
    )


def _run_demo(run: DemoRun, rerun_url: str | None, keys_dir: Path | None, viewer: object) -> int:
    """Launch, supervise, gather the run into ``out``, print the summary."""
    # SIGTERM stops the demo as Ctrl-C does: the processes are stopped, the run written.
    # SIGINT too, set here: a demo started in the background of a script inherits it
    # ignored, and would otherwise run on.
    handler = _Interrupt()
    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    procs: dict[str, subprocess.Popen] = {}
    interrupted = True
    try:
        procs = _launch_demo(run, rerun_url, keys_dir)
        # Start-up slack: the handshake, and each child's start (the log writer's always,
        # the live sender's with a sink: waited for, bounded, against one deadline).
        slack_s = run.args.peer_timeout + READY_TIMEOUT_S + 10.0
        interrupted = _supervise(procs, run.length_s, slack_s)
    except KeyboardInterrupt:
        pass
    finally:
        codes = terminate(procs)
    # Written from here on, whatever comes: a second Ctrl-C must not cut the record short.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    return _conclude(run, codes, interrupted, viewer)


def _started(work: Path) -> bool:
    """Whether a station ran its loop (it leaves its summary only then)."""
    return any((work / f"{r}.json").is_file() for r in ("master", "slave"))


def _conclude(run: DemoRun, codes: dict[str, int], interrupted: bool, viewer: object) -> int:
    """After the processes: the run directory, the summary, one line on what happened."""
    args, work, out = run.args, run.work, run.out
    if interrupted and not _started(work):
        shutil.rmtree(work, ignore_errors=True)
        print(
            "teleop demo: stopped during start-up, before the loops began: nothing was "
            "logged; no process and no shared memory left",
            file=sys.stderr,
        )
        return EXIT_STOPPED
    bad = {r: c for r, c in codes.items() if c != 0}
    problem = save_run(
        out, run.config, work, not args.no_figures, interrupted=interrupted, part_s=args.log_part_s
    )
    where = work if problem else out / "processes"
    stopped = _log_stops(where)
    if bad or problem or stopped:
        what = f"processes failed {bad}; " if bad else ""
        what += f"{stopped}; " if stopped else ""
        if problem:
            what += f"the run directory was not written ({problem}); the processes' data "
            what += f"and logs are in {work}"
        else:
            what += f"the run is in {out} (the processes' logs in {where / 'logs'})"
        print(f"teleop demo: {what}", file=sys.stderr)
        return 1
    emit("demo", json.loads((out / "metrics.json").read_text()), out, as_json=args.json)
    print(f"teleop demo: wrote {out}{' (interrupted)' if interrupted else ''}", file=sys.stderr)
    if viewer is not None and args.linger:
        _linger(args.linger)
    return 0


def _log_stops(where: Path) -> str:
    """What the processes' summaries say of logs that stopped early ('' if none)."""
    said = []
    for role in ROLES:
        try:
            log = json.loads((where / f"{role}.json").read_text()).get("log") or {}
        except (OSError, ValueError):
            continue
        for name, stop in (log.get("stopped") or {}).items():
            at = "before its first row" if stop["t_s"] is None else f"at t = {stop['t_s']:.1f} s"
            said.append(f"{name} stopped {at} ({stop['reason']})")
    if not said:
        return ""
    return "the log stopped early, the loops ran on: " + "; ".join(said)


if __name__ == "__main__":
    sys.exit(main_demo())
