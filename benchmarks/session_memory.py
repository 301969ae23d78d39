"""Memory of a real-time demo against its planned length (issue 25).

``compare``: ``teleop demo --duration 60`` and ``--duration 36000``, each stopped
(SIGINT) at ``--at`` s: the RSS of master, slave and channel and the /dev/shm in use at
that moment, and their ratios (the bound: within 10 %).
``growth``: one demo of ``--duration`` s, RSS sampled every ``--every`` s: each
process's growth after the first minute (the bound: under 5 %), and how long the
run directory took after the loops ended.

Run it on a quiet host; on a shared one pin it and keep it off SCHED_FIFO, e.g.
``taskset -c 1 nice -n 10 .venv/bin/python benchmarks/session_memory.py growth
--duration 600 --fifo 0``.
"""

from __future__ import annotations

import argparse
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ROLES = ("master", "slave", "channel")


def _children(pid: int) -> dict[str, int]:
    """pid of each real-time process the launcher ``pid`` started."""
    found = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            text = stat.read_text()
            cmd = (stat.parent / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        ppid = int(text[text.rindex(")") + 2 :].split()[1])
        if ppid == pid and b"deploy.cli" in cmd:
            role = cmd[cmd.index(b"deploy.cli") + 1].decode()
            found[role] = int(stat.parent.name)
    return found


def _rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def _shm_mb(pids: list[int] | None = None) -> float:
    """/dev/shm held by ``pids`` (each mapped block once, unlinked ones too), or the
    whole of /dev/shm in use (other users' included)."""
    if pids is None:
        return shutil.disk_usage("/dev/shm").used / 2**20
    blocks: dict[str, int] = {}
    for pid in pids:
        try:
            lines = Path(f"/proc/{pid}/maps").read_text().splitlines()
        except OSError:
            continue
        for line in lines:
            fields = line.split()
            if len(fields) >= 6 and fields[5].startswith("/dev/shm/"):
                a, b = (int(x, 16) for x in fields[0].split("-"))
                blocks[fields[4]] = max(blocks.get(fields[4], 0), b - a)
    return sum(blocks.values()) / 2**20


def _demo(duration: str, out: Path, fifo: str | None, figures: bool = False) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "deploy.cli", "demo", "--duration", duration, "--insecure"]
    cmd += ["--out", str(out)] + ([] if figures else ["--no-figures"])
    if fifo is not None:
        cmd += ["--fifo", fifo]
    return subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def _sample(launcher: subprocess.Popen) -> dict[str, float | None]:
    pids = _children(launcher.pid)
    got: dict[str, float | None] = {r: _rss_mb(pids[r]) if r in pids else None for r in ROLES}
    got["shm"] = _shm_mb(list(pids.values()))
    return got


def compare(at_s: float, fifo: str | None) -> None:
    """RSS and /dev/shm at ``at_s`` for a 60 s and a 36000 s demo."""
    shm0 = _shm_mb()
    rows = {}
    for duration in ("60", "36000"):
        with tempfile.TemporaryDirectory() as tmp:
            demo = _demo(duration, Path(tmp) / "run", fifo)
            time.sleep(at_s)
            rows[duration] = _sample(demo)
            demo.send_signal(signal.SIGINT)
            demo.communicate(timeout=120)
    print(f"at {at_s:g} s (/dev/shm before: {shm0:.1f} MB in use)")
    print(f"{'':10s}{'60 s':>12s}{'36000 s':>12s}{'ratio':>8s}")
    for key in (*ROLES, "shm"):
        a, b = rows["60"][key], rows["36000"][key]
        ratio = f"{b / a:8.3f}" if a and b else "       -"
        print(f"{key + ' MB':10s}{a or 0:12.1f}{b or 0:12.1f}{ratio}")


def growth(duration_s: float, every_s: float, fifo: str | None, figures: bool) -> None:
    """RSS every ``every_s`` over one demo; growth after the first minute and over the
    first 10 minutes; how long the run directory (``figures``: with its figures) took."""
    with tempfile.TemporaryDirectory() as tmp:
        demo = _demo(f"{duration_s:g}", Path(tmp) / "run", fifo, figures)
        t0 = time.monotonic()
        series: list[tuple[float, dict[str, float | None]]] = []
        while time.monotonic() - t0 < duration_s - every_s / 2:
            time.sleep(every_s)
            series.append((time.monotonic() - t0, _sample(demo)))
            print(f"{series[-1][0]:7.1f} s  {series[-1][1]}", flush=True)
        loops_end = t0 + duration_s
        _, err = demo.communicate(timeout=3600)
        after_s = time.monotonic() - loops_end
        print(err.decode(errors="replace")[-3000:])
    print(f"run directory written {after_s:.1f} s after the loops' end (exit {demo.returncode})")
    for role in ROLES:
        vals = [(t, s[role]) for t, s in series if s[role] is not None]
        for upto in (600.0, duration_s):
            base = [v for t, v in vals if 60.0 <= t <= upto]
            if not base:
                continue
            grow = (max(base) - base[0]) / base[0] * 100
            top = max(base)
            print(
                f"{role:8s} RSS at 1 min {base[0]:.1f} MB, max to {upto:g} s {top:.1f} MB: "
                f"+{grow:.1f} %"
            )


def main() -> None:
    """Parse the mode and run it."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("mode", choices=("compare", "growth"))
    parser.add_argument("--at", type=float, default=10.0, help="compare: sample at (s)")
    parser.add_argument("--duration", type=float, default=600.0, help="growth: demo length (s)")
    parser.add_argument("--every", type=float, default=10.0, help="growth: sample every (s)")
    parser.add_argument("--fifo", default=None, help="--fifo of the demo (0: off)")
    parser.add_argument("--figures", action="store_true", help="growth: draw the figures")
    args = parser.parse_args()
    if args.mode == "compare":
        compare(args.at, args.fifo)
    else:
        growth(args.duration, args.every, args.fifo, args.figures)


if __name__ == "__main__":
    main()
