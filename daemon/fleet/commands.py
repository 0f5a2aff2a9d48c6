"""`acr fleet status` and `acr fleet fetch`: the operator's side of the fleet link.

``status`` reads every rig's retained messages from the broker (collect.py) and prints one
line per rig: state, last seen, last job and its outcome, open faults (``--json``: a list of
objects with ``rig``, ``last_seen``, ``last_result``, ...). ``fetch`` downloads a job's
recording from the store (the latest job of the site when JOB is omitted), checks its SHA-256
and says how to open it. The broker, the store and their credentials come from the options or
from a rig config's [fleet] section (``--config``); S3 credentials from boto3's standard chain.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Final

from ..errors import NotFoundError, RequestError, UnreachableError
from .collect import BrokerAccess, gather
from .settings import RIG_NAME_RE

STATUS_TIMEOUT_S: Final = 5.0
JOB_PREFIX_RE_HINT: Final = "jobs are named NNNNNN-YYYYMMDDTHHMMSSZ (`acr fleet status` shows the last one)"


def _fleet_section(args: argparse.Namespace):
    if not getattr(args, "config", None):
        return None
    from ..config import load_config

    section = load_config(args.config).fleet
    if section is None:
        raise RequestError(f"{args.config} has no [fleet] section", hint="give --broker / --endpoint instead")
    return section


def _path(value: str | None) -> Path | None:
    return Path(value).expanduser() if value else None


def broker_access(args: argparse.Namespace) -> BrokerAccess:
    section = _fleet_section(args)
    url = args.broker or (section.broker if section else "")
    if not url:
        raise RequestError("no broker: give --broker mqtts://HOST[:PORT] or --config FILE with a [fleet] section")
    return BrokerAccess(url=url, ca_file=_path(args.ca_file) or (section.ca_file if section else None),
                        client_cert=_path(args.client_cert) or (section.client_cert if section else None),
                        client_key=_path(args.client_key) or (section.client_key if section else None),
                        username=args.username or (section.username if section else ""),
                        password_file=_path(args.password_file) or (section.password_file if section else None))


def _when(t: float | None, now: float) -> str:
    if t is None:
        return "never"
    ago = max(0.0, now - t)
    span = f"{ago:.0f} s" if ago < 120 else f"{ago / 60:.0f} min" if ago < 7200 else f"{ago / 3600:.0f} h" \
        if ago < 172800 else f"{ago / 86400:.0f} days"
    return f"{time.strftime('%Y-%m-%d %H:%M:%SZ', time.gmtime(t))} ({span} ago)"


def status_line(row: dict, now: float) -> str:
    last = row["last_result"]
    job = "no job yet" if last is None else (f"last job {last.get('job')} {last.get('site')}: {last.get('outcome')}"
                                             + (f", AFD {last['afd_px']:.2f} px" if last.get("afd_px") is not None else ""))
    state = row["state"] or "?"
    faults = "; ".join(row["open_faults"]) or "none"
    return f"{row['rig']}: {state}, last seen {_when(row['last_seen'], now)}; {job}; faults: {faults}"


def link_line(link: dict) -> str:
    """`acr status`'s line about this rig's own link (the daemon's status()["fleet"])."""
    box = link["outbox"]
    fill = box["events"] + box["uploads"]
    text = (f"fleet: rig {link['rig']}, broker {link['broker']} {'connected' if link['connected'] else 'NOT connected'}"
            f"; outbox {box['events']} events, {box['uploads']} uploads waiting ({fill} of {box['max_items']}"
            + (f", {box['level'].replace('_', ' ')}" if box["level"] != "ok" else "")
            + (f", {box['dropped']} dropped" if box["dropped"] else "") + ")")
    for f in link["faults"]:
        text += f"\n  link fault {f['fault']}: {f['message']}"
    return text


def cmd_status(args: argparse.Namespace) -> int:
    rigs, complete = gather(broker_access(args), args.timeout)
    rows = [rigs[name].to_json() for name in sorted(rigs)]
    if args.json:
        print(json.dumps(rows, indent=1))
    else:
        now = time.time()
        print("\n".join(status_line(r, now) for r in rows) if rows else "no rig has published to this broker")
    if not complete:
        import sys

        print(f"acr: warning: the broker's retained messages were still arriving after {args.timeout:g} s; "
              "the list may be short", file=sys.stderr)
    return 0


# ------------------------------------------------------------------------ fetch
def _store(args: argparse.Namespace):
    section = _fleet_section(args)
    endpoint = args.endpoint or (section.store_endpoint if section else "")
    bucket = args.bucket or (section.bucket if section else "")
    if not endpoint or not bucket:
        raise RequestError("no store: give --endpoint URL and --bucket NAME, or --config FILE with a [fleet] section")
    from .uploader import make_s3_client

    return make_s3_client(endpoint, _path(args.ca_file) or (section.ca_file if section else None)), endpoint, bucket


def _jobs(s3, bucket: str, rig: str, site: str) -> list[str]:
    prefix = f"{rig}/{site}/"
    names: list[str] = []
    for page in s3.get_paginator("list_objects_v2").paginate(Bucket=bucket, Prefix=prefix, Delimiter="/"):
        names += [p["Prefix"][len(prefix):].rstrip("/") for p in page.get("CommonPrefixes", [])]
    return sorted(n for n in names if n != "references")


def cmd_fetch(args: argparse.Namespace) -> int:
    from botocore.exceptions import BotoCoreError, ClientError

    from .link import RECORDING_NAME
    from .uploader import DIGEST_KEY, classify, file_digest

    for what, name in (("RIG", args.rig), ("SITE", args.site)):
        if not RIG_NAME_RE.match(name):
            raise RequestError(f"{what} '{name}': 1-64 letters, digits, '_' or '-'")
    s3, endpoint, bucket = _store(args)
    try:
        jobs = _jobs(s3, bucket, args.rig, args.site)
        if args.job is None and not jobs:
            raise NotFoundError(f"no job of rig '{args.rig}' site '{args.site}' in bucket {bucket}",
                                hint="`acr fleet status` lists the rigs and their last jobs")
        job = args.job or jobs[-1]
        if job not in jobs:
            raise NotFoundError(f"no job '{job}' of {args.rig}/{args.site} in bucket {bucket}", hint=JOB_PREFIX_RE_HINT)
        key = f"{args.rig}/{args.site}/{job}/{RECORDING_NAME}"
        try:
            head = s3.head_object(Bucket=bucket, Key=key)
        except ClientError as exc:
            if str(exc.response.get("Error", {}).get("Code")) in ("404", "NoSuchKey", "NotFound"):
                raise NotFoundError(f"job {job} of {args.rig}/{args.site} has no recording in the store (yet)",
                                    hint="recordings go up after the job's results; upload_recordings may be off") from None
            raise
        out_dir = Path(args.out).expanduser()
        out_dir.mkdir(parents=True, exist_ok=True)
        target = out_dir / f"{args.rig}-{args.site}-{job}.rrd"
        partial = target.with_name(target.name + ".part")
        s3.download_file(bucket, key, str(partial))
    except (ClientError, BotoCoreError) as exc:
        err = classify(exc, f"{endpoint} bucket {bucket}")
        raise UnreachableError(str(err), hint="check --endpoint, --bucket and the S3 credentials") from None
    local = file_digest(partial)
    size, digest = local.size, local.sha256
    expected = head.get("Metadata", {}).get(DIGEST_KEY)
    if expected and expected != digest:
        partial.unlink()
        raise RequestError(f"{key}: SHA-256 of the download {digest[:12]}... differs from the stored {expected[:12]}...",
                           hint="fetch again")
    partial.replace(target)
    reply = {"rig": args.rig, "site": args.site, "job": job, "path": str(target), "size": size, "sha256": digest,
             "open": f"rerun {target}"}
    if args.json:
        print(json.dumps(reply, indent=1))
    else:
        print(f"recording of {args.rig}/{args.site} job {job}: {target} ({size / 2**20:.1f} MiB, SHA-256 verified)\n"
              f"  open it: rerun {target}")
    return 0


def _access_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="FILE", help="take the broker/store and credentials from this [fleet] section")
    p.add_argument("--ca-file", metavar="PEM", help="CA bundle for TLS (default: the config's, else the system's)")
    p.add_argument("--json", action="store_true", help="one JSON document on stdout")


