"""The ``teleop`` command line: the composition root of the whole stack.

Subcommands:

- ``teleop sim``: the paper's experiment in lockstep, faster than real time;
- ``teleop report DIR``: redraw a run directory's figures;
- ``teleop passivity``: conditions (34)-(37) per axis over frequency;
- ``teleop replay DIR``: re-run a run directory on its own recorded schedule, compare;
- ``teleop compare``: every scheme over a grid of delay, jitter and loss
  (:mod:`deploy.analysis.compare`);
- ``teleop master|slave|channel|demo``: the distributed real-time runtime;
- ``teleop keys init DIR``: the keys of a pair (mutual TLS and access rules).

A run (sim, demo, master, slave, channel, replay) ends with a short table on stdout
(:mod:`deploy.analysis.summary`); with ``--json`` it prints its full metrics as JSON instead.
Progress and status lines go to stderr.

Exit status: 0 success, 1 a run failed, 2 bad input (config, scenario, arguments), with
a message naming the file and key; nothing is written on bad input.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from common.config import ScenarioConfig
from common.errors import ConfigError, TeleopError
from deploy.analysis.summary import add_json_arg, emit
from deploy.run.progress import Progress
from deploy.scenarios import scheme_args

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT = 0, 1, 2


def scenario_from_args(args: argparse.Namespace) -> ScenarioConfig:
    """The scenario named by ``--scenario`` with ``--td``, ``--duration``, ``--seed`` applied."""
    from deploy.scenarios import resolve, with_overrides

    return with_overrides(
        resolve(args.scenario),
        td_s=getattr(args, "td", None),
        duration_s=getattr(args, "duration", None),
        seed=getattr(args, "seed", None),
        scheme=getattr(args, "scheme", None),
        unsafe_gains=getattr(args, "unsafe_gains", False),
    )


def simulated_only(config: ScenarioConfig) -> ScenarioConfig:
    """``config``, if its master is the simulated device: lockstep runs on a simulated
    clock; a real device is refused before anything opens it."""
    if config.master.device != "simulated":
        raise ConfigError(
            config.name,
            "master.device",
            f"{config.master.device!r} is a real device; lockstep runs on a simulated clock "
            "and needs the simulated one (a real device runs in real time: teleop demo, "
            "teleop master)",
        )
    return config


def cmd_sim(args: argparse.Namespace) -> int:
    """Lockstep run of a scenario into a run directory."""
    t_setup = time.perf_counter()
    from deploy.lockstep import run_lockstep
    from deploy.run.rundir import write_run_dir

    config = simulated_only(scenario_from_args(args))
    stamp = time.strftime("%Y%m%d-%H%M%S")
    out = Path(args.out) if args.out else Path("runs") / f"{config.name}-{stamp}"
    print(
        f"teleop sim: scenario {config.name}, {config.duration_s:g} s, "
        f"Td m2s {config.channel.m2s.delay_s:g} s / s2m {config.channel.s2m.delay_s:g} s "
        f"({config.channel.m2s.model}), out {out}",
        file=sys.stderr,
    )
    result = run_lockstep(
        config, progress=Progress("sim"), split=False if args.one_process else None
    )
    run_metrics = {
        "scenario": config.name,
        "mode": "lockstep",
        "td_s": {"m2s": result.m2s.model.nominal_delay_s, "s2m": result.s2m.model.nominal_delay_s},
        "duration_s": config.duration_s,
        "wall_s": result.wall_s,
        "startup_s": result.startup_s,
        "realtime_factor": config.duration_s / result.wall_s if result.wall_s > 0 else None,
        "cycles": {"master": result.cycles, "slave": result.cycles},
        "processes": 1 if result.split_peak_rss_mb is None else 2,
        "master_side_peak_rss_mb": result.split_peak_rss_mb,
        "differentiator_method": {
            "master": config.master.differentiator.method,
            "slave": config.slave.differentiator.method,
        },
        "link": {"m2s": _link_counters(result.m2s), "s2m": _link_counters(result.s2m)},
    }
    t_write = time.perf_counter()
    timings: dict[str, float] = {}
    write_run_dir(
        out,
        config,
        result.master,
        result.slave,
        run_metrics,
        channel=_channel_table(result),
        figures=not args.no_figures,
        timings=timings,
    )
    metrics = json.loads((out / "metrics.json").read_text())
    write_s = time.perf_counter() - t_write
    print(f"wrote {out} in {write_s:.1f} s", file=sys.stderr)
    _print_timings(t_setup, result.wall_s, write_s, timings)
    emit("sim", metrics, out, as_json=args.json)
    # The process exits next: its final collections would walk every object of
    # matplotlib, rerun and pyarrow (~0.2-0.4 s) to free memory the OS takes back anyway.
    import gc

    gc.freeze()
    return EXIT_OK


def cmd_compare(args: argparse.Namespace) -> int:
    """The scheme comparison grid (:mod:`deploy.analysis.compare`)."""
    from deploy.analysis.compare import run

    return run(args)


def _print_timings(t_setup: float, loop_s: float, write_s: float, stages: dict[str, float]) -> None:
    """One stderr line of where the time went, for benchmarks/sim_total.py to read."""
    setup_s = time.perf_counter() - t_setup - loop_s - write_s  # imports, start-up, tables
    line = {"setup_s": setup_s, "loop_s": loop_s, "write_s": write_s}
    line.update({f"{k}_s": v for k, v in stages.items()})
    print("timings " + json.dumps({k: round(v, 4) for k, v in line.items()}), file=sys.stderr)


def _link_counters(link) -> dict:
    return {
        "sent": link.sent,
        "lost": link.lost,
        "delivered": link.delivered,
        "superseded": link.superseded,
        "reordered": link.reordered,
    }


def _channel_table(result) -> dict[str, dict]:
    """Per direction the delay of each sample (``t_in_s``: taken in at its send time;
    ``delay_s``, NaN where lost), for the recording's /channel entities."""
    import numpy as np

    out = {}
    for name, link in (("m2s", result.m2s), ("s2m", result.s2m)):
        _, t_send_ns, delay_ns = link.log_arrays()
        delay_s = np.where(delay_ns >= 0, delay_ns * 1e-9, np.nan)
        out[name] = {"t_in_s": t_send_ns * 1e-9, "delay_s": delay_s}
    return out


