"""Per-cycle telemetry: named columns, one preallocated row per cycle, never blocking.

A station fills its ``record`` row in place during its cycle; the driver appends the
row to a :class:`CycleLog`. In lockstep the log is sized for the whole run (nothing is
ever dropped); in real time it is a bounded ring drained by a background thread, and a
full ring drops and counts instead of blocking the 1 ms path.
"""

from __future__ import annotations

import struct
from collections.abc import Mapping, Sequence

import numpy as np

AXES = ("x", "y", "z")


def vector_columns(name: str, axes: Sequence[str] = AXES) -> list[str]:
    """Column names of a 3-vector: ``name_x``, ``name_y``, ``name_z``."""
    return [f"{name}_{a}" for a in axes]


def joint_columns(name: str, n: int = 3) -> list[str]:
    """Column names of joint quantities: ``name_1`` .. ``name_n``."""
    return [f"{name}_{i}" for i in range(1, n + 1)]


def stack_columns(table: Mapping[str, np.ndarray], names: Sequence[str]) -> np.ndarray:
    """Columns ``names`` of ``table`` as one float64 array of shape (N, len(names))."""
    return np.column_stack([np.asarray(table[n], dtype=np.float64) for n in names])


STAGE_ROWS = 64
"""Rows collected row-major before they are moved into the column-major log in one copy."""


class CycleLog:
    """Rows of float64 telemetry with fixed columns; append is one row copy.

    The log is column-major, so that each column of :meth:`table` is one contiguous array
    that Parquet and rerun take without a copy. Writing a row straight into it would
    touch one cache line per column; rows are therefore staged in a small row-major
    buffer and moved in blocks of :data:`STAGE_ROWS`. ``committed`` rows are in the log
    proper (what a reader sharing the buffer may read); ``size`` counts every row.
    """

    def __init__(
        self,
        columns: Sequence[str],
        capacity: int,
        buffer: np.ndarray | None = None,
        ring: bool = False,
    ) -> None:
        """``buffer``: optional float64 (capacity, ncols) array to log into (e.g. shared).

        ``ring``: row ``i`` goes to slot ``i % capacity`` and nothing is ever refused: a
        reader drains the ring as it fills (the log writer) and counts what it missed.
        """
        if len(set(columns)) != len(columns):
            raise ValueError("duplicate telemetry column names")
        self.columns = tuple(columns)
        self.index = {name: i for i, name in enumerate(self.columns)}
        shape = (capacity, len(self.columns))
        if buffer is None:
            # Touch every page now (start-up), not one page fault at a time in the loop.
            self._rows = np.empty(shape, order="F")
            self._rows.fill(0.0)
        else:
            if buffer.shape != shape or buffer.dtype != np.float64:
                raise ValueError(
                    f"buffer must be float64 {shape}, got {buffer.dtype} {buffer.shape}"
                )
            self._rows = buffer
        # The stage is a numpy view of a bytearray that rows are packed into as float64
        # (struct: a third of the cost of assigning a tuple to a numpy row, same bits).
        self._stage_bytes = bytearray(STAGE_ROWS * len(self.columns) * 8)
        self._stage = np.frombuffer(self._stage_bytes).reshape(STAGE_ROWS, len(self.columns))
        self._pack = struct.Struct(f"={len(self.columns)}d").pack_into
        self._row_bytes = len(self.columns) * 8
        self.ring = ring
        self._capacity = 2**62 if ring else shape[0]
        self._staged = 0
        self.committed = 0
        self.size = 0
        self.dropped = 0

    @property
    def capacity(self) -> int:
        """Rows the log can hold."""
        return self._rows.shape[0]

    def append(self, row: Sequence[float]) -> bool:
        """Copy one row in; returns False (and counts a drop) when full."""
        size = self.size
        if size >= self._capacity:
            self.dropped += 1
            return False
        staged = self._staged
        try:
            self._pack(self._stage_bytes, staged * self._row_bytes, *row)
        except struct.error:
            self._stage[staged] = row  # numpy's conversion, and its error if it fails
        self._staged = staged = staged + 1
        self.size = size + 1
        if staged == STAGE_ROWS:
            self.flush()
        return True

    def flush(self) -> None:
        """Move the staged rows into the log (``committed`` becomes ``size``)."""
        n = self._staged
        if n:
            c = self.committed
            if self.ring:
                self._ring_store(c, n)
            else:
                self._rows[c : c + n] = self._stage[:n]
            self.committed = c + n
            self._staged = 0

    def _ring_store(self, c: int, n: int) -> None:
        """Staged rows to slots ``c % cap`` on (two copies where they wrap)."""
        cap = self._rows.shape[0]
        a = c % cap
        first = min(n, cap - a)
        self._rows[a : a + first] = self._stage[:first]
        if first < n:
            self._rows[: n - first] = self._stage[first:n]

    def rows(self, start: int, stop: int) -> np.ndarray:
        """A copy of rows ``start:stop``, below ``committed`` (a ring: still in it)."""
        if self.ring:
            from common.bounded import ring_take

            return ring_take(self._rows, start, stop)
        return self._rows[start:stop].copy()

    def column(self, name: str, start: int, stop: int) -> np.ndarray:
        """A copy of one column over rows ``start:stop``, below ``committed``."""
        if self.ring:
            return self.rows(start, stop)[:, self.index[name]]
        return self._rows[start:stop, self.index[name]].copy()

    def table(self) -> dict[str, np.ndarray]:
        """Column name -> array of the rows logged so far (views, no copy)."""
        self.flush()
        rows = self._rows[: self.size]
        return {name: rows[:, i] for i, name in enumerate(self.columns)}

    def clear(self) -> None:
        """Forget the rows (keeps the buffer)."""
        self.size = self.committed = self._staged = 0
