"""Config loading: defaults are the paper's, TOML round trip, strict validation."""

from __future__ import annotations

import dataclasses

import pytest

from common.config import (
    ScenarioConfig,
    SchemeConfig,
    from_mapping,
    load_toml,
    replace_path,
    to_toml,
    validate,
)
from common.errors import ConfigError
from deploy.scenarios import names, path_of, resolve


def test_defaults_are_the_papers_tables():
    c = ScenarioConfig()
    assert c.master.mass_kg == (0.01,) * 3 and c.master.damping_n_s_per_m == (1.0,) * 3
    assert c.master.stiffness_n_per_m == (0.0,) * 3 and c.master.force_scale == 1.0
    assert c.slave.mass_kg == (10.0,) * 3
    assert c.slave.damping_n_s_per_m == (500.0, 150.0, 180.0)
    assert c.slave.stiffness_n_per_m == (300.0,) * 3
    assert c.slave.kg == (7.0, 1.0, 5.0) and c.slave.ki == (10.0, 10.5, 10.7)
    assert c.slave.kappa_per_s == 6.0 and c.slave.position_scale == 2.7
    assert c.slave.differentiator.lambda0 == (45.0,) * 3
    assert c.slave.differentiator.lambda1 == (35.0,) * 3
    assert c.slave.differentiator.lambda2 == (120.0,) * 3
    assert c.environment.plane_z_m == 0.1 and c.environment.stiffness_n_per_m == 360.0


def test_toml_round_trip(tmp_path):
    c = replace_path(resolve("paper-td1"), "slave.differentiator.method", "taylor")
    path = tmp_path / "c.toml"
    path.write_text(to_toml(c))
    assert load_toml(path) == c


def test_shipped_scenarios_load():
    assert {"paper-td0", "paper-td1"} <= set(names())
    assert resolve("paper-td1").channel.m2s.delay_s == 1.0
    assert resolve("paper-td0").channel.s2m.delay_s == 0.0


@pytest.mark.parametrize(
    ("text", "key", "words"),
    [
        ("[slave]\nkg = [7, 1, 5]\nbogus = 3\n", "slave.bogus", "unknown key"),
        ('[master]\nforce_scale = "one"\n', "master.force_scale", "expected a number"),
        ("[slave]\nki = [10, -1, 10]\n", "slave.ki", "must be > 0"),
        ("[slave]\nkg = [7, 1]\n", "slave.kg", "list of 3"),
        ("duration_s = 0\n", "duration_s", "must be > 0"),
        ('[slave.differentiator]\nmethod = "rk4"\n', "slave.differentiator.method", "one of"),
        ("[channel.m2s]\ndelay_s = -1.0\n", "channel.m2s.delay_s", ">= 0"),
        ("[channel.m2s.loss]\nprobability = 1.5\n", "channel.m2s.loss.probability", "[0, 1]"),
        ("seed = true\n", "seed", "integer"),
        ("[playout]\nmax_extra_s = -0.001\n", "playout.max_extra_s", ">= 0"),
        ("[playout]\nhold_s = 0.01\n", "playout.hold_s", "unknown key"),
        ("slave = 3\n", "slave", "table"),
        ("name = \n", "<file>", "not valid TOML"),
    ],
)
def test_bad_input_names_file_and_key(tmp_path, text, key, words):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_toml(path)
    assert info.value.key == key
    assert info.value.source == str(path)
    assert words in str(info.value)
    assert str(path) in str(info.value)


def test_validate_catches_configs_built_in_code():
    bad = dataclasses.replace(ScenarioConfig(), period_s=-1e-3)
    with pytest.raises(ConfigError, match="period_s"):
        validate(bad)


def test_replace_path_checks_key_and_type():
    c = ScenarioConfig()
    assert replace_path(c, "channel.s2m.delay_s", 0.25).channel.s2m.delay_s == 0.25
    with pytest.raises(ConfigError, match="unknown key"):
        replace_path(c, "channel.s2m.nope", 1.0)
    with pytest.raises(ConfigError, match="must be > 0"):
        replace_path(c, "slave.kappa_per_s", 0.0)


def test_unknown_scenario_name_lists_shipped_ones():
    with pytest.raises(ConfigError, match="paper-td0"):
        path_of("paper-td7")


def test_from_mapping_keeps_defaults_for_unset_fields():
    c = from_mapping(ScenarioConfig, {"slave": {"kappa_per_s": 3.0}}, "<test>")
    assert c.slave.kappa_per_s == 3.0 and c.slave.ki == ScenarioConfig().slave.ki


def test_scheme_names_come_from_the_registry(tmp_path):
    """``[scheme] name`` is checked against common.schemes.NAMES, the one list: every
    registered scheme loads, anything else is refused with the registry's names."""
    from common import schemes

    for name in schemes.NAMES:
        path = tmp_path / f"{name}.toml"
        path.write_text(f'[scheme]\nname = "{name}"\n')
        assert load_toml(path).scheme.name == name
    path = tmp_path / "bad.toml"
    path.write_text('[scheme]\nname = "no-such-scheme"\n')
    with pytest.raises(ConfigError) as err:
        load_toml(path)
    assert err.value.key == "scheme.name" and str(list(schemes.NAMES)) in err.value.problem
    with pytest.raises(ConfigError):
        validate(dataclasses.replace(ScenarioConfig(), scheme=SchemeConfig(name="nope")))
