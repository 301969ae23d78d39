"""One-way latency over Zenoh, plain TCP against mutual TLS with the project's keys.

Two processes on loopback: this one puts a ping every millisecond with the project's
control QoS, the echo process (``--echo``) puts it back; one-way latency is half the
round trip. The same run for ``tcp/`` and for ``tls/`` with keys from
``teleop keys init`` and the access rules of the channel and a station. Prints p50 and
p99 for both and the difference; asserts nothing.

    .venv/bin/python benchmarks/mtls_latency.py [--n 3000]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from common.transport import control_publisher, free_tcp_endpoint, session_config  # noqa: E402
from deploy.security import keys  # noqa: E402

PING, PONG = "teleop/bench/master/state", "teleop/bench/master/slave_force"


def _config(endpoint: str, key_dir: str | None, role: str, listen: bool):
    overrides = keys.zenoh_overrides(Path(key_dir), role) if key_dir else None
    where = ([endpoint], []) if listen else ([], [endpoint])
    return session_config(None, *where, overrides=overrides)


def echo(endpoint: str, key_dir: str | None) -> None:
    """The far end: every ping straight back (as the channel, which listens)."""
    import zenoh

    with zenoh.open(_config(endpoint, key_dir, "channel", listen=True)) as session:
        pub = control_publisher(session, PONG)
        session.declare_subscriber(PING, lambda s: pub.put(s.payload.to_bytes()))
        print("ready", flush=True)
        sys.stdin.read()  # until the parent closes it


def measure(endpoint: str, key_dir: str | None, n: int) -> np.ndarray:
    """One-way latencies (us) of ``n`` pings, half their round trips."""
    import zenoh

    child = subprocess.Popen(
        [sys.executable, __file__, "--echo", endpoint, key_dir or ""],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert child.stdout.readline().strip() == "ready"
        rtt: list[int] = []
        sent: dict[bytes, int] = {}
        with zenoh.open(_config(endpoint, key_dir, "master", listen=False)) as session:

            def back(sample) -> None:
                t0 = sent.pop(sample.payload.to_bytes(), None)
                if t0 is not None:
                    rtt.append(time.perf_counter_ns() - t0)

            session.declare_subscriber(PONG, back)
            pub = control_publisher(session, PING)
            deadline = time.monotonic() + 10
            while not pub.matching_status.matching and time.monotonic() < deadline:
                time.sleep(0.01)
            for i in range(n + 200):
                payload = i.to_bytes(8, "little")
                sent[payload] = time.perf_counter_ns()
                pub.put(payload)
                time.sleep(0.001)
            time.sleep(0.2)
    finally:
        child.stdin.close()
        child.wait(10)
    return np.array(rtt[200:]) / 2e3  # the first 200 warm the links up


def main() -> int:
    """Both transports, then the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=3000)
    parser.add_argument("--echo", nargs=2, metavar=("ENDPOINT", "KEYS"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.echo:
        echo(args.echo[0], args.echo[1] or None)
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        key_dir = str(keys.init(Path(tmp) / "keys"))
        plain = measure(free_tcp_endpoint(), None, args.n)
        port = free_tcp_endpoint().rsplit(":", 1)[1]
        secure = measure(f"tls/localhost:{port}", key_dir, args.n)
    print(f"one-way latency over loopback, {args.n} pings at 1 kHz (us)")
    print(f"{'':10} {'p50':>8} {'p99':>8} {'samples':>8}")
    for name, d in (("tcp", plain), ("mTLS", secure)):
        print(f"{name:10} {np.percentile(d, 50):8.1f} {np.percentile(d, 99):8.1f} {d.size:8d}")
    print(
        f"mTLS - tcp: p50 {np.percentile(secure, 50) - np.percentile(plain, 50):+.1f} us, "
        f"p99 {np.percentile(secure, 99) - np.percentile(plain, 99):+.1f} us"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
