"""docs/CONFIG.md, generated from the config validator itself.

``python -m acr.daemon.config_doc`` (``--check`` to only compare) runs the section readers of
daemon/config.py on empty tables through a reader that records every option they read: its
type, default, bounds and choices come from the validator's own calls, so the reference cannot
drift from what the daemon accepts. Only the one-line descriptions live here (DESCRIPTIONS); a
test fails when an option has none or a description names an option the validator no longer
reads, and when the committed docs/CONFIG.md differs from the generated text.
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
from .fleet.settings import parse_fleet

DOC_PATH: Final = Path(__file__).resolve().parents[1] / "docs" / "CONFIG.md"
EXAMPLE_SITE: Final = "NAME"           # [sites.NAME] in the reference

SECTIONS: Final = {
    "daemon": "The service: directories, queueing, control connections, the pose after a crash.",
    "estimation": "The inspection procedure (daemon/inspection.py InspectionConfig); absent keys keep its defaults.",
    "estimation.features": "SIFT options (estimation/features.py FeatureConfig); absent keys keep its defaults.",
    "estimation.pose": "Relative-pose options (estimation/i2pe.py PoseConfig); absent keys keep its defaults.",
    "policy": "The ACR policy (estimation/acr_policy.py); absent keys keep the method's own defaults.",
    "recording": "Rerun recordings of every job (daemon/recorder.py), in the logs directory.",
    "retention": "What the daemon deletes (daemon/retention.py), at start and after every inspection.",
    f"sites.{EXAMPLE_SITE}": "One table per site the rig inspects; NAME is 1-64 letters, digits, '_' or '-'.",
    "fleet": "Events to the fleet's MQTT broker, artifacts to its S3-compatible store, through a durable "
             "outbox (docs/FLEET.md). Absent: the rig keeps everything to itself.",
}

DESCRIPTIONS: Final = {
    "daemon.state_dir": "reference store, results, persisted state; $STATE_DIRECTORY wins (systemd StateDirectory=)",
    "daemon.logs_dir": "Rerun recordings; $LOGS_DIRECTORY wins (systemd LogsDirectory=)",
    "daemon.runtime_dir": "the control socket control.sock; $RUNTIME_DIRECTORY wins (systemd RuntimeDirectory=)",
    "daemon.queue_inspections": "true: an inspection asked for while a job runs waits its turn; false: refused (busy)",
    "daemon.max_queue": "inspections waiting at most (queue_inspections = true)",
    "daemon.safe_pose": "axis positions to return to after a crash, keyed <axis>_<unit> (mm, m, deg, rad), "
                        "e.g. { x_mm = 0, pan_deg = 0 }, each in its axis' unit (mm/m linear, deg/rad rotary) and "
                        "within its travel (checked by `acr config check` and at start); empty: just stop",
    "daemon.max_clients": "concurrent control connections (one more is answered busy)",
    "daemon.client_timeout_s": "read/write timeout of one control connection",
    "estimation.pose_method": "relative pose method: \"\" (the policy's own), i2pe, 5pt, deh",
    "estimation.depth_route": "reference depth for the absolute scale: ref-aux (the reference's aux pair) "
                              "or init (a known first move)",
    "estimation.aux_translation_mm": "stage translation [x, y, z] of the reference's aux capture, ee frame",
    "estimation.reference_planes": "segment plane regions of the reference at capture (two-view; the survey's "
                                   "planes replace them when the survey runs)",
    "estimation.survey_views": "reference survey views beyond the aux view (0: off, one-aux reference), "
                               "pure stage translations of ~distance/30 in ee x and y (estimation/survey.py)",
    "estimation.survey_max_baseline_mm": "largest survey translation from the reference pose; the travel limits "
                                         "halve any they refuse",
    "estimation.afd_every_iteration": "compute the AFD on every iteration (false: only on the last)",
    "estimation.capture_timeout_s": "longest wait for one frame after the trigger",
    "estimation.move_timeout_s": "longest wait for one motion to be in position",
    "estimation.features.working_max_side": "longest image side SIFT works at (outputs stay full resolution)",
    "estimation.features.max_features": "keypoints kept per image (0: all)",
    "estimation.features.root_sift": "RootSIFT descriptors",
    "estimation.features.contrast_threshold": "SIFT contrast threshold",
    "estimation.features.edge_threshold": "SIFT edge threshold",
    "estimation.features.min_features": "fewer keypoints than this is an error (too little texture)",
    "estimation.features.normalise": "image normalisation before SIFT",
    "estimation.pose.plane_source": "where plane regions come from",
    "estimation.pose.homography_px_at_1920": "homography inlier threshold, px at 1920 px width",
    "estimation.pose.min_plane_inliers": "matches a plane needs to count",
    "estimation.pose.guided_rounds": "rounds of guided matching",
    "estimation.pose.guided_radius_px_at_1920": "guided matching search radius, px at 1920 px width",
    "estimation.pose.guided_ratio": "ratio test of guided matching",
    "estimation.pose.final_inlier_px_at_1920": "final inlier threshold, px at 1920 px width",
    "estimation.pose.joint_refinement": "refine all planes' pose jointly",
    "estimation.pose.retry_normalise": "normalisation of the retry when no model is found",
    "policy.method": "ACR method (i2acr, 5pt-acr, i2acr-he, ...)",
    "policy.max_iterations": "iteration cap",
    "policy.stop_translation_mm": "stop when the estimated step is below this",
    "policy.stop_rotation_deg": "stop when the estimated rotation is below this",
    "policy.scale_route": "i2acr: absolute scale route (auto, eq15, fixed-depth)",
    "policy.init_translation_mm": "i2acr: the known first step [x, y, z], ee frame",
    "policy.init_step_mm": "5pt-acr: the first guessed step",
    "policy.init_angle_bound_deg": "5pt-acr: bound of the first rotation guess",
    "policy.max_step_mm": "i2acr: the largest camera step commanded (3x the largest expected disturbance); a larger estimate is re-measured, then the job stops safely",
    "policy.max_step_deg": "i2acr: the largest camera rotation commanded (as max_step_mm)",
    "recording.enabled": "write a recording per job",
    "recording.image_max_side": "longest side of the images shown in recordings",
    "recording.live_url": "also stream to a Rerun viewer (rerun+http://host:9876/proxy); \"\": off",
    "retention.keep_days": "delete results and inspection recordings older than this (0: keep all)",
    "retention.keep_min_results": "each site's newest results kept whatever their age",
    "retention.max_recordings_mb": "total size cap of the recordings in logs_dir (0: none); the oldest "
                                   "inspection recordings are deleted first, each site's newest and every "
                                   "reference recording kept",
    "recording.min_free_mb": "refuse to start a job (kind 'disk') with less free space on the logs or state "
                             "file system (0: off)",
    f"sites.{EXAMPLE_SITE}.keep_days": "this site's retention.keep_days (unset: the global one)",
    f"sites.{EXAMPLE_SITE}.note": "shown by `acr sites`",
    f"sites.{EXAMPLE_SITE}.schedule": "OnCalendar= expression shown by `acr sites`; the timer drop-in runs it "
                                      "(systemd/README.md)",
    "fleet.rig": "this rig's name: one MQTT topic level and the first part of every object key",
    "fleet.broker": "the broker: mqtts://host[:port] (mqtt:// only with insecure = true)",
    "fleet.store_endpoint": "the S3-compatible store: https://host[:port] (http:// only with insecure = true); "
                            "\"\": no uploads. Credentials: boto3's standard chain (environment, shared file)",
    "fleet.bucket": "the bucket artifacts go to (required with store_endpoint)",
    "fleet.insecure": "true: allow mqtt:// and http:// (clear text; a closed test network only)",
    "fleet.ca_file": "CA bundle (PEM) the broker's and the store's certificates are checked against; \"\": the system's",
    "fleet.client_cert": "TLS client certificate (PEM) for the broker",
    "fleet.client_key": "its key: a secret file, relative names in $CREDENTIALS_DIRECTORY (LoadCredential=)",
    "fleet.username": "broker user name (\"\": none)",
    "fleet.password_file": "file whose first line is the broker password; relative names in $CREDENTIALS_DIRECTORY",
    "fleet.upload_recordings": "upload each job's Rerun recording (the largest artifact)",
    "fleet.outbox_max_items": "events and uploads the outbox holds at most; at 80 % the journal warns, "
                              "at the cap new ones are dropped",
    "fleet.outbox_max_mb": "payload bytes the outbox holds at most (files to upload are not copied)",
    "fleet.heartbeat_s": "the retained status is refreshed this often (its time is the rig's last seen)",
    "fleet.retry_max_s": "longest wait between two attempts to reach the broker or the store",
}


@dataclass(frozen=True)
class Option:
    key: str                     # dotted key path
    kind: str                    # "string", "integer", ...
    default: Any                 # REQUIRED when required
    constraint: str              # bounds or choices, "" when none


class _Recorder(ConfigReader):
    """A ConfigReader that records every option the validator asks for and answers its default."""

    def __init__(self, data: Any, path: str, seen: list[Option]) -> None:
        super().__init__(data, path, error=C.ConfigError)
        self.seen = seen

    def _note(self, option: str, kind: str, default: Any, constraint: str = "") -> None:
        key = self.key_path(option)
        if all(o.key != key for o in self.seen):
            self.seen.append(Option(key, kind, default, constraint))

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
        self._note(option, "integer", default, _bounds(minval, maxval, None, None))
        return super().getint(option, default, minval=minval, maxval=maxval)

    def getfloat(self, option, default=REQUIRED, *, minval=None, maxval=None, above=None, below=None):
        self._note(option, "number", default, _bounds(minval, maxval, above, below))
        return super().getfloat(option, default, minval=minval, maxval=maxval, above=above, below=below)

    def getfloatlist(self, option, default=REQUIRED, *, count=None, minval=None, maxval=None):
        self._note(option, f"array of {count} numbers" if count else "array of numbers", default,
                   _bounds(minval, maxval, None, None))
        return super().getfloatlist(option, default, count=count, minval=minval, maxval=maxval)

    def getsection(self, option, default=REQUIRED):
        if self.key_path(option) in DESCRIPTIONS:            # a table documented as one option (safe_pose)
            self._note(option, "table", default)
        return super().getsection(option, default)


def _bounds(minval, maxval, above, below) -> str:
    parts = []
    if minval is not None:
        parts.append(f">= {minval:g}")
    if above is not None:
        parts.append(f"> {above:g}")
    if maxval is not None:
        parts.append(f"<= {maxval:g}")
    if below is not None:
        parts.append(f"< {below:g}")
    return ", ".join(parts)


def collect() -> list[Option]:
    """Every option the validator reads, in its order, by running its section readers."""
    seen: list[Option] = []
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
    """The default the module behind a ``(built-in)`` option uses: the dataclass field of the same
    name (``_mm`` keys: the ``_m`` field, shown in mm); None when it depends on more (the policy)."""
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
    if value is None:
        builtin = builtin_default(key)
        return "(method's own)" if builtin is None else _show_default(builtin)
    if isinstance(value, tuple):
        return "`[" + ", ".join(f"{x:g}" for x in value) + "]`"
    if isinstance(value, bool):
        return "`true`" if value else "`false`"
    if isinstance(value, str):
        return f'`"{value}"`'
    if isinstance(value, dict):
        return "`{}`"
    return f"`{value:g}`" if isinstance(value, float) else f"`{value}`"


def render(options: list[Option] | None = None) -> str:
    options = collect() if options is None else options
    lines = ["# Configuration reference", "",
             "<!-- generated by `python -m acr.daemon.config_doc` from daemon/config.py; do not edit by hand -->", "",
             "One TOML file (`acr daemon --config FILE`; `config/sim.toml` and `config/example-hardware.toml` "
             "are examples), validated at start: an unknown table or key, a wrong type or a value out of "
             "bounds is an error naming the key, and the daemon exits 78 (systemd does not restart it). "
             "Units are in the key names (`_mm`, `_deg`, `_s`); relative directories are relative to the "
             "config file. Defaults of `[policy]` keys depend on the method (estimation/acr_policy.py).",
             "", "The `[rig]` table (which rig, axes, camera, trigger board) is validated by the drivers: "
             "see `drivers/RIG_CONFIG.md`.", ""]
    tables: dict[str, list[Option]] = {}
    for o in options:
        tables.setdefault(o.key.rpartition(".")[0], []).append(o)
    for table, opts in tables.items():
        lines += [f"## [{table}]", "", SECTIONS.get(table, ""), "",
                  "| key | type | default | allowed | meaning |", "| --- | --- | --- | --- | --- |"]
        for o in opts:
            lines.append(f"| `{o.key.rpartition('.')[2]}` | {o.kind} | {_show_default(o.default, o.key)} | "
                         f"{o.constraint or '-'} | {DESCRIPTIONS.get(o.key, '')} |")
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
