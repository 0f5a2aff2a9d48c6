"""The config schema (daemon/config_schema.py) is the one owner of every option's bounds: the
validator reads exactly its options with its bounds, no other code of the daemon, the estimation
core or the [rig] table's readers (drivers/, the composition root) writes a user-facing bound, the
estimation dataclasses and the drivers take what they are given, and a bad value gets the same
one-line error whether it comes from a file or from code."""
from __future__ import annotations

import ast
import math
import re
from pathlib import Path

import pytest

from acr.daemon import config_doc, exit_codes
from acr.daemon.cli import main
from acr.daemon.config import load_config
from acr.daemon.config_schema import BY_KEY, OWN, RIG_SCHEMA, SCHEMA, Kind, Option, validated
from acr.daemon.errors import ConfigError
from acr.drivers.config_reader import REQUIRED as REQUIRED_VALUE, ConfigReader
from acr.estimation.settings import users_of

REPO = Path(__file__).resolve().parents[1]
# The getter keywords that carry a bound (drivers/config_reader.py).
BOUND_KEYWORDS = {"minval", "maxval", "above", "below"}
# The schema, the reader that takes its bounds and the docs' recording reader (passes them through).
OTHER_TABLES = {"daemon/config_schema.py", "daemon/config_doc.py", "drivers/config_reader.py"}
# Folders (and files) whose config reads take no bound of their own: the daemon's, the estimation
# core's and the [rig] table's (drivers/, the composition root, the twin's axis driver); the twin's
# scene files (twin/scene.py) are their own format with their own bounds (twin/SCENES.md).
CHECKED = ("daemon", "estimation", "drivers", "twin/virtual_axis.py")
BOUNDED = [o for o in SCHEMA if o.lo is not None or o.hi is not None or o.kind is Kind.CHOICE]
RIG_BOUNDED = [o for o in RIG_SCHEMA if not o.reader and (o.lo is not None or o.hi is not None or
                                                         o.kind is Kind.CHOICE)]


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
    for folder in CHECKED:
        paths = [root / folder] if folder.endswith(".py") else sorted((root / folder).rglob("*.py"))
        for path in paths:
            rel = path.relative_to(root).as_posix()
            if rel in OTHER_TABLES:
                continue
            for node in ast.walk(ast.parse(path.read_text(), rel)):
                if isinstance(node, ast.Call):
                    hits += [f"{rel}:{node.lineno} {k.arg}=" for k in node.keywords if k.arg in BOUND_KEYWORDS]
    return hits


def test_no_bound_is_written_outside_the_schema():
    """daemon/, estimation/ and the [rig] table's readers (drivers/, daemon/composition.py, the
    twin's axis driver) pass no bound to a config getter but in the schema. Before the [rig]
    options were in it: 84 (composition 26, cia402 24, modbus 20, virtual axis 12, kinematics 2)."""
    assert _bounds_outside_the_schema(REPO) == []


def test_the_bound_finder_sees_a_planted_bound(tmp_path):
    (tmp_path / "drivers" / "axes").mkdir(parents=True)
    (tmp_path / "drivers" / "axes" / "x.py").write_text("r.getint('node_id', minval=1, maxval=127)\n")
    for folder in ("daemon", "estimation", "twin"):
        (tmp_path / folder).mkdir()
    (tmp_path / "twin" / "virtual_axis.py").write_text("r.getfloat('settle_s', above=0.0)\n")
    assert _bounds_outside_the_schema(tmp_path) == ["drivers/axes/x.py:1 minval=", "drivers/axes/x.py:1 maxval=",
                                                    "twin/virtual_axis.py:1 above="]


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


@pytest.mark.parametrize("method", sorted(BY_KEY["policy.method"].choices))
def test_every_policy_the_schema_admits_is_built(method, tmp_path):
    """procedures._make_policy has no error wrapper: a [policy] the config read accepts, each
    option at either bound, is a policy (make_policy refuses only what the read refuses)."""
    from acr.daemon.procedures import _make_policy
    from acr.estimation.settings import users_of

    opts = [o for o in SCHEMA if o.table == "policy" and o.name != "method" and method in users_of(o.field)]
    assert opts
    for edge in ("lo", "hi"):
        lines = [f'method = "{method}"']
        for o in opts:
            v = getattr(o, edge) if getattr(o, edge) is not None else o.lo
            if o.kind is Kind.VECTOR3:
                lines.append(f"{o.name} = [{v}, 0.0, 0.0]")
            elif o.kind is Kind.CHOICE:
                lines.append(f'{o.name} = "{o.choices[0 if edge == "lo" else -1]}"')
            else:
                lines.append(f"{o.name} = {int(v) if o.kind is Kind.INTEGER else float(v)}")
        cfg = tmp_path / f"{edge}.toml"
        cfg.write_text('[rig]\ntype = "twin"\n[policy]\n' + "\n".join(lines) + "\n")
        assert _make_policy(load_config(cfg, env={})) is not None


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


