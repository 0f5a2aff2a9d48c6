"""`acr config check FILE`: the whole config validated as `acr daemon` would read it, without
touching hardware or creating anything.

Read: every section through the daemon's reader (daemon/config.py), the procedure and policy
options (daemon/procedures.py, as at start), and the [rig] table through the rig factory's dry
run (daemon/composition.py check_rig: every option, the K.json it names, the scene of a simulated
rig), which opens no bus, serial port, camera or emulator. No directory is created: the ones the
daemon would create are listed, with whether they exist.
"""
from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from ..config import check_safe_pose, load_config
from ..dirs import check_not_a_file


def cmd_check(args: argparse.Namespace) -> int:
    from acr.daemon.composition import check_rig          # the drivers' bus libraries: imported only here

    from ..procedures import default_procedures

    cfg = load_config(args.file, env=os.environ)
    default_procedures().validate(cfg)
    check_safe_pose(cfg, check_rig(cfg.rig, base_dir=cfg.base_dir, source=str(cfg.source)))
    d = cfg.daemon
    named = {"state_dir": d.state_dir, "logs_dir": d.logs_dir, "runtime_dir": d.runtime_dir}
    for key, p in named.items():
        check_not_a_file(p, key)          # a file where a directory belongs: the daemon would refuse it
    dirs = {name: {"path": os.path.normpath(p), "exists": p.is_dir()} for name, p in named.items()}
    rig = {k: v for k, v in cfg.rig.items() if isinstance(v, (str, int, float, bool))}
    summary = {"ok": True, "config": str(cfg.source), "rig": rig, "sites": sorted(cfg.sites),
               "policy": cfg.policy.method, "directories": dirs}
    if args.json:
        print(json.dumps(summary, indent=1))
    else:
        lines = [f"{cfg.source}: valid",
                 f"  rig: {', '.join(f'{k} = {v}' for k, v in rig.items())}",
                 f"  sites: {', '.join(sorted(cfg.sites)) or 'none'}; policy {cfg.policy.method}"]
        lines += [f"  {name}: {v['path']}" + ("" if v["exists"] else " (does not exist yet: the daemon creates it)")
                  for name, v in dirs.items()]
        print("\n".join(lines))
    return 0


def cmd_timers(args: argparse.Namespace) -> int:
    """The config's per-site schedules as timer drop-ins (daemon/schedule.py): the one source."""
    from ..schedule import site_timers, write_dropins

    cfg = load_config(args.file, env=os.environ)
    timers = site_timers(cfg.sites)
    files = write_dropins(timers, args.out, str(cfg.source)) if args.out else []
    unscheduled = sorted(n for n, s in cfg.sites.items() if not s.schedule)
    if args.json:
        print(json.dumps({"ok": True, "timers": [{"site": t.site, "schedule": t.schedule, "on_calendar": t.on_calendar,
                                                  "note": t.note} for t in timers],
                          "written": [str(p) for p in files], "unscheduled": unscheduled}, indent=1))
        return 0
    lines = [f"{t.site}: OnCalendar={t.on_calendar}" + (f"  ({t.note})" if t.note else "")
             + ("" if t.on_calendar == t.schedule else f"  (configured {t.schedule}, staggered)") for t in timers]
    lines += [f"{n}: no schedule (on demand only; keep acr-inspect@{n}.timer disabled)" for n in unscheduled]
    if files:
        lines += [f"wrote {p}" for p in files]
        lines.append("then: systemctl daemon-reload && systemctl enable --now "
                     + " ".join(f"acr-inspect@{t.site}.timer" for t in timers))
    print("\n".join(lines) or "no sites")
    return 0


def cmd_profile(args: argparse.Namespace) -> int:
    """A shipped profile (config/*.toml, package data in an installed acr) copied to --out."""
    from ..profiles import profile_path

    src = profile_path(args.name)
    text = src.read_text()
    if args.out == "-":
        print(text, end="")
    else:
        Path(args.out).write_text(text)
        print(f"{args.name} written to {args.out} (from {src})")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    cfg = sub.add_parser("config", help="check a daemon config file")
    cfg_sub = cfg.add_subparsers(dest="config_command", metavar="ACTION", required=True)
    p = cfg_sub.add_parser("check", help="validate FILE as `acr daemon` reads it; touches no hardware, creates nothing")
    p.add_argument("file", metavar="FILE", help="the TOML config (e.g. config/sim.toml, /etc/acr/acr.toml)")
    p.add_argument("--json", action="store_true", help="the summary as one JSON object")
    p.set_defaults(func=cmd_check)
    p = cfg_sub.add_parser("timers", help="each site's schedule as its timer's drop-in (the config is the one source)")
    p.add_argument("file", metavar="FILE", help="the TOML config (e.g. /etc/acr/acr.toml)")
    p.add_argument("--out", metavar="DIR", default=None,
                   help="write acr-inspect@SITE.timer.d/schedule.conf under DIR (e.g. /etc/systemd/system); "
                        "without it, only show them")
    p.add_argument("--json", action="store_true", help="the timers as one JSON object")
    p.set_defaults(func=cmd_timers)
    p = cfg_sub.add_parser("profile", help="copy a shipped config (sim.toml, example-hardware.toml) to start from")
    p.add_argument("name", nargs="?", default="sim.toml", help="sim.toml (default) or example-hardware.toml")
    p.add_argument("--out", default="-", help="file to write (default: stdout)")
    p.set_defaults(func=cmd_profile)
