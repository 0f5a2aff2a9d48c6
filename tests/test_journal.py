"""The daemon's journal: priorities under systemd, library chatter held back, and the lines an
operator reads (per iteration, per result)."""
from __future__ import annotations

import io
import logging
import math
import os

import numpy as np
import pytest

from acr.daemon.journal import LIBRARY_LOGGERS, configure_logging, stderr_is_journal, syslog_priority
from acr.daemon.records import IterationRecord
from acr.daemon.job_recording import iteration_line, result_line
from acr.estimation.geometry import rotvec_to_R


def test_syslog_priorities():
    assert [syslog_priority(x) for x in (logging.CRITICAL, logging.ERROR, logging.WARNING, logging.INFO,
                                         logging.DEBUG, 25, 5)] == [2, 3, 4, 6, 7, 6, 7]


def test_journal_detected_by_journal_stream_of_this_stderr_or_invocation_id(tmp_path):
    with open(tmp_path / "stream", "w") as f:
        st = os.fstat(f.fileno())
        assert stderr_is_journal({"JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}"}, f)
        assert not stderr_is_journal({"JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino + 1}"}, f)   # another stream
        assert not stderr_is_journal({"JOURNAL_STREAM": "garbage"}, f)
        assert not stderr_is_journal({}, f)
        assert stderr_is_journal({"INVOCATION_ID": "0123abcd"}, f)                       # under systemd


def test_daemon_logging_prefixes_priorities_and_mutes_libraries(tmp_path):
    with open(tmp_path / "journal", "w+") as f:
        st = os.fstat(f.fileno())
        configure_logging(0, daemon=True, env={"JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}"}, stream=f)
        logging.getLogger("acr.daemon.service").info("ready")
        logging.getLogger("acr.daemon.service").error("job 1 failed")
        logging.getLogger("acr.daemon.service").debug("not shown at INFO")
        logging.getLogger("canopen.sdo.server").info("SDO chatter")     # a library at INFO: held back
        logging.getLogger("pymodbus.logging").warning("modbus device 3 timed out")
        try:
            raise ValueError("boom")
        except ValueError:
            logging.getLogger("acr.daemon.service").exception("bug")
        f.seek(0)
        lines = f.read().splitlines()
    assert lines[:3] == ["<6>acr.daemon.service: ready", "<3>acr.daemon.service: job 1 failed",
                         "<4>pymodbus.logging: modbus device 3 timed out"]
    assert lines[3] == "<3>acr.daemon.service: bug" and all(ln.startswith("<3>") for ln in lines[4:])
    assert any("ValueError: boom" in ln for ln in lines[4:])


def test_terminal_logging_and_verbosity():
    buf = io.StringIO()
    configure_logging(0, daemon=False, env={}, stream=buf)
    logging.getLogger("acr.daemon.x").info("hidden")
    logging.getLogger("acr.daemon.x").warning("shown")
    assert buf.getvalue() == "WARNING acr.daemon.x: shown\n"
    configure_logging(2, daemon=True, env={}, stream=buf)         # -vv: libraries follow the root
    logging.getLogger("canopen.nmt").debug("nmt state")
    assert buf.getvalue().endswith("DEBUG canopen.nmt: nmt state\n")


def test_iteration_and_result_lines():
    r = IterationRecord(index=1, R_cur_ref=rotvec_to_R(np.array([0.0, math.radians(2.5), 0.0])),
                        t_cur_ref=np.array([1.0, 0, 0]), scale_m=0.0379, n_matches=812, planes=3, commanded=None,
                        axis_positions={}, afd_px=26.614, compute_seconds=1.2, motion_seconds=0.4)
    assert iteration_line(4, r) == ("job 4 iteration 1: S 37.9 mm, rotation 2.500 deg, AFD 26.61 px, "
                                    "3 planes, 812 matches")
    r2 = IterationRecord(2, np.eye(3), np.zeros(3), float("nan"), 0, 0, None, {}, float("nan"), 0.0, 0.0,
                         note="no model")
    assert iteration_line(4, r2) == ("job 4 iteration 2: S unknown, rotation 0.000 deg, AFD not computed, "
                                     "0 planes, 0 matches (no model)")
    rec = {"result_id": "000002-x", "result": {"outcome": "converged", "iterations": 2, "afd_px": 0.284,
                                               "wall_seconds": 12.04, "reason": "stop rule"}}
    assert result_line(4, "demo", rec) == ("job 4 result 000002-x of demo: converged after 2 iterations, "
                                           "AFD 0.28 px, 12.0 s (stop rule)")