# -- the [rig] table --------------------------------------------------------------------------
HARDWARE = REPO / "config" / "example-hardware.toml"
# A valid table per (driver, axis kind) and the chain axis it stands in for; per camera source.
AXES = {
    ("cia402", "linear"): ("x", None),
    ("cia402", "rotary"): ("yaw", {"driver": "cia402", "interface": "virtual", "channel": "c", "node_id": 9,
                                   "kind": "rotary", "increments_per_deg": 1000, "travel_min_deg": -30,
                                   "travel_max_deg": 30, "speed_deg_s": 6, "accel_deg_s2": 20}),
    ("modbus-tcp", "rotary"): ("yaw", None),
    ("modbus-rtu", "rotary"): ("roll", None),
    ("twin", "linear"): ("x", {"driver": "twin", "kind": "linear", "travel_min_mm": -200, "travel_max_mm": 200,
                               "speed_mm_s": 25, "accel_mm_s2": 60}),
    ("twin", "rotary"): ("yaw", {"driver": "twin", "kind": "rotary", "travel_min_deg": -30, "travel_max_deg": 30,
                                 "speed_deg_s": 6, "accel_deg_s2": 20}),
}
CAMERAS = {"v4l2": {}, "gphoto2": {}, "genicam": {"cti": "maker.cti"}}


def _rig_case(o: Option) -> tuple[dict, str, dict, str, str]:
    """(a valid [rig] table, the key path of o's table in it, that table, variant, axis kind)."""
    import copy
    import tomllib

    rig = copy.deepcopy(tomllib.loads(HARDWARE.read_text())["rig"])
    variant = o.variants[0] if o.variants else ""
    if o.table == "rig":
        if variant in ("twin", "emulated"):
            rig = {"type": variant, "scene": "ci_small"}
        return rig, "rig", rig, variant or "hardware", ""
    if o.table == "rig.axes.NAME":
        kind = o.axis_kind or ("rotary" if variant.startswith("modbus") else "linear")
        name, table = AXES[(variant or "cia402", kind)]
        if table is not None:
            rig["axes"][name] = dict(table)
        return rig, f"rig.axes.{name}", rig["axes"][name], variant or "cia402", kind
    sub = o.table.rpartition(".")[2]
    if sub == "camera" and variant and variant != "hot-folder":
        rig["camera"] = {"source": variant, "intrinsics": rig["camera"]["intrinsics"], **CAMERAS[variant]}
    return rig, o.table, rig[sub], variant, ""


@pytest.mark.parametrize("o", RIG_BOUNDED, ids=lambda o: f"{o.key}[{','.join(o.variants)}{o.axis_kind}]")
def test_rig_code_and_file_get_the_same_one_line_error(o):
    """A [rig] option out of bounds: validated() and the composition root's reading of the whole
    [rig] table (`acr config check`) give the same one line, naming the table as written."""
    from acr.daemon.composition import check_rig
    from acr.drivers.errors import DriverConfigError

    rig, path, table, variant, kind = _rig_case(o)
    check_rig(rig, base_dir=HARDWARE.parent)                 # valid as built
    bad = _outside(o)
    table[o.name] = bad
    with pytest.raises(ConfigError) as from_code:
        validated(o.table, table, variant=variant, axis_kind=kind)
    message = str(from_code.value).removesuffix(f" (hint: {ConfigError.default_hint})")   # the daemon's hint
    assert "\n" not in message and message.startswith(f"[{o.table}] option '{o.name}'"), message
    with pytest.raises(DriverConfigError) as from_file:
        check_rig(rig, base_dir=HARDWARE.parent)
    assert str(from_file.value) == message.replace(f"[{o.table}]", f"[{path}]")


