"""The end-of-run summary (deploy/analysis/summary.py): a table of at most 15 lines for every
command, from the metrics the real code computes; ``--json`` the full metrics; missing
values as "-"; help text on every option of every subcommand.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import pytest

from deploy.analysis import summary
from tests.conftest import run_cli

COMMANDS = ("sim", "demo", "master", "slave", "channel", "replay")


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory) -> tuple[Path, str]:
    """A 1.5 s ``teleop sim`` of paper-td0 (tracking counts from 1 s): its run directory
    and its stdout (the table)."""
    out = tmp_path_factory.mktemp("summary") / "sim"
    proc = run_cli(
        "sim", "--scenario", "paper-td0", "--duration", "1.5", "--no-figures", "--out", str(out)
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out, proc.stdout


def _check_table(lines: list[str], title: str) -> None:
    assert 2 <= len(lines) <= summary.MAX_LINES, lines
    assert lines[0].startswith(title), lines
    assert all(line.startswith("  ") for line in lines[1:]), lines


def test_sim_prints_a_short_table_naming_the_run_directory(sim_run):
    out, stdout = sim_run
    lines = stdout.splitlines()
    _check_table(lines, "teleop sim: paper-td0")
    text = "\n".join(lines)
    for label in (
        "tracking error",
        "contact force",
        "transparency",
        "I_q RMS settled",
        "lost samples",
        "run directory",
    ):
        assert label in text
    assert str(out) in lines[-1]
    # The tracking error shown is the one in metrics.json (mm, 3 digits).
    metrics = json.loads((out / "metrics.json").read_text())
    assert f"RMS {metrics['tracking']['rmse_free_m'] * 1e3:.3g} mm" in text


def test_sim_json_prints_the_full_metrics(tmp_path):
    out = tmp_path / "sim"
    proc = run_cli("sim", "--duration", "0.6", "--no-figures", "--json", "--out", str(out))
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert json.loads(proc.stdout) == json.loads((out / "metrics.json").read_text())
    assert "simulated" in proc.stderr  # the progress lines stay on stderr


def test_replay_table_and_json(sim_run):
    out, _ = sim_run
    proc = run_cli("replay", str(out))
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    _check_table(lines, "teleop replay")
    assert "largest deviation 0 " in proc.stdout and "reproduced" in proc.stdout
    proc = run_cli("replay", str(out), "--json")
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert result["reproduced"] is True and result["largest_deviation"] == 0.0
    assert result["master"]["cycles"] == 1500 and "tau_1" in result["slave"]["deviation"]


@pytest.mark.slow
def test_demo_and_its_processes_print_short_tables(tmp_path):
    """One short real demo with ``--json``: the full metrics on stdout; the tables of the
    demo and of each process (whose stdout is its log) from the same run."""
    out = tmp_path / "demo"
    proc = run_cli(
        "demo",
        "--duration",
        "1.5",
        "--no-figures",
        "--insecure",
        "--id",
        "summary",
        "--json",
        "--out",
        str(out),
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    metrics = json.loads((out / "metrics.json").read_text())
    assert json.loads(proc.stdout) == metrics
    lines = summary.lines("demo", metrics, out)
    _check_table(lines, "teleop demo: paper-td0")
    text = "\n".join(lines)
    for label in ("loop period p99", "overruns", "link delay p99", "lost / rejected"):
        assert label in text
    p99 = metrics["link"]["m2s"]["measured_delay_ms"]["p99"]
    assert f"m2s {p99:.3g} ms" in text
    for role in ("master", "slave", "channel"):
        info = json.loads((out / "processes" / f"{role}.json").read_text())
        _check_table(summary.lines(role, info, out), f"teleop {role}:")
        log = (out / "processes" / "logs" / f"{role}.log").read_text().splitlines()
        start = next(i for i, line in enumerate(log) if line.startswith(f"teleop {role}:"))
        printed = log[start:]
        _check_table(printed, f"teleop {role}:")
        assert f"{info['timing']['cycles']} cycles" in printed[0]


# --------------------------------------------------------------------------- pure functions

STATION = {
    "role": "master",
    "timing": {
        "cycles": 1922,
        "wall_s": 2.29,
        "overruns": 16,
        "late": 15,
        "skipped": 78,
        "period_ms": {"p50": 1.0, "p99": 1.063, "max": 8.03},
    },
    "link": {"received": 1934, "rejected": 0, "stale": 0, "published": 1922},
    "telemetry_dropped": 0,
    "cycles": 1922,
}


def test_missing_values_print_as_a_dash():
    """Empty, None-filled and mistyped metrics: every table still prints, with "-"."""
    broken = {
        "scenario": None,
        "duration_s": "two",
        "td_s": None,
        "link": {"m2s": None, "s2m": 3},
        "timing": [],
        "tracking": {"rmse_free_m": float("nan"), "max_free_m": math.inf},
        "sliding": {"iq_rms_settled": [None, "x", 0.1]},
        "contact": 7,
        "crashed": "yes",
        "master": {"largest": None},
        "reproduced": None,
    }
    for command in COMMANDS:
        for metrics in ({}, None, broken, {"link": None, "timing": None}):
            lines = summary.lines(command, metrics)
            assert 2 <= len(lines) <= summary.MAX_LINES
            assert summary.MISSING in "\n".join(lines)
    assert "RMS - mm, max - mm" in "\n".join(summary.lines("sim", broken))
    assert "x -, y -, z 0.1" in "\n".join(summary.lines("sim", broken))


def test_values_and_crash_record_of_a_station():
    lines = summary.lines(
        "master", {**STATION, "crashed": {"reason": "RuntimeError: bug", "cycle": 5, "t_s": 1.5}}
    )
    text = "\n".join(lines)
    assert lines[0] == "teleop master: 1922 cycles, 2.29 s"
    assert "p99 1.06 ms" in text and "16 (late 15, skipped 78)" in text
    assert "crashed" in text and "RuntimeError: bug at t = 1.5 s" in text
    assert not any(line.startswith("[master] crashed: ") for line in lines)
    assert lines[-1].split() == ["output", "directory", "-"]


def test_counts_given_as_floats_and_unknown_command():
    assert summary.num(3.0, fmt="d") == "3" and summary.num(2.5, fmt="d") == "2.5"
    assert summary.num(True) == "-" and summary.num(None, "ms") == "- ms"
    with pytest.raises(ValueError, match="no summary table"):
        summary.lines("passivity", {})


def test_json_is_the_full_dict_with_non_finite_as_null(capsys):
    metrics = {**STATION, "timing": {**STATION["timing"], "mean_rate_hz": float("nan")}}
    summary.emit("master", metrics, as_json=True)
    got = json.loads(capsys.readouterr().out)
    assert got["timing"]["mean_rate_hz"] is None and got["link"] == STATION["link"]
    summary.emit("master", metrics, out="/tmp/x")
    assert capsys.readouterr().out.splitlines()[-1].endswith("/tmp/x")


# --------------------------------------------------------------------------- help


def _walk(name: str, parser: argparse.ArgumentParser):
    """``(command path, action)`` for every argument of ``parser`` and its subparsers."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub_name, sub in action.choices.items():
                yield from _walk(f"{name} {sub_name}", sub)
        yield name, action


def test_every_option_of_every_subcommand_has_help():
    from deploy.cli import subcommand_parsers

    parsers = subcommand_parsers()
    assert set(COMMANDS) | {"report", "passivity", "keys"} <= set(parsers)
    seen = 0
    for name, parser in parsers.items():
        for where, action in _walk(name, parser):
            if isinstance(action, argparse._HelpAction):
                continue
            seen += 1
            label = "/".join(action.option_strings) or action.dest
            assert action.help and action.help.strip(), f"teleop {where}: {label} has no help"
            assert action.help != argparse.SUPPRESS
        parser.format_help()  # every %(default)s expands
    assert seen > 60
    for name in COMMANDS:
        options = {o for a in parsers[name]._actions for o in a.option_strings}
        assert "--json" in options, name
