"""Arithmetic on 3-vectors and 3x3 matrices as plain tuples, for the 1 ms path.

numpy costs about 1 us per call on this hardware whatever the size; a 3-element
operation in plain Python costs a fifth of that. The stations' per-cycle arithmetic is
dominated by such small operations, so the controllers use these helpers and keep numpy
for what crosses into Pinocchio. Vectors are 3-tuples (or any indexable of length 3),
matrices are tuples of three rows.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from common.errors import SingularityError

V3 = tuple[float, float, float]
M3 = tuple[V3, V3, V3]


def add(a: Sequence[float], b: Sequence[float]) -> V3:
    """A + b."""
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


def sub(a: Sequence[float], b: Sequence[float]) -> V3:
    """A - b."""
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def scale(s: float, a: Sequence[float]) -> V3:
    """S a for a scalar s."""
    return (s * a[0], s * a[1], s * a[2])


def add3(a: Sequence[float], b: Sequence[float], c: Sequence[float]) -> V3:
    """A + b + c."""
    return (a[0] + b[0] + c[0], a[1] + b[1] + c[1], a[2] + b[2] + c[2])


def mul(a: Sequence[float], b: Sequence[float]) -> V3:
    """Element-wise a * b (a diagonal gain times a vector)."""
    return (a[0] * b[0], a[1] * b[1], a[2] * b[2])


def sign(a: Sequence[float]) -> V3:
    """Element-wise signum, zero at zero."""
    return (_sgn(a[0]), _sgn(a[1]), _sgn(a[2]))


def _sgn(x: float) -> float:
    return 1.0 if x > 0.0 else (-1.0 if x < 0.0 else 0.0)


def norm(a: Sequence[float]) -> float:
    """Euclidean norm."""
    return math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])


def matvec(m: Sequence[Sequence[float]], v: Sequence[float]) -> V3:
    """M v."""
    r0, r1, r2 = m
    return (
        r0[0] * v[0] + r0[1] * v[1] + r0[2] * v[2],
        r1[0] * v[0] + r1[1] * v[1] + r1[2] * v[2],
        r2[0] * v[0] + r2[1] * v[1] + r2[2] * v[2],
    )


def matTvec(m: Sequence[Sequence[float]], v: Sequence[float]) -> V3:  # noqa: N802
    """m^T v."""
    r0, r1, r2 = m
    return (
        r0[0] * v[0] + r1[0] * v[1] + r2[0] * v[2],
        r0[1] * v[0] + r1[1] * v[1] + r2[1] * v[2],
        r0[2] * v[0] + r1[2] * v[1] + r2[2] * v[2],
    )


def inv(m: Sequence[Sequence[float]], min_abs_det: float = 1e-12) -> M3:
    """Inverse of a 3x3 matrix by its adjugate; raises SingularityError near singular."""
    (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = m
    c00 = a11 * a22 - a12 * a21
    c01 = a12 * a20 - a10 * a22
    c02 = a10 * a21 - a11 * a20
    det = a00 * c00 + a01 * c01 + a02 * c02
    if not abs(det) > min_abs_det:  # also catches NaN
        raise SingularityError(f"3x3 matrix is singular (det = {det:.3g})")
    k = 1.0 / det
    return (
        (c00 * k, (a02 * a21 - a01 * a22) * k, (a01 * a12 - a02 * a11) * k),
        (c01 * k, (a00 * a22 - a02 * a20) * k, (a02 * a10 - a00 * a12) * k),
        (c02 * k, (a01 * a20 - a00 * a21) * k, (a00 * a11 - a01 * a10) * k),
    )
