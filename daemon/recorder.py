"""Rerun recordings of inspections and reference captures (rerun-sdk 0.41).

One ``RerunRecorder`` is one recording: ``<logs_dir>/<site>-<kind>-<UTC time>.rrd``, opened at
construction, flushed after every iteration, closed by ``on_result`` (inspection),
``on_reference`` (reference capture) or ``close()`` (only ``close()`` with
``close_on_result=False``: the daemon, whose last transitions follow the result). Optionally
the same stream is also sent live to a remote viewer (``live_url``, a
``rerun+http://host:9876/proxy`` URL; off by default).

In the daemon all recordings go through one ``SharedStream`` (one rerun RecordingStream for the
daemon's lifetime, its file sink switched per recording): rerun-sdk 0.41 keeps about 2 MiB per
RecordingStream ever created, so a stream per inspection grew the daemon without bound. A
stream's recording id is fixed, so each finished file is relabelled to its own id (its file
stem) off the caller's thread and gets the blueprint merged back (`rerun rrd route` + `rrd
merge`; rerun 0.41's route cannot take a file holding a blueprint); opening two recordings in the
viewer keeps them apart. Live viewing still opens a stream per recording (off by default).

A recording whose process was killed has no footer; ``finish_interrupted_recordings(logs_dir)``
(daemon start-up) rewrites such files so that `rerun rrd verify` accepts them.

Timelines: ``iteration`` (sequence: the ACR iteration index) and ``wall_time`` (timestamp).
Entities (world = the reference camera frame, RDF: x right, y down, z forward, metres):
- ``world/ref_cam``: Pinhole at the identity; ``image``, ``planes``, ``matches`` below it.
- ``world/cur_cam``: Transform3D T_ref_cur = inverse of the estimated T_cur_ref
  (X_cur = R_cur_ref X_ref + t_cur_ref), translation scaled by S_i; same children.
- ``world/aux_cam``: the reference's aux camera at its known stage translation (hand-eye taken
  as identity, as in drivers/rig.py); ``world/depth``: sparse depth points, reference frame.
- ``world/ref_cam/changes/*``: the change map after the loop, in the reference image (its
  "Changes" tab shows them over ``world/ref_cam/image``: the reference is stored once).
- ``metrics/*``: Scalars (S_i, AFD, remaining error on the twin, matches); ``axes/<name>_mm`` and
  ``axes/<name>_deg``: where each image was taken, in the operator's units (``axes/<name>`` in SI
  when the recorder was not told which axes are linear); ``log``: TextLog.
Images are stored encoded (``rr.EncodedImage``): photographs as JPEG (JPEG_QUALITY), masks and
non-8-bit images as PNG; plane labels as 8-bit SegmentationImage. A raw 640x427 RGB frame was
803 KiB; the demo's inspection recording went from 7.4 MB to about 1 MB (docs/COMMISSIONING.md).
Images (the change maps too) are downscaled to ``image_max_side`` (the one place where coordinates are not full
resolution: a viewer overlays points on the image it shows). The 2-D positions logged beside an
image are in that image's pixels ((full-res + 0.5) * f - 0.5, f = shown width / full width), and
its Pinhole is the full-resolution K scaled the same way (Intrinsics.scaled), so 2-D and 3-D agree.

The parts: what a recording holds (entity names, images, palette: daemon/recording_layout.py),
the panels (daemon/recording_panels.py); this module holds the streams, the file, the lock and
the hooks' guard, and the recordings' repair at start-up.
"""
from __future__ import annotations

import datetime as _dt
import logging
import os
import signal
import shutil
import subprocess
import sys
import threading
import time
import warnings
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from .config_schema import BY_KEY
from .errors import StoreError
from .observer import InspectionObserver
from .recording_layout import (  # noqa: F401 (what a recording holds: importers know it from here)
    ANNOTATED_PLANES, AXES_ENTITY, CHANGED_BGRA, CHANGES_ENTITY, FRUSTUM_DEPTH_M, JPEG_QUALITY, MATCH_RADIUS_PX,
    MOTION_ENTITY, NOMINAL_TRANSLATION_M, PROPERTIES_NAME, REFERENCE_ROLES, REGION_COLOURS, STATES_ENTITY,
    encoded_image, plane_annotation,
)
from .recording_panels import CameraPanels, ResultPanels
from .store import validate_site

