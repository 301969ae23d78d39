"""The fault matrix in lockstep: peers lost, outages, absurd samples, a restarted master.

Deterministic: the real stations, nodes, playout buffers and lockstep links, stepped
through the same :class:`common.side.Side` as every driver, with the faults injected
into the inbound link ends (:class:`Faulty`). ``python -m tests.tools.faults [--scenario S]
[--at 7]`` prints what each fault does (the figures of README, Safety); the tests assert
them (tests/test_faults.py).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from common.config import ScenarioConfig
from common.playout import PlayoutBuffer
from common.safety import Mode
from common.side import Side
from common.telemetry import joint_columns, stack_columns, vector_columns
from deploy.lockstep import _links, _playout
from deploy.scenarios import resolve, with_overrides
from master_station.node import COLUMNS as MASTER_COLUMNS
from master_station.node import MasterNode
from slave_station.node import COLUMNS as SLAVE_COLUMNS
from slave_station.node import SlaveNode

Window = tuple[int, int]
Rewrite = Callable[[int, Any], Any]


class Faulty:
    """An inbound end around a lockstep link: drops arrivals in windows, rewrites some."""

    def __init__(self, link: Any, drop: Sequence[Window] = (), rewrite: Rewrite | None = None):
        self.link, self.drop, self.rewrite = link, drop, rewrite

    def arrivals(self, t_ns: int) -> list:
        """What the link releases, less the dropped, rewritten where asked."""
        out = []
        for a, m in self.link.arrivals(t_ns):
            if any(t0 <= a < t1 for t0, t1 in self.drop):
                continue
            m = self.rewrite(a, m) if self.rewrite else m
            if m is not None:
                out.append((a, m))
        return out


class Backlogged:
    """An inbound end around a lockstep link whose far end stops keeping up at ``t0_ns``.

    From then on the samples queue, as in a socket a starved channel no longer reads,
    and come out one every ``every`` ticks, in order: their age grows by ``1 - 1/every``
    of a period each tick, while the stream looks steady to a station that counts
    arrivals (the backlog of an overloaded host).
    """

    def __init__(self, link: Any, t0_ns: int, every: int = 2) -> None:
        self.link, self.t0_ns, self.every = link, t0_ns, every
        self.queue: list[Any] = []
        self.ticks = 0

    def arrivals(self, t_ns: int) -> list:
        """What the link releases, until ``t0_ns``; then one queued sample per ``every``."""
        got = list(self.link.arrivals(t_ns))
        if t_ns < self.t0_ns:
            return got
        self.queue.extend(m for _, m in got)
        self.ticks += 1
        if self.ticks % self.every or not self.queue:
            return []
        return [(t_ns, self.queue.pop(0))]


@dataclasses.dataclass
class FaultRun:
    """The tables and playout buffers of one run with faults."""

    master: dict[str, np.ndarray]
    slave: dict[str, np.ndarray]
    master_playout: PlayoutBuffer
    slave_playout: PlayoutBuffer


def ns(t_s: float) -> int:
    """Seconds to nanoseconds, rounded."""
    return round(t_s * 1e9)


def run(
    config: ScenarioConfig,
    end_s: float,
    *,
    m2s_drop: Sequence[Window] = (),
    s2m_drop: Sequence[Window] = (),
    m2s_rewrite: Rewrite | None = None,
    s2m_rewrite: Rewrite | None = None,
    restart_master_s: float | None = None,
    m2s_backlog_s: float | None = None,
) -> FaultRun:
    """Both sides for ``end_s`` with the faults injected; a restart swaps the master node;
    ``m2s_backlog_s``: the master's samples queue from then on (:class:`Backlogged`)."""
    period_ns = round(config.period_s * 1e9)
    n = round(end_s / config.period_s)
    m2s, s2m = _links(config, n)
    master = Side(
        MasterNode(config),
        MASTER_COLUMNS,
        n,
        Faulty(s2m, s2m_drop, s2m_rewrite),
        m2s,
        _playout(config),
    )
    slave_in: Any = Faulty(m2s, m2s_drop, m2s_rewrite)
    if m2s_backlog_s is not None:
        slave_in = Backlogged(slave_in, ns(m2s_backlog_s))
    slave = Side(SlaveNode(config), SLAVE_COLUMNS, n, slave_in, s2m, _playout(config))
    restart = None if restart_master_s is None else ns(restart_master_s)
    for k in range(n):
        t = k * period_ns
        if t == restart:
            master.node = MasterNode(config)  # a fresh process: seq from 0, its start pose
        master.step(t)
        slave.step(t)
    return FaultRun(master.table(), slave.table(), master.playout, slave.playout)


