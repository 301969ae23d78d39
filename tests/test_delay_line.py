"""DelayLine against the definition y_k = x_{k-N} (initial value for k < N)."""

from __future__ import annotations

import numpy as np
import pytest

from tests.tools.delay_line import DelayLine


def _expected(xs: list[float], n: int, initial: float) -> list[float]:
    return [xs[k - n] if k >= n else initial for k in range(len(xs))]


@pytest.mark.parametrize("n", [0, 1, 2, 7, 100])
def test_matches_definition(n: int) -> None:
    rng = np.random.default_rng(n)
    xs = [float(v) for v in rng.normal(size=350)]
    line = DelayLine(n, -1.0)
    assert [line.push(x) for x in xs] == _expected(xs, n, -1.0)
    assert line.n_samples == n


def test_zero_delay_returns_same_object() -> None:
    line = DelayLine(0, None)
    value = (1.0, 2.0)
    assert line.push(value) is value


def test_reset_refills_with_new_initial() -> None:
    rng = np.random.default_rng(5)
    xs = [float(v) for v in rng.normal(size=40)]
    line = DelayLine(5, 0.0)
    for x in xs[:13]:  # stop mid-ring so reset must also rewind the index
        line.push(x)
    line.reset(9.0)
    assert [line.push(x) for x in xs] == _expected(xs, 5, 9.0)


def test_holds_tuples() -> None:
    line = DelayLine(2, (0.0, 0.0, 0.0))
    out = [line.push((float(k), 0.0, 0.0)) for k in range(4)]
    assert out == [(0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0)]


@pytest.mark.parametrize("n", [-1, 1.5, True])
def test_rejects_bad_length(n: object) -> None:
    with pytest.raises(ValueError):
        DelayLine(n, 0.0)  # type: ignore[arg-type]
