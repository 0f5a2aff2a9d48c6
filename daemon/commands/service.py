"""`acr daemon`, the control commands that talk to it, and `acr demo`.

Every control command finds the socket the same way (``find_socket``) and accepts ``--json``
(one JSON object on stdout, progress on stderr) for scripts; without it the output is for a
person. Jobs (inspect, reference capture) are accepted at once by the daemon; ``--wait`` polls
the job until it ends, printing progress (phase, iteration, S, AFD) as it changes.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Final

from acr.daemon.config import SOCKET_NAME, load_config
from acr.daemon.control import BacklogFullError, ControlClient, NotRunningError, ReplyError
from acr.daemon import exit_codes
from acr.daemon.error_kinds import ErrorKind
from acr.daemon.errors import ConfigError, DaemonError
from acr.daemon.profiles import SIM_PROFILE, SOURCE_DIR, profile_path

REPO: Final = Path(__file__).resolve().parents[2]     # a checkout; absent in an installed package
SYSTEM_SOCKET: Final = Path("/run/acr") / SOCKET_NAME
POLL_S: Final = 0.3
EXIT_CONFIG: Final = 78      # sysexits.h EX_CONFIG: systemd/acr.service RestartPreventExitStatus=78
DEMO_SITE: Final = "demo"
DEMO_START_TIMEOUT_S: Final = 120.0
DEMO_STOP_TIMEOUT_S: Final = 30.0
DEMO_REFERENCE_EPOCH: Final = "reference"      # the twin's lighting epochs (twin/scene.py EPOCHS)
DEMO_INSPECTION_EPOCH: Final = "inspection"
DEMO_DISTURB_SEED: Final = 1
# `acr abort` rides out a daemon momentarily flooded with connections: 3 s in all,
# pauses doubling from 20 ms to 0.4 s (each connect also waits for backlog room meanwhile)
ABORT_RETRY_S: Final = 3.0
ABORT_FIRST_PAUSE_S: Final = 0.02
ABORT_MAX_PAUSE_S: Final = 0.4


# ------------------------------------------------------------------------ socket and client
def find_socket(args: argparse.Namespace) -> Path:
    """--socket, $ACR_SOCKET, --config's runtime_dir, $RUNTIME_DIRECTORY, /run/acr, the sim profile."""
    if getattr(args, "socket", None):
        return Path(args.socket)
    if os.environ.get("ACR_SOCKET"):
        return Path(os.environ["ACR_SOCKET"])
    if getattr(args, "config", None):
        return load_config(args.config).daemon.socket_path
    if os.environ.get("RUNTIME_DIRECTORY"):
        return Path(os.environ["RUNTIME_DIRECTORY"].split(":")[0]) / SOCKET_NAME
    if SYSTEM_SOCKET.exists():
        return SYSTEM_SOCKET
    # a checkout's sim profile keeps its socket in the checkout; an installed one has no fixed
    # place (`acr demo` runs it in a fresh folder): the system socket is the answer
    if (SOURCE_DIR / SIM_PROFILE).is_file():
        return load_config(SOURCE_DIR / SIM_PROFILE, env={}).daemon.socket_path
    return SYSTEM_SOCKET


def _client(args: argparse.Namespace) -> ControlClient:
    return ControlClient(find_socket(args), timeout=args.timeout)


def _emit(args: argparse.Namespace, obj: dict, text: str) -> None:
    print(json.dumps(obj, indent=1) if args.json else text)


def _progress_line(job: dict) -> str:
    p = job.get("progress") or {}
    parts = [str(p.get("phase") or job.get("status", ""))]
    if p.get("afd_px") is not None or p.get("iteration"):
        parts.append(f"iteration {p.get('iteration', 0)}")
    if p.get("S_m") is not None:
        parts.append(f"S = {p['S_m'] * 1e3:.1f} mm")
    if p.get("afd_px") is not None:
        parts.append(f"AFD = {p['afd_px']:.2f} px")
    if p.get("true_error_mm") is not None:
        parts.append(f"true error {p['true_error_mm']:.2f} mm")
    return ", ".join(parts)


