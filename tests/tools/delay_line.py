"""The paper's sample-exact delay: a FIFO of N samples (Td = N * period)."""

from __future__ import annotations

from typing import Generic, TypeVar

T = TypeVar("T")


class DelayLine(Generic[T]):
    """Fixed delay of ``n_samples`` pushes over a preallocated ring, O(1) per push.

    ``push(x_k)`` returns ``x_{k-N}``, or the initial value while ``k < N``; with
    ``n_samples == 0`` it returns ``x_k`` itself. Values are stored by reference: push
    immutable values (tuples, floats) or copies, not an array the caller keeps mutating.
    """

    __slots__ = ("_buf", "_i", "_n")

    def __init__(self, n_samples: int, initial: T) -> None:
        if isinstance(n_samples, bool) or not isinstance(n_samples, int) or n_samples < 0:
            raise ValueError(f"n_samples must be an int >= 0, got {n_samples!r}")
        self._n = n_samples
        self._buf: list[T] = [initial] * n_samples
        self._i = 0

    @property
    def n_samples(self) -> int:
        """Length of the delay in samples."""
        return self._n

    def reset(self, initial: T) -> None:
        """Refill the line with ``initial`` without reallocating."""
        buf = self._buf
        for i in range(self._n):
            buf[i] = initial
        self._i = 0

    def push(self, value: T) -> T:
        """Insert ``value`` and return the value pushed ``n_samples`` pushes ago."""
        n = self._n
        if n == 0:
            return value
        i = self._i
        buf = self._buf
        out = buf[i]
        buf[i] = value
        i += 1
        self._i = 0 if i == n else i
        return out
