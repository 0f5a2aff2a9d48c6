"""docs/COMMISSIONING.md works from an installed package (issue 19): no step needs a checkout
(benchmarks/, a repository path), every `acr` command it runs parses, each step has a pass/fail
line, and the calibration rehearsal (`acr camera twin-views`) and `acr config profile` work."""
from __future__ import annotations

import re
from pathlib import Path

import cv2

from acr.daemon.cli import build_parser, main

DOC = Path(__file__).resolve().parent.parent / "docs" / "COMMISSIONING.md"


def _commands(text: str) -> list[str]:
    """The indented `acr ...` lines (the commands a reader types), comments and continuations joined."""
    lines, out = text.splitlines(), []
    for i, line in enumerate(lines):
        s = line.strip()
        if line.startswith("    ") and s.startswith("acr ") and not s.startswith("acr daemon"):
            while s.endswith("\\"):
                i += 1
                s = s[:-1] + lines[i].strip()
            out.append(re.split(r"\s+#|\s*>|\s*\|\||\s*&&|;", s)[0].strip())
    return out


def test_no_step_needs_a_checkout_and_each_step_has_a_pass_line():
    text = DOC.read_text()
    runnable = [ln for ln in text.splitlines() if ln.startswith("    ")]
    assert not [ln for ln in runnable if "benchmarks/" in ln or ".venv/bin/python" in ln]   # old step 5 did
    steps = re.split(r"^## ", text, flags=re.M)[1:]
    assert len(steps) >= 11
    missing = [s.splitlines()[0] for s in steps if "**Pass:**" not in s]
    assert missing == []
    for topic in ("Hand-eye", "safe_pose", "Schedule", "Handover"):
        assert any(s.startswith(tuple(str(n) for n in range(12))) and topic in s.splitlines()[0] for s in steps), topic


def test_every_acr_command_in_the_guide_parses():
    cmds = _commands(DOC.read_text())
    assert len(cmds) >= 25
    parser = build_parser()
    for cmd in cmds:
        argv = cmd.split()[1:]
        argv = [a.strip('"') for a in argv]
        try:
            parser.parse_args(argv)
        except SystemExit as exc:          # argparse: an unknown command or option
            raise AssertionError(f"`{cmd}` does not parse") from exc


def test_profile_and_twin_views_from_the_package(tmp_path, capsys):
    out = tmp_path / "acr.toml"
    assert main(["config", "profile", "sim.toml", "--out", str(out)]) == 0
    assert "[rig]" in out.read_text()
    assert main(["config", "check", str(out)]) == 0
    assert main(["camera", "twin-views", "--out", str(tmp_path / "views"), "--views", "2"]) == 0
    files = sorted((tmp_path / "views").glob("*.png"))
    assert len(files) == 2 and cv2.imread(str(files[0])).shape[:2] == (480, 640)