def wait_job(client: ControlClient, job_id: int, *, show: bool = True, timeout: float | None = None) -> dict:
    """Poll `job` until it is done or failed; print each new progress line to stderr."""
    last = ""
    deadline = None if timeout is None else time.monotonic() + timeout
    while True:
        job = client.request("job", job_id=job_id)["job"]
        if job.get("status") in ("done", "failed"):
            return job
        line = _progress_line(job)
        if show and line and line != last:
            print(f"  {line}", file=sys.stderr, flush=True)
            last = line
        if deadline is not None and time.monotonic() > deadline:
            raise DaemonError(f"job {job_id} did not finish within {timeout:g} s", hint="`acr status`; `acr abort`")
        time.sleep(POLL_S)


def _job_failed(job: dict) -> str:
    return f"{job.get('error_kind', 'error')}: {job.get('error', '')}" + (f" (hint: {job['hint']})" if job.get("hint") else "")


# ------------------------------------------------------------------------ commands
def cmd_daemon(args: argparse.Namespace) -> int:
    """Exit EXIT_CONFIG for a config the daemon cannot run with (acr.service does not restart
    on it: RestartPreventExitStatus=78); other start-up failures restart (devices may come back)."""
    from acr.daemon.service import run_daemon
    from acr.drivers.errors import DriverConfigError

    try:
        config = load_config(args.config)
        return run_daemon(config)
    except (ConfigError, DriverConfigError) as exc:
        from acr.daemon.journal import stderr_line

        print(stderr_line(f"acr: config error: {exc}"), file=sys.stderr)     # <3> in the journal
        return EXIT_CONFIG


def cmd_status(args: argparse.Namespace) -> int:
    st = _client(args).request("status")
    lines = [f"state: {st['state']}" + (f" / {st['phase']}" if st.get("phase") else "") + f" ({st['reason']})"]
    if st.get("job"):
        j = st["job"]
        lines.append(f"job {j['job_id']}: {j['kind']} {j['site']}: {_progress_line(j)}")
    if st.get("fault"):
        f = st["fault"]
        lines.append(f"fault: {f['kind']}: {f['error']}\n  hint: {f['hint']}")
    if st.get("last_job"):
        j = st["last_job"]
        lines.append(f"last job {j['job_id']}: {j['kind']} {j['site']} {j['status']}"
                     + (f" ({_job_failed(j)})" if j["status"] == "failed" else ""))
    if st.get("recovered"):
        r = st["recovered"]
        lines.append(f"recovered at start: {r['interrupted']} of {r['site']} was interrupted"
                     + (f"; recorded as result {r['result_id']}" if r.get("result_id") else ""))
    if st.get("fleet"):
        from acr.daemon.fleet.commands import link_line

        lines.append(link_line(st["fleet"]))
    lines.append(f"rig: {st['rig']['type']}; sites: {', '.join(st['sites']) or 'none'}; pid {st['pid']}")
    if st.get("disk"):
        lines.append(disk_line(st["disk"]))
    _emit(args, st, "\n".join(lines))
    return exit_codes.FAULT if st["state"] == "fault" else exit_codes.OK


def disk_line(disk: dict) -> str:
    """`acr status`'s disk line: free space where recordings and results go, the recordings' size."""
    def fs(d: dict) -> str:
        return f"{d['free_mb']:.0f} of {d['total_mb']:.0f} MB free" if "free_mb" in d else d.get("error", "?")

    rec = disk.get("recordings", {})
    cap = f" (cap {disk['max_recordings_mb']} MB)" if disk.get("max_recordings_mb") else " (no cap)"
    return (f"disk: logs {fs(disk['logs'])}, state {fs(disk['state'])}; {rec.get('count', 0)} recordings, "
            f"{rec.get('size_mb', 0):.1f} MB{cap}; jobs refused below {disk.get('min_free_mb', 0)} MB free")


