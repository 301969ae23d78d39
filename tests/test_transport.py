"""Zenoh helpers over real sessions on loopback TCP, in one process and across two."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path

import msgpack
import pytest
import zenoh

from common.errors import ConfigError, DecodeError
from common.messages import MasterState, decode_master_state, encode
from common.transport import (
    LatestSubscriber,
    control_publisher,
    free_tcp_endpoint,
    key,
    session_config,
    wait_for_matching,
)
from deploy import topology

REPO_ROOT = Path(__file__).resolve().parents[1]
TIMEOUT_S = 10.0

MASTER_STATE, SLAVE_FORCE, SLAVE_MASTER_STATE, MASTER_SLAVE_FORCE = (
    topology.load().keys[n]
    for n in ("master_state", "slave_force", "slave_master_state", "master_slave_force")
)


def _poll(fn, timeout_s: float = TIMEOUT_S, poll_s: float = 0.002):
    """Call ``fn`` until it returns something truthy; the value, or None on timeout."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = fn()
        if value:
            return value
        time.sleep(poll_s)
    return None


@pytest.fixture
def pair() -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    """Two peer sessions joined by one explicit loopback TCP link."""
    endpoint = free_tcp_endpoint()
    with zenoh.open(session_config(None, [endpoint], [])) as listener:
        with zenoh.open(session_config(None, [], [endpoint])) as dialer:
            yield listener, dialer


# --------------------------------------------------------------------------- config, keys


def test_session_config_overrides_apply() -> None:
    cfg = session_config(None, ["tcp/127.0.0.1:7001"], ["tcp/127.0.0.1:7002"], mode="client")
    assert json.loads(cfg.get_json("mode")) == "client"
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7001"]
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7002"]
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False


def test_the_control_send_queue_holds_16_samples_not_zenohs_2() -> None:
    """Zenoh's default queue (2 batches) drops a relayed sample whenever its I/O thread is
    kept off the CPU for about 2 ms; every session of the project queues 16, the most
    Zenoh takes: a larger value opens a session but panics as a link is set up, so the
    check is a real link carrying a sample."""
    cfg = session_config(None, [], [])
    assert json.loads(cfg.get_json("transport/link/tx/queue/size"))["real_time"] == 16
    endpoint = free_tcp_endpoint()
    with (
        zenoh.open(session_config(None, [endpoint], [])) as a,
        zenoh.open(session_config(None, [], [endpoint])) as b,
        LatestSubscriber(a, "teleop/q/x", depth=4) as sub,
    ):
        pub = control_publisher(b, "teleop/q/x")
        assert wait_for_matching(pub, 20.0)
        deadline = time.monotonic() + 20.0
        got = None
        while got is None and time.monotonic() < deadline:
            pub.put(b"sample")
            time.sleep(0.01)
            got = sub.try_take()
        assert got == b"sample"


