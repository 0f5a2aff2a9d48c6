"""A final image that clips: a second, shorter exposure (rig, camera, twin), the two fused where
the first clips (estimation/changes/exposure.py), and the change map made on the fusion
(daemon/inspection.py ``_bracketed``)."""
from __future__ import annotations

import dataclasses
import logging
import time

import cv2
import numpy as np
import pytest

from acr.daemon.inspection import InspectionConfig, _bracketed
from acr.daemon.observer import InspectionObserver
from acr.drivers.camera import HotFolderSource, TriggeredCamera
from acr.drivers.errors import NotSupportedError
from acr.drivers.trigger import TriggerBoard
from acr.estimation.camera_model import Intrinsics
from acr.estimation.changes import detect_changes
from acr.estimation.changes.exposure import clipped_fraction, fit_response, fuse_exposures
from acr.estimation.errors import EstimationError
from acr.estimation.geometry import Pose
from acr.firmware_protocols.trigger.emulator import TriggerBoardEmulator
from acr.twin.camera import TwinFrameSource
from acr.twin.scene import load_scene, shipped_scene
from acr.twin.twin_rig import TwinRig

GAMMA = 2.2
H, W = 240, 320


def _sensor(radiance: np.ndarray, exposure: float, seed: int) -> np.ndarray:
    """The twin's sensor in small: radiance x exposure, noise, clip, a gamma of 2.2, 8 bits."""
    rng = np.random.default_rng(seed)
    v = radiance * exposure
    v = v + np.sqrt(0.002 ** 2 + 0.004 ** 2 * np.maximum(v, 0)) * rng.standard_normal(v.shape)
    return np.round(255 * np.clip(v, 0, 1) ** (1 / GAMMA)).astype(np.uint8)