def _result_json(job: dict) -> dict:
    out: dict[str, Any] = {"job_id": job["job_id"], "status": job["status"], "result_id": job.get("result_id"),
                           "reference_id": job.get("reference_id")}
    if job.get("result"):
        out.update(job["result"])
    else:
        out.update(converged=False, iterations=0, afd_px=None, final_axis_positions={},
                   recording=job.get("recording", ""), error=job.get("error"), error_kind=job.get("error_kind"),
                   hint=job.get("hint"))
    return out


def summary_text(res: dict) -> str:
    lines = [f"{'converged' if res.get('converged') else 'NOT converged'}: {res.get('outcome', res.get('status'))}"
             f" after {res.get('iterations', 0)} iterations" + (f" ({res['reason']})" if res.get("reason") else "")]
    if res.get("afd_px") is not None:
        lines.append(f"AFD: {res['afd_px']:.2f} px")
    if res.get("final_error_mm") is not None:
        lines.append(f"remaining error (twin): {res['final_error_mm']:.2f} mm, {res['final_error_deg']:.3f} deg")
    if res.get("wall_seconds") is not None:
        rig = f", {res['sim_seconds']:.1f} s simulated rig time" if res.get("sim_seconds") else ""
        lines.append(f"time: {res['wall_seconds']:.1f} s wall{rig}, {res.get('compute_seconds', 0):.1f} s estimation")
    if res.get("error"):
        lines.append(f"error: {res.get('error_kind')}: {res['error']}")
    if res.get("recording"):
        from acr.daemon.recorder import open_command      # rerun-sdk: seconds to import, only needed here

        lines.append(f"recording: {res['recording']}\n  open it: {open_command(res['recording'])}")
    return "\n".join(lines)


def cmd_inspect(args: argparse.Namespace) -> int:
    client = _client(args)
    if args.follow is not None:
        return _follow(args, client)
    if not args.site:
        from acr.daemon.errors import RequestError

        raise RequestError("acr inspect: give SITE (or --follow [JOB] to re-attach to a running job)",
                          hint="`acr sites` lists the sites")
    reply = client.request("inspect", site=args.site, **({"queue": True} if args.queue else {}))
    if not args.wait:
        _emit(args, reply, f"inspection of {args.site} {reply['status']} as job {reply['job_id']}"
                           f" (follow it: acr status)")
        return 0
    from acr.daemon.commands.follow import end_as_signalled, wait_owning

    waited = wait_owning(client, reply["job_id"], wait_job, lambda: _client(args))   # Ctrl-C/SIGTERM abort it
    res = _result_json(waited.job)
    _emit(args, res, summary_text(res))
    end_as_signalled(waited.signum)
    return job_exit_code(waited.job, res)


def _follow(args: argparse.Namespace, client: ControlClient) -> int:
    """`acr inspect --follow [JOB]`: progress and result of a job another client (a timer) started."""
    job_id = args.follow or (client.request("status").get("job") or {}).get("job_id")
    if not job_id:
        from acr.daemon.errors import NotFoundError

        raise NotFoundError("no job is running to follow", hint="`acr history SITE` shows finished ones")
    job = wait_job(client, job_id, show=True)
    res = _result_json(job)
    _emit(args, res, summary_text(res))
    return job_exit_code(job, res)


def job_exit_code(job: dict, res: dict | None = None) -> int:
    """0 converged (or a reference stored); a failed job by its error kind; else not converged."""
    if job.get("status") == "failed":
        return ErrorKind.named(job.get("error_kind", "")).exit_code
    if res is not None and res.get("outcome") == "aborted":      # docs/CLI.md: 8, aborted
        return exit_codes.FAILED
    if res is not None and not res.get("converged"):
        return exit_codes.NOT_CONVERGED
    return exit_codes.OK