def register(sub: argparse._SubParsersAction) -> None:
    fleet = sub.add_parser("fleet", help="the fleet's broker and store: every rig's status, fetch a recording")
    fsub = fleet.add_subparsers(dest="fleet_command", metavar="ACTION", required=True)
    p = fsub.add_parser("status", help="one line per rig: state, last seen, last job and outcome, open faults")
    p.add_argument("--broker", metavar="URL", help="mqtt[s]://HOST[:PORT]")
    p.add_argument("--client-cert", metavar="PEM")
    p.add_argument("--client-key", metavar="PEM")
    p.add_argument("--username", default="")
    p.add_argument("--password-file", metavar="FILE", help="file whose first line is the password")
    p.add_argument("--timeout", type=float, default=STATUS_TIMEOUT_S, help="longest wait for the broker (s)")
    _access_options(p)
    p.set_defaults(func=cmd_status)
    f = fsub.add_parser("fetch", help="download a job's recording from the store (latest job without JOB)")
    f.add_argument("rig", metavar="RIG")
    f.add_argument("site", metavar="SITE")
    f.add_argument("job", metavar="JOB", nargs="?")
    f.add_argument("--endpoint", metavar="URL", help="the S3-compatible store")
    f.add_argument("--bucket")
    f.add_argument("--out", default=".", metavar="DIR", help="where the .rrd goes (default: here)")
    _access_options(f)
    f.set_defaults(func=cmd_fetch)