def cmd_report(args: argparse.Namespace) -> int:
    """Redraw the figures of a run directory."""
    from deploy.analysis.report import make_figures

    run_dir = Path(args.run_dir)
    from deploy.run.parts import log_files

    if not log_files(run_dir, "slave.parquet"):
        raise ConfigError(
            str(run_dir), "<run directory>", "no slave.parquet here: not a run directory"
        )
    for path in make_figures(run_dir):
        print(path)
    return EXIT_OK


def cmd_passivity(args: argparse.Namespace) -> int:
    """Conditions (34)-(37) per axis; a table and a plot, or JSON."""
    from common import passivity

    config = scenario_from_args(args)
    results = passivity.analyse(config)
    if args.json:
        print(json.dumps(passivity.to_json(results), indent=2))
        return EXIT_OK
    print(f"Passivity of the two-port (eq. 34-37), scenario {config.name}:")
    print(passivity.format_table(results))
    out = Path(args.out) if args.out else Path("runs") / f"passivity-{config.name}.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    print(f"plot: {passivity.plot(results, config, out)}")
    return EXIT_OK


def cmd_replay(args: argparse.Namespace) -> int:
    """Replay a run directory on its recorded tick times and deliveries; report the gap."""
    from common.config import load_toml
    from deploy.analysis.replay import compare, replay
    from deploy.run.parts import log_files, read_log

    run_dir = Path(args.run_dir)
    if not (run_dir / "config.toml").is_file():
        raise ConfigError(str(run_dir), "<run directory>", "no config.toml here")
    for name in ("master.parquet", "slave.parquet"):
        if not log_files(run_dir, name):
            raise ConfigError(str(run_dir), "<run directory>", f"no {name} here")
    config = load_toml(run_dir / "config.toml")
    recorded = [read_log(run_dir, n) for n in ("master.parquet", "slave.parquet")]
    try:
        replayed = replay(config, *recorded)
    except ValueError as exc:
        raise ConfigError(str(run_dir), "<run directory>", str(exc)) from None
    result = compare(recorded, replayed, args.tolerance)
    emit("replay", result, run_dir, as_json=args.json)
    if not result["reproduced"]:
        print(f"not reproduced: deviation above {args.tolerance:g}", file=sys.stderr)
        return EXIT_FAILED
    return EXIT_OK


# The real-time processes parse their own arguments; the CLI forwards them.
_REALTIME = {
    "master": "real-time master station (see `teleop master -h`)",
    "slave": "real-time slave station (see `teleop slave -h`)",
    "channel": "real-time channel relay between the stations (see `teleop channel -h`)",
    "demo": "the three real-time processes on this host, one run directory",
    "keys": "make the keys of a pair: a CA and the master, slave, channel certificates",
}


