"""The stage motions and captures of the reference survey (estimation/survey.py computes from them).

From the reference pose, with the aux view already taken (its depth gives the site's distance),
the stage makes the pure translations of ``estimation.survey.plan_baselines`` one after another
(each commanded relative to the previous view, in the ee frame), one capture at each, and
returns to the reference axis positions. A translation the travel limits refuse (LimitError,
raised before anything moves) is halved, down to MIN_BASELINE_M, then left out. What it cost:
the rig's clock (simulated seconds on the twin) and the stage travel (metres, the sum of the
commanded translations' lengths, the return included).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Callable

import numpy as np

from acr.drivers.errors import LimitError
from acr.drivers.rig import Frame, Rig
from acr.estimation.errors import EstimationError
from acr.estimation.features import FeatureConfig, extract_features
from acr.estimation.geometry import Pose
from acr.estimation.survey import MIN_BASELINE_M, SurveyConfig, SurveyView, plan_baselines

log = logging.getLogger(__name__)

# Halvings of a translation the travel limits refuse before it is left out (our choice: 200 mm
# -> 100 -> 50 mm, still 1.2x the default aux baseline).
LIMIT_HALVINGS = 2


@dataclass(frozen=True)
class SurveyCapture:
    """The survey views (ee translations from the reference pose) and their cost."""

    views: list[SurveyView]
    seconds: float          # the rig's clock over the survey's motions and captures
    travel_m: float         # stage travel, the way back included


def capture_survey(rig: Rig, distance_m: float, config: SurveyConfig, features: FeatureConfig,
                   capture: Callable[[str], Frame], move: Callable[[Pose], object],
                   reference_positions: dict[str, float], move_back: Callable[[dict[str, float]], object],
                   at_m: np.ndarray) -> SurveyCapture:
    """Survey views around the reference pose. ``capture(role)`` and ``move(T_ee_new)`` are the
    procedure's own (abort checks, observer); ``move_back(positions)`` returns to the reference.
    ``at_m``: where the stage is on entry, as a pure ee translation from the reference (the aux
    pose); on return it is at the reference axis positions."""
    t0 = rig.elapsed_seconds()
    at = np.asarray(at_m, np.float64)  # ee translation from the reference of where the stage is
    travel = 0.0
    views = []
    for target in plan_baselines(distance_m, config):
        done = False
        for _ in range(LIMIT_HALVINGS + 1):
            step = target - at
            try:
                move(Pose(np.eye(3), step))
            except LimitError as exc:
                log.info("survey: %s mm refused by the travel limits (%s)", np.round(target * 1e3, 1), exc)
                if float(np.linalg.norm(target)) / 2 < MIN_BASELINE_M:
                    break
                target = target / 2
                continue
            travel += float(np.linalg.norm(step))
            at = target
            done = True
            break
        if not done:
            continue
        frame = capture("reference-survey")
        try:
            views.append(SurveyView(frame.image, extract_features(frame.image, rig.intrinsics, features), target.copy()))
        except EstimationError as exc:     # one view less; the survey decides whether enough remain
            log.warning("survey: view at %s mm left out: %s", np.round(target * 1e3, 1), exc)
    move_back(reference_positions)
    travel += float(np.linalg.norm(at))
    return SurveyCapture(views, rig.elapsed_seconds() - t0, travel)
