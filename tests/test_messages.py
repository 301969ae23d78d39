"""Message codec: round trips, every rejection class, and a seeded fuzz."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest

from common.errors import DecodeError
from common.messages import (
    KIND_MASTER_STATE,
    KIND_SLAVE_FORCE,
    MAX_AUX,
    MAX_AUX_VALUE,
    SCHEMA_VERSION,
    SCHEMA_VERSION_AUX,
    MasterState,
    SlaveForce,
    decode_master_state,
    decode_slave_force,
    encode,
)

# Physical bounds the decoder must enforce, restated from the brief, not imported, so a
# silently loosened limit in the module fails here.
POS_M, VEL_M_S, ACC_M_S2, FORCE_N = 10.0, 100.0, 1e5, 1e4


def _master(rng: np.random.Generator, seq: int = 0) -> MasterState:
    def vec(limit: float) -> tuple[float, float, float]:
        return tuple(float(v) for v in rng.uniform(-limit, limit, 3))  # type: ignore[return-value]

    return MasterState(
        seq=seq,
        t_send_ns=int(rng.integers(0, 2**62)),
        x_m=vec(POS_M),
        xd_m=vec(VEL_M_S),
        xdd_m=vec(ACC_M_S2),
    )


def _force(rng: np.random.Generator, seq: int = 0) -> SlaveForce:
    f = tuple(float(v) for v in rng.uniform(-FORCE_N, FORCE_N, 3))
    t_send_ns = int(rng.integers(0, 2**62))
    return SlaveForce(seq=seq, t_send_ns=t_send_ns, f_e=f)  # type: ignore[arg-type]


def _raw(kind: int, seq: int, t: int, floats: list, changes: dict) -> list:
    """A valid wire array, by hand, with the items named in ``changes`` replaced."""
    items = {"version": SCHEMA_VERSION, "kind": kind, "seq": seq, "t": t, "floats": floats}
    items.update(changes)
    return [items["version"], items["kind"], items["seq"], items["t"], *items["floats"]]


def _raw_master(**changes: object) -> list:
    """A valid master-state wire array, by hand, with some items replaced."""
    floats = [0.1, 0.2, 0.3, 1.0, -1.0, 0.5, 10.0, -20.0, 30.0]
    return _raw(KIND_MASTER_STATE, 7, 1_000_000, floats, changes)


def _raw_force(**changes: object) -> list:
    return _raw(KIND_SLAVE_FORCE, 3, 5, [1.0, -2.0, 3.5], changes)


def _pack(arr: object) -> bytes:
    return msgpack.packb(arr)


# --------------------------------------------------------------------------- round trip


def test_round_trip_master_state_random() -> None:
    rng = np.random.default_rng(1)
    for seq in range(500):
        msg = _master(rng, seq)
        assert decode_master_state(encode(msg)) == msg


def test_round_trip_slave_force_random() -> None:
    rng = np.random.default_rng(2)
    for seq in range(500):
        msg = _force(rng, seq)
        assert decode_slave_force(encode(msg)) == msg


def test_round_trip_extremes_and_numpy_inputs() -> None:
    big = MasterState(
        2**63 - 1,
        2**63 - 1,
        (POS_M, -POS_M, 0.0),
        (VEL_M_S, 0.0, -VEL_M_S),
        (ACC_M_S2, -ACC_M_S2, 5e-324),
    )
    assert decode_master_state(encode(big)) == big
    # numpy scalars and ints in the vectors travel as float64
    msg = SlaveForce(0, 0, (np.float64(1.5), np.float32(-2.0), 3))  # type: ignore[arg-type]
    out = decode_slave_force(encode(msg))
    assert out.f_e == (1.5, -2.0, 3.0)
    assert all(type(v) is float for v in out.f_e)


def test_encoding_is_compact_and_tagged() -> None:
    buf = encode(MasterState(1, 2, (0.0,) * 3, (0.0,) * 3, (0.0,) * 3))  # type: ignore[arg-type]
    arr = msgpack.unpackb(buf)
    assert arr[:4] == [SCHEMA_VERSION, KIND_MASTER_STATE, 1, 2]
    assert len(buf) < 128
    arr = msgpack.unpackb(encode(SlaveForce(4, 5, (0.0, 0.0, 0.0))))
    assert arr[:4] == [SCHEMA_VERSION, KIND_SLAVE_FORCE, 4, 5]


def test_encode_rejects_other_types() -> None:
    with pytest.raises(TypeError):
        encode((1, 2, 3))  # type: ignore[arg-type]


def test_hand_built_arrays_decode() -> None:
    msg = decode_master_state(_pack(_raw_master()))
    assert msg.seq == 7 and msg.x_m == (0.1, 0.2, 0.3) and msg.xdd_m == (10.0, -20.0, 30.0)
    force = decode_slave_force(_pack(_raw_force()))
    assert force.f_e == (1.0, -2.0, 3.5)


# --------------------------------------------------------------------------- rejections


def _rejects(buf: object, decoder=decode_master_state, *words: str) -> DecodeError:
    with pytest.raises(DecodeError) as info:
        decoder(buf)
    reason = info.value.reason
    assert isinstance(reason, str) and 0 < len(reason) < 200
    for word in words:
        assert word in reason, reason
    return info.value


@pytest.mark.parametrize("version", [0, 3, 255, -1, 2**64 - 1, True, 1.0, None, [1]])
def test_rejects_wrong_version(version: object) -> None:
    _rejects(_pack(_raw_master(version=version)), decode_master_state, "version")
    _rejects(_pack(_raw_force(version=version)), decode_slave_force, "version")


def test_scheme_payload_round_trips_and_is_checked() -> None:
    """A scheme's ``aux`` travels as version 2; the paper's messages stay version 1."""
    m = MasterState(4, 9, (0.1, 0.2, 0.3), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (1.5, -2.0))
    f = SlaveForce(4, 9, (1.0, 2.0, 3.0), tuple(float(i) for i in range(MAX_AUX)))
    assert decode_master_state(encode(m)) == m and decode_slave_force(encode(f)) == f
    assert msgpack.unpackb(encode(m))[0] == SCHEMA_VERSION_AUX
    assert msgpack.unpackb(encode(MasterState(4, 9, m.x_m, m.xd_m, m.xdd_m)))[0] == SCHEMA_VERSION
    with pytest.raises(ValueError):
        encode(SlaveForce(4, 9, (1.0, 2.0, 3.0), (0.0,) * (MAX_AUX + 1)))
    # version 2 with no payload, a payload too long, or a bad payload item: refused
    _rejects(_pack(_raw_force(version=SCHEMA_VERSION_AUX)), decode_slave_force, "length")
    too_long = _raw_force(version=SCHEMA_VERSION_AUX, floats=[1.0] * (3 + MAX_AUX + 1))
    _rejects(_pack(too_long), decode_slave_force, "length")
    for bad in (float("nan"), float("inf"), 2 * MAX_AUX_VALUE, 1, True):
        arr = _raw_master(version=SCHEMA_VERSION_AUX)
        _rejects(_pack([*arr, 0.5, bad]), decode_master_state, "aux")
    # version 1 with extra items is refused as before
    _rejects(_pack([*_raw_master(), 0.5]), decode_master_state, "length")


def test_rejects_binary_version() -> None:
    # bin and str are refused by the unpacker's limits before the version is read
    _rejects(_pack(_raw_master(version=b"1")), decode_master_state)
    _rejects(_pack(_raw_master(version="1")), decode_master_state)


def test_rejects_wrong_kind() -> None:
    _rejects(encode(SlaveForce(0, 0, (0.0, 0.0, 0.0))), decode_master_state, "kind")
    zero = (0.0, 0.0, 0.0)
    _rejects(encode(MasterState(0, 0, zero, zero, zero)), decode_slave_force, "kind")
    _rejects(_pack(_raw_master(kind=99)), decode_master_state, "kind")
    _rejects(_pack(_raw_master(kind=True)), decode_master_state, "kind")


@pytest.mark.parametrize("n_floats", [0, 2, 8, 10, 20])
def test_rejects_wrong_length(n_floats: int) -> None:
    _rejects(_pack(_raw_master(floats=[0.0] * n_floats)), decode_master_state, "length")


def test_rejects_wrong_force_length() -> None:
    _rejects(_pack(_raw_force(floats=[0.0] * 4)), decode_slave_force, "length")
    _rejects(_pack(_raw_force(floats=[0.0] * 2)), decode_slave_force, "length")


@pytest.mark.parametrize("field", ["seq", "t"])
@pytest.mark.parametrize(
    "value", [-1, 2**63, 2**64 - 1, -(2**63), True, False, 1.0, b"x", None, [1]]
)
def test_rejects_bad_header_ints(field: str, value: object) -> None:
    _rejects(_pack(_raw_master(**{field: value})), decode_master_state)
    _rejects(_pack(_raw_force(**{field: value})), decode_slave_force)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_rejects_non_finite_everywhere(bad: float) -> None:
    for i in range(9):
        floats = [0.0] * 9
        floats[i] = bad
        _rejects(_pack(_raw_master(floats=floats)), decode_master_state)
    for i in range(3):
        floats = [0.0] * 3
        floats[i] = bad
        _rejects(_pack(_raw_force(floats=floats)), decode_slave_force)


@pytest.mark.parametrize(
    ("index", "limit", "name"),
    [(0, POS_M, "x_m"), (4, VEL_M_S, "xd_m"), (8, ACC_M_S2, "xdd_m")],
)
def test_rejects_absurd_master_values(index: int, limit: float, name: str) -> None:
    for sign in (1.0, -1.0):
        floats = [0.0] * 9
        floats[index] = sign * limit
        decode_master_state(_pack(_raw_master(floats=floats)))  # the bound itself is fine
        floats[index] = sign * limit * 1.001
        _rejects(_pack(_raw_master(floats=floats)), decode_master_state, name)


def test_rejects_absurd_force() -> None:
    _rejects(_pack(_raw_force(floats=[0.0, FORCE_N * 1.001, 0.0])), decode_slave_force, "f_e")
    _rejects(_pack(_raw_force(floats=[-1e300, 0.0, 0.0])), decode_slave_force, "f_e")


@pytest.mark.parametrize("junk", [1, True, None, b"ab", "ab", [1.0], {"a": 1.0}, 2**64 - 1])
def test_rejects_wrong_float_types(junk: object) -> None:
    for i in (0, 5, 8):
        floats: list = [0.0] * 9
        floats[i] = junk
        _rejects(_pack(_raw_master(floats=floats)), decode_master_state)


@pytest.mark.parametrize(
    "buf",
    [
        b"",
        b"\xc1",  # never used in msgpack
        b"\x93\x01",  # array of 3 with only one item
        b"\xdd\xff\xff\xff\xff",  # array32 claiming 4 billion items
        b"\xdf\x00\x00\x00\x01",  # map32
        b"\xc6\xff\xff\xff\xff",  # bin32 claiming 4 GiB
        b"\x91" * 200 + b"\x01",  # nested arrays
        b"\x01",  # a bare int
        b"\xcb" + b"\x00" * 8,  # a bare float
        msgpack.packb({"version": 1, "kind": 1}),
        msgpack.packb("hello"),
        msgpack.packb(b"\x00" * 50),
        msgpack.packb(msgpack.ExtType(5, b"abc")),
        msgpack.packb([1]),
        msgpack.packb([]),
        msgpack.packb([[1, 1, 7, 1] + [0.0] * 9]),
        msgpack.packb(_raw_master()) + b"\x00",  # trailing bytes
        b"\x00" * 257,
        msgpack.packb(_raw_master(floats=[0.0] * 9 + [[0.0] * 15] * 15)),  # > 256 bytes
    ],
)
def test_rejects_garbage(buf: bytes) -> None:
    _rejects(buf, decode_master_state)
    _rejects(buf, decode_slave_force)


@pytest.mark.parametrize("buf", [None, "abc", 12, 1.5, ["x"], object()])
def test_rejects_non_bytes(buf: object) -> None:
    _rejects(buf, decode_master_state)
    _rejects(buf, decode_slave_force)


def test_accepts_bytearray_and_memoryview() -> None:
    buf = encode(SlaveForce(1, 2, (1.0, 2.0, 3.0)))
    assert decode_slave_force(bytearray(buf)) == decode_slave_force(memoryview(buf))


def test_rejects_every_truncation() -> None:
    rng = np.random.default_rng(3)
    cases = ((encode(_master(rng)), decode_master_state), (encode(_force(rng)), decode_slave_force))
    for buf, decoder in cases:
        for n in range(len(buf)):
            _rejects(buf[:n], decoder)


# --------------------------------------------------------------------------- fuzz


def _fuzz_one(buf: bytes) -> int:
    """Decode with both decoders; return how many accepted. Anything but DecodeError fails."""
    accepted = 0
    for decoder in (decode_master_state, decode_slave_force):
        try:
            msg = decoder(buf)
        except DecodeError:
            continue
        accepted += 1
        # Whatever got through must satisfy the contract.
        assert type(msg.seq) is int and 0 <= msg.seq < 2**63
        assert type(msg.t_send_ns) is int and 0 <= msg.t_send_ns < 2**63
        vectors = (msg.f_e,) if isinstance(msg, SlaveForce) else (msg.x_m, msg.xd_m, msg.xdd_m)
        for vec in vectors:
            assert len(vec) == 3 and all(type(v) is float and math.isfinite(v) for v in vec)
    return accepted


def test_fuzz_random_bytes_only_raise_decode_error() -> None:
    rng = np.random.default_rng(1234)
    for _ in range(3000):
        n = int(rng.integers(0, 300))
        _fuzz_one(rng.integers(0, 256, n, dtype=np.uint8).tobytes())


def test_fuzz_mutated_messages_only_raise_decode_error() -> None:
    rng = np.random.default_rng(4321)
    accepted = 0
    for i in range(4000):
        base = bytearray(encode(_master(rng, i) if i % 2 else _force(rng, i)))
        for _ in range(int(rng.integers(1, 4))):
            op = int(rng.integers(0, 4))
            pos = int(rng.integers(0, len(base)))
            if op == 0:  # flip a byte
                base[pos] = int(rng.integers(0, 256))
            elif op == 1:  # flip a bit
                base[pos] ^= 1 << int(rng.integers(0, 8))
            elif op == 2 and len(base) > 1:  # delete
                del base[pos]
            else:  # insert
                base.insert(pos, int(rng.integers(0, 256)))
        accepted += _fuzz_one(bytes(base))
    # Bit flips in a float's low mantissa keep the message valid: some must get through,
    # or the fuzz is only exercising the first check.
    assert accepted > 0
