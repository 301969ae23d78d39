"""Messages that cross the channel, eq. (6)-(7), and their msgpack codec.

Wire format: one flat msgpack array, no maps and no strings, so that a message costs a
few tens of bytes and decodes in microseconds::

    [version, kind, seq, t_send_ns, v0, v1, ..., a0, a1, ...]

``kind`` is :data:`KIND_MASTER_STATE` (9 floats: x_m, xd_m, xdd_m) or
:data:`KIND_SLAVE_FORCE` (3 floats: f_e). Floats travel as float64.

Every scheme (:mod:`common.schemes`) sends these two messages, so that the safety layer
checks the same state whatever the law; a scheme other than the paper's appends its own
payload ``aux`` (wave variables, energies, the slave's position: at most
:data:`MAX_AUX` floats, each within :data:`MAX_AUX_VALUE`). Version 1 is the paper's
layout, with no ``aux``; version 2 is the same array with ``aux`` after the floats,
its length implied by the array's.

Decoding never trusts its input: the buffer size is bounded before msgpack sees it,
msgpack runs with explicit container limits, and every field is checked for type,
finiteness and a physically plausible range. Whatever the bytes, the decoders either
return a message or raise :class:`~common.errors.DecodeError`.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Final

import msgpack

from common.errors import DecodeError

Vec3 = tuple[float, float, float]

SCHEMA_VERSION: Final = 1
"""The paper's layout, no scheme payload."""
SCHEMA_VERSION_AUX: Final = 2
"""The same layout followed by the scheme's payload ``aux``."""
MAX_AUX: Final = 8
"""Most floats a scheme may append to a message."""
MAX_AUX_VALUE: Final = 1e6
"""Bound on every ``aux`` float (wave variables in sqrt(W), energies in J, positions in m)."""
KIND_MASTER_STATE: Final = 1
KIND_SLAVE_FORCE: Final = 2

MAX_MESSAGE_BYTES: Final = 256
"""Largest buffer a decoder accepts; a valid message is well under 100 bytes."""

MAX_POSITION_M: Final = 10.0
MAX_VELOCITY_M_PER_S: Final = 100.0
MAX_ACCELERATION_M_PER_S2: Final = 1e5
MAX_FORCE_N: Final = 1e4
_MAX_INT64: Final = 2**63

_HEADER_LEN: Final = 4
_MASTER_STATE_LEN: Final = _HEADER_LEN + 9
_SLAVE_FORCE_LEN: Final = _HEADER_LEN + 3
# A little above the longest valid array, so that a too-long array reaches the length
# check (with a useful reason) while a huge one is refused by msgpack itself.
_MAX_ARRAY_LEN: Final = 32
# (field name, bound) for every float after the header, in wire order.
_MASTER_STATE_LIMITS: Final = (
    (("x_m", MAX_POSITION_M),) * 3
    + (("xd_m", MAX_VELOCITY_M_PER_S),) * 3
    + (("xdd_m", MAX_ACCELERATION_M_PER_S2),) * 3
)
_SLAVE_FORCE_LIMITS: Final = (("f_e", MAX_FORCE_N),) * 3


@dataclass(frozen=True, slots=True)
class MasterState:
    """Master -> slave sample, eq. (6): position and Levant estimates of its derivatives.

    ``x_m`` (m), ``xd_m`` (m/s), ``xdd_m`` (m/s^2) are in the master's base frame;
    ``seq`` counts samples from 0; ``t_send_ns`` is the sender's clock at send time;
    ``aux``: the scheme's payload (module docstring), empty for the paper's.
    """

    seq: int
    t_send_ns: int
    x_m: Vec3
    xd_m: Vec3
    xdd_m: Vec3
    aux: tuple[float, ...] = ()


@dataclass(frozen=True, slots=True)
class SlaveForce:
    """Slave -> master sample, eq. (7): the environment force ``f_e`` (N) on the slave.

    ``aux``: the scheme's payload (module docstring), empty for the paper's.
    """

    seq: int
    t_send_ns: int
    f_e: Vec3
    aux: tuple[float, ...] = ()


