"""Real-time channel process: holds every sample for its model delay, then relays it.

Subscribes to each station's outgoing key (``MASTER_STATE``, ``SLAVE_FORCE``); a Zenoh
callback only stamps the arrival (``perf_counter_ns``) and appends to a deque. The
channel's own precise loop (:class:`~common.runner.RealtimeRunner`, sub-millisecond
period) validates each arrival (bad ones are counted, never forwarded), draws its delay
from the same :class:`~channel.models.DelayModel` as lockstep, keeps it in a heap until
``t_in + delay`` (order kept unless the link reorders) and publishes it unchanged to the
other station's incoming key. Every sample's ``(seq, t_in, t_out)`` is logged.

The channel also coordinates the start: once both stations subscribe, it announces a
common grid origin on ``control/start`` so both loops tick on one time grid.
"""

from __future__ import annotations

import argparse
import heapq
import sys
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np

from channel.models import make_delay_model
from common.config import ScenarioConfig, replace_path
from common.errors import DecodeError, TeleopError
from common.messages import decode_master_state, decode_slave_force
from common.runner import (
    EXIT_PEER_TIMEOUT,
    START_KEY,
    START_LEAD_S,
    RealtimeRunner,
    add_process_args,
    encode_start,
    load_scenario,
    log,
    start_live,
    stop_event_on_signals,
    write_json,
    write_parquet,
)
from common.transport import (
    MASTER_SLAVE_FORCE,
    MASTER_STATE,
    SLAVE_FORCE,
    SLAVE_MASTER_STATE,
    control_publisher,
    key,
    session_config,
)

LOG_COLUMNS = ("seq", "t_in_s", "t_out_s", "delay_s")
"""Per-sample log of one direction: times relative to the grid origin, NaN t_out = lost."""


class Direction:
    """One direction of the relay: arrival queue, delay model, heap, log and counters."""

    def __init__(self, name: str, config: ScenarioConfig, decode: Any, capacity: int) -> None:
        link = getattr(config.channel, name)
        self.name = name
        self.model = make_delay_model(link, config.period_s, config.channel.seed, name)
        self.decode = decode
        self.arrivals: deque[tuple[int, bytes]] = deque(maxlen=100_000)
        self.heap: list[tuple[int, int, int, int, bytes]] = []
        self.log = np.full((capacity, 4), np.nan)
        self.n_log = 0
        self.index = 0
        self.last_release_ns = -(2**63)
        self.max_seq_out = -1
        self.counts = {"received": 0, "rejected": 0, "lost": 0, "relayed": 0, "reordered": 0,
                       "log_dropped": 0}  # fmt: skip
        self.pub: Any = None

    def on_sample(self, sample: Any) -> None:
        """Zenoh callback: stamp and queue, nothing else (never blocks Zenoh's thread)."""
        self.arrivals.append((time.perf_counter_ns(), sample.payload.to_bytes()))

    def _log(self, seq: int, t_in: int, t_out: int | None, origin: int) -> None:
        n = self.n_log
        if n >= self.log.shape[0]:
            self.counts["log_dropped"] += 1
            return
        row = self.log[n]
        row[0] = seq
        row[1] = (t_in - origin) * 1e-9
        if t_out is not None:
            row[2] = (t_out - origin) * 1e-9
            row[3] = (t_out - t_in) * 1e-9
        self.n_log = n + 1

    def service(self, origin: int) -> None:
        """Admit new arrivals into the heap, then release every sample that is due."""
        arrivals, c = self.arrivals, self.counts
        while arrivals:
            t_in, buf = arrivals.popleft()
            c["received"] += 1
            try:
                seq = self.decode(buf).seq
            except DecodeError:
                c["rejected"] += 1
                continue
            delay = self.model.next_delay_ns()
            if delay is None:
                c["lost"] += 1
                self._log(seq, t_in, None, origin)
                continue
            release = t_in + delay
            if not self.model.reorder:
                if release < self.last_release_ns:
                    release = self.last_release_ns
                self.last_release_ns = release
            self.index += 1
            heapq.heappush(self.heap, (release, self.index, seq, t_in, buf))
        heap = self.heap
        clock = time.perf_counter_ns
        while heap and heap[0][0] <= clock():
            _, _, seq, t_in, buf = heapq.heappop(heap)
            self.pub.put(buf)
            t_out = clock()
            c["relayed"] += 1
            if seq < self.max_seq_out:
                c["reordered"] += 1
            else:
                self.max_seq_out = seq
            self._log(seq, t_in, t_out, origin)

    def summary(self, configured_s: float) -> dict[str, Any]:
        """Measured added delay (ms) against the configured one, plus counters."""
        d = self.log[: self.n_log, 3]
        d = d[np.isfinite(d)] * 1e3
        meas: dict[str, Any] = {"p50": None, "p99": None, "max": None, "min": None}
        if d.size:
            p = np.percentile(d, [50, 99])
            meas = {"p50": float(p[0]), "p99": float(p[1]), "max": float(d.max()),
                    "min": float(d.min())}  # fmt: skip
        return {
            "model": self.model.kind,
            "configured_delay_ms": self.model.nominal_delay_s * 1e3,
            "configured_jitter_ms": self.model.jitter_s * 1e3,
            "drawn_delay_ms": None
            if self.model.drawn_delay_s is None
            else self.model.drawn_delay_s * 1e3,
            "measured_delay_ms": meas,
            **self.counts,
        }