def cmd_reference(args: argparse.Namespace) -> int:
    client = _client(args)
    reply = client.request("reference_capture", site=args.site, **({"note": args.note} if args.note else {}),
                           **({"force": True} if args.force else {}))
    job = wait_job(client, reply["job_id"], show=True)
    if job["status"] == "failed":
        _emit(args, job, f"reference capture of {args.site} failed: {_job_failed(job)}")
        return job_exit_code(job)
    _emit(args, job, f"reference {job.get('reference_id')} of {args.site} stored "
                     f"({job.get('features')} features, {job.get('planes')} planes)")
    return 0


def cmd_sites(args: argparse.Namespace) -> int:
    sites = _client(args).request("sites")["sites"]
    lines = []
    for s in sites:
        last = s.get("last_result") or {}
        lines.append(f"{s['site']:<16} reference {s.get('current') or '-':<24} results {s.get('results', 0):<4}"
                     f" last {last.get('outcome', '-')}" + (f"  schedule {s['schedule']}" if s.get("schedule") else "")
                     + (f"  ({s['note']})" if s.get("note") else ""))
    _emit(args, {"sites": sites}, "\n".join(lines) or "no sites")
    return 0


def _changes_summary(ch: dict | None) -> str:
    if not ch:
        return ""
    return (f"  changes: {ch.get('n_regions', 0)} regions ({ch.get('n_new', '?')} new, {ch.get('n_known', '?')} known), "
            f"{100 * float(ch.get('changed_fraction', 0.0)):.3f} % of the image")


def _region_line(g: dict) -> str:
    mm2 = f", {g['area_mm2']:.1f} mm^2" if g.get("area_mm2") is not None else ""
    cx, cy = g["centroid_cur_px"]
    return f"      region {g['id']:>3} {g.get('status') or '-':<5} {g['area_px']:>8.0f} px{mm2} at ({cx:.0f}, {cy:.0f}) px"


def cmd_history(args: argparse.Namespace) -> int:
    h = _client(args).request("history", site=args.site, limit=args.limit, **({"trend": True} if args.trend else {}))
    if not h["references"] and not h["results"]:
        _emit(args, h, f"site {args.site} is configured but has no references or results yet "
                       f"(capture one: acr reference capture {args.site})")
        return exit_codes.OK
    lines = [f"references of {args.site}:"]
    lines += [f"  {r['id']}{' *' if r['current'] else '  '} {r['saved_utc']}  {r['note']}"
              + (f"  PROBLEM: {r['problem']}" if r.get("problem") else "") for r in h["references"]]
    lines.append("results:")
    if args.fresh_s is not None:
        lines += _stale_warning(h["results"], args.fresh_s, args.site)
    for r in h["results"]:
        lines.append(f"  {r['id']}  {r['outcome']:<14} {r['iterations']:>3} it  AFD "
                     + ("-" if r["afd_px"] is None else f"{r['afd_px']:.2f} px") + _changes_summary(r.get("changes"))
                     + (f"  PROBLEM: {r['problem']}" if r.get("problem") else ""))
        lines += [_region_line(g) for g in ((r.get("changes") or {}).get("regions") or [])]
        lines += _files_lines(r)
    if args.trend:
        from acr.daemon.commands.trend import trend_lines

        lines += trend_lines(h, args.site, args.trend_png)
    _emit(args, h, "\n".join(lines))
    return 0


def _stale_warning(results: list[dict], fresh_s: float, site: str) -> list[str]:
    """The failure hook's guard: a newest result older than ``fresh_s`` is not the failed run's
    (a run refused as busy or in fault, or that never reached the daemon, stores none)."""
    newest = max((r.get("started") or 0.0 for r in results), default=0.0)
    if time.time() - newest <= fresh_s:
        return []
    return [f"  NO RESULT from the failed run (none newer than {fresh_s:g} s): it was refused or could not reach "
            f"the daemon; its own output: journalctl -u acr-inspect@{site}. The newest stored result below is an "
            f"earlier run's."]