def test_a_bad_rig_value_is_exit_78_and_one_line(tmp_path, capsys):
    cfg = tmp_path / "acr.toml"
    text = HARDWARE.read_text().replace('intrinsics = "K.example.json"', f'intrinsics = "{HARDWARE.parent}/K.example.json"')
    cfg.write_text(text.replace("node_id = 2\n", "node_id = 128\n", 1))
    assert main(["config", "check", str(cfg)]) == exit_codes.CONFIG
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{cfg}: [rig.axes.y] option 'node_id' = 128: must be <= 127" in err


def test_rig_values_are_handed_over_in_si():
    v = validated("rig.axes.NAME", {"driver": "modbus-tcp", "host": "h", "travel_min_deg": -30, "travel_max_deg": 30,
                                    "speed_deg_s": 6, "accel_deg_s2": 20}, variant="modbus-tcp", axis_kind="rotary")
    assert v["travel_max"] == pytest.approx(math.radians(30)) and v["speed"] == pytest.approx(math.radians(6))
    assert v["following_window"] == pytest.approx(math.radians(0.5)) and v["port"] == 502
    v = validated("rig.axes.NAME", {"driver": "cia402", "interface": "virtual", "channel": "c", "node_id": 1,
                                    "kind": "linear", "increments_per_mm": 1000, "travel_min_mm": -1,
                                    "travel_max_mm": 1, "speed_mm_s": 5, "accel_mm_s2": 5},
                  variant="cia402", axis_kind="linear")
    assert v["increments_per_unit"] == pytest.approx(1e6) and v["speed"] == pytest.approx(5e-3)


def _variant_cases():
    yield from (("rig.axes.NAME", d, k) for d, k in AXES)
    yield from (("rig.camera", s, "") for s in ("hot-folder", *CAMERAS))
    yield from (("rig", t, "") for t in ("twin", "emulated", "hardware"))


@pytest.mark.parametrize("table,variant,kind", list(_variant_cases()), ids=lambda x: str(x))
def test_a_table_takes_exactly_the_options_of_its_variant(table, variant, kind):
    """Option.variants / axis_kind are what the readers accept: every option of the driver (camera
    source, rig type) with its default is read, and any other option of the table is unknown."""
    from acr.daemon.composition import check_rig
    from acr.daemon.config_schema import applies
    from acr.drivers.errors import DriverConfigError

    probe = Option(f"{table}.probe", Kind.STRING, "", variants=(variant,), axis_kind=kind)
    rig, path, section, _, _ = _rig_case(probe)
    opts = [o for o in RIG_SCHEMA if o.table == table and not o.reader]
    own = {o.name for o in opts if applies(o, variant, kind)}
    for o in opts:
        if o.name in own and o.name not in section and o.default not in (REQUIRED_VALUE, OWN, None):
            section[o.name] = list(o.default) if isinstance(o.default, tuple) else o.default
    check_rig(rig, base_dir=HARDWARE.parent)
    for name in sorted({o.name for o in opts} - own):
        section[name] = 1
        with pytest.raises(DriverConfigError, match=rf"^\[{re.escape(path)}\] option '{name}' = 1: unknown key"):
            check_rig(rig, base_dir=HARDWARE.parent)
        del section[name]


def test_the_chain_reader_reads_exactly_the_declared_chain_options():
    """[rig.chain] is read by drivers/kinematics.py (the twin's scene files share it); the
    schema declares its options for the docs: the two must name the same keys."""
    from acr.drivers.kinematics import KinematicChain

    class Seen(ConfigReader):
        def __init__(self, data, path, seen: set[str]) -> None:
            super().__init__(data, path)
            self.seen = seen

        def child(self, data, name):
            return Seen(data, self.key_path(name), self.seen)

        def get(self, option, default=REQUIRED_VALUE):
            self.seen.add(re.sub(r"\[\d+\]", "[]", self.key_path(option)))
            return super().get(option, default)

    seen: set[str] = set()
    KinematicChain.from_config(Seen({"axes": [{"name": "x", "type": "linear", "axis": [1, 0, 0], "limits_mm": [-1, 1]},
                                              {"name": "r", "type": "rotary", "axis": [0, 0, 1], "limits_deg": [-9, 9]}]},
                                    "rig.chain", seen))
    declared = {o.key for o in RIG_SCHEMA if o.reader == "drivers/kinematics.py"}
    assert seen - {"rig.chain.axes"} == declared
