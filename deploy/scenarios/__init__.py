"""Shipped scenarios (TOML files beside this module) and name-or-path resolution."""

from __future__ import annotations

import argparse
from pathlib import Path

from common.config import ScenarioConfig, load_toml, replace_path, validate
from common.errors import ConfigError
from common.schemes import NAMES, check_gains

HERE = Path(__file__).resolve().parent


def names() -> list[str]:
    """Names of the shipped scenarios."""
    return sorted(p.stem for p in HERE.glob("*.toml"))


def path_of(name_or_path: str) -> Path:
    """The TOML file of a shipped scenario name, or the given path if it is a file."""
    candidate = Path(name_or_path)
    if candidate.suffix == ".toml" or candidate.exists():
        if not candidate.is_file():
            raise ConfigError(str(candidate), "<file>", "no such scenario file")
        return candidate
    shipped = HERE / f"{name_or_path}.toml"
    if not shipped.is_file():
        known = ", ".join(names())
        raise ConfigError(name_or_path, "--scenario", f"unknown scenario (shipped: {known})")
    return shipped


def resolve(name_or_path: str) -> ScenarioConfig:
    """Load a shipped scenario by name, or a scenario TOML file by path."""
    return load_toml(path_of(name_or_path))


def with_overrides(
    config: ScenarioConfig,
    *,
    td_s: float | None = None,
    duration_s: float | None = None,
    seed: int | None = None,
    scheme: str | None = None,
    unsafe_gains: bool = False,
    device: str | None = None,
    source: str = "<command line>",
) -> ScenarioConfig:
    """``config`` with the command line's overrides, checked like a scenario file.

    ``td_s``: a constant one-way delay in both directions (``--td``); ``seed``: the seed
    of every random source (``--seed``); ``scheme``: the control scheme (``--scheme``,
    :mod:`common.schemes`); ``unsafe_gains``: run gains that violate the scheme's
    stability condition (``--unsafe-gains``); ``device``: the master's device driver
    (``--device``, :func:`with_device`). The scheme's gains are checked against
    that condition here (:func:`common.schemes.check_gains`), and again by the stations.
    """
    if td_s is not None:
        if not td_s >= 0:
            raise ConfigError(source, "--td", f"must be >= 0, got {td_s}")
        for direction in ("m2s", "s2m"):
            config = replace_path(config, f"channel.{direction}.model", "constant", source)
            config = replace_path(config, f"channel.{direction}.delay_s", float(td_s), source)
    if duration_s is not None:
        config = replace_path(config, "duration_s", float(duration_s), "--duration")
    if seed is not None:
        config = replace_path(config, "seed", int(seed), "--seed")
        config = replace_path(config, "channel.seed", int(seed), "--seed")
    if scheme is not None:
        config = replace_path(config, "scheme.name", scheme, "--scheme")
    if unsafe_gains:
        config = replace_path(config, "scheme.unsafe_gains", True, "--unsafe-gains")
    if device is not None:
        config = with_device(config, device)
    validate(config, source)
    check_gains(config, config.name)
    return config


def with_device(config: ScenarioConfig, device: str) -> ScenarioConfig:
    """``config`` with ``[master] device = device`` (``--device``); a hardware driver
    brings the model of its hardware where the scenario names the simulated default
    (``openhaptics``: the Touch, :data:`master_station.models.DRIVES`)."""
    from master_station.models import DRIVES

    config = replace_path(config, "master.device", device, "--device")
    default_model = type(config.master)().model
    if device in DRIVES and config.master.model == default_model:
        config = replace_path(config, "master.model", DRIVES[device][0], "--device")
    return config


def device_arg(parser: argparse.ArgumentParser) -> None:
    """``--device`` (:func:`with_device`)."""
    parser.add_argument(
        "--device",
        default=None,
        help="the master's haptic device driver: simulated or openhaptics (a Touch "
        "through libHD; $TELEOP_LIBHD names the library) (default: the scenario's)",
    )


def scheme_args(parser: argparse.ArgumentParser) -> None:
    """``--scheme`` and ``--unsafe-gains`` (:mod:`common.schemes`), for :func:`with_overrides`."""
    parser.add_argument(
        "--scheme",
        choices=NAMES,
        help="bilateral control scheme (default: the scenario's [scheme] name, paper)",
    )
    parser.add_argument(
        "--unsafe-gains",
        action="store_true",
        help="run gains that violate the scheme's own stability condition",
    )