log = logging.getLogger(__name__)

APPLICATION_ID = "acr"
KINDS = ("inspection", "reference")
DEFAULT_IMAGE_MAX_SIDE = BY_KEY["recording.image_max_side"].default
# A flush waits at most this long so that a slow live viewer never stalls an inspection.
FLUSH_TIMEOUT_S = 2.0
# Process exit: every healthy recording is closed by then (each one disconnects its file), so
# rerun's own exit flush has nothing to wait for but a stream stuck on a full logs folder.
RERUN_SHUTDOWN_S = 2.0
# `rerun rrd merge` of one recording (tens of MB at most) takes well under a second.
REPAIR_TIMEOUT_S = 120.0
# Recording id of the daemon's long-lived stream: a file carries it only until it is relabelled.
SHARED_STREAM_ID = "acr-daemon-stream"



def open_command(path: str | Path) -> str:
    """The shell command that opens a recording in the Rerun viewer: ``rerun FILE`` when the
    ``rerun`` on $PATH is this environment's, else this environment's viewer by absolute path
    (a venv that is not activated)."""
    import shlex

    cli = _rerun_cli()
    on_path = shutil.which("rerun")
    if cli.exists() and (on_path is None or Path(on_path).resolve() != cli.resolve()):
        return f"{shlex.quote(str(cli.absolute()))} {shlex.quote(str(path))}"
    return f"rerun {shlex.quote(str(path))}"


def normalize_live_url(url: str) -> str:
    """'' (off), or the gRPC URL the SDK takes for a recording.live_url the config schema
    accepted (daemon/config_schema.py LIVE_URL_PREFIXES): plain http(s):// gets the rerun+ prefix."""
    return "rerun+" + url if url.startswith(("http://", "https://")) else url



