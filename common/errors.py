"""One exception hierarchy for the whole stack, each with the payload a user needs."""

from __future__ import annotations

from collections.abc import Mapping
from typing import TypeVar

T = TypeVar("T")


class TeleopError(Exception):
    """Base of every error this project raises on purpose."""


class ConfigError(TeleopError):
    """A scenario or config file is wrong: names the file and the offending key.

    The command line turns it into exit status 2 before anything is written.
    """

    def __init__(self, source: str, key: str, problem: str) -> None:
        self.source = source
        self.key = key
        self.problem = problem
        super().__init__(f"{source}: {key}: {problem}")


class DecodeError(TeleopError):
    """A message on the wire is malformed, of the wrong version or out of range."""

    def __init__(self, reason: str) -> None:
        self.reason = reason
        super().__init__(reason)


class SingularityError(TeleopError):
    """A Jacobian became (near) singular: the arm left its well-conditioned workspace."""


class DeviceError(TeleopError):
    """A haptic device failed to open or faulted: the driver's own words and what to do.

    A station that cannot open its device exits with status 2, before anything moves.
    """


def lookup(registry: Mapping[str, T], name: str, source: str, key: str) -> T:
    """``registry[name]``, or a :class:`ConfigError` naming ``key`` and the choices."""
    if name not in registry:
        raise ConfigError(source, key, f"must be one of {sorted(registry)}, got {name!r}")
    return registry[name]