def _files_lines(r: dict) -> list[str]:
    """A result's recording (or that retention deleted it) and change map."""
    out = []
    if r.get("recording"):
        out.append(f"    recording: {r['recording']}" + ("" if r.get("recording_exists") else " (deleted by retention)"))
    if r.get("change_map"):
        out.append(f"    change map: {r['change_map']}")
    return out


def request_abort(path: Path, timeout: float, retry_s: float = ABORT_RETRY_S, **fields: Any) -> tuple[dict, int, float]:
    """``abort`` (``fields``: e.g. job_id), tried again with backoff for up to ``retry_s`` while
    the daemon cannot take the connection (its backlog full) or answers that every connection is
    busy: (reply, attempts, seconds). Other errors (no daemon at all, no permission) are raised
    at once; when time runs out the last error is raised, saying how often it was tried."""
    t0 = time.monotonic()
    deadline = t0 + retry_s
    pause = ABORT_FIRST_PAUSE_S
    attempts = 0
    while True:
        attempts += 1
        wait = max(ABORT_FIRST_PAUSE_S, deadline - time.monotonic())
        try:
            reply = ControlClient(path, timeout=timeout, connect_wait_s=wait).request("abort", **fields)
            return reply, attempts, time.monotonic() - t0
        except BacklogFullError as exc:
            last: DaemonError = exc
        except ReplyError as exc:
            if exc.kind != "busy":
                raise
            last = exc
        if time.monotonic() + pause > deadline:
            tried = f"{last.message}; abort tried {attempts} times over {time.monotonic() - t0:.1f} s"
            if isinstance(last, ReplyError):
                raise ReplyError(last.kind, tried, last.hint) from None
            raise BacklogFullError(tried, hint=last.hint) from None
        time.sleep(pause)
        pause = min(2 * pause, ABORT_MAX_PAUSE_S)


def cmd_abort(args: argparse.Namespace) -> int:
    r, attempts, seconds = request_abort(find_socket(args), args.timeout)
    if attempts > 1:
        print(f"acr: abort got through on attempt {attempts} after {seconds:.2f} s (the daemon was overloaded: "
              f"backlog full or every connection busy)", file=sys.stderr)
    _emit(args, {**r, "attempts": attempts}, "abort requested" if r["aborting"] else "nothing running")
    return 0


def cmd_clear_fault(args: argparse.Namespace) -> int:
    r = _client(args).request("clear_fault")
    _emit(args, r, f"fault cleared: {r['cleared']['error'] if r.get('cleared') else ''}")
    return 0


def cmd_twin(args: argparse.Namespace) -> int:
    client = _client(args)
    if args.twin_command == "lighting":
        r = client.request("sim_lighting", epoch=args.epoch)
        _emit(args, r, f"lighting epoch {args.epoch}")
    else:
        r = client.request("sim_disturb", seed=args.seed)
        d = r["disturbed"]
        _emit(args, r, f"stage disturbed (seed {args.seed}): {d['translation_mm']:.1f} mm, {d['rotation_deg']:.2f} deg")
    return 0


# ------------------------------------------------------------------------ acr demo
def _demo_workdir(requested: str | None) -> Path:
    if requested:
        d = Path(requested).expanduser().resolve()
    else:
        # a checkout's logs/ (git-ignored); an installed package has none: a fresh temporary folder
        logs = REPO / "logs"
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
        in_checkout = (REPO / "pyproject.toml").is_file() and os.access(logs, os.W_OK)
        d = logs / f"demo-{stamp}" if in_checkout else Path(tempfile.mkdtemp(prefix="acr-demo-"))
    d.mkdir(parents=True, exist_ok=True)
    return d