_HEADS: Final = {
    MasterState: (SCHEMA_VERSION, KIND_MASTER_STATE),
    SlaveForce: (SCHEMA_VERSION, KIND_SLAVE_FORCE),
}
"""The first two items of each message's wire array (the version of a message with no
``aux``)."""


def _fields(msg: MasterState | SlaveForce, head: tuple[int, ...]) -> list:
    """``[*head, seq, t_send_ns, v0, v1, ...]``, one list: the message after ``head``,
    its ``aux`` left out; ``TypeError`` for anything but the two messages.

    Components go through ``float()`` so that ints or numpy scalars become float64.
    """
    if type(msg) is MasterState:
        x, xd, xdd = msg.x_m, msg.xd_m, msg.xdd_m
        return [
            *head,
            msg.seq,
            msg.t_send_ns,
            float(x[0]),
            float(x[1]),
            float(x[2]),
            float(xd[0]),
            float(xd[1]),
            float(xd[2]),
            float(xdd[0]),
            float(xdd[1]),
            float(xdd[2]),
        ]
    if type(msg) is SlaveForce:
        f = msg.f_e
        return [*head, msg.seq, msg.t_send_ns, float(f[0]), float(f[1]), float(f[2])]
    raise TypeError(f"cannot encode {type(msg).__name__}")


def to_row(msg: MasterState | SlaveForce) -> list:
    """The message as one flat row ``[seq, t_send_ns, v0, v1, ..., a0, ...]`` (floats as float).

    The wire array after its two header items, and the slot layout of the split lockstep
    run's shared rings (:func:`from_row` is the inverse). Components go through
    ``float()`` so that ints or numpy scalars become float64.
    """
    row = _fields(msg, ())
    if msg.aux:
        row.extend(float(a) for a in msg.aux)
    return row


def from_row(kind: int, row: list) -> MasterState | SlaveForce:
    """The message of kind ``kind`` from its :func:`to_row` row (trusted: no checks).

    Items past the kind's :data:`ROW_LENGTH` are the ``aux`` payload.
    """
    if kind == KIND_MASTER_STATE:
        return MasterState(
            int(row[0]),
            int(row[1]),
            (row[2], row[3], row[4]),
            (row[5], row[6], row[7]),
            (row[8], row[9], row[10]),
            tuple(row[11:]),
        )
    return SlaveForce(int(row[0]), int(row[1]), (row[2], row[3], row[4]), tuple(row[5:]))


ROW_LENGTH: Final = {
    KIND_MASTER_STATE: _MASTER_STATE_LEN - 2,
    KIND_SLAVE_FORCE: _SLAVE_FORCE_LEN - 2,
}
"""Items in a :func:`to_row` row, per kind."""


def encode(msg: MasterState | SlaveForce) -> bytes:
    """Serialise a message to its compact msgpack array (see the module docstring).

    Raises ``TypeError`` for anything that is not one of the two message types.

    The bytes of ``msgpack.packb([SCHEMA_VERSION, kind, *to_row(msg)])``, from one
    ``Packer`` per thread (``packb`` builds one a call) and one list.
    """
    arr = _fields(msg, _HEADS.get(type(msg), ()))
    aux = msg.aux
    if aux:
        if len(aux) > MAX_AUX:
            raise ValueError(f"aux payload of {len(aux)} floats, at most {MAX_AUX}")
        arr[0] = SCHEMA_VERSION_AUX
        arr.extend(float(a) for a in aux)
    try:
        pack = _packers.pack
    except AttributeError:
        pack = _packers.pack = msgpack.Packer().pack
    return pack(arr)


_packers = threading.local()  # a Packer keeps a buffer: one per thread