def blueprint(kind: str) -> rrb.Blueprint:
    """Operator layout: the two images with planes and matches, the cameras in 3-D, the
    per-iteration curves and the event log."""
    if kind == "inspection":
        second = rrb.Tabs(rrb.Spatial2DView(origin="world/cur_cam", name="Current"),
                          rrb.Spatial2DView(origin="frames/final", name="Final"))
    else:
        second = rrb.Spatial2DView(origin="world/aux_cam", name="Aux (stage-translated)")
    top = rrb.Horizontal(
        rrb.Spatial2DView(origin="world/ref_cam", contents=["+ $origin/**", f"- {CHANGES_ENTITY}/**"],
                          name="Reference"),
        second,
        rrb.Spatial3DView(origin="world", contents=["+ $origin/**", f"- {CHANGES_ENTITY}/**"],
                          name="Cameras and sparse depth"),
        column_shares=[2, 2, 2],
    )
    bottom = rrb.Horizontal(
        rrb.TimeSeriesView(origin="metrics/afd_px", name="AFD (px)"),
        rrb.TimeSeriesView(origin="metrics/scale_m", name="S_i (m)"),
        rrb.TimeSeriesView(origin="metrics/error", name="Remaining error (twin)"),
        motion_views(),
        rrb.Tabs(rrb.TextLogView(origin="log", name="Events"),
                 rrb.StateTimelineView(origin=STATES_ENTITY, name="States")),
        column_shares=[1, 1, 1, 1, 2],
    )
    # the iteration timeline pinned (wall_time stays available); panels collapsed for the operator
    main = rrb.Vertical(top, bottom, row_shares=[3, 2], name="Inspection")
    root = main if kind != "inspection" else rrb.Tabs(main, changes_view(), active_tab=0)
    return rrb.Blueprint(root,
                         rrb.TimePanel(timeline="iteration", state="collapsed"),
                         rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"))


def motion_views() -> rrb.Tabs:
    """What the rig was told and where it was: commanded step sizes, axis positions (SI)."""
    return rrb.Tabs(rrb.TimeSeriesView(origin=MOTION_ENTITY, name="Commanded motion"),
                    rrb.TimeSeriesView(origin=AXES_ENTITY, name="Axis positions (mm, deg)"))


def changes_view() -> rrb.Container:
    """The "Changes" tab, in the reference image as shown (world/ref_cam): the outlines over the
    reference, the aligned final image and the change map (with the outlines), the difference.
    The full-resolution change map is in the result bundle (change_map.png)."""
    c = CHANGES_ENTITY
    return rrb.Grid(
        rrb.Spatial2DView(origin="world/ref_cam", contents=["$origin/image", f"{c}/regions"],
                          name="Reference + changed regions"),
        rrb.Spatial2DView(origin="world/ref_cam", contents=[f"{c}/current_aligned", f"{c}/regions"],
                          name="Final image, aligned"),
        rrb.Spatial2DView(origin="world/ref_cam", contents=[f"{c}/difference"], name="Difference |ref - final|"),
        rrb.Spatial2DView(origin="world/ref_cam", contents=[f"{c}/probability", f"{c}/map", f"{c}/regions"],
                          name="Change probability and map"),
        grid_columns=2, name="Changes")


def _rerun_cli(rerun_cli: str | Path | None = None) -> Path:
    cli = Path(rerun_cli) if rerun_cli else Path(sys.executable).parent / "rerun"
    return cli if cli.exists() else Path(shutil.which("rerun") or cli)


def _replace_durably(tmp: Path, path: Path) -> None:
    with open(tmp, "rb") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fd = os.open(path.parent, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def blueprint_file(logs_dir: Path, kind: str) -> Path:
    """The operator layout of ``kind`` as an .rbl beside the recordings (merged into relabelled files)."""
    path = Path(logs_dir) / f".blueprint-{kind}.rbl"
    blueprint(kind).save(APPLICATION_ID, str(path))
    return path


def run_bounded(cmd: list[str], timeout: float) -> subprocess.CompletedProcess:
    """Run ``cmd`` in its own process group with a deadline; on timeout the whole group is
    killed (the ``rerun`` entry point is a Python wrapper whose native child would otherwise
    be orphaned and keep half a core busy) and TimeoutExpired raised."""
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout)
    except BaseException:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.communicate()
        raise
    return subprocess.CompletedProcess(cmd, proc.returncode, out, err)


def relabel_recording(path: Path, recording_id: str, cli: Path, blueprint_rbl: Path | None = None) -> bool:
    """Rewrite ``path`` with ``recording_id``: `rerun rrd route --recording-id` (metadata only;
    rerun 0.41's route panics on a file that also holds a blueprint store, so the shared stream
    writes none), then `rerun rrd merge` with ``blueprint_rbl`` to put the layout back.
    Atomic: on failure the file is left as it was (valid, with the shared id)."""
    routed = path.parent / f".tmp-{path.stem}-route.partial"
    merged = path.parent / f".tmp-{path.stem}.partial"
    steps = [[str(cli), "rrd", "route", "--recording-id", recording_id, str(path), "-o", str(routed)]]
    if blueprint_rbl is not None:
        steps.append([str(cli), "rrd", "merge", str(routed), str(blueprint_rbl), "-o", str(merged)])
    out = merged if blueprint_rbl is not None else routed
    try:
        for cmd in steps:
            r = run_bounded(cmd, REPAIR_TIMEOUT_S)
            if r.returncode != 0:
                err = [ln for ln in r.stderr.strip().splitlines() if "panicked" in ln or "rror" in ln]
                log.warning("recorder: could not relabel %s (rrd %s): %s", path, cmd[2], (err or ["no output"])[0])
                return False
        _replace_durably(out, path)
        return True
    except (OSError, subprocess.SubprocessError) as exc:
        log.warning("recorder: could not relabel %s: %s", path, exc)
        return False
    finally:
        routed.unlink(missing_ok=True)
        merged.unlink(missing_ok=True)


def _has_footer(path: Path) -> bool:
    """A finished .rrd ends with a footer (manifest); a killed writer leaves none."""
    from rerun.chunk import RrdReader

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")     # RerunWarning "no footer": the very thing we test
        try:
            RrdReader(str(path)).store()
        except (RuntimeError, ValueError, OSError):
            return False
    return True


def _recording_ids(path: Path) -> list[str]:
    from rerun.chunk import RrdReader

    try:
        return [r.recording_id for r in RrdReader(str(path)).recordings()]
    except (RuntimeError, ValueError, OSError):
        return []


def _kind_of(path: Path) -> str:
    """<site>-<kind>-<time>[-n].rrd (recording_name)."""
    return "reference" if "-reference-" in path.name else "inspection"


def finish_interrupted_recordings(logs_dir: str | Path, *, rerun_cli: str | Path | None = None) -> list[Path]:
    """Call at daemon start-up, before any recorder exists. A recording whose process was killed
    has every flushed iteration but no footer, and `rerun rrd verify` refuses it. Each such file
    is rewritten with `rerun rrd merge --continue-on-error` (adds the footer, keeps the blueprint,
    drops a torn last message) and replaced atomically; a file still carrying the shared stream's
    id (stopped before its relabelling) gets its own. Returns the files changed."""
    logs = Path(logs_dir)
    if not logs.is_dir():
        return []
    for stale in logs.glob(".tmp-*.partial"):
        try:
            stale.unlink()
        except OSError as exc:
            log.warning("recorder: cannot remove %s: %s", stale, exc)
    cli = _rerun_cli(rerun_cli)
    finished = []
    for path in sorted(logs.glob("*.rrd")):
        if path.is_symlink() or not path.is_file():      # a directory named x.rrd hung rerun 120 s
            log.warning("recorder: %s is not a regular file; left alone", path)
            continue
        try:
            if _finish_one(path, logs, cli):
                finished.append(path)
        except (OSError, subprocess.SubprocessError) as exc:   # full disk, rerun hung: recording only
            log.warning("recorder: could not finish interrupted recording %s: %s", path, exc)
    return finished


def _finish_one(path: Path, logs: Path, cli: Path) -> bool:
    """One file of finish_interrupted_recordings; True when it was changed."""
    if _has_footer(path):
        if _recording_ids(path) == [SHARED_STREAM_ID] and \
                relabel_recording(path, path.stem, cli, blueprint_file(logs, _kind_of(path))):
            log.warning("recorder: relabelled %s (the daemon stopped before it was)", path)
            return True
        return False
    if not cli.exists():
        log.warning("recorder: %s has no footer and the rerun CLI is missing (%s); left as is", path, cli)
        return False
    tmp = logs / f".tmp-{path.stem}.partial"
    try:
        r = run_bounded([str(cli), "rrd", "merge", "--continue-on-error", str(path), "-o", str(tmp)],
                        REPAIR_TIMEOUT_S)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    if r.returncode != 0 or not tmp.exists() or not _has_footer(tmp):
        tmp.unlink(missing_ok=True)
        log.warning("recorder: could not finish interrupted recording %s: %s", path,
                    (r.stderr.strip().splitlines() or ["no output"])[-1])
        return False
    _replace_durably(tmp, path)
    if _recording_ids(path) == [SHARED_STREAM_ID]:
        relabel_recording(path, path.stem, cli, blueprint_file(logs, _kind_of(path)))
    log.warning("recorder: finished interrupted recording %s (footer added)", path)
    return True


def append_entry(path: str | Path, text: str, *, iteration: int, state: str = "",
                 level: str = "WARN", rerun_cli: str | Path | None = None) -> bool:
    """Add one event (and a state-lane entry) to a finished recording: written as a small file
    with the same recording id, merged in with `rerun rrd merge`, replaced atomically. The
    daemon uses it at start for the recording of an interrupted job ("aborted at restart").
    False (logged) when the file is missing, unreadable or the CLI fails; the file is then as it was."""
    path = Path(path)
    cli = _rerun_cli(rerun_cli)
    ids = _recording_ids(path) if path.is_file() else []
    if not ids or not cli.exists():
        log.warning("recorder: cannot add '%s' to %s (%s)", text, path,
                    "no such recording" if not ids else f"rerun CLI missing: {cli}")
        return False
    entry = path.parent / f".tmp-{path.stem}-entry.partial"
    merged = path.parent / f".tmp-{path.stem}.partial"
    try:
        stream = rr.RecordingStream(APPLICATION_ID, recording_id=ids[0])
        stream.set_sinks(rr.FileSink(str(entry)))
        stream.set_time("iteration", sequence=int(iteration))
        stream.set_time("wall_time", timestamp=time.time())
        stream.log("log", rr.TextLog(text, level=level))
        if state:
            stream.log(f"{STATES_ENTITY}/daemon", rr.StateChange(state=state))
        stream.flush(timeout_sec=FLUSH_TIMEOUT_S)
        stream.disconnect()
        r = run_bounded([str(cli), "rrd", "merge", str(path), str(entry), "-o", str(merged)], REPAIR_TIMEOUT_S)
        if r.returncode != 0 or not _has_footer(merged):
            log.warning("recorder: could not add an entry to %s: %s", path,
                        (r.stderr.strip().splitlines() or ["no output"])[-1])
            return False
        _replace_durably(merged, path)
        return True
    except (OSError, subprocess.SubprocessError, RuntimeError) as exc:
        log.warning("recorder: could not add an entry to %s: %s", path, exc)
        return False
    finally:
        entry.unlink(missing_ok=True)
        merged.unlink(missing_ok=True)


def _connect_quietly(stream: rr.RecordingStream, url: str) -> None:
    try:
        stream.set_sinks(rr.GrpcSink(url))
    except Exception as exc:
        log.warning("recorder: live viewer %s: %s", url, exc)


def _disconnect_quietly(stream: rr.RecordingStream, url: str, connecting: threading.Thread | None) -> None:
    if connecting is not None:
        connecting.join()
    try:
        stream.disconnect()
    except Exception as exc:  # the viewer went away: nothing left to save
        log.warning("recorder: live viewer %s: %s", url, exc)


class SharedStream:
    """The daemon's one file RecordingStream, lent to one RerunRecorder at a time. ``acquire``
    points it at a new file; ``release`` (after the recorder disconnected it) relabels that file
    to its own recording id and merges the blueprint in, in a background thread (~0.1-0.2 s of
    `rerun rrd route` + `rrd merge`, which the inspection does not wait for; non-daemon, so
    interpreter exit waits for it). ``wait`` joins
    the relabelling (tests, shutdown)."""

    def __init__(self, rerun_cli: str | Path | None = None) -> None:
        self._cli = _rerun_cli(rerun_cli)
        self._stream: rr.RecordingStream | None = None     # created on first use
        self._holder: Path | None = None
        self._kind = ""
        self._lock = threading.Lock()
        self._relabels: list[threading.Thread] = []
        self._blueprints: dict[tuple[Path, str], Path] = {}

    def acquire(self, path: Path, kind: str) -> rr.RecordingStream:
        with self._lock:
            if self._holder is not None:
                raise StoreError(f"{path}: the recording stream is still writing {self._holder}")
            if self._stream is None:
                self._stream = rr.RecordingStream(APPLICATION_ID, recording_id=SHARED_STREAM_ID)
            key = (path.parent, kind)
            if key not in self._blueprints:
                self._blueprints[key] = blueprint_file(path.parent, kind)
            try:
                self._stream.set_sinks(rr.FileSink(str(path)))
            except RuntimeError:           # no space for the file: no recording, a fresh stream next time
                self._stream = None
                raise
            self._holder = path
            self._kind = kind
            return self._stream

    def release(self, path: Path, recording_id: str) -> None:
        with self._lock:
            if self._holder != path:
                return
            self._holder = None
            rbl = self._blueprints[(path.parent, self._kind)]
            t = threading.Thread(target=relabel_recording, args=(path, recording_id, self._cli, rbl),
                                 name="rerun-relabel", daemon=False)
            self._relabels = [r for r in self._relabels if r.is_alive()] + [t]
            t.start()

    def abandon(self, path: Path) -> None:
        """The stream's sink cannot write (full disk): drop it; the next acquire makes a new one."""
        with self._lock:
            if self._holder != path:
                return
            self._holder = None
            self._stream = None

    def wait(self, timeout: float = REPAIR_TIMEOUT_S) -> bool:
        """Join pending relabelling; False if some is still running after ``timeout``."""
        deadline = time.monotonic() + timeout
        for t in list(self._relabels):
            t.join(max(0.0, deadline - time.monotonic()))
        return not any(t.is_alive() for t in self._relabels)


def shutdown_rerun(timeout: float = RERUN_SHUTDOWN_S) -> bool:
    """Call once at process exit, after every recorder is closed. rerun's atexit hook
    (``rerun_shutdown``) flushes every stream without a bound, and in rerun 0.41 waits for ever
    on a stream whose file sink hit a full disk (the daemon then ignored SIGTERM at exit): run
    it on a daemon thread with a deadline and unregister the hook. True when it finished."""
    t = threading.Thread(target=rr.rerun_shutdown, name="rerun-shutdown", daemon=True)
    t.start()
    t.join(timeout)
    rr.unregister_shutdown()
    if t.is_alive():
        log.error("recorder: rerun did not shut down within %g s (a recording stream that could not write); "
                  "exiting without it", timeout)
        return False
    return True


def _free_bytes(folder: Path) -> str:
    try:
        return f"{shutil.disk_usage(folder).free} bytes free"
    except OSError as exc:
        return f"free space unknown: {exc.strerror}"


def recording_name(site: str, kind: str, when: _dt.datetime) -> str:
    return f"{site}-{kind}-{when:%Y%m%dT%H%M%SZ}"


def claim_recording_path(logs: Path, name: str) -> Path:
    """``<logs>/<name>[-n].rrd`` created empty with O_EXCL, so that no recording is ever opened
    over another's (two in the same second, or another process writing there: the file sink
    truncates what it opens). StoreError naming the file when none can be created."""
    for n in range(1000):
        path = logs / (f"{name}.rrd" if n == 0 else f"{name}-{n}.rrd")
        try:
            os.close(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o640))
            return path
        except FileExistsError:
            continue
        except OSError as exc:
            raise StoreError(f"{path}: cannot create the recording ({exc.strerror})") from None
    raise StoreError(f"{logs}: 1000 recordings named {name} already exist")


