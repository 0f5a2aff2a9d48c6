"""The one config reader (drivers/config_reader.py): typed getters, bounds, access tracking,
unknown options, one message format; and the one make_policy with the [policy] it is given."""
from __future__ import annotations

import argparse
import math
from pathlib import Path

import pytest

from acr.daemon.commands.sim import _settings
from acr.daemon.config import load_config
from acr.daemon.errors import ConfigError
from acr.drivers.config_reader import ConfigReader
from acr.drivers.errors import DriverConfigError
from acr.estimation.acr_policy import FivePointACRPolicy, I2ACRPolicy
from acr.estimation.policies import PolicySettings, make_policy
from acr.estimation.errors import InputError

REPO = Path(__file__).resolve().parent.parent


def reader(**data) -> ConfigReader:
    return ConfigReader(data, "rig.axes.x", source="acr.toml")


def test_typed_getters_and_defaults():
    r = reader(speed_mm_s=3, name="x", on=True, v=[1, 2.5, 3], kind="rotary", sub={"a": 1})
    assert r.getfloat("speed_mm_s", above=0) == 3.0 and isinstance(r.getfloat("speed_mm_s"), float)
    assert r.getstr("name") == "x"
    assert r.getboolean("on") is True
    assert r.getfloatlist("v", count=3) == (1.0, 2.5, 3.0)
    assert r.getchoice("kind", {"linear": 1, "rotary": 2}) == 2
    assert r.getsection("sub").getint("a", minval=1) == 1
    assert r.getint("absent", 7) == 7 and r.getfloat("absent2", None) is None
    r.check_unknown()                                  # everything was read


@pytest.mark.parametrize("data, call, message", [
    ({"speed_mm_s": -3}, lambda r: r.getfloat("speed_mm_s", above=0),
     "acr.toml: [rig.axes.x] option 'speed_mm_s' = -3: must be > 0"),
    ({"speed_mm_s": 3}, lambda r: r.getfloat("speed_mm_s", below=3),
     "acr.toml: [rig.axes.x] option 'speed_mm_s' = 3: must be < 3"),
    ({"n": 0}, lambda r: r.getint("n", minval=1), "acr.toml: [rig.axes.x] option 'n' = 0: must be >= 1"),
    ({"n": 9}, lambda r: r.getint("n", maxval=8), "acr.toml: [rig.axes.x] option 'n' = 9: must be <= 8"),
    ({"n": True}, lambda r: r.getint("n"), "acr.toml: [rig.axes.x] option 'n' = true: expected an integer"),
    ({"n": 1.5}, lambda r: r.getint("n"), "acr.toml: [rig.axes.x] option 'n' = 1.5: expected an integer"),
    ({"f": "x"}, lambda r: r.getfloat("f"), "acr.toml: [rig.axes.x] option 'f' = 'x': expected a number"),
    ({"f": math.inf}, lambda r: r.getfloat("f"), "acr.toml: [rig.axes.x] option 'f' = inf: expected a finite number"),
    ({"b": 1}, lambda r: r.getboolean("b"), "acr.toml: [rig.axes.x] option 'b' = 1: expected true or false"),
    ({"k": "spiral"}, lambda r: r.getchoice("k", ("linear", "rotary")),
     "acr.toml: [rig.axes.x] option 'k' = 'spiral': not one of linear, rotary"),
    ({"v": [1, 2]}, lambda r: r.getfloatlist("v", count=3), "acr.toml: [rig.axes.x] option 'v' = [1, 2]: expected 3 numbers"),
    ({}, lambda r: r.getstr("port"), "acr.toml: [rig.axes.x] option 'port': missing"),
    ({"s": ""}, lambda r: r.getstr("s", allow_empty=False), "acr.toml: [rig.axes.x] option 's' = '': must not be empty"),
    ({"t": 3}, lambda r: r.getsection("t"), "acr.toml: [rig.axes.x] option 't': expected a table, got 3"),
])
def test_one_message_format(data, call, message):
    with pytest.raises(DriverConfigError) as e:
        call(ConfigReader(data, "rig.axes.x", source="acr.toml"))
    assert str(e.value) == message


def test_unknown_options_are_errors_naming_the_first_and_the_known():
    r = reader(speed_mm_s=3, sped_mm_s=4)
    r.getfloat("speed_mm_s")
    with pytest.raises(DriverConfigError) as e:
        r.check_unknown()
    assert str(e.value) == "acr.toml: [rig.axes.x] option 'sped_mm_s' = 4: unknown key 'sped_mm_s' (did you mean 'speed_mm_s'? known here: speed_mm_s)"


def test_nested_paths_and_the_callers_error_class():
    top = ConfigReader({"planes": [{"size_m": [1]}]}, "", source="s.toml", error=ConfigError)
    (plane,) = top.getsections("planes")
    with pytest.raises(ConfigError) as e:
        plane.getfloatlist("size_m", count=2)
    assert e.value.key == "planes[0].size_m"
    assert str(e.value).startswith("s.toml: [planes[0]] option 'size_m' = [1]: expected 2 numbers")


def test_make_policy_takes_the_settings_of_policy():
    p = make_policy(PolicySettings(method="i2acr", max_iterations=8, stop_translation_m=2e-3))
    assert isinstance(p, I2ACRPolicy) and p.config.max_iterations == 8 and p.config.stop_translation_m == 2e-3
    q = make_policy(PolicySettings(method="5pt-acr", max_iterations=12, init_step_m=0.01))
    assert isinstance(q, FivePointACRPolicy) and q.config.max_steps == 12 and q.config.init_S_m == 0.01
    assert isinstance(make_policy("5pt-acr"), FivePointACRPolicy)
    with pytest.raises(InputError, match="init_step_m applies to method 5pt-acr only"):
        make_policy(PolicySettings(method="i2acr", init_step_m=0.01))
    with pytest.raises(InputError, match="unknown ACR method 'bisect'"):
        make_policy(PolicySettings(method="bisect"))


def test_sim_run_honours_the_configs_policy(tmp_path):
    """`acr sim run` uses --config's [policy] (default config/sim.toml: max_iterations = 8,
    not the policy's default 10); another --method falls back to that method's defaults."""
    assert load_config(REPO / "config" / "sim.toml", env={}).policy.max_iterations == 8
    policy, _ = _settings(argparse.Namespace(config=None, method=None))
    assert policy.method == "i2acr" and make_policy(policy).config.max_iterations == 8
    cfg = tmp_path / "acr.toml"
    cfg.write_text('[rig]\ntype = "twin"\n[policy]\nmethod = "5pt-acr"\nmax_iterations = 5\ninit_step_mm = 20\n')
    policy, _ = _settings(argparse.Namespace(config=str(cfg), method=None))
    assert make_policy(policy).config.max_steps == 5 and make_policy(policy).config.init_S_m == pytest.approx(0.02)
    policy, _ = _settings(argparse.Namespace(config=str(cfg), method="i2acr"))
    assert policy == PolicySettings(method="i2acr")
