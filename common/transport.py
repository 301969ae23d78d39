"""Zenoh helpers shared by every process: session config, keys, QoS, the link ends.

The keys and who publishes on which are declared once, in ``deploy/topology.toml``;
stations only ever see their own ``out`` and ``in`` keys, the channel owns the mapping.
:class:`ZenohInbound` and :class:`ZenohOutbound` are a station side's link ends over
Zenoh (:mod:`common.side`), as :class:`channel.link.Link` is in lockstep.
"""

from __future__ import annotations

import json
import re
import socket
import time
from collections.abc import Callable, Iterator, Mapping
from typing import Any, Final

import zenoh

from common.errors import ConfigError, DecodeError
from common.messages import encode

INBOX_DEPTH: Final = 256
"""Samples a station's subscriber ring keeps between two cycles: 256 ms of the peer's
stream, the playout buffer's own capacity, so a station kept off the CPU while the
channel relays on loses no sample its playout rule could still name."""

KEY_PREFIX: Final = "teleop"
_MODES: Final = ("peer", "client", "router")
_ID_RE: Final = re.compile(r"[A-Za-z0-9_-]+")
_NAME_RE: Final = re.compile(r"[A-Za-z0-9_-]+(/[A-Za-z0-9_-]+)*")


TX_QUEUE_PATH: Final = "transport/link/tx/queue/size/real_time"
TX_QUEUE_BATCHES: Final = 16
"""Zenoh's send queue for the control samples (REAL_TIME priority, each an express batch):
16 samples, the most Zenoh allows (its pipeline's ring, ``RBLEN``: a larger value panics
as a link is set up). Zenoh's default, 2, drops a sample whenever its I/O thread is kept
off the CPU for more than about 2 ms (a busy host): the channel's put returned, its
relay log says relayed, and the station never got it. With 16 that takes the I/O thread
kept off the CPU for 16 ms, or a burst of more than 16 puts it does not drain within
Zenoh's ``wait_before_drop`` (1 ms): the channel, back from a stall of over 16 ms, puts
every held sample still within ``[safety] max_lateness_s`` at once (up to 20 at the
defaults). A config file's own value is replaced; the overrides may set another."""


NO_SHM = ("transport/shared_memory/enabled", False)
"""Zenoh's shared-memory transport off in every session: the control samples are far
under its 3 kB threshold, and each session left a ``/dev/shm/<n>.zenoh`` file behind at
its exit."""


def session_config(
    config_file: str | None,
    listen: list[str],
    connect: list[str],
    mode: str | None = "peer",
    multicast_scouting: bool | None = False,
    overrides: Mapping[str, object] | None = None,
) -> zenoh.Config:
    """Build a Zenoh config: the JSON5 file if given, then these overrides on top.

    An empty ``listen`` list means listen nowhere (Zenoh's own default for a peer is a
    random port on every interface) unless the file says where; an empty ``connect``
    and ``None`` for ``mode``/``multicast_scouting`` leave the file's (or Zenoh's
    default) value alone. ``overrides``: further config paths and values (the TLS and
    access control of :func:`deploy.security.keys.zenoh_overrides`). Raises ``ConfigError`` for
    an unreadable file or a value Zenoh refuses (bad endpoint, unknown mode).
    """
    source = config_file or "<zenoh overrides>"
    if config_file:
        try:
            cfg = zenoh.Config.from_file(config_file)
        except zenoh.ZError as exc:
            raise ConfigError(config_file, "<file>", f"not a usable Zenoh config: {exc}") from None
    else:
        cfg = zenoh.Config()
    if mode is not None and mode not in _MODES:
        raise ConfigError(source, "mode", f"must be one of {list(_MODES)}, got {mode!r}")
    changes: list[tuple[str, object]] = [(TX_QUEUE_PATH, TX_QUEUE_BATCHES), NO_SHM]
    if mode is not None:
        changes.append(("mode", mode))
    if listen or not config_file:
        changes.append(("listen/endpoints", list(listen)))
    if connect:
        changes.append(("connect/endpoints", list(connect)))
    if multicast_scouting is not None:
        changes.append(("scouting/multicast/enabled", bool(multicast_scouting)))
    changes += list((overrides or {}).items())
    for path, value in changes:
        try:
            cfg.insert_json5(path, json.dumps(value))
        except zenoh.ZError as exc:
            raise ConfigError(source, path, f"refused by Zenoh: {exc}") from None
    return cfg


