"""Bounded state for runs of any length: fixed-size histograms and ring reads.

A real-time process keeps nothing that grows with the run (issue 25): its logs are
rings in shared memory that a writer drains (:mod:`deploy.run.log_writer`), and its timing
figures come from :class:`LogHistogram`, filled a window at a time (one vectorised fold
per second, not an array per tick).
"""

from __future__ import annotations

import math

import numpy as np

RING_S = 8.0
"""Seconds of rows a log ring holds: the writer drains it every second, so a writer may
fall 7 s behind (a slow disk, a starved child) before rows are lost."""

BINS_PER_OCTAVE = 128
"""Histogram resolution: bin edges 2**(1/128) apart, a relative width of 0.54 %."""
LOW = 1.0
HIGH = 2.0**40
"""Range of a :class:`LogHistogram` (e.g. 1 ns to 18 min); values outside are clamped
into the end bins, and the exact min and max are kept apart."""


def ring_rows(period_s: float, ring_s: float = RING_S, multiple: int = 64) -> int:
    """Rows of a ring holding ``ring_s`` of a loop of ``period_s``, a multiple of
    ``multiple`` (the cycle log's stage: a staged block never wraps)."""
    n = max(1, math.ceil(ring_s / period_s))
    return -(-n // multiple) * multiple


def ring_take(ring: np.ndarray, start: int, stop: int) -> np.ndarray:
    """A copy of rows ``start:stop`` of a stream stored in ``ring`` at ``index % len``."""
    cap = ring.shape[0]
    a, b = start % cap, stop % cap
    if stop - start <= 0:
        return ring[:0].copy()
    if a < b:
        return ring[a:b].copy()
    return np.concatenate([ring[a:], ring[:b]])


class LogHistogram:
    """Counts of positive values in log-spaced bins; percentiles within 0.3 %.

    :meth:`fold` takes a batch (numpy, once a window); :meth:`percentile` answers from
    the counts, clamped to the exact min and max (a constant signal reads exact).
    """

    def __init__(self, low: float = LOW, high: float = HIGH) -> None:
        self.low = low
        self.scale = BINS_PER_OCTAVE
        self.n_bins = int(math.ceil(math.log2(high / low) * self.scale)) + 1
        self.counts = np.zeros(self.n_bins, dtype=np.int64)
        self.n = 0
        self.min = math.inf
        self.max = -math.inf
        self.total = 0.0

    def fold(self, values: np.ndarray) -> None:
        """Add a batch of values (non-finite ones are left out)."""
        v = np.asarray(values, dtype=np.float64)
        v = v[np.isfinite(v)]
        if not v.size:
            return
        idx = np.log2(np.maximum(v, self.low) / self.low) * self.scale
        idx = np.clip(idx.astype(np.int64), 0, self.n_bins - 1)
        self.counts += np.bincount(idx, minlength=self.n_bins)
        self.n += int(v.size)
        self.min = min(self.min, float(v.min()))
        self.max = max(self.max, float(v.max()))
        self.total += float(v.sum())

    def percentile(self, q: float) -> float | None:
        """The ``q``-th percentile (0-100), or None when empty."""
        if not self.n:
            return None
        rank = q / 100.0 * (self.n - 1)
        i = int(np.searchsorted(np.cumsum(self.counts), rank, side="right"))
        mid = self.low * 2.0 ** ((i + 0.5) / self.scale)  # geometric centre of bin i
        return float(min(max(mid, self.min), self.max))

    def count_above(self, threshold: float) -> int:
        """Values above ``threshold`` (to the bin: exact for thresholds on bin edges
        far from the values, as a late period's 2 ms against 1 ms ticks)."""
        if not self.n:
            return 0
        i = int(math.log2(max(threshold, self.low) / self.low) * self.scale) + 1
        return int(self.counts[min(i, self.n_bins) :].sum())

    def mean(self) -> float | None:
        """The exact mean, or None when empty."""
        return self.total / self.n if self.n else None


def percentiles(hist: LogHistogram, scale: float) -> dict[str, float | None]:
    """p50, p99, p99.9 and max of ``hist`` times ``scale`` (None where empty)."""
    got = {k: hist.percentile(q) for k, q in (("p50", 50.0), ("p99", 99.0), ("p999", 99.9))}
    got["max"] = hist.max if hist.n else None
    return {k: (None if v is None else v * scale) for k, v in got.items()}


def fold_ring(hist: LogHistogram, ring: np.ndarray, start: int, stop: int) -> int:
    """Fold entries ``start:stop`` of a stream kept in ``ring`` (``i % len``) into ``hist``
    (those the ring no longer holds are skipped); returns ``stop``, the next start."""
    a = max(start, stop - ring.shape[0])
    if stop > a:
        hist.fold(ring[np.arange(a, stop) % ring.shape[0]])
    return stop


EXACT_VALUES = 2_000_000
"""Values a :class:`Quantiles` holds for exact percentiles (33 min of rows at 1 kHz)."""


class Quantiles:
    """Percentiles of a stream of values, fed in batches, in bounded memory.

    Exact (``np.percentile``'s linear interpolation) while at most ``cap`` finite values
    have come; past that, from a :class:`LogHistogram` over ``[low, high]`` (within
    0.3 %, clamped to the exact min and max: positive values). Short runs read exactly
    as before, a day-long run in the memory of a half-hour one.
    """

    def __init__(self, cap: int = EXACT_VALUES, low: float = 1e-9, high: float = 1e6) -> None:
        self.cap = cap
        self._held: list[np.ndarray] | None = []
        self._n_held = 0
        self._hist = LogHistogram(low, high)

    def add(self, values: np.ndarray) -> None:
        """Add a batch (non-finite values are left out)."""
        v = np.asarray(values, dtype=np.float64)
        v = v[np.isfinite(v)]
        if not v.size:
            return
        self._hist.fold(v)
        if self._held is not None:
            self._held.append(v.copy())
            self._n_held += v.size
            if self._n_held > self.cap:
                self._held, self._n_held = None, 0

    @property
    def n(self) -> int:
        """Finite values added."""
        return self._hist.n

    @property
    def exact(self) -> bool:
        """Whether :meth:`percentile` is exact (all values still held)."""
        return self._held is not None

    def percentile(self, q: float) -> float | None:
        """The ``q``-th percentile (0-100), or None when empty."""
        if not self.n:
            return None
        if self._held is not None:
            if len(self._held) > 1:
                self._held = [np.concatenate(self._held)]
            return float(np.percentile(self._held[0], q))
        return self._hist.percentile(q)

    @property
    def min(self) -> float | None:
        """The exact smallest value, or None when empty."""
        return self._hist.min if self.n else None

    @property
    def max(self) -> float | None:
        """The exact largest value, or None when empty."""
        return self._hist.max if self.n else None