def start_daemon(config: Path, workdir: Path, *, extra_env: dict | None = None) -> tuple[subprocess.Popen, Path, Path]:
    """`acr daemon` as a subprocess with its directories in ``workdir``; returns (process, socket, log)."""
    runtime = workdir / "run"
    if len(os.fsencode(runtime / SOCKET_NAME)) > 100:    # AF_UNIX path limit: use a short private dir
        runtime = Path(tempfile.mkdtemp(prefix="acr-run-"))
    env = dict(os.environ, STATE_DIRECTORY=str(workdir / "state"), LOGS_DIRECTORY=str(workdir / "logs"),
               RUNTIME_DIRECTORY=str(runtime), **(extra_env or {}))
    env.pop("NOTIFY_SOCKET", None)
    env.pop("ACR_SOCKET", None)
    log_path = workdir / "daemon.log"
    with open(log_path, "ab") as log_file:
        proc = subprocess.Popen([sys.executable, "-m", "acr.daemon.cli", "daemon", "--config", str(config)],
                                stdout=log_file, stderr=subprocess.STDOUT, env=env, cwd=str(workdir),
                                start_new_session=True)
    return proc, runtime / SOCKET_NAME, log_path


def wait_ready(proc: subprocess.Popen, client: ControlClient, log_path: Path, timeout: float) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        if proc.poll() is not None:
            tail = log_path.read_text(errors="replace").strip().splitlines()[-5:]
            raise DaemonError(f"the daemon exited with code {proc.returncode}: {' | '.join(tail)}",
                              hint=f"full log: {log_path}")
        try:
            st = client.request("status")
            if st["state"] != "starting":
                return st
        except (NotRunningError, DaemonError):
            pass
        if time.monotonic() > deadline:
            raise DaemonError(f"the daemon did not become ready within {timeout:g} s", hint=f"see {log_path}")
        time.sleep(0.2)


