"""Levant's robust exact differentiator of second order, eq. (11) of the paper.

For each axis j, with input f (a measured position):

    w0' = -lambda0 |w0 - f|^(2/3) sign(w0 - f) + w1            (v0)
    w1' = -lambda1 |w1 - v0|^(1/2) sign(w1 - v0) + w2           (v1)
    w2' = -lambda2 sign(w2 - v1)                                (v2)

so that w0, w1, w2 converge in finite time to f, f', f'' provided |f'''| <= L with
lambda2 > L (Levant 2003). The paper's gains (45, 35, 120) put L a little below 120.

Two discretisations at the loop period tau:

- ``euler`` (the paper's, and the default): w_i += tau * v_i. Without the Taylor term,
  v0 tracks the forward difference (f(t + tau) - f(t)) / tau, so the velocity error is
  about max|f''| tau / 2, O(tau) (Livne & Levant 2014), and w2 chatters with an
  amplitude of order lambda2 tau. With the paper's lambda0 = 45 the discrete position
  loop is far from homogeneous at tau = 1 ms: on a ramp the acceleration estimate is
  biased by about 12 lambda2 tau (tests/test_differentiator.py), which reaches the
  slave's sliding variable I_q through Ms x~''.
- ``taylor``: Livne & Levant (2014), "Proper discretization of homogeneous
  differentiators": the same v_i, but w0 += tau v0 + tau^2/2 w2. The errors then have
  Levant's orders L tau^3, L tau^2, L tau (tested), with less chattering of w1 and w2.

One object serves all axes of a station (per-axis gains, one call a cycle). Its per-axis
arithmetic is written with scalar floats: for three axes numpy's per-call overhead (about
1 us a ufunc here) exceeds the arithmetic several times over, and this runs on the 1 ms
path of both stations.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from common.config import DifferentiatorConfig


class LevantDifferentiator:
    """Second-order exact differentiator over ``n`` independent axes with per-axis gains."""

    __slots__ = (
        "_l0",
        "_l1",
        "_l2",
        "_taylor",
        "_w0",
        "_w1",
        "_w2",
        "_v0",
        "_v1",
        "_v2",
        "_n",
        "_started",
    )

    def __init__(self, config: DifferentiatorConfig) -> None:
        self._l0 = tuple(float(v) for v in config.lambda0)
        self._l1 = tuple(float(v) for v in config.lambda1)
        self._l2 = tuple(float(v) for v in config.lambda2)
        if not len(self._l0) == len(self._l1) == len(self._l2):
            raise ValueError("lambda0, lambda1 and lambda2 need one gain per axis")
        self._taylor = config.method == "taylor"
        self._n = len(self._l0)
        self.reset()

    def reset(
        self,
        f: Sequence[float] | None = None,
        df: Sequence[float] | None = None,
        ddf: Sequence[float] | None = None,
    ) -> None:
        """Forget the state; the next ``step`` starts from its input if ``f`` is None."""
        self._started = f is not None
        self._w0 = [float(v) for v in f] if f is not None else [0.0] * self._n
        self._w1 = [float(v) for v in df] if df is not None else [0.0] * self._n
        self._w2 = [float(v) for v in ddf] if ddf is not None else [0.0] * self._n
        # Increments computed from the last sample, applied when the next one arrives.
        self._v0 = [0.0] * self._n
        self._v1 = [0.0] * self._n
        self._v2 = [0.0] * self._n

    @property
    def estimates(self) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]:
        """Current (position, velocity, acceleration) estimates, one value per axis."""
        return tuple(self._w0), tuple(self._w1), tuple(self._w2)

    def step(
        self, f: Sequence[float], dt: float
    ) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]:
        """Feed the sample f(t_k), ``dt`` after the previous one; return the estimates at t_k.

        Explicit Euler, written causally: the increments computed from the previous
        sample f(t_(k-1)) are applied over the interval that actually elapsed, ``dt``,
        then the correction terms v_i are computed from f(t_k) and kept for the next call.
        The estimates returned are the state at the sample instant t_k. With a constant
        ``dt`` this is the textbook w(k+1) = w(k) + tau v(w(k), f(k)); when a real-time
        loop skips a period, the state still advances by the time that passed. The first
        sample after a reset initialises w0 on the signal (w1 = w2 = 0); its ``dt`` is
        ignored.
        """
        w0, w1, w2, v0s, v1s, v2s = self._w0, self._w1, self._w2, self._v0, self._v1, self._v2
        n = self._n
        if not self._started:
            for j in range(n):
                w0[j] = float(f[j])
            self._started = True
        else:
            half_dt2 = 0.5 * dt * dt if self._taylor else 0.0
            for j in range(n):
                w0[j] += dt * v0s[j] + half_dt2 * w2[j]
                w1[j] += dt * v1s[j]
                w2[j] += dt * v2s[j]
        estimates = (tuple(w0), tuple(w1), tuple(w2))
        copysign, sqrt, cbrt = math.copysign, math.sqrt, math.cbrt
        for j in range(n):
            e0 = w0[j] - f[j]
            c = cbrt(e0)
            v0 = w1[j] - self._l0[j] * c * abs(c)  # lambda0 |e0|^(2/3) sign(e0)
            e1 = w1[j] - v0
            v1 = w2[j] - self._l1[j] * copysign(sqrt(abs(e1)), e1)
            e2 = w2[j] - v1
            v0s[j] = v0
            v1s[j] = v1
            v2s[j] = -self._l2[j] if e2 > 0.0 else (self._l2[j] if e2 < 0.0 else 0.0)
        return estimates