def key(teleop_id: str, name: str) -> str:
    """Full key expression of ``name`` (e.g. ``master/state``) for one teleop pair."""
    if not isinstance(teleop_id, str) or not _ID_RE.fullmatch(teleop_id):
        raise ConfigError(
            "<transport>", "teleop_id", f"must be non-empty [A-Za-z0-9_-], got {teleop_id!r}"
        )
    if not isinstance(name, str) or not _NAME_RE.fullmatch(name):
        raise ConfigError("<transport>", "key name", f"not a plain key name: {name!r}")
    return f"{KEY_PREFIX}/{teleop_id}/{name}"


def control_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """Publisher for loop signals: express (no batching), drop when congested, top priority.

    A stale control sample is worth less than none, hence DROP rather than BLOCK: the
    loop must never wait on the network.
    """
    return session.declare_publisher(
        key,
        express=True,
        congestion_control=zenoh.CongestionControl.DROP,
        priority=zenoh.Priority.REAL_TIME,
    )


def wait_for_matching(publisher: zenoh.Publisher, timeout_s: float, poll_s: float = 0.01) -> bool:
    """Wait (start-up only, it sleeps) until a subscriber matches; False on timeout."""
    deadline = time.monotonic() + timeout_s
    while True:
        # In zenoh-python 1.x this is a MatchingStatus object, not a bool.
        if publisher.matching_status.matching:
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(poll_s)


def free_tcp_endpoint(host: str = "127.0.0.1") -> str:
    """A ``tcp/<host>:<port>`` endpoint on a port that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        port = sock.getsockname()[1]
    return f"tcp/{host}:{port}"


class LatestSubscriber:
    """Non-blocking input for a loop: a Zenoh ``RingChannel(depth)`` polled without blocking.

    Zenoh's thread only writes into the ring in Rust and never takes the GIL, so a busy
    loop cannot stall the session. With the default depth 1 a take returns the newest
    sample; a deeper ring keeps the last ``depth`` samples for a loop that drains it every
    cycle (oldest first), so that two arrivals within one period both reach it. The ring
    drops its oldest sample when full. ``received`` counts samples taken; samples dropped
    in the ring are never seen (seq gaps reveal them).
    """

    def __init__(self, session: zenoh.Session, key: str, depth: int = 1) -> None:
        self.key_expr = key
        self.received = 0
        self._sub = session.declare_subscriber(key, zenoh.handlers.RingChannel(depth))
        self._closed = False

    def try_take(self) -> bytes | None:
        """Payload of the oldest sample in the ring not yet taken, or ``None``; never blocks."""
        if self._closed:
            return None
        sample = self._sub.try_recv()
        if sample is None:
            return None
        self.received += 1
        return sample.payload.to_bytes()

    def close(self) -> None:
        """Undeclare the subscriber; later :meth:`try_take` calls return ``None``."""
        if not self._closed:
            self._closed = True
            self._sub.undeclare()

    def __enter__(self) -> LatestSubscriber:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


class ZenohInbound:
    """A station's inbound link end: drains its subscriber ring, stamps and decodes.

    A sample is stamped with the tick's grid time, unless it is taken late: then with
    the time it was taken, read per sample, so that one that came during a stalled drain
    (sent after the grid point) never passes for an early one and lowers the playout
    hold. A sample that fails ``decode`` is counted by reason and dropped.
    ``origin_ns`` (grid point 0 on ``clock``) is set once the start is known.
    """

    def __init__(
        self,
        subscriber: LatestSubscriber,
        decode: Callable[[bytes], Any],
        period_ns: int,
        clock: Callable[[], int] = time.perf_counter_ns,
    ) -> None:
        self.subscriber = subscriber
        self.decode = decode
        self.clock = clock
        self.origin_ns = 0
        self._late_ns = period_ns // 2
        self.received = 0
        self.rejected = 0
        self.reasons: dict[str, int] = {}

    def arrivals(self, t_ns: int) -> Iterator[tuple[int, Any]]:
        """``(arrival_ns, message)`` of every valid sample in the ring, oldest first."""
        take = self.subscriber.try_take
        raw = take()
        while raw is not None:
            late_ns = self.clock() - self.origin_ns - t_ns
            self.received += 1
            try:
                msg = self.decode(raw)
            except DecodeError as exc:
                self.rejected += 1
                reason = exc.reason.split(":")[0][:60]
                self.reasons[reason] = self.reasons.get(reason, 0) + 1
            else:
                yield (t_ns + late_ns if late_ns > self._late_ns else t_ns), msg
            raw = take()


class ZenohOutbound:
    """A station's outbound link end: each sample encoded and put, never waiting."""

    def __init__(self, publisher: zenoh.Publisher) -> None:
        self.publisher = publisher
        self.published = 0

    def send(self, t_ns: int, msg: Any) -> None:
        """Encode and put ``msg`` (a congested link drops it: ``CongestionControl.DROP``)."""
        self.publisher.put(encode(msg))
        self.published += 1