def rewrite_first(t0_s: float, count: int, change: Rewrite) -> Rewrite:
    """A rewrite of the first ``count`` samples arriving from ``t0_s`` on."""
    done: list[int] = []

    def rewrite(a: int, m: Any) -> Any:
        if a >= ns(t0_s) and len(done) < count:
            done.append(a)
            return change(a, m)
        return m

    return rewrite


def vec(table: dict[str, np.ndarray], name: str) -> np.ndarray:
    """A logged 3-vector as an (N, 3) array."""
    return stack_columns(table, vector_columns(name))


def joints(table: dict[str, np.ndarray], name: str) -> np.ndarray:
    """Logged joint values as an (N, 3) array."""
    return stack_columns(table, joint_columns(name))


def first_after(mask: np.ndarray, k: int) -> int:
    """The first row at or after ``k`` where ``mask`` holds (ValueError if none)."""
    idx = np.flatnonzero(mask[k:])
    if not idx.size:
        raise ValueError("never")
    return k + int(idx[0])


def lost_peer_figures(config: ScenarioConfig, at_s: float, lost: str) -> dict[str, float]:
    """The master, the slave or the channel lost at ``at_s``: how each side reacts."""
    window = [(ns(at_s), ns(at_s + 3600.0))]
    r = run(
        config,
        at_s + 3.0,
        m2s_drop=window if lost in ("master", "channel") else (),
        s2m_drop=window if lost in ("slave", "channel") else (),
    )
    out: dict[str, float] = {}
    if lost != "slave":
        s = r.slave
        arrived = int(np.flatnonzero(s["rx_seq"] == s["rx_seq"].max())[0])
        hold = first_after(s["mode"] == Mode.HOLD, arrived)
        f, x = np.abs(s["f_e_z"][hold:]), vec(s, "x_s")
        out |= {
            "slave HOLD after (periods)": hold - arrived,
            "contact force growth (N)": float(f.max() - f[0]),
            "arm motion in HOLD (mm)": 1e3
            * float(np.linalg.norm(x[hold:] - x[hold], axis=1).max()),
        }
    if lost != "master":
        m = r.master
        arrived = int(np.flatnonzero(m["rx_seq"] == m["rx_seq"].max())[0])
        rendered = np.abs(vec(m, "f_e_delayed")).max(axis=1)
        zero = first_after(rendered == 0.0, arrived)
        out["master force zero after (periods)"] = zero - arrived
    return out


def outage_figures(config: ScenarioConfig, at_s: float, outage_s: float = 3.0) -> dict[str, float]:
    """A master-to-slave outage of ``outage_s``: the re-engagement."""
    r = run(config, at_s + outage_s + 3.0, m2s_drop=[(ns(at_s), ns(at_s + outage_s))])
    s = r.slave
    back = first_after(s["mode"] == Mode.ENGAGED, first_after(s["mode"] == Mode.HOLD, 1))
    tau = joints(s, "tau")
    return {
        "torque step, largest (N m)": float(np.abs(np.diff(tau, axis=0)).max()),
        "torque step after rejoin (N m)": float(np.abs(np.diff(tau[back - 1 :], axis=0)).max()),
        "reference step after rejoin (mm)": 1e3
        * float(np.linalg.norm(np.diff(vec(s, "x_ref")[back - 1 :], axis=0), axis=1).max()),
        "contact force step after rejoin (N)": float(np.abs(np.diff(s["f_e_z"][back:])).max()),
    }


def main(argv: list[str] | None = None) -> int:
    """Print the fault matrix of a scenario."""
    parser = argparse.ArgumentParser(
        prog="python -m tests.tools.faults", description=__doc__.splitlines()[0]
    )
    parser.add_argument(
        "--scenario", default="paper-td0", help="scenario name or TOML path (default: %(default)s)"
    )
    parser.add_argument(
        "--at",
        type=float,
        default=7.0,
        help="fault time, s (default: %(default)s, paper-td0: in contact)",
    )
    args = parser.parse_args(argv)
    config = with_overrides(resolve(args.scenario), duration_s=args.at + 10.0)
    rows = {
        f"{lost} lost": lost_peer_figures(config, args.at, lost)
        for lost in ("master", "slave", "channel")
    }
    rows["3 s outage, master to slave"] = outage_figures(config, args.at)
    for name, figures in rows.items():
        print(name)
        for key, value in figures.items():
            print(f"  {key:38} {value:10.4g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
