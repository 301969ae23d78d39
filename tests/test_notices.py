"""The overload notices (``deploy/run/overload.py``): what a station's runner and the channel
say on stderr when the host is too slow for their loops, and how a run's summary names
the processes that were.

Unit tests of their logic, on figures and clocks given by hand; the check against real
runs' summaries and logs is in ``tests/test_overload.py``.
"""

from __future__ import annotations

import re

import pytest

from deploy.run.overload import REPEAT_EVERY_S, LateNotice, OverloadNotice, overloaded_processes

S = 1_000_000_000  # ns


def _figures(t_s: float, slow: int = 20, late: int = 3) -> dict:
    """One overloaded second as :class:`common.runner.OverloadMonitor` reports it."""
    return {"t_s": t_s, "ticks": 1000, "slow": slow, "late": late}


def _lines(capsys: pytest.CaptureFixture[str]) -> list[str]:
    captured = capsys.readouterr()
    assert captured.out == ""  # stdout is the summary's: a notice never goes there
    return captured.err.splitlines()


# --------------------------------------------------------------------- OverloadNotice


def test_the_first_overloaded_second_is_said_with_its_figures(capsys) -> None:
    notice = OverloadNotice("slave", 1e-3)
    notice(_figures(2.04, slow=20, late=3))
    assert _lines(capsys) == [
        "[slave] overloaded at t = 2.0 s: 20 of 1000 ticks over 0.8 ms, 3 late (1 s so far); "
        "the loop stays safe, samples past their time are dropped"
    ]
    assert notice.seconds == 1


def test_the_slow_threshold_said_is_the_runners_share_of_the_period(capsys) -> None:
    from common.runner import OVERLOAD_STEP_SHARE

    OverloadNotice("master", 0.5e-3)(_figures(1.0))
    (line,) = _lines(capsys)
    assert f"ticks over {OVERLOAD_STEP_SHARE * 0.5:g} ms" in line


def test_later_seconds_are_counted_and_said_at_most_every_repeat_interval(capsys) -> None:
    notice = OverloadNotice("master", 1e-3)
    ends = [1.0, 2.0, 5.0, 10.9, 11.0, 12.0, 20.9, 21.0]  # overloaded seconds' ends (s)
    said_at = []
    for t in ends:
        notice(_figures(t))
        if _lines(capsys):
            said_at.append(t)
    # 1.0 said; then nothing before 1.0 + 10 s; 11.0 said; then nothing before 21.0.
    assert said_at == [1.0, 11.0, 21.0]
    assert REPEAT_EVERY_S == 10.0
    assert notice.seconds == len(ends)  # every overloaded second counted, said or not


def test_the_count_of_seconds_so_far_is_in_each_line(capsys) -> None:
    notice = OverloadNotice("slave", 1e-3)
    for t in (1.0, 2.0, 3.0, 11.5):
        notice(_figures(t))
    lines = _lines(capsys)
    assert [re.search(r"\((\d+) s so far\)", x).group(1) for x in lines] == ["1", "4"]


def test_a_quiet_notice_says_nothing_but_counts(capsys) -> None:
    notice = OverloadNotice("slave", 1e-3, quiet=True)
    for t in (1.0, 12.0, 30.0):
        notice(_figures(t))
    assert _lines(capsys) == []
    assert notice.seconds == 3


# ------------------------------------------------------------------------ LateNotice


def test_a_second_with_late_samples_is_said_once_with_the_new_and_the_total(capsys) -> None:
    notice = LateNotice()
    origin = 100 * S
    notice.check(origin + S // 2, origin, late=0)  # first look: nothing late
    assert _lines(capsys) == [] and notice.seconds == 0
    notice.check(origin + S, origin, late=7)  # within the second: not looked at
    assert _lines(capsys) == []
    notice.check(origin + 3 * S // 2, origin, late=7)  # a second on: 7 new
    assert _lines(capsys) == [
        "[channel] overloaded at t = 1.5 s: 7 samples dropped as late in the last second (7 so far)"
    ]
    assert notice.seconds == 1


def test_late_samples_are_counted_per_second_and_said_at_most_every_repeat_interval(
    capsys,
) -> None:
    notice = LateNotice()
    late, said, per_second = 0, [], {}
    # One look a second for 25 s; 2 samples late in seconds 1-4 and 12, none elsewhere.
    for k in range(26):
        if k in (1, 2, 3, 4, 12):
            late += 2
        notice.check(k * S, 0, late)
        for line in _lines(capsys):
            said.append(k)
            per_second[k] = line
    assert said == [1, 12]  # 2, 3 and 4 fall within 10 s of the line at 1
    assert "2 samples dropped as late in the last second (10 so far)" in per_second[12]
    assert notice.seconds == 5  # every second with late samples, said or not


def test_looks_between_two_seconds_see_nothing_new(capsys) -> None:
    """The count is read once a second, whatever the rate of calls (every pass)."""
    notice = LateNotice()
    for now in range(0, S, S // 1000):  # 1000 passes in the first second
        notice.check(now, 0, late=now // (S // 1000))  # the count grows as it goes
    assert _lines(capsys) == [] and notice.seconds == 0  # looked once, at 0: 0 late
    notice.check(S, 0, late=999)
    assert len(_lines(capsys)) == 1 and notice.seconds == 1


def test_a_quiet_late_notice_says_nothing_but_counts(capsys) -> None:
    notice = LateNotice(quiet=True)
    for k, late in enumerate((0, 3, 3, 5)):
        notice.check(k * S, 0, late)
    assert _lines(capsys) == [] and notice.seconds == 2


# --------------------------------------------------------------- overloaded_processes


def test_overloaded_processes_names_each_process_that_said_so() -> None:
    said = "overloaded: step p99 0.95 ms of 1 ms, 30 ticks late, 2 of 5 s over budget"
    timing = {
        "master": {"overload": {"overloaded": True, "said": said}},
        "slave": {"overload": {"overloaded": False, "said": None}},
        "channel": {"overload": {"overloaded": True, "said": "overloaded: 4 samples dropped"}},
    }
    assert overloaded_processes(timing) == {
        "master": said,
        "channel": "overloaded: 4 samples dropped",
    }


def test_overloaded_processes_is_empty_when_none_was_and_tolerates_missing_blocks() -> None:
    timing = {
        "master": {"overload": {"overloaded": False, "said": None}},
        "slave": None,  # a process that wrote no timing (crashed before its loop)
        "channel": {"cycles": 10},  # a summary without an overload block
        "viewer": {"overload": None},
    }
    assert overloaded_processes(timing) == {}
