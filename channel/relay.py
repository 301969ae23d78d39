"""Real-time channel process: holds every sample for its model delay, then relays it.

Subscribes to each station's outgoing key (``MASTER_STATE``, ``SLAVE_FORCE``); a Zenoh
callback only stamps the arrival (``perf_counter_ns``), appends to a deque and wakes the
channel's own timer (:class:`RelayLoop`: event-driven, spinning only just before a due
release). The loop validates each arrival (bad ones are counted, never forwarded), draws its delay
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
import threading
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
    acquire_realtime,
    add_process_args,
    encode_start,
    load_scenario,
    log,
    release_realtime,
    start_live,
    stop_event_on_signals,
    wait_until,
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
        self.n_log_cell: np.ndarray | None = None  # shared copy of n_log (live telemetry)
        self.index = 0
        self.last_release_ns = -(2**63)
        self.max_seq_out = -1
        self.counts = {"received": 0, "rejected": 0, "lost": 0, "relayed": 0, "reordered": 0,
                       "log_dropped": 0}  # fmt: skip
        self.pub: Any = None
        self.wake: threading.Event | None = None

    def on_sample(self, sample: Any) -> None:
        """Zenoh callback: stamp, queue and wake the relay loop; never blocks Zenoh's thread."""
        self.arrivals.append((time.perf_counter_ns(), sample.payload.to_bytes()))
        if self.wake is not None:
            self.wake.set()

    def share_log(self, log: np.ndarray, n_log_cell: np.ndarray) -> None:
        """Log into ``log`` (same shape, NaN-filled, e.g. shared) and mirror ``n_log``."""
        if log.shape != self.log.shape or self.n_log:
            raise ValueError("share_log: shape mismatch or log already in use")
        self.log = log
        self.n_log_cell = n_log_cell

    def next_release_ns(self) -> int | None:
        """Release time of the earliest held sample, if any."""
        return self.heap[0][0] if self.heap else None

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
        if self.n_log_cell is not None:
            self.n_log_cell[0] = n + 1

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


class RelayLoop:
    """The channel's own timer: wakes when a sample arrives or when a held one is due.

    No fixed tick: between events it sleeps on an event the Zenoh callbacks set, and the
    last ``spin_us`` before a due release it spins, so that a sample leaves within a few
    tens of microseconds of its release time without a 4 kHz polling loop competing with
    the stations for the CPU. It also wakes at least once a millisecond for
    ``housekeeping`` (the start announcements) and the stop condition.
    """

    def __init__(
        self,
        directions: tuple[Direction, ...],
        origin_ns: int,
        *,
        spin_us: float = 60.0,
        housekeeping: Any = None,
        capacity: int = 4_000_000,
    ) -> None:
        self.directions = directions
        self.origin_ns = origin_ns
        self.spin_ns = round(spin_us * 1e3)
        self.housekeeping = housekeeping
        self.wake = threading.Event()
        for d in directions:
            d.wake = self.wake
        self._step = np.zeros(capacity, dtype=np.int64)
        self.cycles = 0
        self.wall_s = 0.0

    def run(self, should_stop: Any) -> int:
        """Relay until ``should_stop()``; returns the number of service passes."""
        clock, wake, spin = time.perf_counter_ns, self.wake, self.spin_ns
        steps, cap, n = self._step, self._step.shape[0], 0
        t_wall = time.perf_counter()
        while not should_stop():
            wake.clear()  # before servicing: an arrival from now on wakes the next wait
            t0 = clock()
            if self.housekeeping is not None:
                self.housekeeping()
            for d in self.directions:
                d.service(self.origin_ns)
            steps[n % cap] = clock() - t0
            n += 1
            due = [t for t in (d.next_release_ns() for d in self.directions) if t is not None]
            now = clock()
            target = min([now + 1_000_000, *due])
            if target - now > spin:
                wake.wait((target - now - spin) * 1e-9)
            while due and clock() < target and not wake.is_set():
                pass
        self.cycles = n
        self.wall_s = time.perf_counter() - t_wall
        return n

    def timing_summary(self) -> dict[str, Any]:
        """Service passes and their duration (us); the channel has no fixed period."""
        steps = self._step[: min(self.cycles, self._step.shape[0])] * 1e-3
        p = np.percentile(steps, [50, 99]) if steps.size else [None, None]
        return {
            "cycles": self.cycles,
            "wall_s": self.wall_s,
            "mode": "event-driven",
            "step_us": {
                "p50": _f(p[0]),
                "p99": _f(p[1]),
                "max": _f(steps.max()) if steps.size else None,
            },  # fmt: skip
        }


