"""The daemon's parts read alone: the job record's wire form and the request table.

The wire forms below are the ones `status`, `job` and the fleet's job message carried when jobs
were plain dicts: the keys each kind and end of a job has, and those it does not."""
from __future__ import annotations

import math

import pytest

from acr.daemon.control import FAST_COMMANDS, REQUESTS
from acr.daemon.dispatch import Served
from acr.daemon.errors import BusyError, NotFoundError
from acr.daemon.jobs import CapturedReference, JobBook, JobKind, JobStatus


def _ended(book: JobBook, kind: JobKind, status: JobStatus, **fields):
    job = book.new(kind, "wall", "")
    book.start(job, 100.0)
    for k, v in fields.items():
        setattr(job, k, v)
    job.finished, job.job_seconds = 101.0, 1.0
    book.finish(job, status)
    return book.reply(job.job_id)["job"]


def test_a_running_job_shows_its_progress_and_nothing_of_its_end():
    book = JobBook()
    job = book.new(JobKind.INSPECT, "wall", "")
    book.start(job, 100.0)
    job.recording, job.result_id = "/logs/x.rrd", "r1"        # written by the owner while it runs
    assert book.reply(job.job_id)["job"] == {
        "job_id": 1, "kind": "inspect", "site": "wall", "started": 100.0, "status": "running",
        "progress": {"phase": None, "iteration": 0, "S_m": None, "afd_px": None, "n_matches": None}}
    book.set_phase("iterating", "")
    assert book.set_iteration(2, 0.04, math.nan, 812, None) == 100.0
    assert book.reply(1)["job"]["progress"] == {"phase": "iterating", "iteration": 2, "S_m": 0.04, "afd_px": None,
                                                "n_matches": 812, "detail": "", "true_error_mm": None}
    assert book.status_view()["job"]["status"] == "running" and book.status_view()["last_job"] is None


def test_finished_jobs_carry_the_keys_of_their_kind_and_end():
    book = JobBook()
    common = {"job_id", "kind", "site", "started", "status", "recording", "finished", "daemon_hook_seconds",
              "observer_seconds", "job_seconds"}
    done = _ended(book, JobKind.INSPECT, JobStatus.DONE, recording="", reference_id="ref1", result_id="r1",
                  result={"outcome": "converged", "afd_px": math.nan})
    assert set(done) == common | {"reference_id", "result_id", "result"} and done["status"] == "done"
    assert done["result"]["afd_px"] is None                     # JSON has no NaN
    faulted = _ended(book, JobKind.INSPECT, JobStatus.DONE, recording="", reference_id=None, result_id="r2",
                     result={"outcome": "failed"}, error="x timed out", error_kind="motion_timeout", hint="h")
    assert set(faulted) == common | {"reference_id", "result_id", "result", "error", "error_kind", "hint"}
    failed = _ended(book, JobKind.INSPECT, JobStatus.FAILED, recording="", result_id=None, error="boom",
                    error_kind="internal", hint="", recording_error="recording: none opened")
    assert set(failed) == common | {"result_id", "error", "error_kind", "hint", "recording_error"}
    assert failed["result_id"] is None and failed["status"] == "failed"
    ref = _ended(book, JobKind.REFERENCE_CAPTURE, JobStatus.DONE, recording="",
                 reference=CapturedReference("ref2", 900, 40, None, {"x": 0.1}))
    assert set(ref) == common | {"reference_id", "features", "aux_features", "planes", "axis_positions"}
    assert ref["planes"] is None and ref["axis_positions"] == {"x": 0.1}
    assert list(done)[:5] == ["job_id", "kind", "site", "started", "status"]


def test_the_book_queues_drops_and_forgets():
    book = JobBook(kept=2)
    book.start(book.new(JobKind.INSPECT, "wall", ""), 1.0)
    queued = book.new(JobKind.INSPECT, "wall", "", queue_limit=1)
    with pytest.raises(BusyError, match=r"inspection queue full \(1\)"):
        book.new(JobKind.INSPECT, "wall", "", queue_limit=1)
    assert book.reply(queued.job_id) == {"job": {"job_id": 2, "status": "queued"}}
    assert book.status_view()["queued"] == [{"job_id": 2, "kind": "inspect", "site": "wall"}]
    assert book.drop(2) == (False, 1) and book.drop(1) == (True, 0)
    for _ in range(3):
        _ended(book, JobKind.INSPECT, JobStatus.FAILED)
    with pytest.raises(NotFoundError, match="only the last 2 are kept"):
        book.reply(3)
    assert book.status_view()["last_job"]["job_id"] == 5


def test_every_request_has_one_handler_and_the_fast_ones_stay_on_the_io_thread(tmp_path):
    from acr.daemon.config import parse_config
    from acr.daemon.service import Daemon

    d = Daemon(parse_config({"rig": {"type": "test"}, "sites": {"wall": {}}}, tmp_path / "acr.toml", env={}))
    assert set(d.dispatch.routes) == set(REQUESTS)
    assert {cmd for cmd, r in d.dispatch.routes.items() if r.served is Served.IO_THREAD} == FAST_COMMANDS
