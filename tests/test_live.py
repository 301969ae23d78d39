"""The live stream's decimation and lag: min/max pairs, whole buckets, the sender's lag.

The feeds run over real :class:`~common.telemetry.CycleLog` rows and are sent to a real
rerun recording (a file), read back with rerun's own reader.
"""

from __future__ import annotations

import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from common.telemetry import CycleLog
from deploy.live.recording import decimate
from deploy.live.stream import (
    LIVE_READY,
    ChannelFeed,
    DirectionLog,
    LiveRates,
    LiveTelemetry,
    StationFeed,
)
from deploy.run.child import LiveSender


def test_decimation_keeps_every_bucket_s_extremes_in_the_order_they_came() -> None:
    rng = np.random.default_rng(7)
    n, bucket = 1000, 10
    x = np.cumsum(rng.normal(size=n))
    x[437] += 50.0  # a one-cycle spike
    x[800:805] = np.nan  # NaNs inside a bucket are ignored
    t = np.arange(n) * 1e-3
    d = decimate({"t": t, "x": x}, bucket)
    assert len(d["t"]) == len(d["x"]) == 2 * n // bucket
    assert np.nanmax(d["x"]) == np.nanmax(x)  # the spike is there
    assert np.nanmin(d["x"]) == np.nanmin(x)
    pairs = d["x"].reshape(-1, 2)
    chunks = x.reshape(-1, bucket)
    assert np.allclose(
        np.sort(pairs, axis=1),
        np.column_stack([np.nanmin(chunks, axis=1), np.nanmax(chunks, axis=1)]),
    )
    # Stamped at each bucket's first and last time; a rising bucket gives min then max.
    assert np.array_equal(d["t"].reshape(-1, 2), t.reshape(-1, bucket)[:, [0, -1]])
    rising = chunks[:, -1] >= chunks[:, 0]
    assert np.all(pairs[rising, 0] <= pairs[rising, 1])
    assert np.all(
        pairs[~rising & np.isfinite(chunks).all(axis=1), 0]
        >= pairs[~rising & np.isfinite(chunks).all(axis=1), 1]
    )
    # A partial last bucket is one more pair; bucket 1 is the table itself.
    assert len(decimate({"t": t[:15], "x": x[:15]}, bucket)["t"]) == 4
    assert decimate({"t": t, "x": x}, 1)["x"] is x


def test_rates_in_hz_become_row_counts_and_bad_rates_are_refused() -> None:
    assert LiveRates.from_hz(1e-3, 100.0, 30.0) == LiveRates(bucket=10, scene_stride=33)
    assert LiveRates.from_hz(1e-3, 5000.0, 2000.0) == LiveRates(1, 1)  # at most every row
    with pytest.raises(ValueError, match="> 0"):
        LiveRates.from_hz(1e-3, 0.0, 30.0)


def _master_log(n: int) -> CycleLog:
    from deploy.station import STATIONS

    kind = STATIONS["master"]  # the real column set
    log = CycleLog(list(kind.columns), n)
    row = np.zeros(len(kind.columns))
    t_col = list(kind.columns).index("t")
    for k in range(n):
        row[t_col] = k * 1e-3
        log.append(row)
    return log


def _entity_rows(path: Path) -> dict[str, int]:
    from rerun.chunk import RrdReader

    rows: dict[str, int] = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for chunk in RrdReader(str(path)).stream():
            if not chunk.is_static:
                rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    return rows


def test_a_station_feed_sends_whole_buckets_then_the_rest_at_the_end(tmp_path: Path) -> None:
    log = _master_log(1000)
    full = log.size
    log.size = 537  # the loop has written 537 rows so far
    feed = StationFeed("master", log, kp=2.0, plane_z_m=0.0, rates=LiveRates(10, 33))
    live = LiveTelemetry("master", str(tmp_path / "live.rrd"), "rid", feed).open()
    live.once()
    assert feed.cursor == 530  # whole buckets only: 7 rows wait for the next pass
    assert feed.lag_s() == pytest.approx(0.007)
    log.size = full
    summary = live.finish()  # the loop ended: the rest goes too
    assert feed.cursor == full and summary["sent_rows"] == full
    assert summary["lag_s"]["passes"] == 2 and summary["lag_s"]["max"] == pytest.approx(0.007)
    rows = _entity_rows(tmp_path / "live.rrd")
    assert rows["/master/f_h"] == 2 * 100  # 100 buckets of 10, a min/max pair each
    assert "/master/x_m" not in rows  # not in the layout: the record has it, not the stream
    assert rows["/world/master/tool_scaled"] == len(range(0, full, 33))  # 30 Hz scene


