"""Per-cycle telemetry: named columns, one preallocated row per cycle, never blocking.

A station fills its ``record`` row in place during its cycle; the driver appends the
row to a :class:`CycleLog`. In lockstep the log is sized for the whole run (nothing is
ever dropped); in real time it is a bounded ring drained by a background thread, and a
full ring drops and counts instead of blocking the 1 ms path.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

AXES = ("x", "y", "z")


def vector_columns(name: str, axes: Sequence[str] = AXES) -> list[str]:
    """Column names of a 3-vector: ``name_x``, ``name_y``, ``name_z``."""
    return [f"{name}_{a}" for a in axes]


def joint_columns(name: str, n: int = 3) -> list[str]:
    """Column names of joint quantities: ``name_1`` .. ``name_n``."""
    return [f"{name}_{i}" for i in range(1, n + 1)]


class CycleLog:
    """Rows of float64 telemetry with fixed columns; append is one row copy."""

    def __init__(
        self, columns: Sequence[str], capacity: int, buffer: np.ndarray | None = None
    ) -> None:
        """``buffer``: optional float64 (capacity, ncols) array to log into (e.g. shared)."""
        if len(set(columns)) != len(columns):
            raise ValueError("duplicate telemetry column names")
        self.columns = tuple(columns)
        self.index = {name: i for i, name in enumerate(self.columns)}
        # Column-major, so that each column of the table is one contiguous array that
        # Parquet and rerun take without a copy; appending a row stays one assignment.
        shape = (capacity, len(self.columns))
        if buffer is None:
            self._rows = np.zeros(shape, order="F")
        else:
            if buffer.shape != shape or buffer.dtype != np.float64:
                raise ValueError(
                    f"buffer must be float64 {shape}, got {buffer.dtype} {buffer.shape}"
                )
            self._rows = buffer
        self.size = 0
        self.dropped = 0

    @property
    def capacity(self) -> int:
        """Rows the log can hold."""
        return self._rows.shape[0]

    def append(self, row: np.ndarray) -> bool:
        """Copy one row in; returns False (and counts a drop) when full."""
        if self.size >= self._rows.shape[0]:
            self.dropped += 1
            return False
        self._rows[self.size] = row
        self.size += 1
        return True

    def rows(self, start: int, stop: int) -> np.ndarray:
        """A copy of rows ``start:stop`` (rows below ``size`` are complete)."""
        return self._rows[start:stop].copy()

    def column(self, name: str, start: int, stop: int) -> np.ndarray:
        """A copy of one column over rows ``start:stop``."""
        return self._rows[start:stop, self.index[name]].copy()

    def table(self) -> dict[str, np.ndarray]:
        """Column name -> array of the rows logged so far (views, no copy)."""
        rows = self._rows[: self.size]
        return {name: rows[:, i] for i, name in enumerate(self.columns)}

    def clear(self) -> None:
        """Forget the rows (keeps the buffer)."""
        self.size = 0
