"""The declared topology of a teleoperation pair (``deploy/topology.toml``), read once.

``python -m deploy.topology --shell`` prints the two-host layout as shell assignments,
for ``deploy/two_hosts.sh``.
"""

from __future__ import annotations

import functools
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path

from common.transport import key

PATH = Path(__file__).resolve().parent / "topology.toml"
ROLES = ("channel", "slave", "master")
"""Every process of a pair, in the order the launcher starts them."""


@dataclass(frozen=True)
class Direction:
    """One relayed direction: the channel subscribes to ``source``, publishes on ``sink``."""

    name: str
    source: str
    sink: str


@dataclass(frozen=True)
class Topology:
    """Keys (relative to ``teleop/<id>/``), who uses which, where the processes meet."""

    keys: dict[str, str]
    stations: dict[str, tuple[str, str]]  # role -> (publishes, subscribes), key names
    directions: tuple[Direction, ...]
    listener: str  # the role that listens; the others connect to it
    channel_port: int
    viewer_port: int
    hosts: dict[str, tuple[str, tuple[str, ...]]]  # host -> (address, roles it runs)

    def station_keys(self, teleop_id: str, role: str) -> tuple[str, str]:
        """``(out, in)``: the full keys a station publishes on and subscribes to."""
        publishes, subscribes = self.stations[role]
        return key(teleop_id, self.keys[publishes]), key(teleop_id, self.keys[subscribes])

    def start_key(self, teleop_id: str) -> str:
        """The control key of the start announcement."""
        return key(teleop_id, self.keys["start"])

    def start_request_key(self, teleop_id: str) -> str:
        """The control key a waiting station asks on; the channel answers on the start key."""
        return key(teleop_id, self.keys["start_request"])

    def ends(self, direction: Direction) -> tuple[str, str]:
        """``(sender, receiver)``: the station roles at both ends of a direction."""
        sender = next(r for r, (out, _) in self.stations.items() if out == direction.source)
        receiver = next(r for r, (_, in_) in self.stations.items() if in_ == direction.sink)
        return sender, receiver

    def relay_keys(self, teleop_id: str, direction: Direction) -> tuple[str, str]:
        """``(subscribe, publish)``: the full keys the channel relays between."""
        return key(teleop_id, self.keys[direction.source]), key(
            teleop_id, self.keys[direction.sink]
        )


@functools.cache
def load(path: Path = PATH) -> Topology:
    """The topology declared in ``path`` (the shipped file by default)."""
    raw = tomllib.loads(path.read_text(encoding="utf-8"))
    keys = dict(raw["keys"])
    stations = {r: (s["publishes"], s["subscribes"]) for r, s in raw["stations"].items()}
    directions = tuple(Direction(n, d["from"], d["to"]) for n, d in raw["channel"].items())
    for name in [k for pair in stations.values() for k in pair] + [
        k for d in directions for k in (d.source, d.sink)
    ]:
        if name not in keys:
            raise ValueError(f"{path}: key {name!r} is used but not declared in [keys]")
    hosts = {h: (v["address"], tuple(v["runs"])) for h, v in raw["two_hosts"].items()}
    return Topology(
        keys=keys,
        stations=stations,
        directions=directions,
        listener=raw["endpoints"]["listener"],
        channel_port=int(raw["endpoints"]["channel_port"]),
        viewer_port=int(raw["endpoints"]["viewer_port"]),
        hosts=hosts,
    )


def shell_assignments(topology: Topology) -> str:
    """The two-host layout as ``name=value`` lines for a POSIX shell."""
    lines = [f"port={topology.channel_port}", f"listener={topology.listener}"]
    for host, (address, roles) in sorted(topology.hosts.items()):
        lines += [f"addr_{host}={address}", f"roles_{host}='{' '.join(roles)}'"]
        if topology.listener in roles:
            lines.append(f"listener_host={host}")
    return "\n".join(lines)


if __name__ == "__main__":
    if sys.argv[1:] != ["--shell"]:
        sys.exit("usage: python -m deploy.topology --shell")
    print(shell_assignments(load()))