def run_realtime(command: str, argv: list[str]) -> int:
    """Run the real-time process ``command`` (a key of the table above) with ``argv``."""
    if command in ("master", "slave"):
        from deploy.station import main as station_main

        return station_main(command, argv)
    if command == "keys":
        from deploy.security.keys import main as keys_main

        return keys_main(argv)
    if command == "channel":
        from deploy.channel_process import main as channel_main

        return channel_main(argv)
    from deploy.realtime import main_demo

    return main_demo(argv)


def scenario_args(p: argparse.ArgumentParser, default: str = "paper-td0") -> None:
    """``--scenario``, ``--td``, ``--duration``, ``--seed`` (see :func:`scenario_from_args`)."""
    p.add_argument(
        "--scenario",
        default=default,
        help="shipped scenario name (paper-td0, paper-td1, ...) or a TOML path "
        "(default: %(default)s)",
    )
    p.add_argument(
        "--td",
        type=float,
        help="constant one-way delay in both directions, s (default: the scenario's)",
    )
    p.add_argument("--duration", type=float, help="simulated duration, s (default: the scenario's)")
    p.add_argument("--seed", type=int, help="seed of every random source (default: the scenario's)")
    scheme_args(p)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``teleop``."""
    parser = argparse.ArgumentParser(prog="teleop", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("sim", help="lockstep run of a scenario, faster than real time")
    scenario_args(p)
    p.add_argument("--out", help="run directory (default: runs/<scenario>-<time>)")
    p.add_argument(
        "--no-figures",
        action="store_true",
        help="skip drawing the figures (the tables, metrics and recording are written)",
    )
    p.add_argument(
        "--one-process",
        action="store_true",
        help="tick both sides in this process (default: two, where the scenario allows)",
    )
    add_json_arg(p)
    p.set_defaults(func=cmd_sim)

    p = sub.add_parser("report", help="redraw the figures of a run directory")
    p.add_argument("run_dir", help="run directory of `teleop sim` or `teleop demo`")
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("passivity", help="passivity conditions (34)-(37) per axis")
    scenario_args(p)
    p.add_argument("--json", action="store_true", help="print JSON per axis instead of the table")
    p.add_argument("--out", help="plot path (default: runs/passivity-<scenario>.png)")
    p.set_defaults(func=cmd_passivity)

    p = sub.add_parser("replay", help="re-run a run directory on its recorded schedule")
    p.add_argument("run_dir", help="run directory of `teleop sim` or `teleop demo`")
    p.add_argument(
        "--tolerance",
        type=float,
        default=0.0,
        help="largest deviation accepted (default: %(default)s, bit for bit)",
    )
    add_json_arg(p)
    p.set_defaults(func=cmd_replay)

    from deploy.analysis.compare import add_arguments as compare_arguments

    p = sub.add_parser("compare", help="every scheme over a grid of delay, jitter and loss")
    compare_arguments(p)
    p.set_defaults(func=cmd_compare)

    for name, text in _REALTIME.items():
        p = sub.add_parser(name, help=text, add_help=False)
        p.add_argument(
            "rest",
            nargs=argparse.REMAINDER,
            help=f"arguments of the process (see `teleop {name} -h`)",
        )
    return parser


def subcommand_parsers() -> dict[str, argparse.ArgumentParser]:
    """Every subcommand's own parser: those of :func:`build_parser`, and for the real-time
    processes (which parse their own arguments) the parser each builds."""
    from deploy.channel_process import build_parser as channel_parser
    from deploy.realtime import demo_parser
    from deploy.security.keys import build_parser as keys_parser
    from deploy.station import build_parser as station_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    parsers = dict(sub.choices)
    parsers.update(
        master=station_parser("master"),
        slave=station_parser("slave"),
        channel=channel_parser(),
        demo=demo_parser(),
        keys=keys_parser(),
    )
    return parsers


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``teleop`` console script."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in _REALTIME:
        return run_realtime(argv[0], argv[1:])
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ConfigError as exc:
        print(f"teleop {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except TeleopError as exc:
        print(f"teleop {args.command}: failed: {exc}", file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt:
        print(f"teleop {args.command}: interrupted; nothing written", file=sys.stderr)
        return 130


if __name__ == "__main__":
    from deploy.run.process import exit_ignoring_late_signals

    exit_ignoring_late_signals(main())