def _f(x: Any) -> float | None:
    return None if x is None else float(x)


def main(argv: list[str] | None = None) -> int:
    """``python -m channel``: the relay between the two stations (exit 3: peers absent)."""
    import zenoh

    parser = argparse.ArgumentParser(prog="python -m channel", description=__doc__)
    add_process_args(parser)
    parser.add_argument("--td", type=float, default=None, help="constant delay, both ways (s)")
    parser.add_argument(
        "--spin-us",
        type=float,
        default=60.0,
        help="spin this long before a due release instead of sleeping (us)",
    )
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
        dirs = (m2s, s2m)
        spec = {"shape": [cap, len(LOG_COLUMNS)], "dtype": "float64", "fill": float("nan")}
        feed = {"kind": "channel", "directions": [d.name for d in dirs]}
        live = start_live(args, "channel", feed, {f"log_{d.name}": spec for d in dirs})
        for i, d in enumerate(dirs):
            d.share_log(live.array(f"log_{d.name}"), live.block.count_cell(i))

    with zenoh.open(zcfg) as session:
        subs = [
            session.declare_subscriber(k[MASTER_STATE], m2s.on_sample),
            session.declare_subscriber(k[SLAVE_FORCE], s2m.on_sample),
        ]
        m2s.pub = control_publisher(session, k[SLAVE_MASTER_STATE])
        s2m.pub = control_publisher(session, k[MASTER_SLAVE_FORCE])
        start_pub = session.declare_publisher(k[START_KEY])
        log(args.quiet, "channel", f"waiting for both stations (id {args.id!r})")
        outcome = wait_until(
            lambda: m2s.pub.matching_status.matching and s2m.pub.matching_status.matching,
            args.peer_timeout, stop, poll_s=0.005,
        )  # fmt: skip
        if outcome != "ready":
            if live is not None:
                live.stop()
            if outcome == "stopped":
                return 0
            missing = [n for n, d in (("slave", m2s), ("master", s2m))
                       if not d.pub.matching_status.matching]  # fmt: skip
            print(f"[channel] error: no {' and no '.join(missing)} station within "
                  f"{args.peer_timeout:g} s", file=sys.stderr)  # fmt: skip
            return EXIT_PEER_TIMEOUT
        origin = time.perf_counter_ns() + round(START_LEAD_S * 1e9)
        period_ns = round(config.period_s * 1e9)
        announce_until = origin + 1_000_000_000
        end_ns = origin + round(
            (duration_s + max(m2s.model.max_delay_s, s2m.model.max_delay_s) + 1.0) * 1e9
        )
        state = {"next_announce": 0}

        def announce() -> None:
            now = time.perf_counter_ns()
            if now < announce_until and now >= state["next_announce"]:
                start_pub.put(encode_start(origin, period_ns, now))
                state["next_announce"] = now + 5_000_000

        loop = RelayLoop((m2s, s2m), origin, spin_us=args.spin_us, housekeeping=announce)
        got = acquire_realtime(args.fifo or None, args.cpu)
        log(args.quiet, "channel", f"stations present; m2s {m2s.model.nominal_delay_s * 1e3:g} ms,"
            f" s2m {s2m.model.nominal_delay_s * 1e3:g} ms, os={got}")  # fmt: skip
        loop.run(lambda: stop.is_set() or time.perf_counter_ns() > end_ns)
        release_realtime(got)
        live_summary = live.stop() if live is not None else None
        for s in subs:
            s.undeclare()
    summary = {
        "role": "channel",
        "timing": loop.timing_summary(),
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