def test_the_channel_feed_decimates_delays_and_sends_the_configured_delay(tmp_path: Path) -> None:
    log = np.full((500, 4), np.nan)
    log[:, 0] = np.arange(500)
    log[:, 1] = np.arange(500) * 1e-3
    log[:, 3] = 0.2 + 1e-4 * (np.arange(500) % 7)
    log[123, 3] = np.nan  # one lost sample
    d = DirectionLog("m2s", log, n_log=500)
    feed = ChannelFeed([d], configured_s={"m2s": 0.2}, bucket=10)
    live = LiveTelemetry("channel", str(tmp_path / "ch.rrd"), "rid", feed).open()
    summary = live.finish()
    assert summary["sent_rows"] == 500
    rows = _entity_rows(tmp_path / "ch.rrd")
    assert rows["/channel/m2s/delay_s"] == 2 * 50  # 499 kept samples, 50 buckets
    assert rows["/channel/m2s/lost"] == 1
    assert rows["/channel/m2s/configured_delay_s"] == 2


def test_the_demo_hands_its_live_rates_to_every_process(tmp_path: Path, monkeypatch) -> None:
    from deploy import realtime

    seen: dict = {}

    def launch(*_a, extra=None, **_kw):  # stands in for the three processes
        seen.update(extra or {})
        raise KeyboardInterrupt  # stop the demo here: nothing else is under test

    monkeypatch.setattr(realtime, "launch", launch)
    monkeypatch.setattr(realtime.signal, "signal", lambda *_a: None)  # pytest's handlers stay
    # Stopped before any process started: a clean stop, said in one line (issue 25).
    assert (
        realtime.main_demo(
            [
                "--duration",
                "1",
                "--insecure",
                "--out",
                str(tmp_path / "run"),
                "--live-hz",
                "50",
                "--live-scene-hz",
                "10",
                "--live-interval",
                "0.5",
            ]
        )
        == realtime.EXIT_STOPPED
    )
    want = ["--live-hz", "50", "--live-scene-hz", "10", "--live-interval", "0.5"]
    want += ["--log-part-s", "600"]
    assert seen == {"master": want, "slave": want, "channel": want}


def _channel_sender(tmp_path: Path, url: str) -> LiveSender:
    spec = {"shape": [100, 4], "dtype": "float64", "fill": float("nan")}
    feed = {"kind": "channel", "directions": ["m2s"], "period_s": 1e-3}
    return LiveSender("channel", url, "rid", feed, {"log_m2s": spec}, interval_s=0.05)


def test_a_sender_says_when_its_stream_is_open_so_the_loop_can_start_after(tmp_path) -> None:
    live = _channel_sender(tmp_path, str(tmp_path / "ch.rrd")).start()
    try:
        assert live.wait_ready(timeout_s=60.0)  # a real child: rerun imported, file open
        assert live.block.header[LIVE_READY] == 1
    finally:
        summary = live.stop()
    assert summary["errors"] == [] and (tmp_path / "ch.rrd").exists()
    assert not (Path("/dev/shm") / live.block.name).exists()  # its own block: unlinked


def test_a_sender_that_cannot_start_is_not_waited_for(tmp_path) -> None:
    live = _channel_sender(tmp_path, "x")
    live.cfg["feed"] = {"kind": "no such feed"}  # the child fails before it is ready
    live.start()
    t0 = time.monotonic()
    try:
        assert not live.wait_ready(timeout_s=60.0)
        assert time.monotonic() - t0 < 55.0  # it saw the child exit: no wait to the timeout
        assert live.block.header[LIVE_READY] == 0
    finally:
        live.stop()