class RerunRecorder(CameraPanels, ResultPanels, InspectionObserver):
    """One .rrd recording of one inspection (kind='inspection') or reference capture
    (kind='reference'). Hooks never raise: a failing log call is logged with its traceback and
    the recording goes on with the next hook. ``log_event`` takes the daemon's state
    transitions and faults; ``path`` is the file; ``open_command(path)`` the viewer command."""

    def __init__(self, logs_dir: str | Path, site: str, kind: str = "inspection", *,
                 image_max_side: int = DEFAULT_IMAGE_MAX_SIDE, live_url: str = "",
                 now: _dt.datetime | None = None, stream: SharedStream | None = None,
                 close_on_result: bool = True, axis_linear: Mapping[str, bool] | None = None) -> None:
        # image_max_side and live_url: values of [recording], checked by the config schema
        assert kind in KINDS, f"recording kind {kind!r} is not one of {KINDS}"
        live_url = normalize_live_url(live_url)
        self.site = validate_site(site)
        self.kind = kind
        self.image_max_side = image_max_side
        self.live_url = live_url
        logs = Path(logs_dir)
        try:
            logs.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise StoreError(f"{logs}: cannot create the logs directory ({exc.strerror})") from None
        when = now or _dt.datetime.now(_dt.timezone.utc)
        name = recording_name(self.site, kind, when)
        self.path = path = claim_recording_path(logs, name)
        self._lock = threading.Lock()
        self._closed = False
        self._broken = False          # a flush timed out (full disk, stalled sink): recording off
        # why the recording stopped early, one line naming the file (kind 'disk'); None while it records
        self.fault: str | None = None
        self._last_iteration = 0
        self._ref_logged = False
        self._final_logged = False
        self._properties: dict[str, str | float | int] = {}
        # axis name -> linear (mm) or rotary (deg); unknown axes are recorded in SI
        self._axis_linear: dict[str, bool] = dict(axis_linear or {})
        # entity -> the array already logged there as a static image (the reference: once a recording)
        self._static_images: dict[str, np.ndarray] = {}
        # Two streams with the same recording id rather than one stream with two sinks: an
        # unreachable live viewer makes a tee'd flush wait and fail, and the file must never wait
        # for the network. The file stream is flushed each iteration; the live one never is.
        self._shared = stream
        # The daemon closes the recording itself after the job, so that its last state
        # transitions (job done, next state) still reach the file.
        self._close_on_result = close_on_result
        if stream is not None:
            self._rec = stream.acquire(path, kind)
        else:
            self._rec = rr.RecordingStream(APPLICATION_ID, recording_id=path.stem)
            self._rec.set_sinks(rr.FileSink(str(path)))
        self._streams = [self._rec]
        self._live_connect: threading.Thread | None = None
        if live_url:
            # set_sinks(GrpcSink) blocks until connected (up to ~5 s for an absent viewer in
            # rerun 0.41); the stream buffers meanwhile, so connect off the caller's thread.
            live = rr.RecordingStream(APPLICATION_ID, recording_id=path.stem)
            self._live_connect = threading.Thread(target=_connect_quietly, args=(live, live_url),
                                                  name="rerun-live-connect", daemon=True)
            self._live_connect.start()
            self._streams.append(live)
        try:
            self._start(kind, path, when)
        except Exception:
            self._streams = [self._rec]
            self._closed = True
            self._rec.disconnect()
            if self._shared is not None:
                self._shared.release(path, path.stem)
            raise
        log.info("recording %s", path)

    def _start(self, kind: str, path: Path, when: _dt.datetime) -> None:
        for stream in self._streams:
            stream.send_recording_name(path.stem)
            stream.send_recording_start_time_nanos(int(when.timestamp() * 1e9))
            if stream is not self._rec or self._shared is None:   # the shared file gets it at relabelling
                stream.send_blueprint(blueprint(kind))
        self._log("world", rr.ViewCoordinates.RDF, static=True)
        self._log("world", plane_annotation(), static=True)
        self._log("world/ref_cam", rr.Transform3D(translation=[0.0, 0.0, 0.0], mat3x3=np.eye(3)), static=True)
        self._event(f"{kind} recording of site {self.site} started", "INFO")
        self._set_properties(site=self.site, kind=kind)

    # ---------------------------------------------------------------- plumbing

    def _at(self, iteration: int) -> None:
        # set_time is per thread: set both timelines before every batch, under the lock.
        now = time.time()
        for stream in self._streams:
            stream.set_time("iteration", sequence=int(iteration))
            stream.set_time("wall_time", timestamp=now)

    def _log(self, entity: str, data, static: bool = False) -> None:
        for stream in self._streams:
            stream.log(entity, data, static=static)

    def _guard(self, what: str, fn, *args) -> None:
        with self._lock:
            if self._closed or self._broken:
                return
            try:
                fn(*args)
            except Exception:   # a recording problem must never break an inspection
                log.exception("recorder: %s failed; recording %s continues without it", what, self.path)

    def _flush(self) -> None:
        """Flush the file stream (the live stream sends on its own and is never waited for).
        A flush that times out (a full logs folder: rerun keeps retrying the write) turns the
        recording off for the rest of the job: one FLUSH_TIMEOUT_S lost, never the daemon."""
        try:
            self._rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
        except RuntimeError as exc:
            self._broken = True
            self.fault = (f"disk: {self.path}: the recording stopped, a flush did not complete within "
                          f"{FLUSH_TIMEOUT_S:g} s ({_free_bytes(self.path.parent)}); the job went on unrecorded")
            log.error("recorder: %s (%s)", self.fault, exc)

    def _event(self, text: str, level: str) -> None:
        self._at(self._last_iteration)
        self._log("log", rr.TextLog(text, level=level))

    def log_event(self, text: str, level: str = "INFO") -> None:
        """A state transition or fault from the daemon (levels: TRACE DEBUG INFO WARN ERROR CRITICAL)."""
        self._guard("log_event", self._event, text, level)

    def set_axis_kinds(self, linear: Mapping[str, bool]) -> None:
        """Which axes are linear (recorded in mm) and which rotary (deg); before the first iteration."""
        with self._lock:
            self._axis_linear.update({str(k): bool(v) for k, v in linear.items()})

    # ---------------------------------------------------------------- state lanes and properties

    def log_state(self, lane: str, state: str) -> None:
        """One lane of the state timeline (``states/<lane>``: the daemon's state, the phase)."""
        self._guard("log_state", self._state, lane, state)

    def _state(self, lane: str, state: str) -> None:
        self._at(self._last_iteration)
        self._log(f"{STATES_ENTITY}/{lane}", rr.StateChange(state=state))

    def set_properties(self, **values: str | float | int | None) -> None:
        """Recording properties for search (site, kind, reference_id, result_id, outcome, afd_px,
        iterations); later values replace earlier ones, None is left out."""
        self._guard("set_properties", lambda: self._set_properties(**values))

    def _set_properties(self, **values: str | float | int | None) -> None:
        self._properties.update({k: v for k, v in values.items() if v is not None})
        for stream in self._streams:
            stream.send_property(PROPERTIES_NAME, rr.AnyValues(**self._properties))

    def label_reference(self, reference_id: str) -> None:
        """A reference capture's recording, once the store gave the reference its id."""
        self._guard("label_reference", self._label_reference, reference_id)

    def _label_reference(self, reference_id: str) -> None:
        self._set_properties(reference_id=reference_id)
        for stream in self._streams:
            stream.send_recording_name(f"{self.path.stem} (reference {reference_id})")
        self._event(f"stored as reference {reference_id} of site {self.site}", "INFO")

    def close(self) -> None:
        """Flush and finish the file (idempotent)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            if not self._broken:
                try:
                    self._flush()
                except Exception:
                    log.exception("recorder: flushing %s failed", self.path)
            if self._broken:
                # rerun 0.41's disconnect waits for ever on a sink that cannot write (measured on
                # a full tmpfs): let a daemon thread wait, and give the stream up
                threading.Thread(target=_disconnect_quietly, args=(self._rec, str(self.path), None),
                                 name="rerun-broken-close", daemon=True).start()
                if self._shared is not None:
                    self._shared.abandon(self.path)
            else:
                try:
                    self._rec.disconnect()      # drops the sink: the file gets its footer
                except Exception:
                    log.exception("recorder: closing %s failed", self.path)
                if self._shared is not None:
                    self._shared.release(self.path, self.path.stem)
            for live in self._streams[1:]:
                # An unreachable viewer makes disconnect wait for a last connection attempt
                # (about 5 s in rerun 0.41): do it off the inspection's thread.
                threading.Thread(target=_disconnect_quietly, args=(live, self.live_url, self._live_connect),
                                 name="rerun-live-close", daemon=True).start()

    def wait_finished(self, timeout: float = REPAIR_TIMEOUT_S) -> bool:
        """After close: wait until the file carries its own recording id (shared stream only)."""
        return self._shared is None or self._shared.wait(timeout)

    def __enter__(self) -> "RerunRecorder":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
