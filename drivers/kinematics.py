"""Serial kinematic chain of the rig: linear and rotary axes from a config dict (a TOML section).

Frames: ``base`` is the fixed rig base, ``ee`` the end effector (the hand). Joint ``i`` is
T_{i-1}_i(q_i) = Trans(offset_i) @ Motion_i(q_i): the joint's origin (for a rotary axis: its
rotation centre) sits at ``offset_i`` in the previous joint's frame; a linear axis then
translates by ``q_i * axis_i``, a rotary axis rotates by ``q_i`` about ``axis_i`` through that
origin. T_base_ee = T_base_1 @ ... @ T_{n-1}_n @ Trans(ee_offset).

Config (SI only inside; the edge units are in the key names)::

    ee_offset_mm = [0, 0, 0]                    # optional: flange offset after the last joint
    [[axes]]                                    # in order, base to end effector
    name = "x"
    type = "linear"                             # or "rotary"
    axis = [1, 0, 0]                            # unit vector in the previous joint's frame
    offset_mm = [0, 0, 0]                       # joint origin / rotation centre
    limits_mm = [-150, 150]                     # rotary: limits_deg
    home_mm = 0                                 # rotary: home_deg (default 0)

``inverse`` is closed form for three linear axes followed by three rotary axes (any directions
that are not degenerate), least squares otherwise; a chain that cannot produce a pose reports the
part it cannot execute as ``residual`` (T_reached_target, in the reached ee frame).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable, Mapping

import numpy as np
from scipy.optimize import least_squares

from acr.estimation.geometry import Pose, rotvec_to_R, R_to_rotvec
from .axis import AxisKind, TravelLimits
from .config_reader import ConfigReader
from .errors import DriverConfigError, DriverError, LimitError

# A residual below these is "executed exactly" (float64 round-off of a 6-axis closed form is
# ~1e-15; least squares converges to ~1e-12): reported as None.
RESIDUAL_TOL_M = 1e-9
RESIDUAL_TOL_RAD = 1e-9
# Least squares weighs rotation against translation with this length: 1 mrad counts as 1 mm.
# Our choice for a stage 2-4 m from the wall, where 1 mrad moves the image about as much as a few mm.
ROTATION_WEIGHT_M_PER_RAD = 1.0
# Tolerance on limit checks: round-off of inverse kinematics must not refuse a target at the edge.
LIMIT_TOL_M = 1e-9
LIMIT_TOL_RAD = 1e-9
_AXIS_UNIT_NORM_TOL = 1e-6

_AXIS_KEYS_LINEAR = {"limits_mm", "home_mm"}
_AXIS_KEYS_ROTARY = {"limits_deg", "home_deg"}


class KinematicsError(DriverError):
    """A kinematic request that cannot be computed (missing axis position, degenerate chain)."""


@dataclass(frozen=True)
class JointSpec:
    """One axis of the chain, SI units (m or rad)."""

    name: str
    kind: AxisKind
    axis: np.ndarray          # unit vector, previous joint's frame
    offset: np.ndarray        # joint origin in the previous joint's frame, metres
    limits: TravelLimits      # m or rad
    home: float               # m or rad

    def transform(self, q: float) -> Pose:
        """T_prev_joint(q)."""
        if self.kind is AxisKind.LINEAR:
            return Pose(np.eye(3), self.offset + q * self.axis)
        return Pose(rotvec_to_R(self.axis * q), self.offset)

    def to_edge_units(self, q: float) -> float:
        return q * 1e3 if self.kind is AxisKind.LINEAR else math.degrees(q)

    def from_edge_units(self, v: float) -> float:
        return v * 1e-3 if self.kind is AxisKind.LINEAR else math.radians(v)

    @property
    def edge_unit(self) -> str:
        return "mm" if self.kind is AxisKind.LINEAR else "deg"


@dataclass(frozen=True)
class InverseResult:
    """Axis positions (SI) reaching T_base_ee, and what could not be reached.

    ``residual`` is T_reached_target (the target ee pose in the reached ee frame); None when the
    chain produces the target exactly (within RESIDUAL_TOL_*).
    """

    positions: dict[str, float]
    residual: Pose | None


def _parse_joint(r: ConfigReader, extra_keys: frozenset[str]) -> JointSpec:
    name = r.getstr("name", allow_empty=False)
    kind = r.getchoice("type", {k.value: k for k in AxisKind})
    own = _AXIS_KEYS_LINEAR if kind is AxisKind.LINEAR else _AXIS_KEYS_ROTARY
    other = _AXIS_KEYS_ROTARY if kind is AxisKind.LINEAR else _AXIS_KEYS_LINEAR
    for key in r.options():
        if key in other:
            raise r.error(key, f"not valid for a {kind.value} axis (use {', '.join(sorted(own))})", r.get(key))
    axis = np.asarray(r.getfloatlist("axis", count=3))
    n = float(np.linalg.norm(axis))
    if abs(n - 1.0) > _AXIS_UNIT_NORM_TOL:
        raise r.error("axis", f"expected a unit vector, norm is {n:.6g}", r.get("axis"))
    axis = axis / n
    offset = np.asarray(r.getfloatlist("offset_mm", (0.0, 0.0, 0.0), count=3)) * 1e-3
    unit = "mm" if kind is AxisKind.LINEAR else "deg"
    lo, hi = r.getfloatlist(f"limits_{unit}", count=2)
    if not lo < hi:
        raise r.error(f"limits_{unit}", "low must be below high", (lo, hi))
    home_e = r.getfloat(f"home_{unit}", 0.0)
    if not lo <= home_e <= hi:
        raise r.error(f"home_{unit}", f"outside limits_{unit} [{lo:g}, {hi:g}]", home_e)
    r.accessed.update(extra_keys)           # read by the caller (e.g. the scene's speeds)
    r.check_unknown()
    conv = (lambda v: v * 1e-3) if kind is AxisKind.LINEAR else math.radians
    return JointSpec(name, kind, axis, offset, TravelLimits(conv(lo), conv(hi)), conv(home_e))


def _subproblem1(w: np.ndarray, u: np.ndarray, v: np.ndarray) -> float:
    """Angle theta with Rot(w, theta) u = v (Paden-Kahan 1), projections on the plane normal to w."""
    up = u - w * (w @ u)
    vp = v - w * (w @ v)
    return math.atan2(float(w @ np.cross(up, vp)), float(up @ vp))


def _subproblem2(w1: np.ndarray, w2: np.ndarray, p: np.ndarray, q: np.ndarray) -> list[tuple[float, float]]:
    """All (t1, t2) with Rot(w1,t1) Rot(w2,t2) p = q (Paden-Kahan 2, axes through the origin)."""
    c = float(w1 @ w2)
    den = c * c - 1.0
    if abs(den) < 1e-12:
        raise KinematicsError("consecutive rotary axes are parallel: orientation not solvable in closed form")
    a = (c * float(w2 @ p) - float(w1 @ q)) / den
    b = (c * float(w1 @ q) - float(w2 @ p)) / den
    cr = np.cross(w1, w2)
    g2 = (float(p @ p) - a * a - b * b - 2.0 * a * b * c) / float(cr @ cr)
    # A slightly negative g2 is round-off (or an orientation the axes cannot reach: the
    # remaining mismatch then shows up in the residual).
    gs = [0.0] if g2 <= 0 else [math.sqrt(g2), -math.sqrt(g2)]
    out = []
    for g in gs:
        z = a * w1 + b * w2 + g * cr
        out.append((_subproblem1(w1, z, q), _subproblem1(w2, p, z)))
    return out


class KinematicChain:
    """Forward and inverse kinematics of a serial chain; positions are dicts name -> SI value."""

    def __init__(self, joints: Iterable[JointSpec], ee_offset: np.ndarray | None = None) -> None:
        self.joints: tuple[JointSpec, ...] = tuple(joints)
        if not self.joints:
            raise DriverConfigError("kinematics: axes: at least one axis is needed")
        names = [j.name for j in self.joints]
        if len(set(names)) != len(names):
            dup = next(n for n in names if names.count(n) > 1)
            raise DriverConfigError(f"kinematics: axes: duplicate axis name {dup!r}")
        self.ee_offset = np.zeros(3) if ee_offset is None else np.asarray(ee_offset, dtype=np.float64).reshape(3)
        kinds = [j.kind for j in self.joints]
        self._closed_form = kinds == [AxisKind.LINEAR] * 3 + [AxisKind.ROTARY] * 3 and \
            abs(np.linalg.det(np.column_stack([j.axis for j in self.joints[:3]]))) > 1e-9

    # -- construction ---------------------------------------------------------------------
    @staticmethod
    def from_config(d: Mapping | ConfigReader, *, extra_axis_keys: Iterable[str] = ()) -> "KinematicChain":
        """Parse a chain section (a table, or a ConfigReader naming its key path).
        ``extra_axis_keys``: per-axis keys a caller parses itself (e.g. the scene's speeds);
        any other unknown key raises DriverConfigError naming it."""
        r = d if isinstance(d, ConfigReader) else ConfigReader(d, "chain")
        if not r.has("axes"):
            raise r.error("axes", "missing")
        joint_readers = r.getsections("axes")
        if not joint_readers:
            raise r.error("axes", "expected a non-empty array of tables", r.get("axes"))
        extra = frozenset(extra_axis_keys)
        joints = [_parse_joint(j, extra) for j in joint_readers]
        ee = np.asarray(r.getfloatlist("ee_offset_mm", (0.0, 0.0, 0.0), count=3)) * 1e-3
        r.check_unknown()
        names = [j.name for j in joints]
        for i, n in enumerate(names):
            if n in names[:i]:
                raise joint_readers[i].error("name", "duplicate axis name", n)
        return KinematicChain(joints, ee)

    @staticmethod
    def default_config() -> dict:
        """X, Y, Z linear stages carrying yaw, pitch, roll with rotation-centre offsets.

        Base frame like the camera's at home: x right, y down, z forward (towards the wall).
        """
        return {
            "axes": [
                {"name": "x", "type": "linear", "axis": [1, 0, 0], "limits_mm": [-200, 200]},
                {"name": "y", "type": "linear", "axis": [0, 1, 0], "limits_mm": [-150, 150]},
                {"name": "z", "type": "linear", "axis": [0, 0, 1], "limits_mm": [-200, 200]},
                {"name": "yaw", "type": "rotary", "axis": [0, -1, 0], "offset_mm": [0, -60, 0],
                 "limits_deg": [-30, 30]},
                {"name": "pitch", "type": "rotary", "axis": [1, 0, 0], "offset_mm": [0, -40, 25],
                 "limits_deg": [-20, 20]},
                {"name": "roll", "type": "rotary", "axis": [0, 0, 1], "offset_mm": [0, -30, 40],
                 "limits_deg": [-20, 20]},
            ],
            "ee_offset_mm": [0, -20, 30],
        }

    @staticmethod
    def default() -> "KinematicChain":
        return KinematicChain.from_config(KinematicChain.default_config())

    # -- queries --------------------------------------------------------------------------
    @property
    def names(self) -> list[str]:
        return [j.name for j in self.joints]

    def joint(self, name: str) -> JointSpec:
        for j in self.joints:
            if j.name == name:
                return j
        raise KinematicsError(f"no axis named {name!r} (axes: {', '.join(self.names)})")

    def home_positions(self) -> dict[str, float]:
        return {j.name: j.home for j in self.joints}

    def _vector(self, positions: Mapping[str, float]) -> np.ndarray:
        unknown = sorted(set(positions) - set(self.names))
        if unknown:
            raise KinematicsError(f"no axis named {unknown[0]!r} (axes: {', '.join(self.names)})", axis=unknown[0])
        missing = [n for n in self.names if n not in positions]
        if missing:
            raise KinematicsError("position missing", axis=missing[0])
        return np.array([float(positions[n]) for n in self.names])

    def check_limits(self, positions: Mapping[str, float]) -> None:
        """Raise LimitError naming the first axis whose position is outside its travel limits."""
        q = self._vector({**self.home_positions(), **positions})
        for j, v in zip(self.joints, q):
            if j.name not in positions:
                continue
            tol = LIMIT_TOL_M if j.kind is AxisKind.LINEAR else LIMIT_TOL_RAD
            if not j.limits.contains(v, tol):
                raise LimitError(
                    f"target {j.to_edge_units(v):.6g} {j.edge_unit} outside travel limits "
                    f"[{j.to_edge_units(j.limits.low):.6g}, {j.to_edge_units(j.limits.high):.6g}] {j.edge_unit}",
                    axis=j.name)

    def forward(self, positions: Mapping[str, float]) -> Pose:
        """T_base_ee for the given axis positions (SI; every axis must be given)."""
        return self._forward_q(self._vector(positions))

    def _forward_q(self, q: np.ndarray) -> Pose:
        T = Pose.identity()
        for j, v in zip(self.joints, q):
            T = T @ j.transform(float(v))
        return T @ Pose(np.eye(3), self.ee_offset)

    # -- inverse --------------------------------------------------------------------------
    def inverse(self, T_base_ee: Pose, initial: Mapping[str, float] | None = None) -> InverseResult:
        """Axis positions reaching T_base_ee (SI). ``initial``: positions to stay close to
        (rotary branches, wrap-around, least-squares start); default the home positions.
        Limits are NOT checked here (call check_limits before moving)."""
        q0 = self._vector({**self.home_positions(), **(initial or {})})
        if self._closed_form:
            q = self._inverse_closed(T_base_ee, q0)
        else:
            q = self._inverse_lsq(T_base_ee, q0)
        positions = {n: float(v) for n, v in zip(self.names, q)}
        T_base_reached = self._forward_q(q)
        residual = T_base_reached.inverse() @ T_base_ee
        small = (np.linalg.norm(residual.t) <= RESIDUAL_TOL_M
                 and residual.rotation_angle() <= RESIDUAL_TOL_RAD)
        return InverseResult(positions, None if small else residual)

    def _wrap_near(self, j: JointSpec, angle: float, ref: float) -> float:
        """The 2 pi alias of ``angle`` nearest ``ref``, preferring one inside the limits."""
        cands = [angle + 2.0 * math.pi * k for k in range(-2, 3)]
        inside = [a for a in cands if j.limits.contains(a, LIMIT_TOL_RAD)]
        return min(inside or cands, key=lambda a: abs(a - ref))

    def _inverse_closed(self, T: Pose, q0: np.ndarray) -> np.ndarray:
        lin, rot = self.joints[:3], self.joints[3:]
        w4, w5, w6 = (j.axis for j in rot)
        # R = R4 R5 R6 with R6 w6 = w6: first solve R4 R5 w6 = R w6, then R6.
        best, best_cost = None, math.inf
        for t4, t5 in _subproblem2(w4, w5, w6, T.R @ w6):
            t4 = self._wrap_near(rot[0], t4, q0[3])
            t5 = self._wrap_near(rot[1], t5, q0[4])
            R45 = rotvec_to_R(w4 * t4) @ rotvec_to_R(w5 * t5)
            R6 = R45.T @ T.R
            perp = np.cross(w6, [1.0, 0.0, 0.0])
            if np.linalg.norm(perp) < 0.5:
                perp = np.cross(w6, [0.0, 1.0, 0.0])
            t6 = self._wrap_near(rot[2], _subproblem1(w6, perp, R6 @ perp), q0[5])
            qr = np.array([t4, t5, t6])
            outside = sum(not j.limits.contains(v, LIMIT_TOL_RAD) for j, v in zip(rot, qr))
            cost = outside * 1e3 + float(np.sum((qr - q0[3:]) ** 2))
            if cost < best_cost:
                best, best_cost = qr, cost
        t4, t5, t6 = best
        R4 = rotvec_to_R(w4 * t4)
        R45 = R4 @ rotvec_to_R(w5 * t5)
        R456 = R45 @ rotvec_to_R(w6 * t6)
        o = [j.offset for j in self.joints]
        const = o[0] + o[1] + o[2] + o[3] + R4 @ o[4] + R45 @ o[5] + R456 @ self.ee_offset
        A = np.column_stack([j.axis for j in lin])
        ql = np.linalg.solve(A, T.t - const)
        return np.concatenate([ql, best])

    def _inverse_lsq(self, T: Pose, q0: np.ndarray) -> np.ndarray:
        def err(q: np.ndarray) -> np.ndarray:
            Tq = self._forward_q(q)
            dR = R_to_rotvec(Tq.R.T @ T.R) * ROTATION_WEIGHT_M_PER_RAD
            return np.concatenate([T.t - Tq.t, dR])

        sol = least_squares(err, q0, method="lm" if len(q0) >= 6 else "trf",
                            xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=2000)
        q = sol.x
        for k, j in enumerate(self.joints):
            if j.kind is AxisKind.ROTARY:
                q[k] = self._wrap_near(j, q[k], q0[k])
        return q
