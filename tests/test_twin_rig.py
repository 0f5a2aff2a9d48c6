"""Twin rig: hand-eye conjugation of moves, limits before motion, simulated time, captures."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from acr.drivers.errors import LimitError, MotionTimeout
from acr.twin.render import Renderer
from acr.twin.scene import load_scene, shipped_scene
from acr.twin.stage import VirtualStage
from acr.twin.twin_rig import TwinRig
from acr.estimation.geometry import Pose, rotvec_to_R


@pytest.fixture(scope="module")
def scene():
    return load_scene(shipped_scene("ci_small"))


def _ideal(scene):
    """The same scene with perfect positioning (no repeatability error, no backlash)."""
    motion = {n: dataclasses.replace(m, repeatability=0.0, backlash=0.0) for n, m in scene.rig.motion.items()}
    return dataclasses.replace(scene, rig=dataclasses.replace(scene.rig, motion=motion))


def _diff(a: Pose, b: Pose) -> tuple[float, float]:
    d = a.inverse() @ b
    return float(np.linalg.norm(d.t)), d.rotation_angle()


def test_move_changes_camera_pose_by_hand_eye_conjugate(scene):
    rig = TwinRig(_ideal(scene), seed=1)
    X = scene.T_ee_cam
    assert X.rotation_angle() > math.radians(1)          # the conjugation is not trivial here
    rng = np.random.default_rng(4)
    for _ in range(5):
        M = Pose(rotvec_to_R(rng.normal(size=3) * 0.02), rng.normal(size=3) * 0.01)   # T_ee_old_ee_new
        before = rig.true_T_world_cam()
        rep = rig.move_relative(M)
        assert rep.unexecuted is None
        after = rig.true_T_world_cam()
        A = before.inverse() @ after                     # camera motion, T_cam_old_cam_new
        expected = X.inverse() @ M @ X                   # B = X A X^-1  <=>  A = X^-1 B X
        dt, dr = _diff(A, expected)
        assert dt < 1e-9 and dr < 1e-9
        # ... and it is not the unconjugated motion: the hand-eye matters.
        assert _diff(A, M)[0] > 1e-4


def test_positioning_errors_are_small_seeded_and_backlash_shows_on_reversal(scene):
    st = VirtualStage(scene, seed=3)
    p = st.plant("x")
    mot = scene.rig.motion["x"]
    p.command_move(0.02)
    e1 = p.positioning_error()
    p.command_move(0.0)
    e2 = p.positioning_error()
    # Approaching from below stops b/2 short, from above b/2 over: difference ~ backlash.
    assert (e1 - e2) == pytest.approx(-mot.backlash, abs=8 * mot.repeatability)
    st2 = VirtualStage(scene, seed=3)
    st2.plant("x").command_move(0.02)
    assert st2.plant("x").positioning_error() == e1           # same seed, same error


def test_limits_refused_before_any_motion(scene):
    rig = TwinRig(_ideal(scene), seed=0)
    q0 = rig.axis_positions()
    T0 = rig.true_T_world_cam()
    with pytest.raises(LimitError, match="axis x"):
        rig.move_relative(Pose(np.eye(3), [0.5, 0.0, 0.0]))
    with pytest.raises(LimitError, match="axis pitch"):
        rig.move_axes({"pitch": math.radians(40)})
    assert rig.axis_positions() == q0
    assert _diff(T0, rig.true_T_world_cam()) == pytest.approx((0.0, 0.0), abs=1e-15)
    assert rig.elapsed_seconds() == 0.0


def test_simulated_time_is_the_slowest_profile_plus_settle(scene):
    rig = TwinRig(_ideal(scene), seed=0)
    mx, myaw = scene.rig.motion["x"], scene.rig.motion["yaw"]
    rep = rig.move_axes({"x": 0.05, "yaw": math.radians(2.0)})
    # ci_small by hand: x 50 mm at 25 mm/s, 60 mm/s^2 reaches cruise (d > v^2/a = 10.4 mm), so
    # T = d/v + v/a + settle = 2 + 0.41667 + 0.2 s; yaw 2 deg at 6 deg/s, 20 deg/s^2 (d > 1.8 deg):
    # 0.33333 + 0.3 + 0.3 = 0.93333 s. The slower one sets the time.
    assert (mx.speed, mx.accel, mx.settle_s) == pytest.approx((0.025, 0.06, 0.2))
    assert (math.degrees(myaw.speed), math.degrees(myaw.accel), myaw.settle_s) == pytest.approx((6.0, 20.0, 0.3))
    assert rep.seconds == pytest.approx(2.0 + 0.025 / 0.06 + 0.2, rel=1e-12)
    assert rig.elapsed_seconds() == pytest.approx(2.0 + 0.025 / 0.06 + 0.2, rel=1e-12)
    assert rep.reached_positions["x"] == pytest.approx(0.05, abs=1e-12)
    # Only x moves now: the time is x's alone (idle axes add no settle), and the other axes keep
    # their positions exactly (no new positioning error drawn for them).
    q = rig.stage.positions()
    rep2 = rig.move_axes({"x": 0.0})
    assert rep2.seconds == pytest.approx(2.0 + 0.025 / 0.06 + 0.2, rel=1e-12)
    assert all(rig.stage.positions()[n] == q[n] for n in q if n != "x")
    with pytest.raises(MotionTimeout):
        rig.move_axes({"x": -0.15}, timeout=1.0)


def test_idle_axes_keep_their_error_on_a_real_stage(scene):
    rig = TwinRig(scene, seed=2)                            # with repeatability and backlash
    rig.move_axes({"x": 0.01, "y": 0.01})
    y_before = rig.stage.positions()["y"]
    rig.move_relative(Pose(np.eye(3), [0.005, 0.0, 0.0]))   # pure x motion of the ee
    assert rig.stage.positions()["y"] == y_before


def test_start_pose_perturbation_and_true_error(scene):
    rig = TwinRig(_ideal(scene), seed=0)
    ref = rig.reference_T_world_cam()
    assert rig.true_error_to(ref) == pytest.approx((0.0, 0.0), abs=1e-9)
    rig.go_to_start_pose()
    mm, deg = rig.true_error_to(ref)
    # The camera rotates by the ee rotation (conjugation keeps the angle); translation changes.
    assert deg == pytest.approx(scene.poses.perturbation.rotation_rad * 180 / math.pi, abs=1e-6)
    assert 5.0 < mm < 200.0
    rig.go_to_reference_pose()
    assert rig.true_error_to(ref)[0] < 1e-9


def test_capture_renders_true_pose_and_costs_exposure_plus_readout(scene):
    rig = TwinRig(scene, seed=5, renderer=Renderer(scene))
    f = rig.capture()
    cam = scene.camera
    assert f.image.shape == (cam.intrinsics.height, cam.intrinsics.width, 3)
    assert rig.elapsed_seconds() == pytest.approx(cam.exposure_s + cam.readout_s)
    assert f.sequence == 1 and f.timestamp == 0.0
    direct = rig.renderer.render(rig.true_T_world_cam(), "reference", seed=None)
    # Same pose and light: images agree up to sensor noise.
    diff = np.abs(f.image.astype(np.int16) - direct.image.astype(np.int16))
    assert float(np.median(diff)) <= 3.0
    rig.set_epoch("inspection")
    g = rig.capture()
    assert g.meta["epoch"] == "inspection"
    assert float(np.mean(np.abs(g.image.astype(np.int16) - f.image.astype(np.int16)))) > 10.0
