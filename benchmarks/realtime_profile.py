"""Where a real-time tick's time goes, by part: the three processes of a demo, profiled live.

Runs ``teleop demo``'s three processes (``deploy.realtime.launch``, no live telemetry,
``--fifo 0`` unless told: a sampler's reads of a SCHED_FIFO process are delayed until
the loop sleeps, which biases its samples towards the wait) and, once both stations
tick, measures them in consecutive windows of ``--window`` seconds:

1. **Unprofiled**: each thread's CPU from ``/proc/<pid>/task/*/stat`` (the loop's thread,
   Zenoh's runtime threads ``rx-*``, ``tx-*``, ``net-*``, ``app-*``, ``acc-*``, the rest),
   and ``perf stat -e task-clock,context-switches,cpu-migrations`` of each process
   (software counters: this VM has no hardware ones, ``perf stat -e instructions true``
   says ``<not supported>``).
2. **perf record** (``-e cpu-clock``, kernel sampling, no pause) of each process: the
   share of its CPU by thread and by binary (the interpreter, Pinocchio, Zenoh, the
   kernel, ...) and the interpreter's GIL functions (``take_gil``, ``drop_gil``).
3. **py-spy** (``record --nonblocking --idle --threads -r RATE -f raw``) of the master,
   then the slave, then the channel, one at a time, each for a window with ``--idle``
   (every sample: wall time) and one without (only samples of a thread on a CPU or
   runnable, which py-spy cannot tell apart): every sample of the loop thread goes to
   the part its innermost Python line belongs to, so that a station's 1 ms period
   splits into its parts in microseconds. Pinocchio's calls and numpy's are C, not
   frames: a sample in one is its calling line's, so a line that calls a Pinocchio
   function (``pin.NAME`` or a name bound to one, found by scanning the project's
   modules) counts as Pinocchio, and numpy's time is its caller's part (the
   controllers' arithmetic is mostly numpy and floats on their own lines). ``--native``
   unwinds C/C++/Rust frames too but pauses the process per sample (and so makes it
   late); use it only to check the attribution. Under SCHED_FIFO (``--fifo 50``) py-spy
   gets a CPU only while the loops sleep: it then sees nothing but the sleep, and only
   tables 1 and 2 mean anything.

The parts: Pinocchio, the differentiators, the controllers' and stations' arithmetic,
the safety checks, the playout buffer, encode/decode, logging (the cycle log, the audit),
Zenoh put/recv (the calls on the loop's thread; Zenoh's own threads are in table 1), the
runner's sleep and spin and bookkeeping, the simulated devices and operator, the side's
glue. ``sum(range(10**7))``'s wall time is printed first, for scale between machines.

The demo is stopped (SIGINT) once measured: about ``8 * window`` s of it, under 1 min
at the default.

    .venv/bin/python benchmarks/realtime_profile.py [--window 5] [--rate 1000] [--fifo 0]
        [--native] [--keep] [--scenario paper-td0] [--td 0.0]
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import sys
import tempfile
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from _bench import ROOT
from deploy.realtime import launch, terminate

ROLES = ("master", "slave", "channel")
IO_PREFIXES = ("app-", "net-", "acc-", "rx-", "tx-")  # deploy.run.realtime_os.IO_THREAD_PREFIXES
PY_SPY = Path(sys.executable).parent / "py-spy"


def scale_s() -> float:
    """Wall time of ``sum(range(10**7))`` (best of 3), for scale between machines."""
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        sum(range(10**7))
        best = min(best, time.perf_counter() - t0)
    return best


# ------------------------------------------------------------------ per-thread CPU


def _clk_tck() -> float:
    import os

    return 1.0 / os.sysconf("SC_CLK_TCK")


def thread_cpu(pid: int) -> dict[str, float]:
    """CPU seconds so far of each thread group of ``pid``: loop, zenoh, other."""
    out = {"loop": 0.0, "zenoh": 0.0, "other": 0.0}
    tick = _clk_tck()
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            comm = (task / "comm").read_text().strip()
            fields = (task / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        cpu = (int(fields[11]) + int(fields[12])) * tick
        group = (
            "loop"
            if int(task.name) == pid
            else "zenoh"
            if comm.startswith(IO_PREFIXES)
            else "other"
        )
        out[group] += cpu
    return out


# ------------------------------------------------------------------ perf


def perf_stat(pids: dict[str, int], seconds: float) -> dict[str, dict[str, float]]:
    """``perf stat`` software counters of each process over ``seconds`` (all at once)."""
    procs = {
        r: subprocess.Popen(
            ["perf", "stat", "-x,", "-e", "task-clock,context-switches,cpu-migrations"]
            + ["-p", str(pid), "--", "sleep", str(seconds)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        for r, pid in pids.items()
    }
    out: dict[str, dict[str, float]] = {}
    for r, p in procs.items():
        _, err = p.communicate()
        got: dict[str, float] = {}
        for line in err.splitlines():
            cells = line.split(",")
            if len(cells) > 3 and cells[0].replace(".", "", 1).isdigit():
                got[cells[2]] = float(cells[0])
        out[r] = got
    return out


def perf_record(pids: dict[str, int], seconds: float, tmp: Path) -> dict[str, Path]:
    """``perf record -e cpu-clock`` of each process over ``seconds`` (all at once)."""
    files = {r: tmp / f"{r}.perf" for r in pids}
    procs = [
        subprocess.Popen(
            ["perf", "record", "-q", "-e", "cpu-clock", "-F", "2000", "-p", str(pid)]
            + ["-o", str(files[r]), "--", "sleep", str(seconds)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        for r, pid in pids.items()
    ]
    for p in procs:
        p.wait()
    return {r: f for r, f in files.items() if f.exists()}


def perf_shares(path: Path) -> dict:
    """A recording's CPU shares by thread x binary, and the GIL functions' share."""
    syms = _perf_report(path, "comm,sym")
    gil = sum(s for (_c, sym), s in syms.items() if re.search(r"\b(take|drop)_gil\b", sym))
    return {"by_thread_dso": _perf_report(path, "comm,dso"), "gil_share": gil}


def _perf_report(path: Path, sort: str) -> dict[tuple[str, str], float]:
    text = subprocess.run(
        ["perf", "report", "-i", str(path), "--stdio", "--no-children", "--sort", sort]
        + ["--percent-limit", "0.2"],
        capture_output=True,
        text=True,
    ).stdout
    rows: dict[tuple[str, str], float] = {}
    for line in text.splitlines():
        m = re.match(r"\s*([\d.]+)%\s+(\S+)\s+(.+?)\s*$", line)
        if m:
            rows[m.group(2), m.group(3)] = rows.get((m.group(2), m.group(3)), 0.0) + float(
                m.group(1)
            )
    return rows


def _thread_group(comm: str) -> str:
    return "zenoh" if comm.startswith(IO_PREFIXES) else "loop" if "python" in comm else comm


def _dso_group(dso: str) -> str:
    for key, name in (
        ("kernel", "kernel"),
        ("pinocchio", "Pinocchio"),
        ("zenoh", "Zenoh"),
        ("libpython", "interpreter"),
        ("python3", "interpreter"),
        ("msgpack", "msgpack"),
        ("numpy", "numpy"),
        ("openblas", "numpy"),
        ("libc", "libc"),
        ("boost", "Boost.Python"),
    ):
        if key in dso:
            return name
    return "other"


# ------------------------------------------------------------------ py-spy


def py_spy(pid: int, seconds: float, args: argparse.Namespace, out: Path, idle: bool) -> Counter:
    """Raw py-spy stacks of ``pid``: ``Counter((thread, stack tuple) -> samples)``.

    ``idle``: every sample (wall time); else only those of threads on a CPU or runnable.
    """
    cmd = [str(PY_SPY), "record", "--pid", str(pid), "-r", str(args.rate), "--threads"]
    cmd += ["-d", str(max(1, round(seconds))), "-f", "raw", "-o", str(out)]
    cmd += ["--idle"] if idle else []
    cmd += ["--native"] if args.native else ["--nonblocking"]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"py-spy failed ({done.returncode}): {done.stderr[-1000:]}")
    stacks: Counter = Counter()
    for line in out.read_text().splitlines():
        body, _, n = line.rpartition(" ")
        frames = body.split(";")
        stacks[frames[0], tuple(frames[1:])] += int(n)
    return stacks


_FRAME = re.compile(r"^(?P<func>.*) \((?P<file>[^():]+?)(?::(?P<line>\d+))?\)$")


class Classifier:
    """The part a sample belongs to, from its innermost frame (and that frame's line)."""

    def __init__(self) -> None:
        self.pin_names = _pinocchio_names()
        self.pin_call = re.compile(
            r"\b(pin\.\w+|" + "|".join(map(re.escape, sorted(self.pin_names))) + r")\s*\("
        )
        self._lines: dict[str, list[str]] = {}

    def line(self, file: str, n: int) -> str:
        """Line ``n`` of ``file`` (a project file relative to the root), stripped."""
        if file not in self._lines:
            path = Path(file) if Path(file).is_absolute() else ROOT / file
            try:
                self._lines[file] = path.read_text().splitlines()
            except OSError:
                self._lines[file] = []
        lines = self._lines[file]
        return lines[n - 1].strip() if 0 < n <= len(lines) else ""

    def part(self, stack: tuple[str, ...]) -> str:
        """The part of one stack (outermost first)."""
        for frame in reversed(stack):
            m = _FRAME.match(frame)
            if m is None:
                continue
            file, func = m.group("file"), m.group("func")
            if m.group("line") is None:  # a native frame (--native)
                for key, name in (
                    ("pinocchio", "Pinocchio"),
                    ("zenoh", "Zenoh put, recv (native, on the loop thread)"),
                    ("msgpack", "encode/decode (messages, msgpack)"),
                ):
                    if key in file:
                        return name
                continue  # interpreter, libc, numpy: the Python frame that called it
            return self._python_part(file, func, self.line(file, int(m.group("line"))))
        return "other"

    def _python_part(self, file: str, func: str, text: str) -> str:
        if text.startswith("sleep(") or "time.sleep" in text or ".wait(" in text:
            return "wait: sleep"
        if text.startswith("while clock() <") or text == "pass":
            return "wait: spin"
        if self.pin_call.search(text):
            return "Pinocchio"
        if file.endswith(("common/transport.py", "channel/relay.py", "deploy/channel_process.py")):
            if ".put(" in text:
                return "Zenoh put (on the loop thread)"
            if re.search(r"try_recv|try_take|to_bytes|take\(\)", text):
                return "Zenoh recv (on the loop thread)"
        for ends, name in (
            (
                ("common/runner.py", "deploy/run/overload.py"),
                "runner bookkeeping (buffers, overload)",
            ),
            (("common/messages.py",), "encode/decode (messages, msgpack)"),
            (("common/differentiator.py",), "differentiator"),
            (("common/safety.py",), "safety checks"),
            (("common/playout.py",), "playout buffer"),
            (("common/telemetry.py",), "logging (cycle log)"),
            (("common/side.py",), "Side.step glue, delivery audit"),
            (("common/transport.py",), "link ends (transport.py, Python)"),
            (("channel/link.py",), "delay scheduler (channel/link.py)"),
            (("channel/relay.py",), "relay (channel/relay.py, Python)"),
            (("deploy/channel_process.py",), "housekeeping (announcer, notices)"),
            (("common/arm.py",), "arm.py (conversions, plant integration)"),
            (
                ("/controller.py", "/station.py", "common/vec3.py", "common/passivity.py"),
                "controllers and stations (arithmetic)",
            ),
            (
                (
                    "/node.py",
                    "phantom.py",
                    "catalyst.py",
                    "operator.py",
                    "environment.py",
                    "device.py",
                    "common/interval.py",
                ),
                "simulated devices, operator, environment",
            ),
        ):
            if file.endswith(ends):
                return name
        return "other (" + Path(file).name + ")"


def _pinocchio_names() -> set[str]:
    """Names the project binds to Pinocchio's functions (``_aba = pin.aba``, ...)."""
    import importlib

    names = set()
    for mod in (
        "common.arm",
        "master_station.station",
        "master_station.phantom",
        "master_station.controller",
        "slave_station.station",
        "slave_station.catalyst",
        "slave_station.controller",
        "slave_station.environment",
    ):
        try:
            m = importlib.import_module(mod)
        except ImportError:
            continue
        for attr, val in vars(m).items():
            if type(val).__name__ == "function" and "Boost" in type(val).__module__:
                names.add(attr)
    return names


# ------------------------------------------------------------------ main


def _parts(stacks: Counter, cls: Classifier, w: float) -> tuple[Counter, int, float, int]:
    """The loop thread's samples by part, their number and rate (per window second), and
    the samples of every other Python thread."""
    threads: Counter = Counter()
    for (thread, _stack), n in stacks.items():
        threads[thread] += n
    loop = next((t for t in threads if "MainThread" in t), None)
    parts: Counter = Counter()
    for (thread, stack), n in stacks.items():
        if thread == loop:
            parts[cls.part(stack)] += n
    total = sum(parts.values())
    return parts, total, total / w, sum(n for t, n in threads.items() if t != loop)


def _wait_started(work: Path, procs: dict, timeout_s: float = 30.0) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if any(p.poll() is not None for p in procs.values()):
            raise SystemExit(f"a process ended early; logs in {work / 'logs'}")
        logs = [work / "logs" / f"{r}.log" for r in ("master", "slave")]
        if all(f.exists() and "start in" in f.read_text(errors="replace") for f in logs):
            return
        time.sleep(0.1)
    raise SystemExit(f"the stations did not start; logs in {work / 'logs'}")


@dataclass
class Windows:
    """What the measurement windows of :func:`measure` got."""

    wall_s: float  # the unprofiled window's length
    cpu0: dict[str, dict[str, float]]  # each process's CPU by thread group, at its start
    cpu1: dict[str, dict[str, float]]  # ... and at its end
    stat: dict[str, dict[str, float]]  # perf stat over it
    records: dict[str, Path]  # perf record, per process
    spied: dict[tuple[str, bool], Counter]  # py-spy stacks per (process, --idle)


def measure(args: argparse.Namespace, tmp: Path) -> tuple[Windows | None, dict]:
    """The demo's three processes in ``tmp``, measured once both stations tick, then
    stopped: ``(the windows, None where a process failed; their summaries)``."""
    w = args.window
    procs = launch(
        args.scenario,
        tmp,
        td_s=args.td,
        duration_s=8 * w + 60.0,  # stopped (SIGINT) once measured
        teleop_id="profile",
        extra={r: ["--fifo", str(args.fifo)] for r in ROLES},
    )
    pids = {r: p.pid for r, p in procs.items()}
    try:
        _wait_started(tmp, procs)
        time.sleep(1.5)  # past the grid's start and the first second's announcements
        cpu0 = {r: thread_cpu(pid) for r, pid in pids.items()}
        t0 = time.perf_counter()
        stat = perf_stat(pids, w)
        wall = time.perf_counter() - t0
        cpu1 = {r: thread_cpu(pid) for r, pid in pids.items()}
        records = perf_record(pids, w, tmp)
        spied = {
            (r, idle): py_spy(pid, w, args, tmp / f"{r}-{'idle' if idle else 'active'}.txt", idle)
            for r, pid in pids.items()
            for idle in (True, False)
        }
    finally:
        codes = terminate(procs)
    if any(codes.values()):
        print(f"process failed: {codes}; logs in {tmp / 'logs'}")
        return None, {}
    info = {r: json.loads((tmp / f"{r}.json").read_text()) for r in ROLES}
    return Windows(wall, cpu0, cpu1, stat, records, spied), info


def print_threads(args: argparse.Namespace, m: Windows) -> None:
    """Table 1: each process's CPU by thread, unprofiled, and perf stat's counters."""
    w, wall = args.window, m.wall_s
    print(
        f"\n{args.scenario}, Td {args.td * 1e3:g} ms, --fifo {args.fifo}; windows of {w:g} s. "
        f"1. CPU by thread, unprofiled ({wall:.2f} s), us per ms of the run "
        f"(= per station tick; the channel relays 2 samples a ms):"
    )
    print(
        f"{'process':8} {'loop thread':>11} {'Zenoh threads':>13} {'other':>6} {'total':>6}"
        f" {'perf task-clock':>15} {'ctx switches/ms':>15} {'migrations/s':>12}"
    )
    for r in ROLES:
        d = {k: (m.cpu1[r][k] - m.cpu0[r][k]) / wall * 1e3 for k in m.cpu0[r]}  # us/ms
        s = m.stat.get(r, {})
        tc = s.get("task-clock", float("nan")) / (w * 1e3)  # msec / ms -> us/ms
        print(
            f"{r:8} {d['loop']:11.0f} {d['zenoh']:13.0f} {d['other']:6.0f}"
            f" {sum(d.values()):6.0f} {tc * 1e3:15.0f}"
            f" {s.get('context-switches', float('nan')) / (w * 1e3):15.1f}"
            f" {s.get('cpu-migrations', float('nan')) / w:12.0f}"
        )


def print_perf(records: dict[str, Path]) -> None:
    """Table 2: perf record's shares of each process's CPU, by thread and binary."""
    print("\n2. perf record -e cpu-clock: share of each process's CPU, by thread and binary")
    for r, f in records.items():
        rec = perf_shares(f)
        groups: Counter = Counter()
        for (comm, dso), share in rec["by_thread_dso"].items():
            groups[f"{_thread_group(comm)}:{_dso_group(dso)}"] += share
        top = ", ".join(f"{k} {v:.0f}%" for k, v in groups.most_common(9))
        other = Counter()
        for (_comm, dso), share in rec["by_thread_dso"].items():
            if _dso_group(dso) == "other":
                other[dso] += share
        print(f"{r:8} {top}; GIL take/drop {rec['gil_share']:.1f}%")
        print(f"{'':8} other: " + ", ".join(f"{k} {v:.1f}%" for k, v in other.most_common(4)))


def print_parts(args: argparse.Namespace, spied: dict, per_sample_ms: float) -> None:
    """Table 3: py-spy's samples of each loop thread by part, in us a tick (a sample)."""
    w, cls = args.window, Classifier()
    print(
        f"\n3. py-spy --{'native' if args.native else 'nonblocking'} -r {args.rate}, the loop "
        f"thread's samples by part, {w:g} s with --idle (wall), then {w:g} s without (on a CPU "
        f"or runnable); per station tick (1000 us), and for the channel per relayed sample "
        f"({per_sample_ms * 1e3:.0f} us of wall)"
    )
    for r in ROLES:
        unit = 1000.0 if r != "channel" else per_sample_ms * 1e3
        wall, wall_n, rate, others = _parts(spied[r, True], cls, w)
        cpu, cpu_n, _, others_cpu = _parts(spied[r, False], cls, w)
        print(
            f"{r}: {wall_n} samples with --idle ({rate:.0f}/s), {cpu_n} without; Python "
            f"samples on other threads: {others + others_cpu}"
        )
        print(f"  {'part':46} {'wall %':>6} {'wall us':>8} {'CPU us':>7}")
        rows = sorted(set(wall) | set(cpu), key=lambda k: -wall.get(k, 0))
        for part in rows:
            share = wall.get(part, 0) / wall_n
            cpu_us = cpu.get(part, 0) / (rate * w) * unit  # active samples at the idle rate
            print(f"  {part:46} {share:6.1%} {share * unit:8.1f} {cpu_us:7.1f}")
        busy = 1 - wall.get("wait: sleep", 0) / wall_n
        print(
            f"  {'(all but the sleep)':46} {busy:6.1%} {busy * unit:8.1f}"
            f" {cpu_n / (rate * w) * unit:7.1f}"
        )


def main() -> int:
    """Run the demo, measure and print."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="paper-td0")
    parser.add_argument("--td", type=float, default=0.0)
    parser.add_argument("--window", type=float, default=5.0, help="s per measurement window")
    parser.add_argument("--rate", type=int, default=1000, help="py-spy samples a second")
    parser.add_argument("--fifo", type=int, default=0, help="SCHED_FIFO priority (0: off)")
    parser.add_argument("--native", action="store_true", help="py-spy --native (pauses)")
    parser.add_argument("--keep", action="store_true", help="keep the raw profiles")
    args = parser.parse_args()
    print(f"sum(range(10**7)): {scale_s() * 1e3:.0f} ms wall on this machine (for scale)")
    tmp = Path(tempfile.mkdtemp(prefix="teleop-profile-"))
    windows, info = measure(args, tmp)
    if windows is None:
        return 1
    relayed = sum(info["channel"]["link"][d]["relayed"] for d in ("m2s", "s2m"))
    ch_wall = info["channel"]["timing"]["wall_s"]
    per_sample_ms = ch_wall * 1e3 / relayed if relayed else float("nan")  # wall ms a sample
    print_threads(args, windows)
    print_perf(windows.records)
    print_parts(args, windows.spied, per_sample_ms)
    if args.keep:
        print(f"raw profiles kept in {tmp}")
        return 0
    shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
