"""The config schema (daemon/config_schema.py) is the one owner of every option's bounds: the
validator reads exactly its options with its bounds, no other code of the daemon or the
estimation core writes a user-facing bound, the estimation dataclasses take what they are given,
and a bad value gets the same one-line error whether it comes from a file or from code."""
from __future__ import annotations

import ast
import math
from pathlib import Path

import pytest

from acr.daemon import config_doc, exit_codes
from acr.daemon.cli import main
from acr.daemon.config import load_config
from acr.daemon.config_schema import BY_KEY, OWN, SCHEMA, Kind, Option, validated
from acr.daemon.errors import ConfigError
from acr.estimation.settings import users_of

REPO = Path(__file__).resolve().parents[1]
# The getter keywords that carry a bound (drivers/config_reader.py).
BOUND_KEYWORDS = {"minval", "maxval", "above", "below"}
# Files of daemon/ that pass bounds but not the daemon config's: the [rig] table's reader (the
# drivers' options, drivers/RIG_CONFIG.md) and the docs' recording reader (passes them through).
OTHER_TABLES = {"daemon/config_schema.py", "daemon/composition.py", "daemon/config_doc.py"}
BOUNDED = [o for o in SCHEMA if o.lo is not None or o.hi is not None or o.kind is Kind.CHOICE]


def _outside(o: Option):
    """A value of the option's type that its bounds refuse (as a config file writes it)."""
    if o.kind is Kind.CHOICE:
        return "no-such-" + o.name
    if o.kind is Kind.VECTOR3:
        return [0.0, 0.0, 0.0] if o.lo > 0 else [o.hi * 2, 0.0, 0.0]
    if o.kind is Kind.POSE:
        return {"x_mm": 1e12}
    if o.lo is not None:
        v = o.lo if o.lo_open else o.lo - 1
    else:
        v = o.hi if o.hi_open else o.hi + 1
    return int(v) if o.kind is Kind.INTEGER else float(v)


def test_the_validator_reads_exactly_the_schemas_options_in_its_order():
    read = config_doc.collect()            # what daemon/config.py's section readers ask for
    assert [r.key for r in read] == [o.key for o in SCHEMA]
    assert [r.kind for r in read] == [o.kind.label for o in SCHEMA]
    by_key = {r.key: r for r in read}
    for o in SCHEMA:
        if o.kind in (Kind.INTEGER, Kind.NUMBER):     # the getters got the schema's bounds
            assert by_key[o.key].constraint == o.constraint, o.key


def _bounds_outside_the_schema(root: Path) -> list[str]:
    hits = []
    for folder in ("daemon", "estimation"):
        for path in sorted((root / folder).rglob("*.py")):
            rel = path.relative_to(root).as_posix()
            if rel in OTHER_TABLES:
                continue
            for node in ast.walk(ast.parse(path.read_text(), rel)):
                if isinstance(node, ast.Call):
                    hits += [f"{rel}:{node.lineno} {k.arg}=" for k in node.keywords if k.arg in BOUND_KEYWORDS]
    return hits


def test_no_bound_is_written_outside_the_schema():
    """daemon/ and estimation/ pass no bound to a config getter but in the schema (the drivers'
    [rig] table and the twin's scene files have their own)."""
    assert _bounds_outside_the_schema(REPO) == []


@pytest.mark.parametrize("o", [o for o in BOUNDED if o.table in ("estimation", "estimation.features",
                                                                  "estimation.pose", "policy")], ids=lambda o: o.key)
def test_estimation_dataclasses_take_values_unchecked(o):
    """The schema refuses a value out of bounds; the dataclass it feeds does not check it again."""
    from acr.daemon.inspection import InspectionConfig
    from acr.estimation.features import FeatureConfig
    from acr.estimation.i2pe import PoseConfig
    from acr.estimation.policies import PolicySettings, make_policy

    bad = _outside(o)
    with pytest.raises(ConfigError):
        validated(o.table, {o.name: bad})
    si = tuple(bad) if isinstance(bad, list) else bad
    if o.unit == "mm":
        si = tuple(x * 1e-3 for x in si) if isinstance(si, tuple) else si * 1e-3
    elif o.unit == "deg":
        si = math.radians(si)
    if o.table == "policy":
        if o.name == "method":
            return                         # a method name is a dispatch, not a bound
        make_policy(PolicySettings(method=users_of(o.field)[0], **{o.field: si}))
    else:
        owner = {"estimation": InspectionConfig, "estimation.features": FeatureConfig,
                 "estimation.pose": PoseConfig}[o.table]
        owner(**{o.field: si})


def test_the_recorder_takes_its_values_unchecked(tmp_path):
    from acr.daemon.recorder import RerunRecorder

    rec = RerunRecorder(tmp_path, "north-wall", image_max_side=4)       # [recording] refuses 4
    rec.close()


# What a table needs besides the option tried.
REQUIRED = {"fleet": {"rig": "r", "broker": "mqtts://broker"}}


@pytest.mark.parametrize("o", BOUNDED, ids=lambda o: o.key)
def test_code_and_file_get_the_same_one_line_error(o, tmp_path):
    bad = _outside(o)
    with pytest.raises(ConfigError) as from_code:
        validated(o.table, {**REQUIRED.get(o.table, {}), o.name: bad})
    message = str(from_code.value)
    assert "\n" not in message and message.startswith(f"[{o.table}] option '{o.name}'")
    table = o.table.replace("sites.NAME", "sites.north")
    value = ("{ " + ", ".join(f"{k} = {v!r}" for k, v in bad.items()) + " }" if isinstance(bad, dict)
             else f'"{bad}"' if isinstance(bad, str) else repr(bad))
    extra = "".join(f'{k} = "{v}"\n' for k, v in REQUIRED.get(o.table, {}).items())
    cfg = tmp_path / "acr.toml"
    cfg.write_text(f'[rig]\ntype = "twin"\n[{table}]\n{extra}{o.name} = {value}\n')
    with pytest.raises(ConfigError) as from_file:
        load_config(cfg, env={})
    if o.kind is not Kind.POSE:
        assert str(from_file.value) == f"{cfg}: " + message.replace("sites.NAME", "sites.north")


def test_a_bad_estimation_value_is_exit_78_and_one_line(tmp_path, capsys):
    cfg = tmp_path / "acr.toml"
    cfg.write_text('[rig]\ntype = "twin"\n[estimation.features]\nworking_max_side = 10\n')
    assert main(["config", "check", str(cfg)]) == exit_codes.CONFIG
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "[estimation.features] option 'working_max_side' = 10: must be >= 64" in err


def test_validated_hands_over_si_by_field_name():
    assert validated("policy", {"max_step_mm": 30, "stop_rotation_deg": 0.5}) == \
        {"method": "i2acr", "max_step_m": pytest.approx(0.03), "stop_rotation_rad": pytest.approx(math.radians(0.5))}
    assert validated("estimation", {"aux_translation_mm": [40, 0, 0]}) == {"aux_translation_m": pytest.approx((0.04, 0, 0))}
    assert BY_KEY["estimation.features.working_max_side"].default is OWN
    with pytest.raises(ConfigError, match=r"unknown key 'working_max_sid' \(did you mean 'working_max_side'"):
        validated("estimation.features", {"working_max_sid": 960})
