"""``teleop compare --tune``: each scheme at its best, by a small stated search.

For each task, scheme and delay, the scheme's own gains are scaled by each factor of
its :data:`SPACES` entry (every listed gain by the same factor, 1 being the gains as
published), on the grid's nominal channel (its first jitter and loss: no jitter, no
loss by default). A candidate whose gains break the scheme's own stability condition
(its ``check()``, :func:`common.schemes.check_gains`) is refused before it runs, as
``--unsafe-gains`` would have to be said for it. Of the rest, the candidate with the
lowest free-motion tracking RMS (``free_rmse_m``) among those whose verdict is
``stable`` (:mod:`deploy.analysis.stability`: no oscillation, divergence or hold) is
the tuned gains at that delay; where none is stable, the published gains stay. The
tuned gains then run on every channel of the grid at that delay: the table has a
published and a tuned row for every scheme.

Four candidates a scheme and delay, one or two gains each: the search is a check of
whether a published gain is far from its best, not an optimiser.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from typing import Any

from common import schemes
from common.config import ScenarioConfig, replace_path
from common.errors import ConfigError
from common.schemes import check_gains

SPACES: dict[str, tuple[tuple[str, ...], tuple[float, ...]]] = {
    name: (schemes.tuning(name).gains, schemes.tuning(name).factors) for name in schemes.NAMES
}
"""Per scheme: the gains scaled together and the factors tried, as each scheme declares
them (``TUNING`` in its module, :class:`common.schemes.Tuning`)."""


def _scaled(value: Any, factor: float) -> Any:
    if isinstance(value, tuple | list):
        return tuple(float(v) * factor for v in value)
    return float(value) * factor


def get_path(config: ScenarioConfig, path: str) -> Any:
    """The value at a dotted ``path`` of ``config`` (as :func:`replace_path` names it)."""
    return functools.reduce(getattr, path.split("."), config)


def apply(config: ScenarioConfig, factor: float) -> ScenarioConfig:
    """``config`` with its scheme's :data:`SPACES` gains scaled by ``factor``."""
    paths, _ = SPACES[config.scheme.name]
    for path in paths:
        config = replace_path(config, path, _scaled(get_path(config, path), factor), "--tune")
    return config


def label(scheme: str, factor: float) -> str:
    """What a candidate changed, e.g. ``scheme.pd.coupling_stiffness_n_per_m x2``."""
    paths, _ = SPACES[scheme]
    return "as published" if factor == 1.0 else f"{', '.join(paths)} x{factor:g}"


def candidates(config: ScenarioConfig) -> list[tuple[float, ScenarioConfig | str]]:
    """``(factor, config)`` for each factor of the scheme's space, or ``(factor, why)``
    where the scaled gains break the scheme's own condition (module docstring)."""
    _, factors = SPACES[config.scheme.name]
    out: list[tuple[float, ScenarioConfig | str]] = []
    for factor in factors:
        scaled = apply(config, factor)
        try:
            check_gains(scaled, "--tune")
        except ConfigError as exc:
            out.append((factor, f"refused by its condition: {exc}"))
            continue
        out.append((factor, scaled))
    return out


def choose(results: Sequence[tuple[float, Mapping[str, Any]]]) -> float:
    """The factor whose result tracks best among the stable ones; 1 if none is stable."""
    stable = [
        (r["free_rmse_m"], factor)
        for factor, r in results
        if r.get("verdict") == "stable" and r.get("free_rmse_m") is not None
    ]
    if not stable:
        return 1.0
    return min(stable, key=lambda pair: (pair[0], abs(pair[1] - 1.0)))[1]


def describe(choices: Mapping[tuple[str, str, float], float]) -> list[str]:
    """One line per tuned (task, scheme, delay): the factor chosen."""
    return [
        f"{task}, {scheme}, {delay * 1e3:g} ms: {label(scheme, factor)}"
        for (task, scheme, delay), factor in sorted(choices.items())
    ]
