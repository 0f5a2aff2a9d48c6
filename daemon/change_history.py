"""A site's results over time: each change region of a new result is "known" when an earlier
result on the same reference already had it (estimation.changes.classify_regions), else "new";
the files an operator opens per result (recording, change map); the trend of AFD, motions,
changed area and duration (`acr history SITE --trend`, a PNG drawn with OpenCV)."""
from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import numpy as np

from acr.estimation.changes import ChangeRegion, classify_regions
from acr.fileio.limits import FileKind, read_bounded

from .records import InspectionResult
from .store import ResultInfo


def classify_result_changes(result: InspectionResult, earlier: list[ResultInfo], reference_id: str) -> InspectionResult:
    """``result`` with each change region's status set against ``earlier`` results of the site
    that used the same reference (regions of other references live in another frame)."""
    if result.changes is None:
        return result
    previous = [ChangeRegion.from_json(r) for info in earlier
                if info.reference_id == reference_id and info.changes and not info.problem
                for r in info.changes.get("regions", [])]
    compared = sum(1 for info in earlier if info.reference_id == reference_id and info.changes and not info.problem)
    current = classify_regions([ChangeRegion.from_json(r) for r in result.changes.get("regions", [])], previous)
    doc = dict(result.changes, regions=[r.to_json() for r in current],
               n_new=sum(r.status == "new" for r in current), n_known=sum(r.status == "known" for r in current),
               compared_with_results=compared)
    return dataclasses.replace(result, changes=doc)


# ---------------------------------------------------------------- files and trends of a site's results
def result_files(info: ResultInfo) -> dict:
    """What an operator opens for one result: its recording (``recording_exists`` False when
    retention deleted it) and its full-resolution change map (None when none was computed)."""
    doc = _result_doc(info)
    recording = str(doc.get("recording") or "")
    change_map = Path(info.path) / "change_map.png"
    return {"recording": recording, "recording_exists": bool(recording) and Path(recording).is_file(),
            "change_map": str(change_map) if change_map.is_file() else None}


def _result_doc(info: ResultInfo) -> dict:
    try:
        doc = json.loads(read_bounded(Path(info.path) / "result.json", FileKind.BUNDLE_JSON))
        return doc if isinstance(doc, dict) else {}
    except (OSError, ValueError):
        return {}


@dataclass(frozen=True)
class TrendPoint:
    """One inspection in a site's trend (`acr history SITE --trend`)."""

    result_id: str
    started: float                 # unix time
    outcome: str
    afd_px: float                  # nan when not computed
    motions: int
    changed_percent: float         # nan without a change map
    duration_s: float              # wall time of the job

    def to_json(self) -> dict:
        def num(v: float) -> float | None:
            return None if not math.isfinite(v) else round(v, 6)
        return {"result_id": self.result_id, "started": self.started, "outcome": self.outcome,
                "afd_px": num(self.afd_px), "motions": self.motions, "changed_percent": num(self.changed_percent),
                "duration_s": num(self.duration_s)}


def trend(results: list[ResultInfo]) -> list[TrendPoint]:
    """The series of a site's results, oldest first (results with a problem are left out)."""
    out = []
    for info in results:
        if info.problem:
            continue
        doc = _result_doc(info)
        ch = doc.get("changes") or {}
        frac = ch.get("changed_fraction")
        out.append(TrendPoint(info.id, float(info.started), info.outcome,
                              float(info.afd_px) if info.afd_px is not None else math.nan, int(info.iterations),
                              100.0 * float(frac) if isinstance(frac, (int, float)) else math.nan,
                              float(doc.get("wall_seconds") or math.nan)))
    return out


# Each panel: its title and the series it plots.
TREND_PANELS: Final[tuple[tuple[str, Callable[[TrendPoint], float]], ...]] = (
    ("AFD (px)", lambda p: p.afd_px), ("motions", lambda p: p.motions),
    ("changed area (%)", lambda p: p.changed_percent), ("duration (s)", lambda p: p.duration_s))
PLOT_W, PANEL_H, MARGIN = 900, 170, 70


def plot_trend(points: list[TrendPoint], site: str, path: Path) -> Path:
    """A PNG of the four series against the inspection date (OpenCV drawing: no plotting library)."""
    import datetime as dt

    import cv2

    h = PANEL_H * len(TREND_PANELS) + 40
    img = np.full((h, PLOT_W, 3), 255, np.uint8)
    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.putText(img, f"site {site}: {len(points)} inspections", (MARGIN, 25), font, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    times = [p.started for p in points]
    t0, t1 = (min(times), max(times)) if times else (0.0, 1.0)
    span = max(t1 - t0, 1.0)
    for k, (title, series) in enumerate(TREND_PANELS):
        top = 40 + k * PANEL_H
        x0, x1, y0, y1 = MARGIN, PLOT_W - 20, top + 20, top + PANEL_H - 30
        cv2.rectangle(img, (x0, y0), (x1, y1), (180, 180, 180), 1)
        cv2.putText(img, title, (8, y0 + 12), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        vals = [(p.started, float(series(p))) for p in points if math.isfinite(float(series(p)))]
        if not vals:
            cv2.putText(img, "no data", (x0 + 10, (y0 + y1) // 2), font, 0.45, (120, 120, 120), 1, cv2.LINE_AA)
            continue
        lo, hi = min(v for _, v in vals), max(v for _, v in vals)
        lo, hi = (min(lo, 0.0), hi if hi > lo else lo + 1.0)
        pts = [(int(x0 + (t - t0) / span * (x1 - x0)), int(y1 - (v - lo) / (hi - lo) * (y1 - y0))) for t, v in vals]
        for a, b in zip(pts, pts[1:]):
            cv2.line(img, a, b, (200, 90, 20), 2, cv2.LINE_AA)
        for q in pts:
            cv2.circle(img, q, 4, (200, 90, 20), -1, cv2.LINE_AA)
        cv2.putText(img, f"{hi:.3g}", (x0 - 60, y0 + 10), font, 0.4, (80, 80, 80), 1, cv2.LINE_AA)
        cv2.putText(img, f"{lo:.3g}", (x0 - 60, y1), font, 0.4, (80, 80, 80), 1, cv2.LINE_AA)
    for t, anchor in ((t0, MARGIN), (t1, PLOT_W - 120)):
        cv2.putText(img, dt.datetime.fromtimestamp(t, dt.timezone.utc).strftime("%Y-%m-%d"), (anchor, h - 8), font,
                    0.45, (0, 0, 0), 1, cv2.LINE_AA)
    path = Path(path)
    if not cv2.imwrite(str(path), img):
        raise OSError(f"cannot write {path}")
    return path