def test_session_config_file_then_overrides(tmp_path: Path) -> None:
    path = tmp_path / "zenoh.json5"
    path.write_text(
        "{ mode: 'router', listen: { endpoints: ['tcp/127.0.0.1:7100'] },"
        "  connect: { endpoints: ['tcp/127.0.0.1:7101'] },"
        "  scouting: { multicast: { enabled: true } } }"
    )
    kept = session_config(str(path), [], [], mode=None, multicast_scouting=None)
    assert json.loads(kept.get_json("mode")) == "router"
    assert json.loads(kept.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7100"]
    assert json.loads(kept.get_json("scouting/multicast/enabled")) is True
    over = session_config(str(path), ["tcp/127.0.0.1:7200"], [])
    assert json.loads(over.get_json("mode")) == "peer"
    assert json.loads(over.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7200"]
    assert json.loads(over.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7101"]
    assert json.loads(over.get_json("scouting/multicast/enabled")) is False


def test_session_config_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as info:
        session_config(str(tmp_path / "missing.json5"), [], [])
    assert info.value.key == "<file>"
    with pytest.raises(ConfigError) as info:
        session_config(None, ["not-an-endpoint"], [])
    assert info.value.key == "listen/endpoints"
    with pytest.raises(ConfigError) as info:
        session_config(None, [], [], mode="broker")
    assert info.value.key == "mode"


def test_keys() -> None:
    assert key("lab-1", MASTER_STATE) == "teleop/lab-1/master/state"
    assert key("a_B", SLAVE_MASTER_STATE) == "teleop/a_B/slave/master_state"
    assert key("x", SLAVE_FORCE) == "teleop/x/slave/force"
    assert key("x", MASTER_SLAVE_FORCE) == "teleop/x/master/slave_force"
    assert len({MASTER_STATE, SLAVE_MASTER_STATE, SLAVE_FORCE, MASTER_SLAVE_FORCE}) == 4
    for bad_id in ["", "a/b", "a b", "*", "**", "a$", "é"]:
        with pytest.raises(ConfigError):
            key(bad_id, MASTER_STATE)
    for bad_name in ["", "/x", "x/", "a//b", "a/*"]:
        with pytest.raises(ConfigError):
            key("ok", bad_name)


# --------------------------------------------------------------------------- one process


def test_control_publisher_qos(pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    _, dialer = pair
    pub = control_publisher(dialer, key("qos", MASTER_STATE))
    assert pub.congestion_control == zenoh.CongestionControl.DROP
    assert pub.priority == zenoh.Priority.REAL_TIME
    pub.undeclare()


def test_express_flag_reaches_subscriber(pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    listener, dialer = pair
    k = key("qos", SLAVE_FORCE)
    sub = listener.declare_subscriber(k, zenoh.handlers.RingChannel(1))
    pub = control_publisher(dialer, k)
    assert wait_for_matching(pub, TIMEOUT_S)
    sample = _poll(lambda: (pub.put(b"x"), sub.try_recv())[1])
    assert sample is not None
    assert sample.express is True
    assert sample.priority == zenoh.Priority.REAL_TIME


def test_latest_subscriber_keeps_newest_only(pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    listener, dialer = pair
    k = key("newest", SLAVE_MASTER_STATE)
    with LatestSubscriber(listener, k) as sub:
        assert sub.try_take() is None  # nothing yet, and it returns at once
        pub = control_publisher(dialer, k)
        assert wait_for_matching(pub, TIMEOUT_S)
        # Far more samples than any FIFO would hold while nobody takes them: if Zenoh's
        # thread blocked on a full handler, the last sample would never arrive.
        n = 3000
        zero = (0.0, 0.0, 0.0)
        for seq in range(n):
            pub.put(encode(MasterState(seq, seq, zero, zero, zero)))

        def newest() -> MasterState | None:
            buf = sub.try_take()
            return None if buf is None else decode_master_state(buf)

        # The control publisher drops under congestion, by design, so any one sample may
        # be lost: keep sending newer ones until one arrives (none would if Zenoh's
        # thread were blocked), newest first.
        last = None
        seq = n
        deadline = time.monotonic() + TIMEOUT_S
        while time.monotonic() < deadline and (last is None or last.seq < n):
            got = newest()
            last = got or last
            if last is None or last.seq < n:
                pub.put(encode(MasterState(seq, seq, zero, zero, zero)))
                seq += 1
            time.sleep(0.005)
        assert last is not None and last.seq >= n
        again = newest()  # a newer one may still have been on its way
        assert again is None or again.seq > last.seq  # taken once, not again
        assert 1 <= sub.received < n  # the ring overwrote most of them
    assert sub.try_take() is None  # closed


def test_deep_subscriber_keeps_the_last_samples_in_order(
    pair: tuple[zenoh.Session, zenoh.Session],
) -> None:
    """A station drains a RingChannel(depth) each cycle: what arrived since reaches it,
    oldest first; past the depth the oldest are dropped, never the newest.
    """
    listener, dialer = pair
    k = key("deep", SLAVE_MASTER_STATE)
    zero = (0.0, 0.0, 0.0)
    with LatestSubscriber(listener, k, depth=8) as sub:
        pub = control_publisher(dialer, k)
        assert wait_for_matching(pub, TIMEOUT_S)
        with LatestSubscriber(listener, k, depth=64) as reference:
            assert wait_for_matching(pub, TIMEOUT_S)
            for seq in range(20):
                pub.put(encode(MasterState(seq, seq, zero, zero, zero)))
            # The control publisher may drop under congestion, so what arrived is what
            # a 64-deep subscriber of the same session got (the session hands each
            # sample to both): taken until the last one, or until 2 s bring nothing new.
            delivered: list[int] = []
            quiet_until = time.monotonic() + 2.0
            deadline = time.monotonic() + TIMEOUT_S
            while (not delivered or delivered[-1] < 19) and time.monotonic() < min(
                quiet_until, deadline
            ):
                buf = reference.try_take()
                if buf is None:
                    time.sleep(0.005)
                    continue
                delivered.append(decode_master_state(buf).seq)
                quiet_until = time.monotonic() + 2.0
            assert delivered, "nothing arrived"
            time.sleep(0.1)  # the deep ring got each sample microseconds after the reference
        seqs: list[int] = []
        buf = sub.try_take()
        while buf is not None:
            seqs.append(decode_master_state(buf).seq)
            buf = sub.try_take()
        assert seqs == delivered[-8:]  # the newest 8 of what arrived, oldest first


def test_start_announcement_shares_the_origin_exactly_on_one_host() -> None:
    import dataclasses

    from common.messages import StartAnnouncement, decode_start, encode_start
    from common.runner import host_clock_id, start_origin_ns

    buf = encode_start(
        origin_ns=5_000_000, period_ns=1_000_000, now_ns=1_000_000, clock_id=host_clock_id()
    )
    got = decode_start(buf)
    assert got == StartAnnouncement(4_000_000, 1_000_000, 5_000_000, host_clock_id())
    # Same clock: the absolute origin, whenever the announcement was read.
    assert host_clock_id() and start_origin_ns(got, received_ns=3_000_000) == 5_000_000
    # Another host's clock: the time remaining at sending, from receipt.
    other = dataclasses.replace(got, clock_id="another-host")
    assert start_origin_ns(other, received_ns=3_000_000) == 7_000_000
    for bad in (b"garbage", msgpack.packb([1, 99, 1, 1, 1]), msgpack.packb([1, 99, 1, 0, 1, ""])):
        assert decode_start(bad) is None


def test_two_peers_both_directions(pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    listener, dialer = pair
    k_out, k_in = key("duplex", MASTER_STATE), key("duplex", MASTER_SLAVE_FORCE)
    with (
        LatestSubscriber(dialer, k_out) as at_dialer,
        LatestSubscriber(listener, k_in) as at_listener,
    ):
        pub_a = control_publisher(listener, k_out)
        pub_b = control_publisher(dialer, k_in)
        assert wait_for_matching(pub_a, TIMEOUT_S) and wait_for_matching(pub_b, TIMEOUT_S)
        assert _poll(lambda: (pub_a.put(b"a"), at_dialer.try_take())[1]) == b"a"
        assert _poll(lambda: (pub_b.put(b"b"), at_listener.try_take())[1]) == b"b"


# --------------------------------------------------------------------------- two processes

_PUBLISHER = textwrap.dedent(
    """
    import os, sys, time
    import zenoh
    from common.messages import MasterState, encode
    from common.transport import control_publisher, session_config, wait_for_matching

    endpoint, key_expr, n, stop = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4]
    with zenoh.open(session_config(None, [], [endpoint])) as session:
        pub = control_publisher(session, key_expr)
        if not wait_for_matching(pub, 30.0):
            sys.exit(3)
        period_ns = 1_000_000
        next_ns = time.perf_counter_ns()
        end = time.monotonic() + 120.0  # never outlives a test that forgot it
        seq = 0
        # n samples, then newer ones until told to stop: the control publisher drops under
        # congestion, by design, so any one sample (the n-th too) may be lost.
        while (seq < n or not os.path.exists(stop)) and time.monotonic() < end:
            x = (0.001 * seq % 1.0, 0.0, 0.1)
            zero = (0.0, 0.0, 0.0)
            pub.put(encode(MasterState(seq, time.perf_counter_ns(), x, zero, zero)))
            seq += 1
            next_ns += period_ns
            time.sleep(max(0.0, (next_ns - time.perf_counter_ns()) / 1e9))
    """
)


def test_across_two_processes(tmp_path: Path) -> None:
    script = tmp_path / "publisher.py"
    script.write_text(_PUBLISHER)
    endpoint = free_tcp_endpoint()
    k = key("proc", SLAVE_MASTER_STATE)
    n = 1000
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT))
    with (
        zenoh.open(session_config(None, [endpoint], [])) as session,
        LatestSubscriber(session, k) as sub,
    ):
        proc = subprocess.Popen(
            [sys.executable, str(script), endpoint, k, str(n), str(tmp_path / "stop")],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
        )
        seqs: list[int] = []
        bad = 0
        try:
            deadline = time.monotonic() + 3 * TIMEOUT_S
            while time.monotonic() < deadline and (not seqs or seqs[-1] < n - 1):
                buf = sub.try_take()
                if buf is None:
                    time.sleep(0.0005)
                    continue
                try:
                    seqs.append(decode_master_state(buf).seq)
                except DecodeError:
                    bad += 1
            (tmp_path / "stop").touch()
            _, stderr = proc.communicate(timeout=TIMEOUT_S)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        assert proc.returncode == 0, stderr.decode(errors="replace")[-2000:]
    assert bad == 0
    assert seqs and seqs[-1] >= n - 1  # the stream reached its end
    assert seqs == sorted(set(seqs))  # one publisher, one TCP link: never out of order
    # How many the newest-only ring passed on depends on the scheduler (not asserted).
    assert sub.received == len(seqs)
