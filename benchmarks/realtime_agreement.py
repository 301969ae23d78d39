"""Real-time figures that depend on the scheduler, measured (the tests assert rules instead).

Over ``--repeat`` runs of three real processes on loopback Zenoh, prints:

- delivery: the share of ticks on which each station got exactly one new sample, the
  ticks whose due sample had not arrived, the channel's added delay p50/p99 and the
  delay at which samples were first used, at Td = 0 and 0.2 s (4 s runs);
- real time against lockstep (``rt-vs-lockstep``, 8 s): free-motion tracking RMS,
  contact share, mean force, penetration, each as RT / lockstep - 1;
- an unknown delay drawn in [50, 150] ms: the lag recovered from the positions minus it;
- how long the three processes take to exit after SIGINT.

Measures; asserts nothing. Writes the numbers to ``--json`` when given.

    .venv/bin/python benchmarks/realtime_agreement.py [--repeat 3] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import tempfile
import time
from pathlib import Path

from _bench import run_metrics  # the project on sys.path
from deploy.analysis.delivery_audit import position_lag_s  # noqa: E402
from deploy.lockstep import run_lockstep  # noqa: E402
from deploy.realtime import gather, launch, terminate  # noqa: E402
from deploy.scenarios import resolve  # noqa: E402


def _run(scenario: str, work: Path, **kw) -> dict:
    procs = launch(scenario, work, peer_timeout_s=30.0, **kw)
    try:
        codes = {r: p.wait(60) for r, p in procs.items()}
    finally:
        terminate(procs)
    if any(codes.values()):
        raise SystemExit(f"a process failed: {codes}; logs in {work / 'logs'}")
    return gather(work)


def delivery(work: Path, td_s: float) -> dict:
    """One 4 s run at ``td_s``: per direction, the delivery figures of the audit."""
    got = _run("paper-td0", work, td_s=td_s, duration_s=4.0, teleop_id="bd")
    out = {}
    for d, block in got["metrics"]["link"].items():
        audit = block["delivery"]
        out[d] = {
            "one_sample_share": audit["one_sample_share"],
            "late_ticks": audit["late_arrival_ticks"],
            "violations": len(audit["violations"]),
            "channel_p50_ms": block["measured_delay_ms"]["p50"],
            "channel_p99_ms": block["measured_delay_ms"]["p99"],
            "first_use_p50_ms": audit["delay_at_first_use_ms"]["p50"],
            "hold_ms": block["playout_hold_ms"],
        }
    return out


def agreement(work: Path, ls_metrics: dict, config) -> dict:
    """One real-time run of ``rt-vs-lockstep`` against the lockstep metrics."""
    got = _run("rt-vs-lockstep", work, teleop_id="ba")
    rt = run_metrics(config, got["master"], got["slave"], period_s=config.period_s)
    out = {}
    for name in (
        "tracking.rmse_free_m",
        "contact.fraction",
        "contact.mean_force_n",
        "contact.max_penetration_m",
    ):
        block, key = name.split(".")
        a, b = rt[block][key], ls_metrics[block][key]
        out[name] = {"rt": a, "lockstep": b, "rel": (a - b) / b}
    return out


def unknown_delay(work: Path) -> dict:
    """The lag recovered from positions against the delay the channel drew."""
    config = resolve("unknown-delay")
    got = _run("unknown-delay", work, duration_s=4.0, teleop_id="bu")
    drawn = got["metrics"]["link"]["m2s"]["drawn_delay_ms"] * 1e-3
    lag = position_lag_s(got["master"], got["slave"], config.slave.position_scale, config.period_s)
    return {"drawn_ms": drawn * 1e3, "recovered_minus_drawn_ms": (lag - drawn) * 1e3}


def sigint_exit(work: Path) -> float:
    """Seconds from SIGINT to the last of the three processes exiting."""
    procs = launch("paper-td0", work, duration_s=60.0, teleop_id="bs", peer_timeout_s=30.0)
    try:
        time.sleep(8.0)
        t0 = time.monotonic()
        for p in procs.values():
            p.send_signal(signal.SIGINT)
        for p in procs.values():
            p.wait(30)
        return time.monotonic() - t0
    finally:
        terminate(procs)


def _pct(values: list[float]) -> str:
    return " ".join(f"{100 * v:6.2f}%" for v in values)


def measure(repeat: int, base: Path) -> dict:
    """Every measurement ``repeat`` times, in runs under ``base``."""
    config = resolve("rt-vs-lockstep")
    ls = run_lockstep(config)
    ls_metrics = run_metrics(config, ls.master, ls.slave, period_s=config.period_s)
    result: dict = {"delivery": {}, "agreement": [], "unknown": [], "sigint_exit_s": []}
    for i in range(repeat):
        for td in (0.0, 0.2):
            result["delivery"].setdefault(str(td), []).append(delivery(base / f"d{td}-{i}", td))
        result["agreement"].append(agreement(base / f"a{i}", ls_metrics, config))
        result["unknown"].append(unknown_delay(base / f"u{i}"))
        result["sigint_exit_s"].append(sigint_exit(base / f"s{i}"))
        print(f"run {i + 1}/{repeat} done", file=sys.stderr)
    return result


def print_delivery(result: dict, repeat: int) -> None:
    """The delivery rows: per Td and direction, one column per run."""
    print("\ndelivery (4 s runs)          " + "  ".join(f"run {i + 1:<3}" for i in range(repeat)))
    for td, runs in result["delivery"].items():
        for d in ("m2s", "s2m"):
            rows = [r[d] for r in runs]
            print(f"Td {td} s {d} one sample/tick  {_pct([r['one_sample_share'] for r in rows])}")
            print(
                f"Td {td} s {d} late ticks       " + " ".join(f"{r['late_ticks']:7d}" for r in rows)
            )
            print(
                f"Td {td} s {d} channel p99 ms   "
                + " ".join(f"{r['channel_p99_ms']:7.2f}" for r in rows)
            )
            print(
                f"Td {td} s {d} first use p50 ms "
                + " ".join(f"{r['first_use_p50_ms']:7.2f}" for r in rows)
            )
            print(
                f"Td {td} s {d} rule violations  " + " ".join(f"{r['violations']:7d}" for r in rows)
            )


def main() -> int:
    """Run every measurement ``--repeat`` times; print the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3, help="runs of each (default 3)")
    parser.add_argument("--json", type=Path, default=None, help="write the numbers here")
    args = parser.parse_args()
    base = Path(tempfile.mkdtemp(prefix="teleop-agree-"))
    result = measure(args.repeat, base)
    print(f"\n{args.repeat} runs of each, on {base}")
    print_delivery(result, args.repeat)
    print("\nreal time / lockstep - 1 (rt-vs-lockstep, 8 s)")
    for name in result["agreement"][0]:
        print(f"  {name:28s} {_pct([r[name]['rel'] for r in result['agreement']])}")
    print(
        "\nunknown delay: recovered - drawn (ms)  "
        + " ".join(f"{r['recovered_minus_drawn_ms']:6.1f}" for r in result["unknown"])
    )
    print(
        "SIGINT to all exited (s)               "
        + " ".join(f"{v:6.2f}" for v in result["sigint_exit_s"])
    )
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
