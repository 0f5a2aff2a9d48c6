"""What the daemon calls: job start and end, state changes and faults, status. Every method
runs on the daemon's owner thread, returns at once (a short SQLite insert into the outbox) and
never raises: the fleet link can fail in any way without touching an inspection or the control
socket (daemon/service.py calls it in a handful of places)."""
from __future__ import annotations

import json
import logging
import threading
from pathlib import Path
from typing import Any, Final

from .link_faults import LinkFaults
from .outbox import FILE_NAME, Lane, Outbox
from .publisher import Publisher
from .settings import FleetSection
from .topics import (
    encode, fault_payload, fault_topic, fleet_job_id, job_key, job_payload, reference_key, result_payload, site_topic,
    status_payload,
)
from .uploader import Uploader

log = logging.getLogger(__name__)

RECORDING_NAME: Final = "recording.rrd"
RUNNING_NOTE: Final = "running_job"      # the outbox's note of the job that has started and not ended
JOBS_KEPT: Final = 64             # job id -> fleet job name, for the running and last jobs only


class FleetLink:
    def __init__(self, settings: FleetSection, state_dir: Path, store_root: Path, version: str) -> None:
        self.settings = settings
        self.store_root = Path(store_root)
        self.version = version
        self.faults = LinkFaults()
        self.outbox = Outbox(Path(state_dir) / FILE_NAME, max_items=settings.outbox_max_items,
                             max_bytes=settings.outbox_max_bytes)
        self._lock = threading.Lock()
        self._state = "starting"
        self._rig_fault: dict | None = None
        self._announced = False                     # the fault topic was set once since start
        self._jobs: dict[int, str] = {}
        self.publisher = Publisher(settings, self.outbox, self.faults, self._status_payload)
        self.uploader = Uploader(settings, self.outbox, self.faults) if settings.store_endpoint else None

    def start(self) -> None:
        self._report_interrupted()
        self.publisher.start()
        if self.uploader is not None:
            self.uploader.start()

    # ------------------------------------------------------------------ hooks (owner thread)
    def job_started(self, job_id: int, kind: str, site: str, started: float) -> None:
        try:
            running = {"site": site, "kind": kind, "started": started}
            queued = self.outbox.put_numbered(
                Lane.EVENT, site_topic(self.settings.rig, site, "job"),
                lambda number: encode(job_payload(self.settings.rig, site, fleet_job_id(number, started), kind, started,
                                                  self.version)),
                note=(RUNNING_NOTE, lambda number: json.dumps(dict(running, job=fleet_job_id(number, started)))))
            if queued is None:
                return
            with self._lock:
                self._jobs[job_id] = fleet_job_id(queued[0], started)
                while len(self._jobs) > JOBS_KEPT:
                    self._jobs.pop(next(iter(self._jobs)))
        except Exception:
            log.exception("fleet: job %d start not queued", job_id)

    def job_finished(self, job_id: int, record: dict) -> None:
        """``record``: the daemon's job record (status, result, result_id, reference_id, recording)."""
        try:
            site = record["site"]
            with self._lock:
                name = self._jobs.get(job_id)
            if name is None:       # its start was not queued (outbox full): a number of its own
                name = fleet_job_id(self.outbox.next_job_number(), record.get("started", 0))
            uploads = self._artifacts(site, name, record) if self.uploader is not None else []
            payload = result_payload(self.settings.rig, site, name, record, self.version, [k for k, _ in uploads])
            # one transaction (one fsync): the result, then its uploads
            self.outbox.put_many([(Lane.EVENT, site_topic(self.settings.rig, site, "result"), encode(payload), True)]
                                 + [(Lane.UPLOAD, key, encode({"path": str(path), "site": site, "job": name}), False)
                                    for key, path in uploads], forget=RUNNING_NOTE)
        except Exception:
            log.exception("fleet: the result of job %d not queued", job_id)

    def state_changed(self, state: str, fault: dict | None) -> None:
        """Every transition of the daemon; ``fault``: the open fault record, None when none."""
        try:
            with self._lock:
                self._state = state
                first, self._announced = not self._announced, True
                before, self._rig_fault = self._rig_fault, (dict(fault) if fault else None)
            if first and not fault:          # a retained fault of the previous run is over
                self._event(fault_topic(self.settings.rig), fault_payload(
                    self.settings.rig, open_=False, kind="", error="", hint="", since=None, job=None), retain=True)
            elif fault and before != fault:
                self._event(fault_topic(self.settings.rig), fault_payload(
                    self.settings.rig, open_=True, kind=fault.get("kind", ""), error=fault.get("error", ""),
                    hint=fault.get("hint", ""), since=fault.get("since"), job=None), retain=True)
            elif before and not fault:
                self._event(fault_topic(self.settings.rig), fault_payload(
                    self.settings.rig, open_=False, kind=before.get("kind", ""), error=before.get("error", ""),
                    hint="", since=before.get("since"), job=None), retain=True)
            self.publisher.status_changed()
        except Exception:
            log.exception("fleet: state change not queued")

    def _report_interrupted(self) -> None:
        """A job whose start was queued and whose end never was (kill -9, power cut): its result
        says so, so that every job message has a result (the daemon records the same job as
        ABORTED on the rig at start, daemon/recovery.py)."""
        try:
            text = self.outbox.note(RUNNING_NOTE)
            if text is None:
                return
            running = json.loads(text)
            record = {"kind": running.get("kind", ""), "status": "failed", "started": running.get("started"),
                      "error_kind": "aborted", "error": "interrupted by a daemon crash or power loss; "
                                                        "recorded on the rig as an aborted result at restart"}
            payload = result_payload(self.settings.rig, running["site"], running["job"], record, self.version, [])
            payload["outcome"] = "aborted"
            self.outbox.put_many([(Lane.EVENT, site_topic(self.settings.rig, running["site"], "result"),
                                   encode(payload), True)], forget=RUNNING_NOTE)
            log.warning("fleet: job %s of %s was interrupted; its result says so", running["job"], running["site"])
        except Exception:
            log.exception("fleet: the interrupted job's result not queued")

    # ------------------------------------------------------------------ reading (any thread)
    def status(self) -> dict:
        """For `acr status`: the link, its faults, the outbox's fill."""
        return {"rig": self.settings.rig, "broker": self.settings.broker, "connected": self.publisher.connected.is_set(),
                "store": self.settings.store_endpoint or None, "bucket": self.settings.bucket or None,
                "sent_events": self.publisher.sent,
                "uploaded": None if self.uploader is None else self.uploader.uploaded,
                "faults": self.faults.to_json(), "outbox": self.outbox.stats().to_json()}

    def close(self) -> None:
        self.publisher.close()
        if self.uploader is not None:
            self.uploader.close()
        self.outbox.close()

    # ------------------------------------------------------------------ helpers
    def _event(self, topic: str, payload: dict, *, retain: bool = False) -> None:
        self.outbox.put(Lane.EVENT, topic, encode(payload), retain=retain)

    def _status_payload(self) -> dict:
        with self._lock:
            state, fault = self._state, self._rig_fault
        doc = status_payload(self.settings.rig, state, version=self.version, fleet_faults=self.faults.names(),
                             outbox=self.outbox.stats().to_json())
        doc["fault"] = fault
        return doc

    def _artifacts(self, site: str, job: str, record: dict) -> list[tuple[str, Path]]:
        """(key, file) of everything a finished job leaves: its result bundle, the reference
        bundle it stored, its recording."""
        rig = self.settings.rig
        out: list[tuple[str, Path]] = []
        if record.get("result_id"):
            out += [(job_key(rig, site, job, p.name), p) for p in _files(self.store_root / site / "results" / record["result_id"])]
        if record.get("kind") == "reference_capture" and record.get("reference_id"):
            ref = record["reference_id"]
            out += [(reference_key(rig, site, ref, p.name), p) for p in _files(self.store_root / site / "references" / ref)]
        recording = record.get("recording")
        if self.settings.upload_recordings and recording and Path(recording).is_file():
            out.append((job_key(rig, site, job, RECORDING_NAME), Path(recording)))
        return out


def _files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_file()) if folder.is_dir() else []


def start_link(config: Any, store_root: Path, version: str) -> FleetLink | None:
    """The daemon's link for ``config.fleet`` (None without a [fleet] section, or when the
    outbox cannot be opened: logged, the daemon runs without the link)."""
    settings = getattr(config, "fleet", None)
    if settings is None:
        return None
    try:
        link = FleetLink(settings, config.daemon.state_dir, store_root, version)
        link.start()
    except Exception as exc:
        log.error("fleet link not started: %s", exc)
        return None
    return link
