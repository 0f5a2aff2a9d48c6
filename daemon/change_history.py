"""Changes across inspections of one site: each region of a new result is "known" when an earlier
result on the same reference already had it (estimation.changes.classify_regions), else "new"."""
from __future__ import annotations

import dataclasses

from estimation.changes import ChangeRegion, classify_regions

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
