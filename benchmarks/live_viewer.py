"""The live view with a browser on the same machine: viewer lag, what it costs, loop timing.

Three measurements on this machine, one after the other:

1. **The viewer's own cost.** rerun's web viewer with no data, open in headless Chromium,
   repainting while the mouse moves over it (``--repaint-s``): its frames a second and the
   CPU of Chromium's processes, as ms of CPU per frame. rerun ingests what arrives inside
   its frame (at most ~10 ms of messages per frame), so its frame rate bounds how live
   it can be.
2. **A demo, watched.** ``teleop demo --viewer web`` for ``--duration`` s with the page
   open: the viewer's lag (the loops' time minus the newest sim time the viewer holds,
   read from the viewer twice a second) p50/p99/max, when the curated layout first
   showed, the page's frames a second, the CPU of Chromium's processes and of the three
   loop processes, and each telemetry sender's CPU and lag.
3. **The same demo, no viewer**: the loops' CPU and period p99, against run 2.

Measures; asserts nothing.

    .venv/bin/python benchmarks/live_viewer.py [--duration 60] [--repaint-s 5]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from _bench import teleop  # the project on sys.path
from benchmarks._browser import Browser, ChromiumCpu, lags_s, watch_demo  # noqa: E402
from deploy.live.recording import view_names  # noqa: E402
from deploy.realtime import serve_web  # noqa: E402

COUNT_FRAMES = (
    "window.__frames = 0; (function f() { window.__frames++; requestAnimationFrame(f); })(); 0"
)


def repaint_cost(seconds: float) -> dict[str, float]:
    """An empty viewer made to repaint (mouse moves) for ``seconds``: frames/s and CPU."""
    _, page, server = serve_web()
    try:
        with Browser() as b:
            b.open(page).viewer_handle()
            time.sleep(3.0)  # past the start-up work
            b.evaluate(COUNT_FRAMES)
            meter, t0, i = ChromiumCpu(b.proc.pid), time.monotonic(), 0
            while time.monotonic() - t0 < seconds:
                i += 1
                b.call(
                    "Input.dispatchMouseEvent",
                    {"type": "mouseMoved", "x": 200 + 7 * (i % 100), "y": 300},
                )
            frames = b.evaluate("window.__frames")
            wall = time.monotonic() - t0
            cpu = meter.shares()
    finally:
        os.killpg(server.pid, signal.SIGINT)
        server.wait(10)
    return {"fps": frames / wall, "cpu": cpu}


def _processes(out: Path) -> dict[str, dict]:
    return {
        r: json.loads((out / "processes" / f"{r}.json").read_text())
        for r in ("master", "slave", "channel")
    }


def _cpu_line(cpu: dict[str, float]) -> str:
    top = sorted(cpu.items(), key=lambda kv: -kv[1])[:3]
    return ", ".join(f"{kind} {share:.2f}" for kind, share in top)


def run_demos(duration_s: float, screenshot: Path | None) -> tuple[dict, dict, dict]:
    """Measurements 2 and 3: the demo watched (what :func:`watch_demo` saw), and the
    processes' summaries of the watched run and of the plain one."""
    with tempfile.TemporaryDirectory() as tmp:
        viewed, plain = Path(tmp) / "viewed", Path(tmp) / "plain"
        got = watch_demo(
            viewed,
            duration_s,
            screenshot=screenshot,
            extra=["--insecure"],
            catch_up_s=0.0,
            fps=True,
        )
        teleop(
            "demo",
            "--duration",
            f"{duration_s:g}",
            "--no-figures",
            "--insecure",
            "--out",
            str(plain),
        )
        return got, _processes(viewed), _processes(plain)


def print_viewer(got: dict, with_viewer: dict, duration_s: float) -> None:
    """The viewer's lag, when its curated layout first showed, its frames and CPU."""
    origin = with_viewer["slave"]["timing"]["origin_ns"]
    in_run = [s for s in got["samples"] if (s[0] - origin) * 1e-9 <= duration_s]
    lags = np.array(lags_s(in_run, origin))
    p50, p99 = np.percentile(lags, [50, 99])
    print(
        f"viewer: started {got['viewer_start_s']:.1f} s after the page opened; lag over "
        f"{lags.size} samples p50 {p50:.2f} s, p99 {p99:.2f} s, max {lags.max():.2f} s "
        f"({got['busy']} reads unanswered for 2 s: painting)"
    )
    curated = [t for t, views, _ in got["samples"] if set(views) == set(view_names())]
    if curated:
        shown = (
            f"{(curated[0] - got['opened_ns']) * 1e-9:.1f} s after the page opened, "
            f"{(curated[0] - origin) * 1e-9:.1f} s after the loops started"
        )
    else:
        shown = "never"
    fps = np.array(got["fps"])
    print(
        f"viewer: curated layout first seen {shown}; frames a second p50 "
        f"{np.percentile(fps, 50):.0f}, min {fps.min()}, max {fps.max()}"
    )
    print(
        f"Chromium during the run: {sum(got['cpu'].values()):.2f} cores ({_cpu_line(got['cpu'])})"
    )


def print_processes(with_viewer: dict, without: dict) -> None:
    """Each telemetry sender's cost and lag, and each loop's CPU and period, with the
    viewer and without."""
    for role, info in with_viewer.items():
        live, lag = info["live"], info["live"]["lag_s"]
        print(
            f"{role:7} sender: CPU {100 * live['cpu_s'] / live['wall_s']:4.1f} % of a core, "
            f"lag p50 {lag['p50']:.3f} p99 {lag['p99']:.3f} max {lag['max']:.3f} s, "
            f"{live['batches']} batches, {live['dropped_rows']} rows dropped"
        )
    for role in ("master", "slave", "channel"):
        a, b = with_viewer[role]["timing"], without[role]["timing"]
        line = (
            f"{role:7} process CPU {a['cpu']['core_share']:.2f} cores with the viewer, "
            f"{b['cpu']['core_share']:.2f} without"
        )
        if "period_ms" in a:
            line += (
                f"; period p99 {a['period_ms']['p99']:.3f} ms with, "
                f"{b['period_ms']['p99']:.3f} ms without"
            )
        print(line)


def main() -> int:
    """The three measurements, then the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=60.0, help="demo length, s")
    parser.add_argument(
        "--repaint-s",
        type=float,
        default=5.0,
        help="how long the empty viewer is made to repaint, s",
    )
    parser.add_argument("--screenshot", default=None, help="save the live view here (PNG)")
    args = parser.parse_args()
    cost = repaint_cost(args.repaint_s)
    shot = Path(args.screenshot) if args.screenshot else None
    got, with_viewer, without = run_demos(args.duration, shot)
    per_frame = sum(cost["cpu"].values()) / max(cost["fps"], 1e-9) * 1e3
    print(
        f"empty viewer, repainting: {cost['fps']:.1f} frames/s, Chromium CPU "
        f"{sum(cost['cpu'].values()):.2f} cores ({_cpu_line(cost['cpu'])}): "
        f"{per_frame:.0f} ms of CPU a frame"
    )
    print_viewer(got, with_viewer, args.duration)
    print_processes(with_viewer, without)
    return 0


if __name__ == "__main__":
    sys.exit(main())
