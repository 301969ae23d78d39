"""The live view in a real browser: headless Chromium on the demo's web viewer.

What a person opening the printed URL gets, read from the viewer's own state (its
``WebHandle``'s ``viewer_state``: the views it shows and how far its recording reaches):
the curated layout from the first moment it shows anything, never rerun's heuristic
grid, and every second of the run reaching it. How far behind the loops it is (its lag) is
printed here and measured over 60 s by ``benchmarks/live_viewer.py``; it is not asserted
(it depends on the host's CPU, and Chromium renders in software here).

Needs Debian's ``chromium`` (``.ci/run`` installs it when it can); skipped without it.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from deploy.live.recording import view_names
from tests.tools.browser import find_chromium, lags_s, watch_demo

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(
        find_chromium() is None,
        reason="no chromium (apt-get install chromium; .ci/run does it as root)",
    ),
]

DURATION_S = 6.0
PERIOD_S = 1e-3
STATIONS = ("master", "slave")


def test_the_web_viewer_shows_the_curated_layout_and_the_whole_run(tmp_path: Path) -> None:
    out, shot = tmp_path / "run", tmp_path / "live.png"
    got = watch_demo(out, DURATION_S, screenshot=shot, extra=["--insecure"])
    assert got["exit"] == 0, got["stderr"][-2000:]
    samples = got["samples"]
    shown = [set(views) for _, views, _ in samples if views]
    assert shown, "the viewer never showed a layout"
    # The curated layout, every time the viewer showed one: never the heuristic grid.
    assert all(views == set(view_names()) for views in shown), shown
    # Every second of the run the stations' senders confirmed reached the viewer: the
    # whole run, unless a sender could not flush its tail in time (Chromium, rendering in
    # software, shares the CPU), and then it counted what it dropped.
    infos = {r: json.loads((out / "processes" / f"{r}.json").read_text()) for r in STATIONS}
    confirmed_s = max(infos[r]["live"]["sent_rows"] * PERIOD_S for r in STATIONS)
    for r in STATIONS:
        live = infos[r]["live"]
        assert live["sent_rows"] + live["dropped_rows"] == infos[r]["cycles"], (r, live)
    assert confirmed_s >= DURATION_S / 2, infos  # most of the run was sent live
    newest = max((n for _, _, n in samples if n is not None), default=None)
    assert newest is not None and newest >= confirmed_s - 0.05, (samples, confirmed_s)
    assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and shot.stat().st_size > 10_000
    origin = infos["slave"]["timing"]["origin_ns"]
    lags = lags_s(samples, origin)
    print(
        f"viewer start {got['viewer_start_s']:.1f} s; lag at each sample (s): "
        + " ".join(f"{x:.2f}" for x in lags)
    )
