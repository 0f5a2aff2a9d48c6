"""i2ACR with the hand-eye X = T_ee_cam learned online ("i2acr-he"; pure logic).

Everything of i2ACR (estimation, scale, step bounds, stop rule) is I2ACRPolicy's; only the
mapping of a camera motion to a hand motion changes: B = X A X^-1 with the X estimated from this
inspection's pairs (estimation/hand_eye.py), seeded by a stored estimate when there is one, and
X = I (i2ACR's own choice) whenever the estimate is not usable.

Pairs: the inspection hands over the pure stage translations it knows (the reference's aux pair,
the paper's init step) with ``add_translation_pair``; each executed step gives one more pair:
hand motion B_i (as commanded) and camera motion A_i = E_i E_{i+1}^-1, where E_i = T_cam_i_ref is
the metric estimate of iteration i (so A_i = T_cam_i_cam_i+1).

Frames: X = T_ee_cam; A = T_cam_old_cam_new; B = T_ee_old_ee_new; E = T_cur_ref.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .acr_policy import I2ACRConfig, I2ACRPolicy, Observation
from .errors import EstimationError
from .geometry import Pose
from .hand_eye import (
    HandEyeEstimate, MotionPair, RemountVerdict, TranslationPair, consistent_hand_eye, estimate_hand_eye, remount,
    usable_hand_eye,
)


@dataclass(frozen=True)
class HandEyeUse:
    """Which X mapped one motion: ``source`` "identity", "stored" or "learned"; the estimate
    behind it (None for identity before any pair) and why."""

    iteration: int
    source: str
    X: Pose
    estimate: HandEyeEstimate | None
    reason: str

    def to_json(self) -> dict:
        d = {"iteration": self.iteration, "source": self.source, "reason": self.reason,
             "rotvec_deg": np.degrees(self.X.rotvec()).tolist(), "t_mm": (self.X.t * 1e3).tolist()}
        if self.estimate is not None:
            d["sigma_rot_deg"] = math.degrees(self.estimate.sigma_rot_rad)
            d["sigma_t_mm"] = self.estimate.sigma_t_m * 1e3
            d["n_pairs"] = self.estimate.n_translation_pairs + self.estimate.n_motion_pairs
        return d


class I2ACRHandEyePolicy(I2ACRPolicy):
    """i2ACR whose hand motions use the online hand-eye estimate once it is usable."""

    name = "i2acr-he"

    def __init__(self, config: I2ACRConfig = I2ACRConfig(), stored: HandEyeEstimate | None = None) -> None:
        super().__init__(config)
        self.stored = stored
        self.translations: list[TranslationPair] = []
        self.motions: list[MotionPair] = []
        self.estimate: HandEyeEstimate | None = stored      # with the stored prior (until a remount)
        self.fresh: HandEyeEstimate | None = None           # from this inspection's pairs alone
        self.remount_verdict: RemountVerdict | None = None
        self.uses: list[HandEyeUse] = []
        self._last_step: tuple[Pose, Pose] | None = None    # (E_i, B_i) of the last commanded step
        self._error = ""

    def seed_hand_eye(self, estimate: HandEyeEstimate | None) -> None:
        """The stored X of this rig (before any pair of this inspection)."""
        self.stored = estimate
        self.estimate = estimate
        if self.translations or self.motions:
            self._update()

    # -- pairs --------------------------------------------------------------------------------
    def add_translation_pair(self, t_ee_m: np.ndarray, t_cam_dir: np.ndarray) -> None:
        """A pure stage translation t_ee_m (ee frame, metres) seen as the camera translation
        direction t_cam_dir (old camera frame)."""
        self.translations.append(TranslationPair(np.asarray(t_ee_m, dtype=np.float64),
                                                 np.asarray(t_cam_dir, dtype=np.float64)))
        self._update()

    def observe_metric_pose(self, obs: Observation, T_cur_ref: Pose) -> None:
        if self._last_step is not None:
            E_prev, B_prev = self._last_step
            self.motions.append(MotionPair(B_prev, E_prev @ T_cur_ref.inverse()))
            self._last_step = None
            self._update()

    def _update(self) -> None:
        try:
            self.fresh = estimate_hand_eye(self.translations, self.motions)
            if self.stored is not None and (self.remount_verdict is None or not self.remount_verdict.remounted):
                v = remount(self.stored, self.fresh)
                if v.remounted or self.remount_verdict is None or "not judged" in self.remount_verdict.reason:
                    self.remount_verdict = v
            prior = None if self.remounted else self.stored
            self.estimate = estimate_hand_eye(self.translations, self.motions, prior=prior)
            self._error = ""
        except EstimationError as exc:     # keep the last estimate; X = I if there is none
            self._error = str(exc)

    @property
    def remounted(self) -> bool:
        return self.remount_verdict is not None and self.remount_verdict.remounted

    # -- the hand-eye part of the policy ---------------------------------------------------
    def current_use(self, iteration: int) -> HandEyeUse:
        """The X the next motion would use, with its source and reason."""
        ok, why = usable_hand_eye(self.estimate)
        if self._error:
            why += f" (last update failed: {self._error})"
        if not ok:
            return HandEyeUse(iteration, "identity", Pose.identity(), self.estimate, why)
        learned = self.motions or self.remounted or self.stored is None
        return HandEyeUse(iteration, "learned" if learned else "stored", self.estimate.X, self.estimate, why)

    def hand_eye(self) -> Pose:
        return self.current_use(len(self.uses)).X

    def camera_to_hand(self, T_cur_new: Pose) -> Pose:
        use = self.current_use(len(self.uses))
        self.uses.append(use)
        X = use.X
        B = X @ T_cur_new @ X.inverse()
        # E_i is the estimate behind the step (the commanded T_cur_new differs under a gain):
        # the camera's motion is E_i E_i+1^-1 whatever was commanded
        self._last_step = (self.last_estimate or T_cur_new, B)
        return B

    def hand_eye_state(self) -> dict:
        """The X the latest motion used (or the next would use) and the estimate after the
        latest pair, for the per-iteration record."""
        d = (self.uses[-1] if self.uses else self.current_use(0)).to_json()
        if self.estimate is not None:
            d["estimate"] = self.estimate.to_dict()
        if self.remounted:
            d["remounted"] = self.remount_verdict.reason
        return d

    def hand_eye_report(self) -> dict:
        """For the result: the X each motion used, the final estimate, the remount verdict."""
        d: dict = {"uses": [u.to_json() for u in self.uses],
                   "stored_used": self.stored is not None and not self.remounted,
                   "remounted": self.remounted,
                   "remount_reason": "" if self.remount_verdict is None else self.remount_verdict.reason}
        if self.estimate is not None:
            d["final"] = self.estimate.to_dict()
            d["final_usable"] = usable_hand_eye(self.estimate)[0]
            d["final_consistent"] = consistent_hand_eye(self.estimate)[0]
        if self.stored is not None:
            d["stored_sigma_rot_deg"] = math.degrees(self.stored.sigma_rot_rad)
        return d
