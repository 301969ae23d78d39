"""Replay a recorded run in lockstep: each node re-ticked on its own recorded schedule.

A real-time run differs from a lockstep run in one respect only: when each sample was
delivered (and, after an overrun, how much time a tick integrated). Every cycle both
stations log their tick time ``t`` and the seq of the peer's sample in force
(``rx_seq``); the peer's table holds what that sample carried, since a station's seq is
its row. Replaying steps a fresh master side and a fresh slave side (:class:`~common.side.Side`,
as every driver does) at their recorded tick times, and hands each the peer's sample on
exactly the ticks it arrived: a pass-through playout, since the run's buffer chose them. Because the
nodes are pure functions of time and inputs, the replay reproduces the run's tables:
bit for bit in the tests. So a difference between a real-time run and a lockstep run
of the same scenario is a difference of delivery, and the replay shows which.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from common import schemes
from common.config import ScenarioConfig
from common.messages import MasterState, SlaveForce
from common.playout import PassThrough
from common.side import Discard, Side
from common.telemetry import vector_columns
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


class Recorded:
    """Inbound end of a replayed side: the peer's samples on the ticks they came into force.

    ``message(peer, row, t_send_ns)`` rebuilds the peer's sample of ``row`` from its table.
    """

    def __init__(
        self,
        own: Table,
        peer: Table,
        message: Callable[[Table, int, int], MasterState | SlaveForce],
    ) -> None:
        self.peer = peer
        self.peer_times = _tick_times_ns(peer)
        self.message = message
        self._arrivals = deliveries(own["rx_seq"])
        self._k = 0

    def arrivals(self, t_ns: int) -> tuple:
        """The sample that came into force on this tick, if one did."""
        k, self._k = self._k, self._k + 1
        j = self._arrivals.get(k)
        if j is None:
            return ()
        if not 0 <= j < len(self.peer_times):
            raise ValueError(f"tick {k} received peer sample {j}, which the peer's table lacks")
        return ((t_ns, self.message(self.peer, j, int(self.peer_times[j]))),)


def _replay_side(
    node: MasterNode | SlaveNode, columns: list[str], own: Table, inbound: Recorded
) -> Table:
    """Step ``node`` on ``own``'s tick times with the recorded deliveries; its table."""
    times = _tick_times_ns(own)
    side = Side(node, columns, len(times), inbound, Discard(), PassThrough())
    for t_ns in times.tolist():
        side.step(t_ns)
    return side.table()


def _vec(table: Table, name: str, row: int) -> tuple[float, float, float]:
    return tuple(float(table[c][row]) for c in vector_columns(name))  # type: ignore[return-value]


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
    if not schemes.traits(config.scheme.name).replayable:
        raise ValueError(
            f"a {config.scheme.name} run cannot be replayed: its messages carry a scheme "
            "payload the tables do not log (replay knows the paper's messages only)"
        )
    for name, table in (("master", master), ("slave", slave)):
        missing = {"t", "rx_seq"} - set(table)
        if missing:
            raise ValueError(f"the {name} table lacks {sorted(missing)}: not a replayable run")
    return (
        _replay_side(
            MasterNode(config), MASTER_COLUMNS, master, Recorded(master, slave, _slave_force)
        ),
        _replay_side(
            SlaveNode(config), SLAVE_COLUMNS, slave, Recorded(slave, master, _master_state)
        ),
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


def compare(recorded: Sequence[Table], replayed: Sequence[Table], tolerance: float) -> dict:
    """The replay's metrics: per station its cycles, columns, per-column deviation and the
    largest; the largest over both and whether it is within ``tolerance``."""
    out: dict = {"tolerance": tolerance}
    worst_all = 0.0
    for role, rec, rep in zip(("master", "slave"), recorded, replayed, strict=True):
        deviation = max_deviation(rec, rep)
        worst = max(deviation, key=deviation.get) if deviation else None
        value = deviation[worst] if worst is not None else 0.0
        worst_all = max(worst_all, value)
        out[role] = {
            "cycles": len(rep["t"]),
            "columns": len(deviation),
            "largest": {"column": worst, "deviation": value},
            "deviation": deviation,
        }
    out["largest_deviation"] = worst_all
    out["reproduced"] = bool(worst_all <= tolerance)
    return out
