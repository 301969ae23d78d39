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

- ``implicit``: the set-valued (implicit) realisation, in the spirit of Acary & Brogliato
  (2010) and of the implicit differentiators of Mojallizadeh, Brogliato & Acary (2021)
  and Seeber (2024). Eq. (11) written non-recursively with the equivalent gains
  a0 = lambda0, a1 = lambda1 sqrt(lambda0), a2 = lambda2 and e = w0 - f:

      w0' = -a0 |e|^(2/3) s + w1,   w1' = -a1 |e|^(1/3) s + w2,   w2' = -a2 s,   s in Sign(e)

  is discretised with the error and its set-valued sign taken at the *new* instant. The
  exact Taylor prediction over the step, p = (w0 + h w1 + h^2/2 w2, w1 + h w2, w2),
  carries the state; the corrections act backward:

      w2+ = p2 - h a2 s
      w1+ = p1 - h a1 u s - h^2 a2 s
      w0+ = p0 - h a0 u^2 s - h^2 a1 u s - h^3 a2 s,      u = |e+|^(1/3), s in Sign(e+)

  With b = p0 - f(k+1), e+ = b - s (h a0 u^2 + h^2 a1 u + h^3 a2), a scalar inclusion
  with exactly one solution: if |b| <= h^3 a2 then e+ = 0 and s = b / (h^3 a2) (the
  estimate lands on the sample, the sign is interior: no switching); otherwise
  s = sign(b) and u is the positive root of u^3 + h a0 u^2 + h^2 a1 u + h^3 a2 = |b|,
  monotone and convex in u, found by Newton from an upper bound in a few steps. The
  prediction makes it exact on polynomials of degree 2 (w1 carries no O(h) lag, unlike
  the plain backward Euler step whose prediction uses h w1+ instead of the Taylor
  terms), and once e+ = 0 the outputs do not chatter: s moves inside [-1, 1] and the
  acceleration estimate changes by h a2 (s+ - s) rather than flipping by 2 h a2. The
  estimates returned at t_k use f(t_k) itself: no sample of lag.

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
        "_a1",
        "_taylor",
        "_implicit",
        "_substeps",
        "_f",
        "_w0",
        "_w1",
        "_w2",
        "_v0",
        "_v1",
        "_v2",
        "_n",
        "_started",
        "_h",
        "_axes",
    )

    def __init__(self, config: DifferentiatorConfig) -> None:
        self._l0 = tuple(float(v) for v in config.lambda0)
        self._l1 = tuple(float(v) for v in config.lambda1)
        self._l2 = tuple(float(v) for v in config.lambda2)
        if not len(self._l0) == len(self._l1) == len(self._l2):
            raise ValueError("lambda0, lambda1 and lambda2 need one gain per axis")
        self._taylor = config.method == "taylor"
        self._implicit = config.method == "implicit"
        self._substeps = int(config.substeps)
        if self._substeps > 1 and self._implicit:
            raise ValueError("substeps apply to the explicit methods only")
        self._a1 = tuple(l1 * math.sqrt(l0) for l0, l1 in zip(self._l0, self._l1, strict=True))
        self._n = len(self._l0)
        self._h = None  # the step the per-axis constants of the implicit step are for
        self._axes: tuple = ()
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
        self._f = list(self._w0)  # the last sample (held over the sub-steps)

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
        w0, w1, w2 = self._w0, self._w1, self._w2
        if not self._started:
            for j in range(self._n):
                w0[j] = float(f[j])
            self._started = True
            if self._implicit:
                return (tuple(w0), tuple(w1), tuple(w2))
        elif self._implicit:
            return self._step_implicit(f, dt)
        else:
            self._advance(dt)
        estimates = (tuple(w0), tuple(w1), tuple(w2))
        self._corrections(f)
        if self._substeps > 1:
            self._f = [float(x) for x in f]  # held over the next interval's sub-steps
        return estimates

    def _advance(self, dt: float) -> None:
        """Apply the pending increments over ``dt``, in ``substeps`` equal parts: (11) stepped.

        ``euler`` is the paper's step; ``taylor`` adds tau^2/2 w2 to w0 (departs, see above).

        Between parts the increments are recomputed against the last sample, held.
        """
        w0, w1, w2, v0s, v1s, v2s = self._w0, self._w1, self._w2, self._v0, self._v1, self._v2
        h = dt / self._substeps
        half_h2 = 0.5 * h * h if self._taylor else 0.0
        for i in range(self._substeps):
            if i:
                self._corrections(self._f)
            for j in range(self._n):
                w0[j] += h * v0s[j] + half_h2 * w2[j]
                w1[j] += h * v1s[j]
                w2[j] += h * v2s[j]

    def _corrections(self, f: Sequence[float]) -> None:
        """The increments v_i of eq. (11) at the current state against the sample f."""
        w0, w1, w2, v0s, v1s, v2s = self._w0, self._w1, self._w2, self._v0, self._v1, self._v2
        copysign, sqrt, cbrt = math.copysign, math.sqrt, math.cbrt
        for j in range(self._n):
            e0 = w0[j] - f[j]
            c = cbrt(e0)
            v0 = w1[j] - self._l0[j] * c * abs(c)  # (11), first row: lambda0 |e0|^(2/3) sign(e0)
            e1 = w1[j] - v0
            v1 = w2[j] - self._l1[j] * copysign(sqrt(abs(e1)), e1)  # (11), second row
            e2 = w2[j] - v1
            v0s[j] = v0
            v1s[j] = v1
            # (11), third row: -lambda2 sign(w2 - v1)
            v2s[j] = -self._l2[j] if e2 > 0.0 else (self._l2[j] if e2 < 0.0 else 0.0)

    def _step_implicit(
        self, f: Sequence[float], h: float
    ) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]:
        """One implicit step to the sample f(t_k), ``h`` after the previous one (see above).

        Eq. (11) in its non-recursive form, discretised implicitly: departs from the paper's
        explicit Euler, same continuous-time differentiator.

        The products of h and the gains are computed once per step length (every step of
        a lockstep run has the same), in the order the formulas below group them.
        """
        if h != self._h:
            self._set_step(h)
        w0, w1, w2 = self._w0, self._w1, self._w2
        half_h2 = 0.5 * (h * h)
        for j, (ha0, ha1, ha2, h2a1, h2a2, c) in enumerate(self._axes):
            p2 = w2[j]
            v = w1[j]
            p1 = v + h * p2
            p0 = w0[j] + h * v + half_h2 * p2
            b = p0 - f[j]
            mag = abs(b)
            if mag <= c:  # e+ = 0: the sign is interior, s = b / c; u = 0 drops its terms
                s = b / c
                w2[j] = p2 - ha2 * s
                w1[j] = p1 - h2a2 * s
                w0[j] = p0 - c * s
            else:
                s = 1.0 if b > 0.0 else -1.0
                u = _cubic_root(ha0, h2a1, c - mag)
                w2[j] = p2 - ha2 * s  # w2+ = p2 - h a2 s
                w1[j] = p1 - (ha1 * u + h2a2) * s  # w1+ = p1 - h a1 u s - h^2 a2 s
                w0[j] = p0 - (ha0 * u * u + h2a1 * u + c) * s  # w0+ = p0 - h a0 u^2 s - ...
        return (tuple(w0), tuple(w1), tuple(w2))

    def _set_step(self, h: float) -> None:
        """Per axis: h a0, h a1, h a2, h^2 a1, h^2 a2 and c = h^3 a2 for the step ``h``."""
        h2, h3 = h * h, h * h * h
        self._axes = tuple(
            (h * a0, h * a1, h * a2, h2 * a1, h2 * a2, h3 * a2)
            for a0, a1, a2 in zip(self._l0, self._a1, self._l2, strict=True)
        )
        self._h = h


def _cubic_root(a: float, b: float, c: float) -> float:
    """The positive root of u^3 + a u^2 + b u + c = 0, for a, b >= 0 and c < 0.

    The cubic is increasing and convex on u >= 0, so Newton's method from any point above
    the root descends to it monotonically; the start is the smallest of three upper
    bounds (each term alone reaching -c), and the loop ends when a step no longer
    shrinks u: at most a handful of iterations, bounded at 12.
    """
    m = -c
    u = math.cbrt(m)
    if a > 0.0:
        u = min(u, math.sqrt(m / a))
    if b > 0.0:
        u = min(u, m / b)
    for _ in range(12):
        g = ((u + a) * u + b) * u + c
        if g <= 0.0:
            break
        step = g / ((3.0 * u + 2.0 * a) * u + b)
        u -= step
        if step <= 1e-15 * u:
            break
    return u
