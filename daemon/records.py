"""Value types of the inspection procedure, persisted by the reference store.

Frames: ``T_ee_new`` is a commanded end-effector motion (new ee pose in the current ee frame).
Units: metres and radians inside; millimetres and degrees appear only in ``summary()`` and JSON
fields whose names carry the unit (``_mm``, ``_deg``, ``_px``, ``_s``).
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np

from acr.estimation.camera_model import Intrinsics
from acr.estimation.depth import ReferenceDepth
from acr.estimation.geometry import Pose
from acr.estimation.survey import ReferenceSurvey
from acr.estimation.types import Features, PlaneSegmentation


@dataclass(frozen=True)
class ReferenceData:
    """Everything an inspection needs from a reference capture of one site."""

    site: str
    image: np.ndarray                 # full resolution, uint8, lossless
    aux_image: np.ndarray             # same light, after a known stage translation
    aux_translation_ee: np.ndarray    # (3,) metres: the known stage translation, ee frame
    intrinsics: Intrinsics
    axis_positions: dict[str, float]  # SI units, at the reference image
    features: Features
    aux_features: Features
    planes: PlaneSegmentation | None = None
    depth: ReferenceDepth | None = None   # at the reference keypoints (idx set)
    meta: dict = field(default_factory=dict)   # time, software version, operator note, light...
    # The reference survey (estimation/survey.py): dense metric depth with its sigma, 3-D planes
    # (reference camera frame); ``survey.sample(step_px)`` and ``survey.segmentation()``. None for
    # a reference captured with the survey off, or by an acr before it (one-aux bundles).
    survey: ReferenceSurvey | None = None
    # The reference image fused with a shorter exposure where it clips (estimation/changes/
    # exposure.py; the same view, uint8 like ``image``), what the change map compares; None: the
    # reference did not clip (or could not be bracketed), ``image`` is compared.
    change_image: np.ndarray | None = None


class Outcome(enum.Enum):
    CONVERGED = "converged"
    NOT_CONVERGED = "not_converged"   # iteration cap reached
    DIVERGED = "diverged"             # divergence guard tripped
    ABORTED = "aborted"               # operator abort, shutdown or crash recovery
    FAILED = "failed"                 # an error (estimation, device) ended it


@dataclass(frozen=True)
class IterationRecord:
    """One ACR iteration: what was seen, estimated, commanded and measured."""

    index: int
    R_cur_ref: np.ndarray
    t_cur_ref: np.ndarray          # unit direction (or zeros)
    scale_m: float                 # S_i (metres); nan for policies that guess it
    n_matches: int
    planes: int
    commanded: Pose | None         # T_ee_new sent to the rig; None on the stopping iteration
    axis_positions: dict[str, float]
    afd_px: float
    compute_seconds: float
    motion_seconds: float
    true_error_mm: float | None = None     # twin only: remaining camera position error
    true_error_deg: float | None = None    # twin only: remaining camera rotation error
    note: str = ""
    hand_eye: dict | None = None           # i2acr-he: the X this motion used, its sigma, the estimate
    failed: bool = False                   # no estimate (a typed estimation error, in ``note``)
    # The estimated remaining motion's uncertainty (estimation.acr_policy.MotionUncertainty):
    # predicted image displacement and its sigma (px), translation (m) and rotation (rad) sigma.
    displacement_px: float = math.nan
    displacement_sigma_px: float = math.nan
    sigma_translation_m: float = math.nan
    sigma_rotation_rad: float = math.nan
    # The checks beyond the covariance and the bound of the true displacement that the stop
    # rule judged (px; MotionUncertainty.cross_check_px / effect_gap_px / bound_px).
    cross_check_px: float = math.nan
    effect_gap_px: float = math.nan
    displacement_bound_px: float = math.nan
    # The final stage's light floor in that bound (px) and which stage decided: "coarse" (i2PE
    # keypoints) or "final" (the dense final stage, estimation/final_stage.py).
    light_floor_px: float = math.nan
    stage: str = "coarse"

    def to_json(self) -> dict:
        d = {
            "iteration": self.index,
            "R": np.asarray(self.R_cur_ref).tolist(),
            "t": np.asarray(self.t_cur_ref).tolist(),
            "S_m": None if not np.isfinite(self.scale_m) else float(self.scale_m),
            "n_matches": int(self.n_matches),
            "planes": int(self.planes),
            "commanded": None if self.commanded is None else self.commanded.to_dict(),
            "axis_positions": {k: float(v) for k, v in self.axis_positions.items()},
            "afd_px": float(self.afd_px),
            "compute_seconds": float(self.compute_seconds),
            "motion_seconds": float(self.motion_seconds),
            "note": self.note,
            "failed": self.failed,
            "predicted_displacement_px": _finite(self.displacement_px),
            "predicted_displacement_sigma_px": _finite(self.displacement_sigma_px),
            "sigma_translation_mm": _finite(self.sigma_translation_m * 1e3),
            "sigma_rotation_deg": _finite(math.degrees(self.sigma_rotation_rad)),
            "cross_check_px": _finite(self.cross_check_px),
            "effect_gap_px": _finite(self.effect_gap_px),
            "displacement_bound_px": _finite(self.displacement_bound_px),
            "light_floor_px": _finite(self.light_floor_px),
            "stage": self.stage,
        }
        if self.true_error_mm is not None:
            d["true_error_mm"] = float(self.true_error_mm)
            d["true_error_deg"] = float(self.true_error_deg)
        if self.hand_eye is not None:
            d["hand_eye"] = self.hand_eye
        return d


@dataclass(frozen=True)
class InspectionResult:
    site: str
    method: str
    outcome: Outcome
    reason: str
    iterations: int
    afd_px: float
    per_iteration: tuple[IterationRecord, ...]
    final_axis_positions: dict[str, float]
    final_image: np.ndarray | None
    sim_seconds: float             # rig time (simulated on the twin)
    compute_seconds: float
    wall_seconds: float
    started: float                 # unix time
    final_error_mm: float | None = None    # twin only
    final_error_deg: float | None = None   # twin only
    recording: str = ""
    hand_eye: dict | None = None           # i2acr-he: which X each motion used, what was learned
    # The change map of the final image against the reference (estimation.changes): regions
    # (with "new"/"known" once the daemon compared them with the site's history) and the binary
    # map (bool, final image's frame and size); None when not computed (failed, aborted, off).
    changes: dict | None = None
    change_map: np.ndarray | None = None

    @property
    def converged(self) -> bool:
        return self.outcome is Outcome.CONVERGED

    def _last_estimate(self) -> IterationRecord | None:
        """The last iteration whose estimate carried a predicted displacement, or None."""
        return next((r for r in reversed(self.per_iteration) if np.isfinite(r.displacement_px)), None)

    @property
    def remaining_bound_px(self) -> float:
        """The last estimate's bound of the true remaining image displacement (px), nan if none."""
        r = self._last_estimate()
        return math.nan if r is None else r.displacement_bound_px

    @property
    def remaining(self) -> tuple[float, float]:
        """(px, sigma px): the last estimate's predicted image displacement of the remaining
        motion and its uncertainty, nan when no estimate carried one."""
        r = self._last_estimate()
        return (math.nan, math.nan) if r is None else (r.displacement_px, r.displacement_sigma_px)

    def to_json(self) -> dict:
        return {
            "site": self.site,
            "method": self.method,
            "outcome": self.outcome.value,
            "converged": self.converged,
            "reason": self.reason,
            "iterations": self.iterations,
            "afd_px": float(self.afd_px),
            "remaining_displacement_px": _finite(self.remaining[0]),
            "remaining_displacement_sigma_px": _finite(self.remaining[1]),
            "remaining_displacement_bound_px": _finite(self.remaining_bound_px),
            "final_error_mm": self.final_error_mm,
            "final_error_deg": self.final_error_deg,
            "sim_seconds": float(self.sim_seconds),
            "compute_seconds": float(self.compute_seconds),
            "wall_seconds": float(self.wall_seconds),
            "started": self.started,
            "final_axis_positions": {k: float(v) for k, v in self.final_axis_positions.items()},
            "recording": self.recording,
            "per_iteration": [r.to_json() for r in self.per_iteration],
            **({} if self.hand_eye is None else {"hand_eye": self.hand_eye}),
            **({} if self.changes is None else {"changes": self.changes}),
        }


def _finite(x: float) -> float | None:
    """JSON has no nan: unknown values are null."""
    return float(x) if np.isfinite(x) else None
