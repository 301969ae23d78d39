"""The live view with a browser on the same machine: viewer lag, sender cost, loop timing.

Runs ``teleop demo`` for ``--duration`` s twice on this machine: once with the web viewer
open in headless Chromium (software rendering), then with no viewer. Prints the viewer's
lag (the loops' time minus the newest sim time the viewer holds, read from the viewer
every 2 s) p50/p99/max, each sender's CPU share of a core and its own lag p50/p99/max,
and the loops' period p99 with and without the viewer. Measures; asserts nothing.

    .venv/bin/python benchmarks/live_viewer.py [--duration 60]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.recording import view_names  # noqa: E402
from deploy.browser import lags_s, watch_demo  # noqa: E402


def _processes(out: Path) -> dict[str, dict]:
    return {r: json.loads((out / "processes" / f"{r}.json").read_text())
            for r in ("master", "slave", "channel")}  # fmt: skip


def main() -> int:
    """Both runs, then the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=60.0, help="demo length, s")
    parser.add_argument("--screenshot", default=None, help="save the live view here (PNG)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        viewed, plain = Path(tmp) / "viewed", Path(tmp) / "plain"
        shot = Path(args.screenshot) if args.screenshot else None
        got = watch_demo(viewed, args.duration, every_s=2.0, screenshot=shot,
                         extra=["--insecure"], catch_up_s=0.0)  # fmt: skip
        subprocess.run([sys.executable, "-m", "deploy.cli", "demo", "--duration",
                        f"{args.duration:g}", "--no-figures", "--insecure", "--out", str(plain)],
                       check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
        with_viewer, without = _processes(viewed), _processes(plain)
    origin = with_viewer["slave"]["timing"]["origin_ns"]
    lags = np.array(lags_s(got["samples"], origin))
    p50, p99 = np.percentile(lags, [50, 99])
    print(f"viewer: started {got['viewer_start_s']:.1f} s after the page opened; lag over "
          f"{lags.size} samples p50 {p50:.2f} s, p99 {p99:.2f} s, max {lags.max():.2f} s")
    curated = [t for t, views, _ in got["samples"] if set(views) == set(view_names())]
    shown = f"{(curated[0] - got['opened_ns']) * 1e-9:.1f} s" if curated else "never"
    fps = np.array(got["fps"])
    print(f"viewer: curated layout first seen {shown} after the page opened; frames a "
          f"second p50 {np.percentile(fps, 50):.0f}, min {fps.min()}, max {fps.max()}")
    for role, info in with_viewer.items():
        live = info["live"]
        lag = live["lag_s"]
        print(f"{role:7} sender: CPU {100 * live['cpu_s'] / live['wall_s']:4.1f} % of a core, "
              f"lag p50 {lag['p50']:.3f} p99 {lag['p99']:.3f} max {lag['max']:.3f} s, "
              f"{live['batches']} batches, {live['dropped_rows']} rows dropped")
    for role in ("master", "slave"):
        a = with_viewer[role]["timing"]["period_ms"]
        b = without[role]["timing"]["period_ms"]
        print(f"{role:7} period p99 {a['p99']:.3f} ms with the viewer, {b['p99']:.3f} ms "
              f"without (max {a['max']:.1f} / {b['max']:.1f} ms)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
