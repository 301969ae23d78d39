"""Replay a recorded run in lockstep: each node re-ticked on its own recorded schedule.

A real-time run differs from a lockstep run in one respect only: when each sample was
delivered (and, after an overrun, how much time a tick integrated). Every cycle both
stations log their tick time ``t`` and the seq of the peer's sample in force
(``rx_seq``); the peer's table holds what that sample carried, since a station's seq is
its row. Replaying runs a fresh master node and a fresh slave node at their recorded tick
times and hands each the peer's sample on exactly the ticks it arrived. Because the
nodes are pure functions of time and inputs, the replay reproduces the run's tables:
bit for bit in the tests. So a difference between a real-time run and a lockstep run
of the same scenario is a difference of delivery, and the replay shows which.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from common.config import ScenarioConfig
from common.messages import MasterState, SlaveForce
from common.telemetry import CycleLog
from master_station.node import COLUMNS as MASTER_COLUMNS
from master_station.node import MasterNode
from slave_station.node import COLUMNS as SLAVE_COLUMNS
from slave_station.node import SlaveNode

Table = dict[str, np.ndarray]


def deliveries(rx_seq: np.ndarray) -> dict[int, int]:
    """Tick index -> seq of the peer sample that arrived on that tick.

    ``rx_seq`` is the seq in force at each tick (-1 before the first); a sample arrived
    wherever it changes.
    """
    seq = np.asarray(rx_seq, dtype=np.int64)
    return {int(k): int(seq[k]) for k in arrival_rows(seq)}


def arrival_rows(rx_seq: np.ndarray) -> np.ndarray:
    """Rows (ticks) on which a new peer sample came into force: where ``rx_seq`` changes."""
    seq = np.asarray(rx_seq, dtype=np.int64)
    return np.flatnonzero(seq != np.concatenate(([-1], seq[:-1])))


def _tick_times_ns(table: Table) -> np.ndarray:
    return np.round(np.asarray(table["t"], dtype=np.float64) * 1e9).astype(np.int64)


def _vec(table: Table, name: str, row: int) -> tuple[float, float, float]:
    return tuple(float(table[f"{name}_{c}"][row]) for c in "xyz")  # type: ignore[return-value]


def _run_node(
    node: MasterNode | SlaveNode,
    columns: list[str],
    own: Table,
    peer: Table,
    message: Callable[[Table, int, int], MasterState | SlaveForce],
) -> Table:
    times = _tick_times_ns(own)
    peer_times = _tick_times_ns(peer)
    arrivals = deliveries(own["rx_seq"])
    log = CycleLog(columns, len(times))
    for k, t_ns in enumerate(times.tolist()):
        j = arrivals.get(k)
        if j is not None and not 0 <= j < len(peer_times):
            raise ValueError(f"tick {k} received peer sample {j}, which the peer's table lacks")
        node.tick(t_ns, None if j is None else message(peer, j, int(peer_times[j])))
        log.append(node.record)
    return log.table()


def _master_state(master: Table, row: int, t_ns: int) -> MasterState:
    return MasterState(
        seq=row,
        t_send_ns=t_ns,
        x_m=_vec(master, "x_m", row),
        xd_m=_vec(master, "xd_hat_m", row),
        xdd_m=_vec(master, "xdd_hat_m", row),
    )


def _slave_force(slave: Table, row: int, t_ns: int) -> SlaveForce:
    return SlaveForce(seq=row, t_send_ns=t_ns, f_e=_vec(slave, "f_e", row))


def replay(config: ScenarioConfig, master: Table, slave: Table) -> tuple[Table, Table]:
    """Re-run both nodes of a recorded run on its tick times and deliveries.

    ``master`` and ``slave`` are the run's tables (``master.parquet``, ``slave.parquet``),
    each holding every cycle from the first. Returns the replayed tables, with the
    columns of a lockstep run.
    """
    for name, table in (("master", master), ("slave", slave)):
        missing = {"t", "rx_seq"} - set(table)
        if missing:
            raise ValueError(f"the {name} table lacks {sorted(missing)}: not a replayable run")
    return (
        _run_node(MasterNode(config), MASTER_COLUMNS, master, slave, _slave_force),
        _run_node(SlaveNode(config), SLAVE_COLUMNS, slave, master, _master_state),
    )


def max_deviation(recorded: Table, replayed: Table) -> dict[str, float]:
    """Largest |recorded - replayed| per column both hold (NaN where both are NaN: 0)."""
    out = {}
    for name in replayed:
        if name in recorded:
            a = np.asarray(recorded[name], dtype=np.float64)
            b = np.asarray(replayed[name], dtype=np.float64)
            n = min(len(a), len(b))
            d = np.abs(a[:n] - b[:n])
            d[np.isnan(a[:n]) & np.isnan(b[:n])] = 0.0
            out[name] = float(np.nanmax(d, initial=0.0)) if not np.isnan(d).any() else np.inf
    return out
