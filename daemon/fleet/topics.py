"""The wire contract: the topic tree, the object keys and the versioned JSON payloads.

Topics (docs/FLEET.md is the reference; ``v1`` is the payload schema's major version)::

    acr/v1/<rig>/status             retained; the last will "offline" says a rig dropped off
    acr/v1/<rig>/fault              retained; the rig's fault, open or cleared
    acr/v1/<rig>/<site>/job         a job started
    acr/v1/<rig>/<site>/result      retained; a job's result (the site's last one stays on the broker)
    acr/v1/<rig>/<site>/artifact    an object is in the store (key, size, SHA-256)

Keys in the bucket: ``<rig>/<site>/<job>/<file>`` for a job's artifacts and
``<rig>/<site>/references/<reference id>/<file>`` for a reference bundle (uploaded once).
Every payload carries ``v`` (schema version), ``rig``, ``time`` (unix seconds when it was made)
and, when queued, ``seq``: a number the rig never reuses, so a consumer recognises a duplicate
(QoS 1 delivers at least once) by (rig, seq); job payloads also name the job (``job``).
"""
from __future__ import annotations

import json
import time
from typing import Any, Final

SCHEMA: Final = 1
ROOT: Final = f"acr/v{SCHEMA}"
OFFLINE: Final = "offline"          # the state of the last will


def status_topic(rig: str) -> str:
    return f"{ROOT}/{rig}/status"


def fault_topic(rig: str) -> str:
    return f"{ROOT}/{rig}/fault"


def site_topic(rig: str, site: str, what: str) -> str:
    """``what``: job, result or artifact."""
    return f"{ROOT}/{rig}/{site}/{what}"


# What `acr fleet status` subscribes to (every retained topic of every rig).
STATUS_FILTERS: Final = (f"{ROOT}/+/status", f"{ROOT}/+/fault", f"{ROOT}/+/+/result")


def parse_topic(topic: str) -> tuple[str, str | None, str] | None:
    """(rig, site or None, kind) of a topic of the tree, None for any other topic."""
    parts = topic.split("/")
    if parts[:2] != ROOT.split("/"):
        return None
    if len(parts) == 4 and parts[3] in ("status", "fault"):
        return parts[2], None, parts[3]
    if len(parts) == 5 and parts[4] in ("job", "result", "artifact"):
        return parts[2], parts[3], parts[4]
    return None


def job_key(rig: str, site: str, job: str, name: str) -> str:
    return f"{rig}/{site}/{job}/{name}"


def reference_key(rig: str, site: str, reference_id: str, name: str) -> str:
    return f"{rig}/{site}/references/{reference_id}/{name}"


def fleet_job_id(number: int, started: float) -> str:
    """A job's name across restarts: the rig's durable job number and its UTC start, as the
    store's ids (``000042-20261214T051937Z``)."""
    return f"{number:06d}-{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime(started))}"


def encode(payload: dict[str, Any]) -> bytes:
    return json.dumps(payload, separators=(",", ":"), allow_nan=False, sort_keys=True).encode()


def decode(data: bytes) -> dict[str, Any] | None:
    """A payload of this schema's major version, or None (a newer major, not JSON, not ours)."""
    try:
        doc = json.loads(data)
    except (ValueError, UnicodeDecodeError):
        return None
    return doc if isinstance(doc, dict) and doc.get("v") == SCHEMA else None


def base(rig: str, **fields: Any) -> dict[str, Any]:
    return {"v": SCHEMA, "rig": rig, "time": time.time(), **fields}


def status_payload(rig: str, state: str, *, version: str, fleet_faults: list[str], outbox: dict,
                   online: bool = True) -> dict[str, Any]:
    return base(rig, state=state, online=online, software_version=version, fleet_faults=fleet_faults,
                outbox=outbox)


def offline_payload(rig: str) -> dict[str, Any]:
    """The last will; ``time`` is when the connection it belongs to was opened."""
    return base(rig, state=OFFLINE, online=False)


def result_payload(rig: str, site: str, job: str, record: dict, version: str, artifacts: list[str]) -> dict:
    """A finished job's result from the daemon's job record (daemon/jobs.py JobRecord.to_json)."""
    res = record.get("result") or {}
    changes = res.get("changes") or {}
    regions = changes.get("regions") or []
    areas_mm2 = [r.get("area_mm2") for r in regions]
    fault = None
    if record.get("status") == "failed" or record.get("error"):
        fault = {"kind": record.get("error_kind", ""), "error": record.get("error", ""), "hint": record.get("hint", "")}
    return base(
        rig, site=site, job=job, kind=record.get("kind", ""), status=record.get("status", "failed"),
        outcome=res.get("outcome") or ("reference_stored" if record.get("reference_id") and not res
                                       and record.get("status") == "done" else record.get("status", "failed")),
        converged=res.get("converged"), reason=res.get("reason"),
        motions=res.get("iterations"), afd_px=res.get("afd_px"),
        remaining_displacement_px=res.get("remaining_displacement_px"),
        final_error_mm=res.get("final_error_mm"),
        changed_area_px=round(sum(float(r.get("area_px") or 0.0) for r in regions), 1) if changes else None,
        changed_area_mm2=(round(sum(areas_mm2), 3) if changes and all(a is not None for a in areas_mm2) else None),
        new_changes=changes.get("n_new"), result_id=record.get("result_id"), reference_id=record.get("reference_id"),
        started=record.get("started"), finished=record.get("finished"), wall_seconds=res.get("wall_seconds"),
        fault=fault, software_version=version, artifacts=artifacts)


def job_payload(rig: str, site: str, job: str, kind: str, started: float, version: str) -> dict:
    return base(rig, site=site, job=job, kind=kind, started=started, software_version=version)


def fault_payload(rig: str, *, open_: bool, kind: str, error: str, hint: str, since: float | None,
                  job: str | None) -> dict:
    return base(rig, open=open_, kind=kind, error=error, hint=hint, since=since, job=job)


def artifact_payload(rig: str, site: str, job: str, key: str, size: int, sha256: str) -> dict:
    return base(rig, site=site, job=job, key=key, size=size, sha256=sha256)

