"""Site schedules (systemd OnCalendar= expressions, systemd.time(7)) checked by systemd itself.

``schedule_problem`` asks `systemd-analyze calendar` whether an expression parses and ever
elapses ("*-02-30 10:00" parses and never fires: a site that would silently never be
inspected). Without systemd-analyze (a developer's machine without systemd) nothing is
refused here; the syntax check of daemon/config.py still applies.
"""
from __future__ import annotations

import shutil
import subprocess
from typing import Final

ANALYZE_TIMEOUT_S: Final = 10.0


def _analyze() -> str | None:
    return shutil.which("systemd-analyze")


def schedule_problem(expression: str) -> str | None:
    """None when ``expression`` fires at some future time (or cannot be checked here), else
    one line saying why it never does."""
    cli = _analyze()
    if not expression or cli is None:
        return None
    try:
        r = subprocess.run([cli, "calendar", expression], capture_output=True, text=True, timeout=ANALYZE_TIMEOUT_S,
                           env={"LC_ALL": "C", "SYSTEMD_LOG_COLOR": "0", "PATH": "/usr/bin:/bin"})
    except (OSError, subprocess.SubprocessError):
        return None
    if r.returncode != 0:
        err = (r.stderr.strip().splitlines() or ["systemd-analyze refused it"])[-1]
        return f"not an OnCalendar expression systemd accepts ({err})"
    for line in r.stdout.splitlines():
        key, _, value = line.strip().partition(":")
        if key == "Next elapse" and value.strip() == "never":
            return "never fires (systemd-analyze calendar: next elapse never); the site would never be inspected"
    return None