def decode_master_state(buf: bytes) -> MasterState:
    """Decode and validate a :class:`MasterState`; raise ``DecodeError`` on any fault."""
    arr = _unpack(buf, KIND_MASTER_STATE, _MASTER_STATE_LEN)
    x0, x1, x2, v0, v1, v2, a0, a1, a2 = arr[4:_MASTER_STATE_LEN]
    # The checks of _check_floats, all at once; it runs on a failure, for the reason.
    if not (
        type(x0) is float
        and type(x1) is float
        and type(x2) is float
        and type(v0) is float
        and type(v1) is float
        and type(v2) is float
        and type(a0) is float
        and type(a1) is float
        and type(a2) is float
        and -MAX_POSITION_M <= x0 <= MAX_POSITION_M
        and -MAX_POSITION_M <= x1 <= MAX_POSITION_M
        and -MAX_POSITION_M <= x2 <= MAX_POSITION_M
        and -MAX_VELOCITY_M_PER_S <= v0 <= MAX_VELOCITY_M_PER_S
        and -MAX_VELOCITY_M_PER_S <= v1 <= MAX_VELOCITY_M_PER_S
        and -MAX_VELOCITY_M_PER_S <= v2 <= MAX_VELOCITY_M_PER_S
        and -MAX_ACCELERATION_M_PER_S2 <= a0 <= MAX_ACCELERATION_M_PER_S2
        and -MAX_ACCELERATION_M_PER_S2 <= a1 <= MAX_ACCELERATION_M_PER_S2
        and -MAX_ACCELERATION_M_PER_S2 <= a2 <= MAX_ACCELERATION_M_PER_S2
    ):
        _check_floats(arr, _MASTER_STATE_LIMITS)
    aux = _aux(arr, _MASTER_STATE_LEN)
    return MasterState(arr[2], arr[3], (x0, x1, x2), (v0, v1, v2), (a0, a1, a2), aux)


def decode_slave_force(buf: bytes) -> SlaveForce:
    """Decode and validate a :class:`SlaveForce`; raise ``DecodeError`` on any fault."""
    arr = _unpack(buf, KIND_SLAVE_FORCE, _SLAVE_FORCE_LEN)
    f0, f1, f2 = arr[4:_SLAVE_FORCE_LEN]
    if not (
        type(f0) is float
        and type(f1) is float
        and type(f2) is float
        and -MAX_FORCE_N <= f0 <= MAX_FORCE_N
        and -MAX_FORCE_N <= f1 <= MAX_FORCE_N
        and -MAX_FORCE_N <= f2 <= MAX_FORCE_N
    ):
        _check_floats(arr, _SLAVE_FORCE_LIMITS)
    return SlaveForce(arr[2], arr[3], (f0, f1, f2), _aux(arr, _SLAVE_FORCE_LEN))


# ------------------------------------------------------------------ start announcement

KIND_START: Final = 99
"""Channel -> stations on the control key: where grid point 0 of the run lies."""


@dataclass(frozen=True, slots=True)
class StartAnnouncement:
    """The grid of a run: its origin, absolute and as the time left when it was sent.

    ``origin_ns`` is on the sender's ``perf_counter_ns``; a station on the same clock
    (same ``clock_id``, :func:`common.runner.host_clock_id`) uses it as is, one on another
    host adds ``remaining_ns`` to its receive time (late by the one-way latency).
    """

    remaining_ns: int
    period_ns: int
    origin_ns: int
    clock_id: str


def encode_start(origin_ns: int, period_ns: int, now_ns: int, clock_id: str) -> bytes:
    """The start announcement of a grid at ``origin_ns``, sent at ``now_ns``."""
    return msgpack.packb(
        [
            SCHEMA_VERSION,
            KIND_START,
            int(origin_ns - now_ns),
            int(period_ns),
            int(origin_ns),
            clock_id,
        ]
    )


_DAY_NS: Final = 86_400 * 10**9


def decode_start(buf: bytes) -> StartAnnouncement | None:
    """A start announcement (also of a grid that began long ago: the answer a station
    joining a running pair gets), or None for anything else on the control key."""
    try:
        arr = msgpack.unpackb(buf, max_array_len=8, max_str_len=64, max_bin_len=0, max_map_len=0)
    except Exception:  # garbage on the control key: ignore it
        return None
    if (
        isinstance(arr, list)
        and len(arr) == 6
        and arr[:2] == [SCHEMA_VERSION, KIND_START]
        and all(type(v) is int for v in arr[2:5])
        and abs(arr[2]) < _DAY_NS  # ahead of a start, or behind a grid running for long
        and arr[3] > 0
        and isinstance(arr[5], str)
    ):
        return StartAnnouncement(arr[2], arr[3], arr[4], arr[5])
    return None


