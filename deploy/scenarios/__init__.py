"""Shipped scenarios (TOML files beside this module) and name-or-path resolution."""

from __future__ import annotations

from pathlib import Path

from common.config import ScenarioConfig, load_toml
from common.errors import ConfigError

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