def _site(change: bool) -> np.ndarray:
    """Linear radiance (HxWx3): a textured wall, its right half white plaster bright enough to
    clip at exposure 1 under the inspection light; on the plaster a stain (blue-tinted, darker)."""
    rng = np.random.default_rng(7)
    tex = cv2.GaussianBlur(rng.random((H, W)).astype(np.float32), (0, 0), 2.0)
    tex = (tex - tex.mean()) / tex.std()
    base = np.stack([0.25, 0.22, 0.18]) * (1 + 0.15 * tex[..., None])
    plaster = np.stack([1.3, 1.3, 1.25]) * (1 + 0.04 * tex[..., None])
    rad = np.where((np.arange(W) >= W // 2)[None, :, None], plaster, base).astype(np.float32)
    if change:
        rad[100:116, 220:236] *= np.array([0.7, 0.85, 1.0], np.float32)
    return rad


def _chip_found(changed: np.ndarray) -> float:
    return float(changed[100:116, 220:236].mean())


def test_fusion_finds_a_change_on_a_surface_the_inspection_image_clips():
    ref = _sensor(_site(False), 0.6, 1)                   # the reference light: nothing clips
    long = _sensor(_site(True), 1.0, 2)                   # the inspection light: the plaster clips
    short = _sensor(_site(True), 0.25, 3)
    assert clipped_fraction(ref) == 0 and clipped_fraction(long) > 0.4 and clipped_fraction(short) == 0
    H_id = np.eye(3)
    single = detect_changes(ref, long, H_cur_ref=H_id)
    assert _chip_found(single.changed) == 0 and not single.comparable[100:116, 220:236].any()
    fused = fuse_exposures(long, short)
    both = detect_changes(ref, fused.image, H_cur_ref=H_id)
    assert both.comparable[100:116, 220:236].all()
    assert _chip_found(both.changed) > 0.5
    # and nothing else: the seam between the two exposures is not a change
    outside = both.changed.copy()
    outside[90:126, 210:246] = False
    assert outside.mean() < 0.002
    assert fused.clipped == 0 and fused.scale < 1 and 0.4 < fused.from_short < 0.6


def test_response_fit_recovers_the_exposure_ratio_and_gamma():
    long = _sensor(_site(False), 1.0, 4)
    short = _sensor(_site(False), 0.25, 5)
    fit = fit_response(long, short)
    assert all(abs(p - 1.0) < 0.03 for p in fit.power)            # a power-law response
    assert fit.gamma(4.0) == pytest.approx(GAMMA, abs=0.15)       # gain = 4 ** (1 / 2.2)
    assert fit.rms < 2.0


def test_exposures_of_different_views_are_refused():
    long = _sensor(_site(False), 1.0, 4)
    moved = np.roll(_sensor(_site(False), 0.25, 5), 40, axis=1)
    with pytest.raises(EstimationError, match="exposure fusion"):
        fuse_exposures(long, moved)
    with pytest.raises(EstimationError, match="not the shorter"):
        fit_response(_sensor(_site(False), 0.25, 4), _sensor(_site(False), 0.5, 5))


@pytest.fixture(scope="module")
def bright_scene():
    """ci_small with its camera's gain tripled: the view clips."""
    sc = load_scene(shipped_scene("ci_small"))
    return dataclasses.replace(sc, camera=dataclasses.replace(sc.camera, gain=sc.camera.gain * 3))


def test_twin_rig_exposes_shorter_and_says_so(bright_scene):
    rig = TwinRig(bright_scene, seed=2)
    cam = bright_scene.camera
    a = rig.capture()
    t0 = rig.elapsed_seconds()
    b = rig.capture_exposure(0.25)
    assert rig.elapsed_seconds() - t0 == pytest.approx(cam.exposure_s * 0.25 + cam.readout_s)
    assert (a.exposure_s, b.exposure_s) == (cam.exposure_s, pytest.approx(cam.exposure_s * 0.25))
    assert b.meta["exposure_scale"] == 0.25
    assert clipped_fraction(a.image) > 0.05 and clipped_fraction(b.image) < clipped_fraction(a.image)
    assert fit_response(a.image, b.image).gamma(4.0) == pytest.approx(cam.gamma, abs=0.2)
    assert rig.capture().exposure_s == cam.exposure_s                 # back to the configured one
    with pytest.raises(ValueError, match="exposure scale"):
        rig.capture_exposure(0.0)


def test_bracket_before_the_change_map(bright_scene, caplog):
    rig = TwinRig(bright_scene, seed=3)
    image = rig.capture().image
    here = rig.axis_positions()
    config = InspectionConfig(bracket_clipped_frac=0.01)
    t0 = rig.elapsed_seconds()
    with caplog.at_level(logging.INFO, logger="acr.daemon.inspection"):
        mapped, b = _bracketed(rig, "site", image, here, config, InspectionObserver())
    assert b is not None and not b.why_not and b.fused is not None
    assert len(b.exposures_s) >= 2 and b.exposures_s[1] == pytest.approx(b.exposures_s[0] / 4)
    assert b.rig_seconds == pytest.approx(rig.elapsed_seconds() - t0) and b.rig_seconds > 0
    assert clipped_fraction(mapped) < clipped_fraction(image) / 2
    assert "bracketed" in caplog.text
    # off, or too little clips: the image itself, no capture
    for off in (InspectionConfig(bracket_clipped_frac=1.0), InspectionConfig(bracket_clipped_frac=0.99)):
        t1 = rig.elapsed_seconds()
        same, none = _bracketed(rig, "site", image, here, off, InspectionObserver())
        assert same is image and none is None and rig.elapsed_seconds() == t1
    # moved since the final image: not bracketed (another view), said so
    rig.move_axes({"x": here["x"] + 0.002})
    same, b2 = _bracketed(rig, "site", image, here, config, InspectionObserver())
    assert same is image and "no longer where" in b2.why_not


class _OneExposureRig(TwinRig):
    def capture_exposure(self, scale, timeout=10.0):
        raise NotSupportedError("a hot folder cannot set the camera's exposure")


def test_a_rig_that_cannot_bracket_still_gets_its_image(bright_scene, caplog):
    rig = _OneExposureRig(bright_scene, seed=3)
    image = rig.capture().image
    with caplog.at_level(logging.WARNING, logger="acr.daemon.inspection"):
        same, b = _bracketed(rig, "site", image, rig.axis_positions(), InspectionConfig(), InspectionObserver())
    assert same is image and "cannot set its exposure" in b.why_not
    assert len([r for r in caplog.records if "not bracketed" in r.getMessage()]) == 1


def test_triggered_camera_sets_reads_back_and_restores_the_exposure():
    K = Intrinsics(np.array([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]]), 64, 48)
    asked: list[float] = []

    def render(T, epoch, seed):
        time.sleep(0.01)                  # rendering takes time (and the 1 ms pulse ends)
        asked.append(1.0)
        return np.full((48, 64, 3), 200, np.uint8)

    def render_at(T, epoch, seed, scale):
        time.sleep(0.01)
        asked.append(scale)
        return np.full((48, 64, 3), round(200 * scale ** (1 / GAMMA)), np.uint8)

    src = TwinFrameSource(render, Pose.identity, lambda: 0, render_at_exposure=render_at)
    with TriggerBoardEmulator(src.on_trigger) as emu, \
            TriggeredCamera(TriggerBoard(emu.port), src, K, exposure_s=0.02) as cam:
        short = cam.capture_exposure(0.25, timeout=2.0)
        again = cam.capture(timeout=2.0)
    assert asked == [0.25, 1.0]
    assert short.exposure_s == pytest.approx(0.005) and short.meta["exposure_scale"] == 0.25
    assert again.exposure_s == 0.02 and int(again.image[0, 0, 0]) == 200


def test_sources_without_exposure_control_say_so(tmp_path):
    with pytest.raises(NotSupportedError, match="cannot set the camera's exposure"):
        HotFolderSource(tmp_path).set_exposure_scale(0.25)
    src = TwinFrameSource(lambda T, e, s: np.zeros((4, 4), np.uint8), Pose.identity, lambda: 0)
    try:
        with pytest.raises(NotSupportedError):
            src.set_exposure_scale(0.5)
    finally:
        src.shutdown()


def test_a_clipping_reference_is_bracketed_stored_and_compared(bright_scene, tmp_path):
    from acr.daemon.inspection import capture_reference, final_changes
    from acr.daemon.store import ReferenceStore

    rig = TwinRig(bright_scene, seed=4)
    config = InspectionConfig(survey_views=0, reference_planes=False)
    ref = capture_reference(rig, "site", config, InspectionObserver())
    assert ref.change_image is not None and ref.change_image.shape == ref.image.shape
    assert clipped_fraction(ref.change_image) < clipped_fraction(ref.image) / 2
    assert ref.meta["bracket"]["fused"]["response_px"] > 0
    store = ReferenceStore(tmp_path)
    store.save_reference(ref)
    back = store.load_reference("site")
    assert np.array_equal(back.change_image, ref.change_image)
    # the change map compares the fused reference: the reference's clipped pixels become comparable
    single = dataclasses.replace(ref, change_image=None)
    maps = [final_changes(r, ref.change_image, None, None, config) for r in (single, ref)]
    assert maps[1].comparable.mean() > maps[0].comparable.mean() + 0.1
    off = capture_reference(TwinRig(bright_scene, seed=4), "site", dataclasses.replace(config, bracket_clipped_frac=1.0),
                            InspectionObserver())
    assert off.change_image is None and "bracket" not in off.meta
    store.save_reference(off)
    assert store.load_reference("site").change_image is None


def test_the_daemons_watched_rig_forwards_the_bracket(bright_scene):
    from acr.daemon.watched_rig import WatchedRig

    watched = WatchedRig(TwinRig(bright_scene, seed=5))
    assert watched.capture_exposure(0.25).meta["exposure_scale"] == 0.25
    one = WatchedRig(_OneExposureRig(bright_scene, seed=5))
    with pytest.raises(NotSupportedError):
        one.capture_exposure(0.25)
    assert one.last_error is None                # a missing function is not the rig's fault
