"""The lockstep run split over two processes gives the single-process run's tables exactly."""

from __future__ import annotations

import multiprocessing

import numpy as np
import pytest

from common.config import replace_path
from common.errors import SingularityError
from deploy.lockstep import can_split, run_lockstep
from deploy.scenarios import resolve
from master_station.node import MasterNode
from slave_station.node import SlaveNode


def _short(name: str, duration_s: float = 2.0, **paths):
    config = replace_path(resolve(name), "duration_s", duration_s)
    for path, value in paths.items():
        config = replace_path(config, path.replace("__", "."), value)
    return config


CASES = {
    "paper-td0": _short("paper-td0", 4.0),
    "retuned-td1": _short("retuned-td1", 3.0),
    "jitter, loss, reordering": _short(
        "retuned-td0",
        3.0,
        channel__m2s__model="varying",
        channel__m2s__delay_s=0.005,
        channel__m2s__jitter_s=0.004,
        channel__m2s__reorder=True,
        channel__m2s__loss__model="bursty",
        channel__m2s__loss__probability=0.05,
        channel__s2m__model="unknown",
        channel__s2m__range_s=(0.002, 0.03),
        playout__max_extra_s=0.002,
    ),
}


@pytest.mark.parametrize("name", list(CASES))
def test_split_run_is_the_single_process_run(name: str) -> None:
    config = CASES[name]
    assert can_split(config)
    one, two = run_lockstep(config, split=False), run_lockstep(config, split=True)
    assert one.split_peak_rss_mb is None and two.split_peak_rss_mb > 0
    for side in ("master", "slave"):
        a, b = getattr(one, side), getattr(two, side)
        assert a.keys() == b.keys()
        for column in a:
            assert np.array_equal(a[column], b[column], equal_nan=True), (side, column)
    for d in ("m2s", "s2m"):
        a, b = getattr(one, d), getattr(two, d)
        counters = ("sent", "lost", "delivered", "superseded", "reordered")
        assert [getattr(a, c) for c in counters] == [getattr(b, c) for c in counters], d
        for x, y in zip(a.log_arrays(), b.log_arrays(), strict=True):
            assert np.array_equal(x, y), d
    assert not multiprocessing.active_children()


def test_what_cannot_be_split_runs_in_one_process() -> None:
    assert not can_split(_short("paper-td0", playout__max_extra_s=0.0))
    varying_under_a_period = _short(
        "paper-td0", channel__m2s__model="varying", channel__m2s__jitter_s=0.002
    )
    assert not can_split(varying_under_a_period)
    with pytest.raises(ValueError, match="cannot be split"):
        run_lockstep(varying_under_a_period, split=True)
    assert run_lockstep(varying_under_a_period).split_peak_rss_mb is None


def _fail_at(cls, k_fail: int):
    tick = cls.tick

    def failing(self, t_ns, inbox):
        if t_ns >= k_fail * 1_000_000:
            raise SingularityError("the arm left its workspace (injected)")
        return tick(self, t_ns, inbox)

    return failing


@pytest.mark.parametrize("cls", [MasterNode, SlaveNode])
def test_a_failure_on_either_side_stops_both_with_its_error(monkeypatch, cls) -> None:
    monkeypatch.setattr(cls, "tick", _fail_at(cls, 300))
    with pytest.raises(SingularityError, match="injected"):
        run_lockstep(_short("paper-td0"), split=True)
    assert not multiprocessing.active_children()
