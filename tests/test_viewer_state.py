"""Reading the web viewer's state (tests.tools.browser.viewer_state), without a browser.

The browser test reads the real thing from Chromium; here the decoder is checked on
messages built field by field, in the shape rerun 0.41's ``ViewerState`` has: what the
tests and the benchmark conclude (the layout shown, how far the data reaches) must not
come from a misread field.
"""

from __future__ import annotations

import struct

import pytest

from tests.tools.browser import viewer_state


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        byte, n = n & 0x7F, n >> 7
        out.append(byte | (0x80 if n else 0))
        if not n:
            return bytes(out)


def _field(number: int, value: int | bytes) -> bytes:
    if isinstance(value, int):
        return _varint(number << 3) + _varint(value)
    return _varint(number << 3 | 2) + _varint(len(value)) + value


def _timeline(name: str, end_ns: int | None, current_ns: int) -> bytes:
    body = _field(1, _field(1, name.encode())) + _field(2, 2)
    if end_ns is not None:
        body += _field(3, _field(2, end_ns))  # the range: 1 its start, 2 its end
    return body + _field(4, _field(1, current_ns))  # the cursor: not the data's end


def _view(title: str, kind: str = "TimeSeries") -> bytes:
    return _field(5, _field(1, b"id") + _field(2, kind.encode()) + _field(3, title.encode()))


def _state(timelines: list[bytes], views: list[bytes]) -> bytes:
    active = _field(1, b"Recording:teleop:x") + b"".join(_field(2, t) for t in timelines)
    return (
        _field(1, b"about:recording?app_id=teleop")
        + _field(3, active)
        + _field(4, b"rerun+http://127.0.0.1:0")
        + b"".join(views)
        + _field(6, b"0.41.0")
        + b"\x4d"
        + struct.pack("<f", 1.0)
    )


def test_the_views_and_the_end_of_the_sim_time_range_are_read() -> None:
    state = _state(
        [
            _timeline("log_time", 1_797_318_736_360_106_826, 0),
            _timeline("sim_time", 12_345_000_000, 3_000_000_000),
        ],
        [_view("forces (N)"), _view("arm", "3D")],
    )
    views, newest = viewer_state(state)
    assert views == ["forces (N)", "arm"]
    assert newest == pytest.approx(12.345)  # the range's end, not log_time, not the cursor


def test_a_viewer_without_a_recording_holds_nothing() -> None:
    welcome = _field(1, b"rerun://_examples.rerun.io:443/catalog") + _field(6, b"0.41.0")
    assert viewer_state(welcome) == ([], None)
    # a recording with a sim_time timeline but no range yet: no data either
    assert viewer_state(_state([_timeline("sim_time", None, 0)], [])) == ([], None)


def test_a_state_the_decoder_does_not_know_is_refused_not_misread() -> None:
    with pytest.raises(ValueError, match="wire type"):
        viewer_state(b"\x0b")  # field 1, wire type 3 (a group): not in ViewerState
    with pytest.raises(ValueError, match="truncated"):
        viewer_state(_field(5, _field(3, b"a title"))[:-2])
