"""Kinematic chain: forward/inverse round trips, config errors naming the key, residuals."""
from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from acr.drivers.errors import DriverConfigError, LimitError
from acr.drivers.kinematics import KinematicChain, KinematicsError
from acr.estimation.geometry import Pose, rotvec_to_R


def _random_positions(chain: KinematicChain, rng: np.random.Generator, margin: float = 0.95) -> dict:
    out = {}
    for j in chain.joints:
        mid = 0.5 * (j.limits.low + j.limits.high)
        half = 0.5 * (j.limits.high - j.limits.low) * margin
        out[j.name] = float(rng.uniform(mid - half, mid + half))
    return out


def _pose_diff(a: Pose, b: Pose) -> tuple[float, float]:
    d = a.inverse() @ b
    return float(np.linalg.norm(d.t)), d.rotation_angle()


def test_forward_of_inverse_is_identity_over_random_poses():
    chain = KinematicChain.default()
    rng = np.random.default_rng(1)
    for _ in range(200):
        q = _random_positions(chain, rng)
        T = chain.forward(q)
        res = chain.inverse(T)
        assert res.residual is None
        dt, dr = _pose_diff(chain.forward(res.positions), T)
        assert dt < 1e-9 and dr < 1e-9
        chain.check_limits(res.positions)            # the in-limits branch was chosen
        for n in chain.names:                        # and it is the one that produced T
            assert res.positions[n] == pytest.approx(q[n], abs=1e-9)


def test_closed_form_handles_tilted_non_orthogonal_axes():
    cfg = KinematicChain.default_config()
    a = np.array([0.1, -1.0, 0.2])
    cfg["axes"][3]["axis"] = (a / np.linalg.norm(a)).tolist()
    b = np.array([1.0, 0.3, 0.0])
    cfg["axes"][1]["axis"] = (b / np.linalg.norm(b)).tolist()   # skewed linear axis too
    chain = KinematicChain.from_config(cfg)
    assert chain._closed_form
    rng = np.random.default_rng(2)
    for _ in range(50):
        T = chain.forward(_random_positions(chain, rng))
        res = chain.inverse(T)
        dt, dr = _pose_diff(chain.forward(res.positions), T)
        assert dt < 1e-9 and dr < 1e-9


def test_rotary_first_chain_uses_least_squares_and_round_trips():
    cfg = KinematicChain.default_config()
    cfg["axes"] = cfg["axes"][3:] + cfg["axes"][:3]          # rotary stages carry the linear ones
    chain = KinematicChain.from_config(cfg)
    assert not chain._closed_form
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = _random_positions(chain, rng, margin=0.5)
        T = chain.forward(q)
        res = chain.inverse(T)
        dt, dr = _pose_diff(chain.forward(res.positions), T)
        assert dt < 1e-9 and dr < 1e-9


def test_four_axis_chain_reports_the_unexecuted_residual():
    cfg = KinematicChain.default_config()
    cfg["axes"] = cfg["axes"][:4]                             # x, y, z, yaw
    cfg["ee_offset_mm"] = [0, 0, 0]
    chain = KinematicChain.from_config(cfg)
    home = chain.forward(chain.home_positions())
    # Reachable: translation plus yaw -> no residual.
    M = Pose(rotvec_to_R(np.array([0, -1.0, 0]) * math.radians(5)), [0.01, -0.02, 0.03])
    res = chain.inverse(home @ M)
    assert res.residual is None
    # Adds a pitch of 2 deg the chain has no axis for: the residual holds exactly that rotation.
    M2 = M @ Pose(rotvec_to_R([math.radians(2), 0, 0]), [0, 0, 0])
    res2 = chain.inverse(home @ M2)
    assert res2.residual is not None
    assert math.degrees(res2.residual.rotation_angle()) == pytest.approx(2.0, abs=0.05)
    # reached @ residual == target
    dt, dr = _pose_diff(chain.forward(res2.positions) @ res2.residual, home @ M2)
    assert dt < 1e-12 and dr < 1e-12


