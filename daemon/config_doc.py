"""docs/CONFIG.md, generated from the config schema (daemon/config_schema.py).

``python -m acr.daemon.config_doc`` (``--check`` to only compare) renders every option of the
schema: its type, default, bounds or choices and meaning, in the schema's order. ``collect``
runs the section readers of daemon/config.py on empty tables through a reader that records
every option they read and with which bounds; a test holds that to the schema, so the
reference cannot drift from what the daemon accepts, and fails when the committed
docs/CONFIG.md differs from the generated text.
"""
from __future__ import annotations

import argparse
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

from acr.drivers.config_reader import REQUIRED, ConfigReader

from . import config as C
from .config_schema import EXAMPLE_SITE, OWN, RIG_SCHEMA, RULES, SCHEMA, show_bound
from .fleet.settings import parse_fleet

DOC_PATH: Final = Path(__file__).resolve().parents[1] / "docs" / "CONFIG.md"

SECTIONS: Final = {
    "daemon": "The service: directories, queueing, control connections, the pose after a crash.",
    "estimation": "The inspection procedure (daemon/inspection.py InspectionConfig); absent keys keep its defaults.",
    "estimation.features": "SIFT options (estimation/features.py FeatureConfig); absent keys keep its defaults.",
    "estimation.pose": "Relative-pose options (estimation/i2pe.py PoseConfig); absent keys keep its defaults.",
    "policy": "The ACR policy (estimation/acr_policy.py); absent keys keep the method's own defaults.",
    "recording": "Rerun recordings of every job (daemon/recorder.py), in the logs directory.",
    "retention": "What the daemon deletes (daemon/retention.py), at start and after every inspection.",
    f"sites.{EXAMPLE_SITE}": "One table per site the rig inspects; NAME is 1-64 letters, digits, '_' or '-'.",
    "rig": "Which rig (daemon/composition.py builds it; drivers/RIG_CONFIG.md has a full example). `for`: "
           "the options of that type only.",
    "rig.chain": "The kinematic chain, base to end effector (drivers/kinematics.py, which also reads the "
                 "twin's scene files).",
    "rig.chain.axes[]": "One `[[rig.chain.axes]]` per joint, base first.",
    "rig.axes.NAME": "One table per chain axis; `for`: the drivers (and axis kind) an option belongs to. "
                     "Linear axes are written in mm, rotary in deg; the drivers take SI.",
    "rig.camera": "The triggered camera (type hardware); `for`: the sources an option belongs to.",
    "rig.trigger": "The trigger board (type hardware).",
    "fleet": "Events to the fleet's MQTT broker, artifacts to its S3-compatible store, through a durable "
             "outbox (docs/FLEET.md). Absent: the rig keeps everything to itself.",
}

@dataclass(frozen=True)
class Read:
    """One option as the validator read it."""

    key: str                     # dotted key path
    kind: str                    # "string", "integer", ...
    default: Any                 # REQUIRED when required, None when absent keeps a default elsewhere
    constraint: str              # bounds or choices, "" when none


class _Recorder(ConfigReader):
    """A ConfigReader that records every option the validator asks for and answers its default."""

    def __init__(self, data: Any, path: str, seen: list[Read]) -> None:
        super().__init__(data, path, error=C.ConfigError)
        self.seen = seen

    def _note(self, option: str, kind: str, default: Any, constraint: str = "") -> None:
        key = self.key_path(option)
        if all(o.key != key for o in self.seen):
            self.seen.append(Read(key, kind, default, constraint))

    def child(self, data: Any, name: str) -> "ConfigReader":
        return _Recorder(data, self.key_path(name), self.seen)

    def getstr(self, option, default=REQUIRED, *, allow_empty=True):
        self._note(option, "string", default, "" if allow_empty else "not empty")
        return super().getstr(option, default, allow_empty=allow_empty)

    def getchoice(self, option, choices: Sequence[str] | Mapping[str, Any], default=REQUIRED):
        self._note(option, "string", default, "one of " + ", ".join(repr(c) for c in choices))
        return super().getchoice(option, choices, default)

    def getboolean(self, option, default=REQUIRED):
        self._note(option, "boolean", default)
        return super().getboolean(option, default)

    def getint(self, option, default=REQUIRED, *, minval=None, maxval=None):
        self._note(option, "integer", default, _bounds(minval, maxval, None, None, show=lambda v: f"{int(v)}"))
        return super().getint(option, default, minval=minval, maxval=maxval)

    def getfloat(self, option, default=REQUIRED, *, minval=None, maxval=None, above=None, below=None):
        self._note(option, "number", default, _bounds(minval, maxval, above, below))
        return super().getfloat(option, default, minval=minval, maxval=maxval, above=above, below=below)

    def getfloatlist(self, option, default=REQUIRED, *, count=None, minval=None, maxval=None):
        self._note(option, f"array of {count} numbers" if count else "array of numbers", default,
                   _bounds(minval, maxval, None, None))
        return super().getfloatlist(option, default, count=count, minval=minval, maxval=maxval)

    def getsection(self, option, default=REQUIRED):
        if any(o.key == self.key_path(option) for o in SCHEMA):   # a table that is one option (safe_pose)
            self._note(option, "table", default)
        return super().getsection(option, default)