def main(argv: list[str] | None = None) -> int:
    """``python -m channel``: the relay between the two stations (exit 3: peers absent)."""
    import zenoh

    parser = argparse.ArgumentParser(prog="python -m channel", description=__doc__)
    add_process_args(parser)
    parser.add_argument("--td", type=float, default=None, help="constant delay, both ways (s)")
    parser.add_argument("--tick-us", type=float, default=250.0, help="relay loop period (us)")
    args = parser.parse_args(argv)
    stop = stop_event_on_signals()
    try:
        config = load_scenario(args.scenario)
        if args.td is not None:
            for d in ("m2s", "s2m"):
                config = replace_path(config, f"channel.{d}.model", "constant")
                config = replace_path(config, f"channel.{d}.delay_s", args.td)
        zcfg = session_config(args.zenoh_config, args.listen, args.connect)
        k = {n: key(args.id, n) for n in (MASTER_STATE, SLAVE_FORCE, SLAVE_MASTER_STATE,
                                          MASTER_SLAVE_FORCE, START_KEY)}  # fmt: skip
        duration_s = args.duration if args.duration is not None else config.duration_s
        cap = round(duration_s / config.period_s) + 10_000
        m2s = Direction("m2s", config, decode_master_state, cap)
        s2m = Direction("s2m", config, decode_slave_force, cap)
    except TeleopError as exc:
        print(f"[channel] error: {exc}", file=sys.stderr)
        return 2

    live = None
    if args.rerun_url:
        from common.live import ChannelFeed

        live = start_live(args, "channel", ChannelFeed([m2s, s2m]))

    with zenoh.open(zcfg) as session:
        subs = [
            session.declare_subscriber(k[MASTER_STATE], m2s.on_sample),
            session.declare_subscriber(k[SLAVE_FORCE], s2m.on_sample),
        ]
        m2s.pub = control_publisher(session, k[SLAVE_MASTER_STATE])
        s2m.pub = control_publisher(session, k[MASTER_SLAVE_FORCE])
        start_pub = session.declare_publisher(k[START_KEY])
        log(args.quiet, "channel", f"waiting for both stations (id {args.id!r})")
        deadline = time.monotonic() + args.peer_timeout
        while not (m2s.pub.matching_status.matching and s2m.pub.matching_status.matching):
            if stop.is_set():
                if live is not None:
                    live.stop()
                return 0
            if time.monotonic() > deadline:
                if live is not None:
                    live.stop()
                missing = [n for n, d in (("slave", m2s), ("master", s2m))
                           if not d.pub.matching_status.matching]  # fmt: skip
                print(f"[channel] error: no {' and no '.join(missing)} station within "
                      f"{args.peer_timeout:g} s", file=sys.stderr)  # fmt: skip
                return EXIT_PEER_TIMEOUT
            time.sleep(0.005)
        origin = time.perf_counter_ns() + round(START_LEAD_S * 1e9)
        period_ns = round(config.period_s * 1e9)
        announce_until = origin + 1_000_000_000
        end_ns = origin + round(
            (duration_s + max(m2s.model.max_delay_s, s2m.model.max_delay_s) + 1.0) * 1e9
        )
        state = {"next_announce": 0}

        def tick(_t_ns: int) -> None:
            now = time.perf_counter_ns()
            if now < announce_until and now >= state["next_announce"]:
                start_pub.put(encode_start(origin - now, period_ns))
                state["next_announce"] = now + 5_000_000
            m2s.service(origin)
            s2m.service(origin)

        runner = RealtimeRunner(args.tick_us * 1e-6, tick, spin_us=min(50.0, args.tick_us / 4),
                                fifo_priority=args.fifo, cpu=args.cpu, name="channel")  # fmt: skip
        got = runner.setup_os()
        log(args.quiet, "channel", f"stations present; m2s {m2s.model.nominal_delay_s * 1e3:g} ms,"
            f" s2m {s2m.model.nominal_delay_s * 1e3:g} ms, os={got}")  # fmt: skip
        runner.run(lambda: stop.is_set() or time.perf_counter_ns() > end_ns)
        live_summary = live.stop() if live is not None else None
        for s in subs:
            s.undeclare()
    summary = {
        "role": "channel",
        "timing": runner.timing_summary(),
        "link": {"m2s": m2s.summary(0.0), "s2m": s2m.summary(0.0)},
        "live": live_summary,
        "telemetry_dropped": live_summary["dropped_rows"] if live_summary else 0,
    }
    log(
        args.quiet,
        "channel",
        "stopped: "
        + ", ".join(
            f"{d} p99 {summary['link'][d]['measured_delay_ms']['p99']} ms" for d in ("m2s", "s2m")
        ),
    )
    if args.out:
        out = Path(args.out)
        for d in (m2s, s2m):
            rows = d.log[: d.n_log]
            write_parquet(out / f"channel_{d.name}.parquet",
                          {c: rows[:, i] for i, c in enumerate(LOG_COLUMNS)})  # fmt: skip
        write_json(out / "channel.json", summary)
    return 0


if __name__ == "__main__":
    sys.exit(main())