def test_check_limits_names_the_axis():
    chain = KinematicChain.default()
    q = chain.home_positions()
    q["pitch"] = math.radians(25)
    with pytest.raises(LimitError, match=r"axis pitch: target 25 deg outside travel limits \[-20, 20\]"):
        chain.check_limits(q)
    with pytest.raises(LimitError, match="axis y"):
        chain.check_limits({"y": 0.2})
    chain.check_limits({"x": 0.2})                            # exactly at the edge is allowed


@pytest.mark.parametrize("mutate,pattern", [
    (lambda c: c.__setitem__("speed", 1), r"^\[chain\] option 'speed' = 1: unknown key"),
    (lambda c: c["axes"][2].__setitem__("limit_mm", [0, 1]), r"^\[chain\.axes\[2\]\] option 'limit_mm' = \[0, 1\]: unknown key"),
    (lambda c: c["axes"][3].__setitem__("limits_mm", [0, 1]), r"^\[chain\.axes\[3\]\] option 'limits_mm' = \[0, 1\]: not valid for a rotary axis"),
    (lambda c: c["axes"][1].pop("limits_mm"), r"^\[chain\.axes\[1\]\] option 'limits_mm': missing$"),
    (lambda c: c["axes"][0].__setitem__("axis", [1, 0]), r"^\[chain\.axes\[0\]\] option 'axis' = \[1, 0\]: expected 3 numbers$"),
    (lambda c: c["axes"][0].__setitem__("axis", [1, 1, 0]), r"^\[chain\.axes\[0\]\] option 'axis' = \[1, 1, 0\]: expected a unit vector"),
    (lambda c: c["axes"][4].__setitem__("type", "prismatic"), r"^\[chain\.axes\[4\]\] option 'type' = 'prismatic': not one of linear, rotary$"),
    (lambda c: c["axes"][5].__setitem__("name", "x"), r"^\[chain\.axes\[5\]\] option 'name' = 'x': duplicate axis name$"),
    (lambda c: c["axes"][0].__setitem__("home_mm", 500), r"^\[chain\.axes\[0\]\] option 'home_mm' = 500: outside limits_mm \[-200, 200\]$"),
    (lambda c: c.__setitem__("ee_offset_mm", "0"), r"^\[chain\] option 'ee_offset_mm' = '0': expected 3 numbers$"),
])
def test_config_errors_name_the_key(mutate, pattern):
    cfg = copy.deepcopy(KinematicChain.default_config())
    mutate(cfg)
    with pytest.raises(DriverConfigError, match=pattern):
        KinematicChain.from_config(cfg)


def test_extra_axis_keys_are_left_to_the_caller():
    cfg = copy.deepcopy(KinematicChain.default_config())
    cfg["axes"][0]["speed_mm_s"] = 20
    with pytest.raises(DriverConfigError, match=r"\[chain\.axes\[0\]\] option 'speed_mm_s' = 20: unknown key"):
        KinematicChain.from_config(cfg)
    chain = KinematicChain.from_config(cfg, extra_axis_keys={"speed_mm_s"})
    assert chain.names == ["x", "y", "z", "yaw", "pitch", "roll"]


def test_forward_composes_joint_offsets_as_documented():
    chain = KinematicChain.default()
    # yaw of 90 deg about -y through its centre: ee offsets after the yaw joint rotate with it.
    q = chain.home_positions()
    q["yaw"] = math.radians(90)
    T = chain.forward(q)
    R = rotvec_to_R(np.array([0, -1.0, 0]) * math.pi / 2)
    tail = np.array([0, -0.040, 0.025]) + np.array([0, -0.030, 0.040]) + np.array([0, -0.020, 0.030])
    expected = np.array([0, -0.060, 0]) + R @ tail
    np.testing.assert_allclose(T.t, expected, atol=1e-15)
    np.testing.assert_allclose(T.R, R, atol=1e-15)
    with pytest.raises(KinematicsError, match="axis roll: position missing"):
        chain.forward({k: v for k, v in q.items() if k != "roll"})