def _bounds(minval, maxval, above, below, show=show_bound) -> str:
    parts = []
    if minval is not None:
        parts.append(f">= {show(minval)}")
    if above is not None:
        parts.append(f"> {show(above)}")
    if maxval is not None:
        parts.append(f"<= {show(maxval)}")
    if below is not None:
        parts.append(f"< {show(below)}")
    return ", ".join(parts)


def collect() -> list[Read]:
    """Every option the validator reads, in its order, by running its section readers."""
    seen: list[Read] = []
    base = Path("/etc/acr")
    C._daemon(_Recorder({}, "daemon", seen), base, {})
    C._estimation(_Recorder({}, "estimation", seen))
    C._policy(_Recorder({}, "policy", seen))
    C._recording(_Recorder({}, "recording", seen))
    C._retention(_Recorder({}, "retention", seen))
    C._sites(_Recorder({EXAMPLE_SITE: {}}, "sites", seen))
    # required keys answered so that the section's own cross-checks pass
    parse_fleet(_Recorder({"rig": "r", "broker": "mqtts://broker"}, "fleet", seen), base, {})
    return seen


def builtin_default(key: str) -> Any:
    """The default the module behind an option with default OWN uses: the dataclass field of the
    same name (``_mm`` keys: the ``_m`` field, shown in mm); None when it depends on more (the policy)."""
    import dataclasses

    from acr.estimation.features import FeatureConfig
    from acr.estimation.i2pe import PoseConfig

    from .inspection import InspectionConfig

    owners = {"estimation": InspectionConfig, "estimation.features": FeatureConfig, "estimation.pose": PoseConfig}
    table, _, name = key.rpartition(".")
    owner = owners.get(table)
    if owner is None:
        return None
    fields = {f.name: f.default for f in dataclasses.fields(owner)}
    if name.endswith("_mm") and name[:-3] + "_m" in fields:
        v = fields[name[:-3] + "_m"]
        if v is dataclasses.MISSING:
            return None
        return round(v * 1e3, 6) if isinstance(v, (int, float)) else tuple(round(x * 1e3, 6) for x in v)
    v = fields.get(name, dataclasses.MISSING)
    return None if v is dataclasses.MISSING else v


def _show_default(value: Any, key: str = "") -> str:
    if value is REQUIRED:
        return "required"
    if value is OWN:
        builtin = builtin_default(key)
        return "(method's own)" if builtin is None else _show_default(builtin)
    if value is None:
        return "unset"
    if isinstance(value, tuple):
        return "`[" + ", ".join(f"{x:g}" for x in value) + "]`"
    if isinstance(value, bool):
        return "`true`" if value else "`false`"
    if isinstance(value, str):
        return f'`"{value}"`'
    if isinstance(value, dict):
        return "`{}`"
    return f"`{value:g}`" if isinstance(value, float) else f"`{value}`"


def _rules(table: str) -> list[str]:
    return [f"Rules over several options: {RULES[table]}.", ""] if table in RULES else []


def render() -> str:
    lines = ["# Configuration reference", "",
             "<!-- generated by `python -m acr.daemon.config_doc` from daemon/config_schema.py; do not edit by hand -->",
             "",
             "One TOML file (`acr daemon --config FILE`; `config/sim.toml` and `config/example-hardware.toml` "
             "are examples), validated at start: an unknown table or key, a wrong type or a value out of "
             "bounds is an error naming the key, and the daemon exits 78 (systemd does not restart it). "
             "Units are in the key names (`_mm`, `_deg`, `_s`); relative directories are relative to the "
             "config file. Defaults of `[policy]` keys depend on the method (estimation/acr_policy.py).",
             ""]
    tables: dict[str, list] = {}
    for o in SCHEMA:
        tables.setdefault(o.table, []).append(o)
    for table, opts in tables.items():
        lines += [f"## [{table}]", "", SECTIONS.get(table, ""), "", *_rules(table),
                  "| key | type | default | allowed | meaning |", "| --- | --- | --- | --- | --- |"]
        for o in opts:
            lines.append(f"| `{o.name}` | {o.kind.label} | {_show_default(o.default, o.key)} | "
                         f"{o.constraint or '-'} | {o.doc} |")
        lines.append("")
    rig: dict[str, list] = {}
    for o in RIG_SCHEMA:
        rig.setdefault(o.table, []).append(o)
    for table, opts in rig.items():
        lines += [f"## [{table}]", "", SECTIONS.get(table, ""), ""]
        lines += _rules(table)
        lines += ["| key | for | type | default | allowed | meaning |", "| --- | --- | --- | --- | --- | --- |"]
        for o in opts:
            where = ", ".join(o.variants) + (f" ({o.axis_kind})" if o.axis_kind else "")
            unit = f" ({o.unit})" if o.unit and o.unit not in o.name else ""
            lines.append(f"| `{o.name}` | {where or 'all'} | {o.kind.label}{unit} | {_show_default(o.default, o.key)} | "
                         f"{o.constraint or '-'} | {o.doc} |")
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m acr.daemon.config_doc", description=__doc__.splitlines()[0])
    p.add_argument("--check", action="store_true", help="exit 1 if docs/CONFIG.md is not up to date")
    p.add_argument("--output", type=Path, default=DOC_PATH)
    args = p.parse_args(argv)
    text = render()
    if args.check:
        current = args.output.read_text() if args.output.exists() else ""
        if current != text:
            print(f"{args.output} is out of date: run python -m acr.daemon.config_doc", file=sys.stderr)
            return 1
        return 0
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(text)
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