def stop_daemon(proc: subprocess.Popen, timeout: float = DEMO_STOP_TIMEOUT_S) -> int:
    """SIGTERM, then SIGKILL after ``timeout``; returns the exit code."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


def cmd_demo(args: argparse.Namespace) -> int:
    workdir = _demo_workdir(args.workdir)
    config = Path(args.config) if args.config else profile_path()
    say = (lambda *a: print(*a, file=sys.stderr, flush=True)) if args.json else (lambda *a: print(*a, flush=True))
    say(f"acr demo: work directory {workdir}")
    t0 = time.monotonic()
    proc, sock, log_path = start_daemon(config, workdir)
    say(f"started the daemon (pid {proc.pid}, config {config}, log {log_path})")
    client = ControlClient(sock, timeout=args.timeout)
    try:
        wait_ready(proc, client, log_path, DEMO_START_TIMEOUT_S)
        client.request("sim_lighting", epoch=DEMO_REFERENCE_EPOCH)
        say(f"capturing the reference of site '{DEMO_SITE}' under the {DEMO_REFERENCE_EPOCH} lighting ...")
        job = wait_job(client, client.request("reference_capture", site=DEMO_SITE, note="acr demo",
                                              force=True)["job_id"])
        if job["status"] == "failed":
            raise DaemonError(f"reference capture failed: {_job_failed(job)}")
        say(f"  reference {job['reference_id']} stored ({job.get('features')} features)")
        client.request("sim_lighting", epoch=DEMO_INSPECTION_EPOCH)
        d = client.request("sim_disturb", seed=DEMO_DISTURB_SEED)["disturbed"]
        say(f"lighting switched to the {DEMO_INSPECTION_EPOCH} epoch; stage disturbed by "
            f"{d['translation_mm']:.1f} mm and {d['rotation_deg']:.2f} deg (seed {DEMO_DISTURB_SEED})")
        say(f"inspecting site '{DEMO_SITE}' ...")
        job = wait_job(client, client.request("inspect", site=DEMO_SITE)["job_id"])
        res = _result_json(job)
        res["demo_seconds"] = time.monotonic() - t0
        res["workdir"] = str(workdir)
    finally:
        code = stop_daemon(proc)
        say(f"daemon stopped (exit code {code})")
    if args.json:
        print(json.dumps(res, indent=1))
    else:
        print("\n" + summary_text(res) + f"\ndemo took {res['demo_seconds']:.0f} s; everything is in {workdir}")
    return job_exit_code(job, res)


# ------------------------------------------------------------------------ parsers
def _common(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    p.add_argument("--socket", help="control socket path (default: --config's, $RUNTIME_DIRECTORY, /run/acr)")
    p.add_argument("--config", help="daemon config file, to find its socket")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout (progress on stderr)")
    p.add_argument("--timeout", type=float, default=40.0, help="seconds to wait for each reply")
    return p


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("daemon", help="run the service (Type=notify under systemd)")
    p.add_argument("--config", required=True, help="the TOML config file (see config/sim.toml)")
    p.set_defaults(func=cmd_daemon)

    _common(sub.add_parser("status", help="the daemon's state, job progress and last result")).set_defaults(func=cmd_status)

    p = _common(sub.add_parser("inspect", help="run an inspection of SITE"))
    p.add_argument("site", nargs="?", help="the site (not with --follow)")
    p.add_argument("--wait", action="store_true", help="follow progress until the result")
    p.add_argument("--queue", action="store_true",
                   help="wait behind a running job instead of being refused as busy (the timers use it)")
    p.add_argument("--follow", nargs="?", type=int, const=0, default=None, metavar="JOB",
                   help="re-attach to a running job (default: the one running now) and wait for its result; "
                        "Ctrl-C detaches, the job goes on")
    p.set_defaults(func=cmd_inspect)

    ref = sub.add_parser("reference", help="reference captures")
    ref_sub = ref.add_subparsers(dest="reference_command", metavar="ACTION", required=True)
    p = _common(ref_sub.add_parser("capture", help="capture and store the reference of SITE (waits)"))
    p.add_argument("site")
    p.add_argument("--note", default="", help="operator note stored with the reference")
    p.add_argument("--force", action="store_true", help="replace the site's current reference (kept in history)")
    p.set_defaults(func=cmd_reference)

    _common(sub.add_parser("sites", help="configured and stored sites")).set_defaults(func=cmd_sites)

    p = _common(sub.add_parser("history", help="references and results of SITE"))
    p.add_argument("site")
    p.add_argument("--limit", type=int, default=20, help="newest entries shown (default 20)")
    p.add_argument("--trend", action="store_true",
                   help="also the series of every result (AFD, motions, changed area, duration) and a PNG plot of it")
    p.add_argument("--trend-png", metavar="FILE", default=None, help="where the plot goes (default SITE-trend.png)")
    p.add_argument("--fresh-s", type=float, default=None, metavar="S",
                   help="say so when the newest result is older than S seconds (the failure hook: the failed run "
                        "stored none)"),
    p.set_defaults(func=cmd_history)

    _common(sub.add_parser("abort", help="abort the running job")).set_defaults(func=cmd_abort)
    _common(sub.add_parser("clear-fault", help="leave the fault state once its cause is fixed")).set_defaults(func=cmd_clear_fault)

    twin = sub.add_parser("twin", help="controls of the simulated rig (refused on hardware)")
    twin_sub = twin.add_subparsers(dest="twin_command", metavar="ACTION", required=True)
    p = _common(twin_sub.add_parser("lighting", help="switch the twin's lighting epoch"))
    p.add_argument("epoch", help="the twin's lighting epoch: reference or inspection")
    p.set_defaults(func=cmd_twin)
    p = _common(twin_sub.add_parser("disturb", help="move the twin's stage by a seeded random offset"))
    p.add_argument("seed", type=int)
    p.set_defaults(func=cmd_twin)

    p = sub.add_parser("demo", help="the whole job on the emulated rig: daemon, reference, inspection, summary")
    p.add_argument("--workdir", help="where state, logs and recordings go (default: a new folder under logs/)")
    p.add_argument("--config", help="config to run (default: the shipped sim profile, config/sim.toml)")
    p.add_argument("--json", action="store_true", help="the summary as one JSON object on stdout")
    p.add_argument("--timeout", type=float, default=40.0, help="seconds to wait for each reply")
    p.set_defaults(func=cmd_demo)