# --------------------------------------------------------------------------- internals


def _unpack(buf: bytes, kind: int, length: int) -> tuple:
    if type(buf) is not bytes:
        # Zenoh hands out ZBytes, tests may hand out anything: accept the buffer types
        # msgpack reads, refuse the rest with a DecodeError rather than a TypeError.
        if not isinstance(buf, bytes | bytearray | memoryview):
            raise DecodeError(f"expected bytes, got {type(buf).__name__}")
    if len(buf) > MAX_MESSAGE_BYTES:
        raise DecodeError(f"message too large: {len(buf)} > {MAX_MESSAGE_BYTES} bytes")
    try:
        arr = msgpack.unpackb(
            buf,
            use_list=False,
            raw=True,
            strict_map_key=True,
            max_str_len=0,
            max_bin_len=0,
            max_ext_len=0,
            max_map_len=0,
            max_array_len=_MAX_ARRAY_LEN,
        )
    except Exception as exc:  # msgpack raises several unrelated types; all mean garbage
        raise DecodeError(f"not valid msgpack: {type(exc).__name__}") from None
    if type(arr) is not tuple:
        raise DecodeError(f"expected an array, got {type(arr).__name__}")
    if len(arr) < 2:
        raise DecodeError(f"array too short: {len(arr)} items")
    version = arr[0]
    if type(version) is not int or version not in (SCHEMA_VERSION, SCHEMA_VERSION_AUX):
        raise DecodeError(
            f"unsupported schema version {_short(version)} "
            f"(expected {SCHEMA_VERSION} or {SCHEMA_VERSION_AUX})"
        )
    if type(arr[1]) is not int or arr[1] != kind:
        raise DecodeError(f"wrong message kind {_short(arr[1])} (expected {kind})")
    if version == SCHEMA_VERSION:
        if len(arr) != length:
            raise DecodeError(f"wrong length: {len(arr)} items (expected {length})")
    elif not length < len(arr) <= length + MAX_AUX:
        raise DecodeError(
            f"wrong length: {len(arr)} items (expected {length + 1} to {length + MAX_AUX})"
        )
    seq = arr[2]
    t_send_ns = arr[3]
    # `type(...) is int` refuses bools, which msgpack decodes as a distinct type.
    if type(seq) is not int or not 0 <= seq < _MAX_INT64:
        raise DecodeError(f"bad seq {_short(seq)}: expected an int in [0, 2**63)")
    if type(t_send_ns) is not int or not 0 <= t_send_ns < _MAX_INT64:
        raise DecodeError(f"bad t_send_ns {_short(t_send_ns)}: expected an int in [0, 2**63)")
    return arr


def _aux(arr: tuple, length: int) -> tuple[float, ...]:
    """The scheme payload after the first ``length`` items, each a float within bounds."""
    if len(arr) == length:
        return ()
    aux = arr[length:]
    for v in aux:
        if type(v) is not float or not -MAX_AUX_VALUE <= v <= MAX_AUX_VALUE:
            raise DecodeError(f"bad aux item {_short(v)}: expected a float in +-{MAX_AUX_VALUE:g}")
    return aux


def _check_floats(arr: tuple, limits: tuple[tuple[str, float], ...]) -> None:
    # One loop over the payload; a chained comparison rejects NaN and +-Inf as well as
    # out-of-range values, and `type(v) is float` refuses ints, bools and containers.
    i = _HEADER_LEN
    for name, limit in limits:
        v = arr[i]
        if type(v) is not float or not -limit <= v <= limit:
            raise DecodeError(f"bad {name} component {_short(v)}: expected a float in +-{limit:g}")
        i += 1


def _short(value: object) -> str:
    # Reasons end up in logs and counters: keep them short whatever the junk was.
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."
