"""Replay of a recorded run on its own schedule (the real-time case is in test_realtime_live)."""

from __future__ import annotations

import numpy as np
import pytest

from common.config import replace_path
from deploy.analysis.replay import deliveries, max_deviation, replay
from deploy.lockstep import run_lockstep
from deploy.scenarios import resolve


@pytest.fixture(scope="module")
def jittery_run():
    """3 s of retuned-td0 over a jittery, lossy channel: irregular deliveries both ways."""
    config = resolve("retuned-td0")
    for d in ("m2s", "s2m"):
        config = replace_path(config, f"channel.{d}.model", "varying")
        config = replace_path(config, f"channel.{d}.delay_s", 0.005)
        config = replace_path(config, f"channel.{d}.jitter_s", 0.004)
        config = replace_path(config, f"channel.{d}.loss.model", "random")
        config = replace_path(config, f"channel.{d}.loss.probability", 0.05)
    config = replace_path(config, "duration_s", 3.0)
    result = run_lockstep(config)
    return config, result.master, result.slave


def test_deliveries_are_where_the_seq_in_force_changes() -> None:
    assert deliveries(np.array([-1, -1, 0, 0, 2, 3, 3, 7])) == {2: 0, 4: 2, 5: 3, 7: 7}
    assert deliveries(np.array([4.0, 4.0])) == {0: 4}


def test_replay_reproduces_a_lockstep_run_exactly(jittery_run) -> None:
    config, master, slave = jittery_run
    seq = slave["rx_seq"]
    assert np.any(np.diff(seq[seq >= 0]) > 1)  # the schedule really is irregular
    again_m, again_s = replay(config, master, slave)
    for recorded, replayed in ((master, again_m), (slave, again_s)):
        deviation = max_deviation(recorded, replayed)
        assert set(deviation) == set(recorded)
        assert max(deviation.values()) == 0.0


def test_replay_follows_the_schedule_it_is_given(jittery_run) -> None:
    """One delivery moved by a tick changes what the slave did from then on, not before."""
    config, master, slave = jittery_run
    moved = dict(slave)
    seq = slave["rx_seq"].copy()
    k = 1500
    while seq[k] == seq[k - 1]:
        k += 1
    seq[k] = seq[k - 1]  # the sample of tick k arrives a tick later
    moved["rx_seq"] = seq
    _, again_s = replay(config, master, moved)
    x = slave["x_ref_x"]
    assert np.array_equal(again_s["x_ref_x"][:k], x[:k])
    assert again_s["x_ref_x"][k] == x[k - 1] != x[k]
    assert np.max(np.abs(again_s["tau_1"][k:] - slave["tau_1"][k:])) > 0.0


def test_replay_refuses_tables_it_cannot_replay(jittery_run) -> None:
    config, master, slave = jittery_run
    without = {c: v for c, v in slave.items() if c != "rx_seq"}
    with pytest.raises(ValueError, match="rx_seq"):
        replay(config, master, without)
    cut = {c: v[:100] for c, v in master.items()}
    with pytest.raises(ValueError, match="lacks"):
        replay(config, cut, slave)
    # a scheme whose messages carry a payload: refused by name, not replayed wrong
    with pytest.raises(ValueError, match="payload"):
        replay(replace_path(config, "scheme.name", "wave"), master, slave)
