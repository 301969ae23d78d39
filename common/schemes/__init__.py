"""Bilateral control schemes: the laws a station runs between its sensors and its peer.

A scheme is a master law, a slave law, the payload they append to the two messages
(:mod:`common.messages`: ``MasterState.aux``, ``SlaveForce.aux``) and its parameters,
the ``[scheme]`` table of a scenario (:class:`common.config.SchemeConfig`). Everything
else is shared by every scheme: the arms, the operator, the plane and the task, the
Levant differentiators, the playout buffer, the safety layer (the stations' checks,
watchdog, modes and torque guards), telemetry and figures. The station cycles call a
law once a tick; a law is pure (no clock, no I/O), like the cycle around it.

The paper's laws live with their stations (``master_station/controller.py``,
``slave_station/controller.py``); every other scheme is one module here, holding both
of its laws, each equation tagged at its line, the source cited in its docstring, and
its tuning rule as :func:`check`: the conditions under which its own stability result
holds, refused unless ``unsafe_gains``.

**The master law** (``MasterLaw(config, arm)``)::

    step(q, x, jac, xd, f_h, f_e, peer, gain, dt) -> [tau0, tau1, tau2]

``q`` joint angles; ``x``, ``jac`` the tool point and its Jacobian rows; ``xd`` the
Levant velocity estimate; ``f_h`` the operator's force; ``f_e`` the slave's force as
the safety layer passes it on (the last good sample, faded by ``gain``); ``peer`` the
last good :class:`~common.messages.SlaveForce` (``None`` before the first); ``gain`` in
[0, 1]: 1 engaged, fading to 0 while the slave is lost (a law scales its coupling by
it); ``dt`` the time since the last tick. After ``step``: ``aux`` (the payload of this
tick's sample) and ``port_power_w``.

**The slave law** (``SlaveLaw(config, arm)``)::

    step(t_s, q, x_s, jac, xd_s, xdd_s, x_ref, xd_ref, xdd_ref, f_e, dt, hold, peer)
        -> (tau0, tau1, tau2)
    reset()              engage afresh on the next step (the station calls it on joining)
    hold_point(x_s)      the still reference at which the held law keeps the arm at x_s

``x_ref, xd_ref, xdd_ref`` are the station's references: k_p times the last good master
sample (eq. 9), blended on re-engagement, still at ``hold_point`` in HOLD; ``hold``: the
master is lost (the law must hold the arm still where it is, integrals frozen);
``peer`` the last good :class:`~common.messages.MasterState`. After ``step``: ``aux``,
``port_power_w``, and two 3-vectors of the law's own telemetry, ``iq`` and ``omega``
(the paper's I_q and Omega; each scheme says what it puts there).

**Port power** (W), one definition for every scheme, in the slave's units (the master's
velocity scaled by k_p): the power flowing *into* the channel at this side's port, the
force the side exchanges with the channel dotted with the port's velocity. The
channel's observed energy is the integral of both sides' port powers; a negative value
means the channel made energy (``channel_energy_min_j`` of ``teleop compare``).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from types import ModuleType
from typing import Any, Protocol

from common.errors import ConfigError


class ScenarioConfig(Protocol):
    """What this module reads of a :class:`common.config.ScenarioConfig`: its
    ``[scheme]`` table (``name``, ``unsafe_gains``). A protocol, not an import:
    :mod:`common.config` validates ``[scheme] name`` against :data:`NAMES`, so this
    package imports nothing of it."""

    @property
    def scheme(self) -> Any:
        """The ``[scheme]`` table (:class:`common.config.SchemeConfig`)."""


NAMES = ("paper", "pf", "pd", "wave", "tdpa", "lawrence")
"""Every scheme, in the order tables list them: the one list of the names
(``[scheme] name`` is checked against it); the first is the default."""
DEFAULT = NAMES[0]


@dataclass(frozen=True)
class Traits:
    """What the rest of the code may need to know of a scheme, declared by its module
    (``TRAITS``), so that nothing outside this package tests a scheme's name.

    ``station_laws``: its laws are the stations' own controllers (``MasterLaw`` and
    ``SlaveLaw`` are not in its module). ``target_impedance``: its slave realises the
    target impedance (16), so a run's impedance-tracking metrics and the I_q line of
    its summary apply. ``replayable``: its messages carry no payload, so a run replays
    from its tables alone (``teleop replay``).
    """

    station_laws: bool = False
    target_impedance: bool = False
    replayable: bool = False


@dataclass(frozen=True)
class Payload:
    """How many ``aux`` floats a scheme appends, per direction."""

    m2s: int
    s2m: int


def module(name: str) -> ModuleType:
    """The scheme's module (``common.schemes.<name>``); ``ValueError`` for an unknown name."""
    if name not in NAMES:
        raise ValueError(f"unknown scheme {name!r} (known: {', '.join(NAMES)})")
    return importlib.import_module(f"common.schemes.{name}")


TUNE_FACTORS = (0.5, 1.0, 2.0, 4.0)
"""The scale factors of a scheme's gains that ``teleop compare --tune`` tries (1: as
published)."""


@dataclass(frozen=True)
class Tuning:
    """What ``teleop compare --tune`` searches for a scheme (``TUNING`` in its module):
    the dotted config paths of the gains scaled together, and the factors tried."""

    gains: tuple[str, ...]
    factors: tuple[float, ...] = TUNE_FACTORS


def tuning(name: str) -> Tuning:
    """The :class:`Tuning` scheme ``name`` declares."""
    return module(name).TUNING


def traits(name: str) -> Traits:
    """The :class:`Traits` scheme ``name`` declares (none declared: all False)."""
    return getattr(module(name), "TRAITS", Traits())


def station_law(config: ScenarioConfig, arm: Any, law: str, own: Callable[[], Any]) -> Any:
    """The configured scheme's ``law`` (``"MasterLaw"`` or ``"SlaveLaw"``) on ``arm``:
    ``own()``, the station's own controller, for a scheme whose laws are the stations'
    (:attr:`Traits.station_laws`: the paper's), else the one its module holds."""
    name = config.scheme.name
    if traits(name).station_laws:
        return own()
    return getattr(module(name), law)(config, arm)


def payload(name: str) -> Payload:
    """The ``aux`` lengths of scheme ``name``."""
    return module(name).PAYLOAD


def violations(config: ScenarioConfig) -> list[str]:
    """The stability conditions of the configured scheme that its gains violate."""
    return list(module(config.scheme.name).check(config))


def check_gains(config: ScenarioConfig, source: str = "<scenario>") -> None:
    """Refuse gains that violate the scheme's own stability condition (:class:`ConfigError`),
    unless ``[scheme] unsafe_gains``."""
    if config.scheme.unsafe_gains:
        return
    bad = violations(config)
    if bad:
        raise ConfigError(
            source,
            f"scheme.{config.scheme.name}",
            "gains violate the scheme's stability condition: "
            + "; ".join(bad)
            + " (--unsafe-gains runs them anyway)",
        )
