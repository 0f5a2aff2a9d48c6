"""The twin's scene file (TOML, documented in twin/SCENES.md) loaded into frozen dataclasses.

Frames: ``world`` is the scene frame (metres; by convention x right, y down, z into the scene, like
a camera at home); ``base`` the rig base (T_world_base from [rig]); ``ee`` the end effector;
``cam`` the OpenCV camera (x right, y down, z forward). Every problem raises SceneError with a
one-line message naming the file and the key path, e.g. "scene.toml: planes[2].size_m: expected
2 numbers".
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from estimation.camera_model import Intrinsics
from estimation.errors import InputError
from estimation.geometry import Pose, rotvec_to_R
from drivers.axis import AxisKind
from drivers.errors import DriverConfigError, LimitError
from drivers.kinematics import KinematicChain

EPOCHS = ("reference", "inspection")
PROCEDURAL_TEXTURES = ("mural", "stone", "brick", "plaster", "wood", "checker")
# Corners given as four points must form a parallelogram to this tolerance (a plane is a rectangle
# or parallelogram; anything else is a typo in the file).
CORNER_TOLERANCE_M = 1e-3
# Light power that gives irradiance 1.0 at 7 m: the paper's "standard environment" is front
# light at 7 m (i2acr.tex, section 4.3), so exposure is set for that.
STANDARD_DISTANCE_M = 7.0
DEFAULT_SIDE_ANGLE_DEG = 60.0
MAX_TEXTURE_PX = 4096


class SceneError(DriverConfigError):
    """A scene file that cannot be used; the message names the file and the key path."""


# --------------------------------------------------------------------------- value types
@dataclass(frozen=True)
class TextureSpec:
    """Procedural (``name`` + ``seed``) or image (``path``) texture; ``tile_m``: physical size of
    one tile (None: the texture spans the whole surface); ``texel_m``: procedural resolution."""

    name: str | None = None
    seed: int = 0
    path: Path | None = None
    tile_m: tuple[float, float] | None = None
    texel_m: float = 0.0015
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)


@dataclass(frozen=True)
class Surface:
    texture: TextureSpec
    albedo: float = 0.8          # multiplies the texture's reflectance
    relief: float = 0.0          # multiplies the texture's height map (0: flat shading)
    specular: float = 0.0        # Blinn-Phong weight
    shininess: float = 30.0      # Blinn-Phong exponent


@dataclass(frozen=True)
class PlaneSpec:
    """Rectangle (parallelogram) centred at ``center`` (world, m) with full edge vectors ``u``, ``v``.
    Texture coordinates run along u (columns) and v (rows); the front normal is v x u."""

    name: str
    center: np.ndarray
    u: np.ndarray
    v: np.ndarray
    surface: Surface

    @property
    def normal(self) -> np.ndarray:
        n = np.cross(self.v, self.u)
        return n / np.linalg.norm(n)

    def corners(self) -> np.ndarray:
        """4x3 world corners in order (-u-v, +u-v, +u+v, -u+v)/2 around the centre."""
        c, u, v = self.center, self.u / 2, self.v / 2
        return np.array([c - u - v, c + u - v, c + u + v, c - u + v])


@dataclass(frozen=True)
class SphereSpec:
    name: str
    center: np.ndarray
    radius: float
    surface: Surface


@dataclass(frozen=True)
class CylinderSpec:
    """Closed cylinder (a column): base centre, unit axis, height, radius (world, m)."""

    name: str
    base: np.ndarray
    axis: np.ndarray
    height: float
    radius: float
    surface: Surface


@dataclass(frozen=True)
class BoxSpec:
    """Oriented box: T_world_box maps box coordinates (|x| <= size/2) to world."""

    name: str
    T_world_box: Pose
    size: np.ndarray
    surface: Surface


@dataclass(frozen=True)
class Lighting:
    """One point light placed by the paper's protocol, plus ambient light.

    ``direction``: 1..12 (o'clock side light, seen by a viewer facing the scene) or 0 for front
    light; ``distance_m``: distance from ``target`` (1..13 m in the paper, acting as intensity).
    """

    direction: int
    distance_m: float
    ambient: float = 0.15
    power: float = STANDARD_DISTANCE_M ** 2
    side_angle_deg: float = DEFAULT_SIDE_ANGLE_DEG
    color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    target: np.ndarray = field(default_factory=lambda: np.zeros(3))
    up: np.ndarray = field(default_factory=lambda: np.array([0.0, -1.0, 0.0]))
    front: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, -1.0]))

    def position(self) -> np.ndarray:
        """Light position, world frame (m)."""
        front = self.front / np.linalg.norm(self.front)
        up = self.up - front * (front @ self.up)
        up = up / np.linalg.norm(up)
        right = np.cross(-front, up)
        if self.direction == 0:
            d = front
        else:
            phi = math.radians(30.0 * self.direction)
            s = math.radians(self.side_angle_deg)
            d = math.cos(s) * front + math.sin(s) * (math.cos(phi) * up + math.sin(phi) * right)
        return np.asarray(self.target, dtype=np.float64) + self.distance_m * d

    def with_(self, **kw: Any) -> "Lighting":
        d = {k: getattr(self, k) for k in self.__dataclass_fields__}
        d.update(kw)
        return Lighting(**d)


PAPER_DIRECTIONS = tuple(range(1, 13)) + (0,)          # 1..12 o'clock and front (i2acr.tex 4.3)
PAPER_DISTANCES_M = tuple(float(d) for d in range(1, 14))   # 1..13 m, standing for intensity


def paper_light_sweep(base: Lighting) -> list[tuple[int, float, Lighting]]:
    """The paper's 13 x 13 lighting grid around ``base`` (its target, ambient, power, angles):
    (direction, distance_m, Lighting) for every direction (0 = front) and distance."""
    return [(d, r, base.with_(direction=d, distance_m=r)) for d in PAPER_DIRECTIONS for r in PAPER_DISTANCES_M]


@dataclass(frozen=True)
class CameraSpec:
    intrinsics: Intrinsics
    exposure_s: float = 0.02
    readout_s: float = 0.08
    gain: float = 0.8              # linear radiance -> [0, 1] sensor value
    gamma: float = 2.2
    read_noise: float = 0.002      # std of additive noise, fraction of full scale (linear)
    shot_noise: float = 0.004      # std at full scale of signal-dependent noise (sqrt law)
    supersample: int = 3           # edge pixels get supersample^2 rays (1: off)
    color: bool = True
    blur_px: float = 0.0           # optical blur (Gaussian sigma, px) before the sensor
    vignetting: float = 0.0        # relative fall-off of the signal at the image corners


@dataclass(frozen=True)
class AxisMotion:
    """Mechanics of one axis, SI (m or rad, /s, /s^2)."""

    speed: float
    accel: float
    settle_s: float
    repeatability: float      # 1-sigma random error of each positioning
    backlash: float           # full lost motion on reversal


@dataclass(frozen=True)
class RigSpec:
    chain: KinematicChain
    T_world_base: Pose
    motion: dict[str, AxisMotion]


@dataclass(frozen=True)
class Perturbation:
    seed: int
    translation_m: float
    rotation_rad: float


@dataclass(frozen=True)
class PosesSpec:
    """Axis positions (SI) of the reference and of the start of inspection (or a perturbation)."""

    reference: dict[str, float]
    start: dict[str, float] | None
    perturbation: Perturbation | None


@dataclass(frozen=True)
class ChangeSpec:
    """A fine-grained surface change in the inspection epoch: a patch of ``target``'s texture
    (centre ``center_m`` from the texture origin (top-left of the surface), ``size_m``) removed
    (bare plaster) or altered (colour and height disturbed)."""

    target: str
    kind: str
    center_m: tuple[float, float]
    size_m: tuple[float, float]
    seed: int = 0


@dataclass(frozen=True)
class Scene:
    name: str
    path: Path | None
    description: str
    background: tuple[float, float, float]
    planes: tuple[PlaneSpec, ...]
    objects: tuple[SphereSpec | CylinderSpec | BoxSpec, ...]
    lights: dict[str, Lighting]
    camera: CameraSpec
    rig: RigSpec
    T_ee_cam: Pose
    poses: PosesSpec
    changes: tuple[ChangeSpec, ...] = ()

    @property
    def primitive_names(self) -> list[str]:
        """Label i+1 is primitive_names[i]: planes 1..n, then objects n+1.."""
        return [p.name for p in self.planes] + [o.name for o in self.objects]

    def label_of(self, name: str) -> int:
        try:
            return self.primitive_names.index(name) + 1
        except ValueError:
            raise SceneError(f"{self.name}: no plane or object named {name!r}") from None

    def T_world_cam_at(self, positions: Mapping[str, float]) -> Pose:
        """True camera pose for axis positions (SI): T_world_base @ T_base_ee(q) @ T_ee_cam."""
        return self.rig.T_world_base @ self.rig.chain.forward(positions) @ self.T_ee_cam

    def lighting(self, epoch: str) -> Lighting:
        if epoch not in self.lights:
            raise SceneError(f"{self.name}: unknown epoch {epoch!r} (expected one of {', '.join(EPOCHS)})")
        return self.lights[epoch]


# --------------------------------------------------------------------------- parsing helpers
class _Reader:
    """Typed access to a TOML table with key paths in every message; tracks used keys."""

    def __init__(self, d: Mapping, path: str, src: str) -> None:
        if not isinstance(d, Mapping):
            raise SceneError(f"{src}: {path}: expected a table")
        self.d, self.path, self.src = d, path, src
        self.used: set[str] = set()

    def k(self, key: str) -> str:
        return f"{self.path}.{key}" if self.path else key

    def err(self, key: str, msg: str) -> SceneError:
        return SceneError(f"{self.src}: {self.k(key)}: {msg}")

    def has(self, key: str) -> bool:
        return key in self.d

    def raw(self, key: str, default: Any = ...) -> Any:
        self.used.add(key)
        if key not in self.d:
            if default is ...:
                raise self.err(key, "missing")
            return default
        return self.d[key]

    def num(self, key: str, default: Any = ..., lo: float = -math.inf, hi: float = math.inf,
            lo_open: bool = False) -> float:
        v = self.raw(key, default)
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
            raise self.err(key, "expected a finite number")
        if v < lo or v > hi or (lo_open and v <= lo):
            rng = f"({lo}, {hi}]" if lo_open else f"[{lo}, {hi}]"
            raise self.err(key, f"{v} out of range {rng}")
        return float(v)

    def int_(self, key: str, default: Any = ..., lo: int = -2**62, hi: int = 2**62) -> int:
        v = self.raw(key, default)
        if not isinstance(v, int) or isinstance(v, bool):
            raise self.err(key, "expected an integer")
        if not lo <= v <= hi:
            raise self.err(key, f"{v} out of range [{lo}, {hi}]")
        return int(v)

    def str_(self, key: str, default: Any = ..., choices: tuple[str, ...] | None = None) -> str:
        v = self.raw(key, default)
        if not isinstance(v, str):
            raise self.err(key, "expected a string")
        if choices is not None and v not in choices:
            raise self.err(key, f"expected one of {', '.join(choices)}, got {v!r}")
        return v

    def vec(self, key: str, n: int, default: Any = ..., lo: float = -math.inf) -> np.ndarray:
        v = self.raw(key, default)
        if not isinstance(v, (list, tuple)) or len(v) != n or not all(
                isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v):
            raise self.err(key, f"expected {n} numbers")
        a = np.asarray(v, dtype=np.float64)
        if np.any(a < lo):
            raise self.err(key, f"values must be >= {lo}")
        return a

    def table(self, key: str, default: Any = ...) -> "_Reader":
        v = self.raw(key, default)
        return _Reader(v, self.k(key), self.src)

    def tables(self, key: str) -> list["_Reader"]:
        v = self.raw(key, [])
        if not isinstance(v, list):
            raise self.err(key, "expected an array of tables")
        return [_Reader(x, f"{self.k(key)}[{i}]", self.src) for i, x in enumerate(v)]

    def done(self) -> None:
        """Unknown keys are errors (CONTRIBUTING: never silently ignore a typo)."""
        for key in self.d:
            if key not in self.used:
                raise self.err(key, "unknown key")


def _surface(r: _Reader, base_dir: Path | None) -> Surface:
    tex = r.raw("texture")
    tp = r.k("texture")
    if isinstance(tex, str):
        tex = {"procedural": tex}
    t = _Reader(tex, tp, r.src)
    tile = None
    if t.has("tile_m"):
        tile = tuple(float(x) for x in t.vec("tile_m", 2))
        if min(tile) <= 0:
            raise t.err("tile_m", "sizes must be positive")
    texel = t.num("texel_mm", 1.5, lo=0.05, hi=100.0) * 1e-3
    tint = tuple(float(x) for x in t.vec("tint", 3, [1.0, 1.0, 1.0], lo=0.0))
    if t.has("procedural") == t.has("image"):
        raise t.err("procedural", "give exactly one of 'procedural' (a name) or 'image' (a path)")
    if t.has("procedural"):
        spec = TextureSpec(name=t.str_("procedural", choices=PROCEDURAL_TEXTURES),
                           seed=t.int_("seed", 0, lo=0), tile_m=tile, texel_m=texel, tint=tint)
    else:
        rel = t.str_("image")
        p = Path(rel) if Path(rel).is_absolute() or base_dir is None else base_dir / rel
        if not p.is_file():
            raise t.err("image", f"file not found: {p}")
        spec = TextureSpec(path=p, tile_m=tile, texel_m=texel, tint=tint)
    t.done()
    return Surface(spec, albedo=r.num("albedo", 0.8, lo=0.0, hi=1.0), relief=r.num("relief", 0.0, lo=0.0, hi=50.0),
                   specular=r.num("specular", 0.0, lo=0.0, hi=1.0), shininess=r.num("shininess", 30.0, lo=1.0, hi=10000.0))


def _plane(r: _Reader, base_dir: Path | None) -> PlaneSpec:
    name = r.str_("name")
    forms = [k for k in ("u_m", "corners_m", "size_m") if r.has(k)]
    if len(forms) != 1:
        raise r.err("u_m", "give exactly one of u_m+v_m, corners_m, or size_m+normal")
    if forms[0] == "u_m":
        c, u, v = r.vec("center_m", 3), r.vec("u_m", 3), r.vec("v_m", 3)
    elif forms[0] == "corners_m":
        raw = r.raw("corners_m")
        if not isinstance(raw, list) or len(raw) != 4:
            raise r.err("corners_m", "expected 4 corners of 3 numbers")
        try:
            P = np.asarray(raw, dtype=np.float64)
        except (TypeError, ValueError):
            raise r.err("corners_m", "expected 4 corners of 3 numbers") from None
        if P.shape != (4, 3) or not np.all(np.isfinite(P)):
            raise r.err("corners_m", "expected 4 corners of 3 numbers")
        if np.linalg.norm((P[0] + P[2]) - (P[1] + P[3])) > 2 * CORNER_TOLERANCE_M:
            raise r.err("corners_m", f"corners are not a parallelogram (tolerance {CORNER_TOLERANCE_M * 1e3} mm)")
        c, u, v = P.mean(axis=0), P[1] - P[0], P[3] - P[0]
    else:
        size = r.vec("size_m", 2)
        if np.any(size <= 0):
            raise r.err("size_m", "sizes must be positive")
        c = r.vec("center_m", 3)
        n = r.vec("normal", 3)
        up = r.vec("up", 3, [0.0, -1.0, 0.0])
        if np.linalg.norm(n) < 1e-9:
            raise r.err("normal", "expected a non-zero vector")
        n = n / np.linalg.norm(n)
        ud = np.cross(up, n)
        if np.linalg.norm(ud) < 1e-6:
            raise r.err("up", "must not be parallel to normal")
        ud /= np.linalg.norm(ud)
        vd = np.cross(ud, n)
        u, v = ud * size[0], vd * size[1]
    if np.linalg.norm(np.cross(u, v)) < 1e-9:
        raise r.err(forms[0], "edges are degenerate (zero area)")
    return PlaneSpec(name, c, u, v, _surface(r, base_dir))


def _object(r: _Reader, base_dir: Path | None) -> SphereSpec | CylinderSpec | BoxSpec:
    kind = r.str_("type", choices=("sphere", "cylinder", "box"))
    name = r.str_("name")
    if kind == "sphere":
        c = r.vec("center_m", 3)
        rad = r.num("radius_m", lo=0.0, lo_open=True)
        return SphereSpec(name, c, rad, _surface(r, base_dir))
    if kind == "cylinder":
        base = r.vec("base_m", 3)
        ax = r.vec("axis", 3)
        if np.linalg.norm(ax) < 1e-9:
            raise r.err("axis", "expected a non-zero vector")
        return CylinderSpec(name, base, ax / np.linalg.norm(ax), r.num("height_m", lo=0.0, lo_open=True),
                            r.num("radius_m", lo=0.0, lo_open=True), _surface(r, base_dir))
    c = r.vec("center_m", 3)
    size = r.vec("size_m", 3)
    if np.any(size <= 0):
        raise r.err("size_m", "sizes must be positive")
    rv = np.radians(r.vec("rotvec_deg", 3, [0.0, 0.0, 0.0]))
    return BoxSpec(name, Pose(rotvec_to_R(rv), c), size, _surface(r, base_dir))


def _lighting(r: _Reader, common: dict) -> Lighting:
    d = r.raw("direction")
    if d == "front":
        direction = 0
    elif isinstance(d, int) and not isinstance(d, bool) and 1 <= d <= 12:
        direction = d
    else:
        raise r.err("direction", f"expected 1..12 (o'clock) or \"front\", got {d!r}")
    lt = Lighting(direction=direction, distance_m=r.num("distance_m", lo=0.0, lo_open=True),
                  ambient=r.num("ambient", 0.15, lo=0.0, hi=10.0),
                  power=r.num("power", STANDARD_DISTANCE_M ** 2, lo=0.0),
                  side_angle_deg=r.num("side_angle_deg", common["side_angle_deg"], lo=0.0, hi=89.0),
                  color=tuple(float(x) for x in r.vec("color", 3, [1.0, 1.0, 1.0], lo=0.0)),
                  target=common["target"], up=common["up"], front=common["front"])
    r.done()
    return lt


def _camera(r: _Reader) -> CameraSpec:
    w, h = r.int_("width", lo=16, hi=20000), r.int_("height", lo=16, hi=20000)
    if r.has("hfov_deg"):
        for k in ("fx", "fy"):
            if r.has(k):
                raise r.err(k, "give either hfov_deg or fx/fy, not both")
        fx = fy = (w / 2.0) / math.tan(math.radians(r.num("hfov_deg", lo=1.0, hi=170.0)) / 2.0)
    else:
        fx, fy = r.num("fx", lo=0.0, lo_open=True), r.num("fy", lo=0.0, lo_open=True)
    cx = r.num("cx", (w - 1) / 2.0)
    cy = r.num("cy", (h - 1) / 2.0)
    dist = r.raw("dist", [])
    if not isinstance(dist, list) or len(dist) not in (0, 4, 5, 8) or not all(
            isinstance(x, (int, float)) and not isinstance(x, bool) for x in dist):
        raise r.err("dist", "expected 0, 4, 5 or 8 numbers (OpenCV order k1 k2 p1 p2 [k3 [k4 k5 k6]])")
    try:
        intr = Intrinsics(np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]), w, h, np.asarray(dist, dtype=np.float64))
    except InputError as exc:
        raise r.err("fx", str(exc)) from None
    cam = CameraSpec(intr, exposure_s=r.num("exposure_s", 0.02, lo=0.0, hi=60.0),
                     readout_s=r.num("readout_s", 0.08, lo=0.0, hi=60.0), gain=r.num("gain", 0.8, lo=0.0, lo_open=True),
                     gamma=r.num("gamma", 2.2, lo=0.1, hi=10.0), read_noise=r.num("read_noise", 0.002, lo=0.0, hi=1.0),
                     shot_noise=r.num("shot_noise", 0.004, lo=0.0, hi=1.0),
                     supersample=r.int_("supersample", 3, lo=1, hi=8), color=r.raw("color", True),
                     blur_px=r.num("blur_px", 0.0, lo=0.0, hi=10.0), vignetting=r.num("vignetting", 0.0, lo=0.0, hi=0.9))
    if not isinstance(cam.color, bool):
        raise r.err("color", "expected true or false")
    r.done()
    return cam


_MOTION_KEYS = {"speed_mm_s", "speed_deg_s", "accel_mm_s2", "accel_deg_s2", "settle_s",
                "repeatability_mm", "repeatability_deg", "backlash_mm", "backlash_deg"}
_MOTION_DEFAULTS = {AxisKind.LINEAR: (20.0, 50.0, 0.005, 0.01), AxisKind.ROTARY: (5.0, 15.0, 0.002, 0.005)}


def _rig(r: _Reader) -> RigSpec:
    chain_d = {k: r.raw(k) for k in ("axes", "ee_offset_mm") if r.has(k)}
    if "axes" not in chain_d:
        chain_d = KinematicChain.default_config() | {k: v for k, v in chain_d.items()}
    try:
        chain = KinematicChain.from_config(chain_d, source=f"{r.src}: rig", extra_axis_keys=_MOTION_KEYS)
    except DriverConfigError as exc:
        raise SceneError(str(exc)) from None
    T_world_base = Pose(rotvec_to_R(np.radians(r.vec("base_rotvec_deg", 3, [0.0, 0.0, 0.0]))),
                        r.vec("base_t_m", 3, [0.0, 0.0, 0.0]))
    motion = {}
    axes_raw = chain_d["axes"]
    for i, (j, a) in enumerate(zip(chain.joints, axes_raw)):
        ar = _Reader(a, f"rig.axes[{i}]", r.src)
        u = j.edge_unit
        allowed = {f"speed_{u}_s", f"accel_{u}_s2", f"repeatability_{u}", f"backlash_{u}", "settle_s"}
        for key in a:
            if key in _MOTION_KEYS and key not in allowed:
                raise ar.err(key, f"not valid for a {j.kind.value} axis (use {', '.join(sorted(allowed))})")
        sp, ac, rep, bl = _MOTION_DEFAULTS[j.kind]
        conv = j.from_edge_units
        motion[j.name] = AxisMotion(
            speed=conv(ar.num(f"speed_{u}_s", sp, lo=0.0, lo_open=True)),
            accel=conv(ar.num(f"accel_{u}_s2", ac, lo=0.0, lo_open=True)),
            settle_s=ar.num("settle_s", 0.2, lo=0.0, hi=60.0),
            repeatability=conv(ar.num(f"repeatability_{u}", rep, lo=0.0)),
            backlash=conv(ar.num(f"backlash_{u}", bl, lo=0.0)))
    return RigSpec(chain, T_world_base, motion)


def _positions(r: _Reader, key: str, chain: KinematicChain) -> dict[str, float]:
    t = r.table(key)
    out = chain.home_positions()
    for name in t.d:
        if name not in chain.names:
            raise t.err(name, f"unknown axis (axes: {', '.join(chain.names)})")
        out[name] = chain.joint(name).from_edge_units(t.num(name))
    try:
        chain.check_limits(out)
    except LimitError as exc:       # a pose outside the travel limits is a scene-file error here
        raise r.err(key, str(exc)) from None
    return out


def _poses(r: _Reader, chain: KinematicChain) -> PosesSpec:
    ref = _positions(r, "reference_mm_deg", chain) if r.has("reference_mm_deg") else chain.home_positions()
    start = _positions(r, "start_mm_deg", chain) if r.has("start_mm_deg") else None
    pert = None
    if r.has("perturbation"):
        if start is not None:
            raise r.err("perturbation", "give either start_mm_deg or perturbation, not both")
        p = r.table("perturbation")
        pert = Perturbation(seed=p.int_("seed", 0, lo=0), translation_m=p.num("translation_mm", lo=0.0) * 1e-3,
                            rotation_rad=math.radians(p.num("rotation_deg", lo=0.0, hi=45.0)))
        p.done()
    r.done()
    return PosesSpec(ref, start, pert)


def _change(r: _Reader, names: list[str]) -> ChangeSpec:
    tgt = r.str_("target")
    if tgt not in names:
        raise r.err("target", f"no plane or object named {tgt!r}")
    size = r.vec("size_m", 2)
    if np.any(size <= 0):
        raise r.err("size_m", "sizes must be positive")
    ch = ChangeSpec(tgt, r.str_("kind", choices=("remove", "alter")),
                    tuple(float(x) for x in r.vec("center_m", 2)), tuple(float(x) for x in size), r.int_("seed", 0, lo=0))
    r.done()
    return ch


# --------------------------------------------------------------------------- entry points
def parse_scene(d: Mapping, *, source: str = "scene", base_dir: Path | None = None) -> Scene:
    """Build a Scene from an already-parsed TOML document (``source`` names it in messages)."""
    top = _Reader(d, "", source)
    meta = top.table("scene", {})
    name = meta.str_("name", source)
    desc = meta.str_("description", "")
    bg = tuple(float(x) for x in meta.vec("background_rgb", 3, [0.05, 0.06, 0.08], lo=0.0))
    meta.done()

    planes = []
    for pr in top.tables("planes"):
        planes.append(_plane(pr, base_dir))
        pr.done()
    objects = []
    for orr in top.tables("objects"):
        objects.append(_object(orr, base_dir))
        orr.done()
    names = [p.name for p in planes] + [o.name for o in objects]
    for i, n in enumerate(names):
        if n in names[:i]:
            key = f"planes[{i}]" if i < len(planes) else f"objects[{i - len(planes)}]"
            raise SceneError(f"{source}: {key}.name: duplicate name {n!r}")
    if not names:
        raise SceneError(f"{source}: planes: a scene needs at least one plane or object")

    lr = top.table("lights")
    default_target = np.mean([p.center for p in planes], axis=0) if planes else np.zeros(3)
    common = {"target": lr.vec("target_m", 3, default_target.tolist()), "up": lr.vec("up", 3, [0.0, -1.0, 0.0]),
              "front": lr.vec("front", 3, [0.0, 0.0, -1.0]),
              "side_angle_deg": lr.num("side_angle_deg", DEFAULT_SIDE_ANGLE_DEG, lo=0.0, hi=89.0)}
    if np.linalg.norm(np.cross(common["up"], common["front"])) < 1e-6:
        raise lr.err("up", "must not be parallel to front")
    lights = {ep: _lighting(lr.table(ep), common) for ep in EPOCHS}
    lr.done()

    camera = _camera(top.table("camera"))
    rr = top.table("rig", {})
    rig = _rig(rr)
    rr.done()
    he = top.table("hand_eye", {})
    T_ee_cam = Pose(rotvec_to_R(np.radians(he.vec("rotvec_deg", 3, [0.0, 0.0, 0.0]))),
                    he.vec("t_mm", 3, [0.0, 0.0, 0.0]) * 1e-3)
    he.done()
    poses = _poses(top.table("poses", {}), rig.chain)
    changes = []
    for cr in top.tables("changes"):
        changes.append(_change(cr, names))
    top.done()
    return Scene(name=name, path=None, description=desc, background=bg, planes=tuple(planes),
                 objects=tuple(objects), lights=lights, camera=camera, rig=rig, T_ee_cam=T_ee_cam,
                 poses=poses, changes=tuple(changes))


def load_scene(path: str | Path) -> Scene:
    """Read and validate a scene file; image texture paths are relative to the file."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise SceneError(f"{p.name}: cannot read scene file ({exc.strerror})") from None
    try:
        d = tomllib.loads(raw.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise SceneError(f"{p.name}: not valid TOML ({exc})") from None
    sc = parse_scene(d, source=p.name, base_dir=p.parent)
    return Scene(**{**{k: getattr(sc, k) for k in sc.__dataclass_fields__}, "path": p})


SCENES_DIR = Path(__file__).resolve().parent / "scenes"


def shipped_scene(name: str) -> Path:
    """Path of a scene shipped in twin/scenes (``name`` without .toml)."""
    p = SCENES_DIR / f"{name}.toml"
    if not p.is_file():
        have = ", ".join(sorted(q.stem for q in SCENES_DIR.glob("*.toml")))
        raise SceneError(f"no shipped scene {name!r} (have: {have})")
    return p
