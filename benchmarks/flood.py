"""A flood from an authorised peer: what it does to the real samples' delay.

The pair runs over mutual TLS (keys made here); after a second, a second session with
the slave's certificate puts valid-looking slave samples on the slave's key as fast as
it can for ``--flood-s``. Prints, per direction, the channel's added delay p50/p99/max
over the flood window and outside it, and what the channel admitted, cut and relayed.
Measures; asserts nothing.

    .venv/bin/python benchmarks/flood.py [--duration 8] [--flood-s 3] [--flooder-fifo 30]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from _bench import add_fifo_option  # the project on sys.path
from common.messages import SlaveForce, encode  # noqa: E402
from common.transport import control_publisher, key, session_config  # noqa: E402
from deploy import topology  # noqa: E402
from deploy.realtime import launch, terminate  # noqa: E402
from deploy.run.tables import read_table  # noqa: E402
from deploy.security import keys  # noqa: E402

FLOOD_SEQ0 = 1 << 40
"""The flood's first seq: far from the real slave's, so the two can be told apart in the
channel's log (a seq jump the channel first counts as suspicious, then adopts)."""


def flood(
    endpoint: str, key_dir: Path, teleop_id: str, seconds: float, fifo: int
) -> tuple[float, float, int]:
    """Put slave samples as fast as possible; (start, end) on the monotonic clock, count.

    A flooder with ``fifo`` > 0 asks for SCHED_FIFO (below the pair's I/O threads at the
    default priorities): it floods about as hard as a peer on another host could, and
    starves the machine's best-effort work (the kernel's own softirq threads included).
    """
    import zenoh

    from deploy.run.realtime_os import acquire_realtime

    cfg = session_config(None, [], [endpoint], overrides=keys.zenoh_overrides(key_dir, "slave"))
    with zenoh.open(cfg) as session:
        pub = control_publisher(session, key(teleop_id, topology.load().keys["slave_force"]))
        if fifo:
            acquire_realtime(fifo, None)
        t0, n = time.monotonic(), 0
        while time.monotonic() < t0 + seconds:
            n += 1
            pub.put(encode(SlaveForce(FLOOD_SEQ0 + n, 0, (0.0, 0.0, -1.0))))
        return t0, time.monotonic(), n


def main() -> int:
    """Run the pair, flood it, print the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=8.0)
    parser.add_argument("--flood-s", type=float, default=3.0)
    add_fifo_option(parser, "--flooder-fifo", 0, "the flooder (0: a normal process)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        work, key_dir = Path(tmp) / "run", keys.init(Path(tmp) / "keys")
        endpoint = "tls/localhost:" + session_port()
        procs = launch(
            "paper-td0",
            work,
            duration_s=args.duration,
            teleop_id="flood",
            peer_timeout_s=30.0,
            endpoint=endpoint,
            keys_dir=key_dir,
        )
        try:
            while b"start in" not in (work / "logs" / "slave.log").read_bytes():
                time.sleep(0.1)
            t_start = time.monotonic()
            time.sleep(1.0)
            f0, f1, n = flood(endpoint, key_dir, "flood", args.flood_s, args.flooder_fifo)
            codes = {r: p.wait(60) for r, p in procs.items()}
        finally:
            terminate(procs)
        print(f"exit codes {codes}; flood: {n} samples in {f1 - f0:.2f} s")
        link = json.loads((work / "channel.json").read_text())["link"]
        window = (f0 - t_start + 0.3, f1 - t_start + 0.3)  # grid 0 is ~0.3 s after start
        for d in ("m2s", "s2m"):
            log = read_table(work / f"channel_{d}.parquet")
            ok = np.isfinite(log["delay_s"]) & (log["seq"] < FLOOD_SEQ0)  # the real samples
            inside = ok & (log["t_in_s"] >= window[0]) & (log["t_in_s"] <= window[1])
            for name, m in (("during the flood", inside), ("outside it", ok & ~inside)):
                ms = log["delay_s"][m] * 1e3
                if ms.size:
                    print(
                        f"{d} {name:17} added delay p50 {np.percentile(ms, 50):6.3f} p99 "
                        f"{np.percentile(ms, 99):6.3f} max {ms.max():7.3f} ms ({ms.size})"
                    )
            c = link[d]
            print(
                f"{d} real samples relayed during the flood: {int(inside.sum())} of "
                f"{round((window[1] - window[0]) * 1e3)} ticks"
            )
            print(
                f"{d} received {c['received']} rate-limited {c['rate_limited']} overflowed "
                f"{c['overflowed']} relayed {c['relayed']}"
            )
    return 0


def session_port() -> str:
    """A free port on loopback."""
    from common.transport import free_tcp_endpoint

    return free_tcp_endpoint().rsplit(":", 1)[1]


if __name__ == "__main__":
    sys.exit(main())
