"""The twin's scene file (TOML, documented in twin/SCENES.md) loaded into frozen dataclasses.

Frames: ``world`` is the scene frame (metres; by convention x right, y down, z into the scene, like
a camera at home); ``base`` the rig base (T_world_base from [rig]); ``ee`` the end effector;
``cam`` the OpenCV camera (x right, y down, z forward). Every problem raises SceneError with a
one-line message naming the file and the key path, in the one config reader's format
(drivers/config_reader.py), e.g. "scene.toml: [planes[2]] option 'size_m' = [1]: expected 2 numbers".
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from acr.estimation.camera_model import Intrinsics
from acr.estimation.errors import InputError
from acr.fileio.limits import FileKind, read_bounded
from acr.estimation.geometry import Pose, rotvec_to_R
from acr.drivers.axis import AxisKind
from acr.drivers.config_reader import REQUIRED, ConfigReader, config_message
from acr.drivers.errors import DriverConfigError, LimitError
from acr.drivers.kinematics import KinematicChain

EPOCHS = ("reference", "inspection")
PROCEDURAL_TEXTURES = ("mural", "stone", "brick", "plaster", "wood", "checker")
# Corners given as four points must form a parallelogram to this tolerance (a plane is a rectangle
# or parallelogram; anything else is a typo in the file).
CORNER_TOLERANCE_M = 1e-3
# Light power that gives irradiance 1.0 at 7 m: the paper's "standard environment" is front
# light at 7 m (Tian et al., i2ACR, section 4.3), so exposure is set for that.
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


PAPER_DIRECTIONS = tuple(range(1, 13)) + (0,)          # 1..12 o'clock and front (Tian et al., i2ACR, 4.3)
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
def _scene_error(message: str, key: str) -> Exception:
    return SceneError(message)


def _reader(d: Any, path: str, src: str) -> ConfigReader:
    return ConfigReader(d, path, source=src, error=_scene_error)


def _vec(r: ConfigReader, key: str, n: int, default: Any = REQUIRED, minval: float | None = None) -> np.ndarray:
    """An array of ``n`` finite numbers as a float vector."""
    return np.asarray(r.getfloatlist(key, default, count=n, minval=minval), dtype=np.float64)


def _surface(r: ConfigReader, base_dir: Path | None) -> Surface:
    tex = r.get("texture")
    t = r.child({"procedural": tex} if isinstance(tex, str) else tex, "texture")
    tile = None
    if t.has("tile_m"):
        tile = tuple(float(x) for x in _vec(t, "tile_m", 2))
        if min(tile) <= 0:
            raise t.error("tile_m", "sizes must be positive")
    texel = t.getfloat("texel_mm", 1.5, minval=0.05, maxval=100.0) * 1e-3
    tint = tuple(float(x) for x in _vec(t, "tint", 3, [1.0, 1.0, 1.0], minval=0.0))
    if t.has("procedural") == t.has("image"):
        raise t.error("procedural", "give exactly one of 'procedural' (a name) or 'image' (a path)")
    if t.has("procedural"):
        spec = TextureSpec(name=t.getchoice("procedural", PROCEDURAL_TEXTURES),
                           seed=t.getint("seed", 0, minval=0), tile_m=tile, texel_m=texel, tint=tint)
    else:
        rel = t.getstr("image")
        p = Path(rel) if Path(rel).is_absolute() or base_dir is None else base_dir / rel
        if not p.is_file():
            raise t.error("image", f"file not found: {p}")
        spec = TextureSpec(path=p, tile_m=tile, texel_m=texel, tint=tint)
    t.check_unknown()
    return Surface(spec, albedo=r.getfloat("albedo", 0.8, minval=0.0, maxval=1.0), relief=r.getfloat("relief", 0.0, minval=0.0, maxval=50.0),
                   specular=r.getfloat("specular", 0.0, minval=0.0, maxval=1.0), shininess=r.getfloat("shininess", 30.0, minval=1.0, maxval=10000.0))


def _plane(r: ConfigReader, base_dir: Path | None) -> PlaneSpec:
    name = r.getstr("name")
    forms = [k for k in ("u_m", "corners_m", "size_m") if r.has(k)]
    if len(forms) != 1:
        raise r.error("u_m", "give exactly one of u_m+v_m, corners_m, or size_m+normal")
    if forms[0] == "u_m":
        c, u, v = _vec(r, "center_m", 3), _vec(r, "u_m", 3), _vec(r, "v_m", 3)
    elif forms[0] == "corners_m":
        raw = r.get("corners_m")
        if not isinstance(raw, list) or len(raw) != 4:
            raise r.error("corners_m", "expected 4 corners of 3 numbers")
        try:
            P = np.asarray(raw, dtype=np.float64)
        except (TypeError, ValueError):
            raise r.error("corners_m", "expected 4 corners of 3 numbers") from None
        if P.shape != (4, 3) or not np.all(np.isfinite(P)):
            raise r.error("corners_m", "expected 4 corners of 3 numbers")
        if np.linalg.norm((P[0] + P[2]) - (P[1] + P[3])) > 2 * CORNER_TOLERANCE_M:
            raise r.error("corners_m", f"corners are not a parallelogram (tolerance {CORNER_TOLERANCE_M * 1e3} mm)")
        c, u, v = P.mean(axis=0), P[1] - P[0], P[3] - P[0]
    else:
        size = _vec(r, "size_m", 2)
        if np.any(size <= 0):
            raise r.error("size_m", "sizes must be positive")
        c = _vec(r, "center_m", 3)
        n = _vec(r, "normal", 3)
        up = _vec(r, "up", 3, [0.0, -1.0, 0.0])
        if np.linalg.norm(n) < 1e-9:
            raise r.error("normal", "expected a non-zero vector")
        n = n / np.linalg.norm(n)
        ud = np.cross(up, n)
        if np.linalg.norm(ud) < 1e-6:
            raise r.error("up", "must not be parallel to normal")
        ud /= np.linalg.norm(ud)
        vd = np.cross(ud, n)
        u, v = ud * size[0], vd * size[1]
    if np.linalg.norm(np.cross(u, v)) < 1e-9:
        raise r.error(forms[0], "edges are degenerate (zero area)")
    return PlaneSpec(name, c, u, v, _surface(r, base_dir))


def _object(r: ConfigReader, base_dir: Path | None) -> SphereSpec | CylinderSpec | BoxSpec:
    kind = r.getchoice("type", ("sphere", "cylinder", "box"))
    name = r.getstr("name")
    if kind == "sphere":
        c = _vec(r, "center_m", 3)
        rad = r.getfloat("radius_m", above=0.0)
        return SphereSpec(name, c, rad, _surface(r, base_dir))
    if kind == "cylinder":
        base = _vec(r, "base_m", 3)
        ax = _vec(r, "axis", 3)
        if np.linalg.norm(ax) < 1e-9:
            raise r.error("axis", "expected a non-zero vector")
        return CylinderSpec(name, base, ax / np.linalg.norm(ax), r.getfloat("height_m", above=0.0),
                            r.getfloat("radius_m", above=0.0), _surface(r, base_dir))
    c = _vec(r, "center_m", 3)
    size = _vec(r, "size_m", 3)
    if np.any(size <= 0):
        raise r.error("size_m", "sizes must be positive")
    rv = np.radians(_vec(r, "rotvec_deg", 3, [0.0, 0.0, 0.0]))
    return BoxSpec(name, Pose(rotvec_to_R(rv), c), size, _surface(r, base_dir))


def _lighting(r: ConfigReader, common: dict) -> Lighting:
    d = r.get("direction")
    if d == "front":
        direction = 0
    elif isinstance(d, int) and not isinstance(d, bool) and 1 <= d <= 12:
        direction = d
    else:
        raise r.error("direction", "expected 1..12 (o'clock) or \"front\"", d)
    lt = Lighting(direction=direction, distance_m=r.getfloat("distance_m", above=0.0),
                  ambient=r.getfloat("ambient", 0.15, minval=0.0, maxval=10.0),
                  power=r.getfloat("power", STANDARD_DISTANCE_M ** 2, minval=0.0),
                  side_angle_deg=r.getfloat("side_angle_deg", common["side_angle_deg"], minval=0.0, maxval=89.0),
                  color=tuple(float(x) for x in _vec(r, "color", 3, [1.0, 1.0, 1.0], minval=0.0)),
                  target=common["target"], up=common["up"], front=common["front"])
    r.check_unknown()
    return lt


def _camera(r: ConfigReader) -> CameraSpec:
    w, h = r.getint("width", minval=16, maxval=20000), r.getint("height", minval=16, maxval=20000)
    if r.has("hfov_deg"):
        for k in ("fx", "fy"):
            if r.has(k):
                raise r.error(k, "give either hfov_deg or fx/fy, not both")
        fx = fy = (w / 2.0) / math.tan(math.radians(r.getfloat("hfov_deg", minval=1.0, maxval=170.0)) / 2.0)
    else:
        fx, fy = r.getfloat("fx", above=0.0), r.getfloat("fy", above=0.0)
    cx = r.getfloat("cx", (w - 1) / 2.0)
    cy = r.getfloat("cy", (h - 1) / 2.0)
    dist = r.get("dist", [])
    if not isinstance(dist, list) or len(dist) not in (0, 4, 5, 8) or not all(
            isinstance(x, (int, float)) and not isinstance(x, bool) for x in dist):
        raise r.error("dist", "expected 0, 4, 5 or 8 numbers (OpenCV order k1 k2 p1 p2 [k3 [k4 k5 k6]])")
    try:
        intr = Intrinsics(np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]), w, h, np.asarray(dist, dtype=np.float64))
    except InputError as exc:
        raise r.error("fx", str(exc)) from None
    cam = CameraSpec(intr, exposure_s=r.getfloat("exposure_s", 0.02, minval=0.0, maxval=60.0),
                     readout_s=r.getfloat("readout_s", 0.08, minval=0.0, maxval=60.0), gain=r.getfloat("gain", 0.8, above=0.0),
                     gamma=r.getfloat("gamma", 2.2, minval=0.1, maxval=10.0), read_noise=r.getfloat("read_noise", 0.002, minval=0.0, maxval=1.0),
                     shot_noise=r.getfloat("shot_noise", 0.004, minval=0.0, maxval=1.0),
                     supersample=r.getint("supersample", 3, minval=1, maxval=8), color=r.get("color", True),
                     blur_px=r.getfloat("blur_px", 0.0, minval=0.0, maxval=10.0), vignetting=r.getfloat("vignetting", 0.0, minval=0.0, maxval=0.9))
    if not isinstance(cam.color, bool):
        raise r.error("color", "expected true or false")
    r.check_unknown()
    return cam


_MOTION_KEYS = {"speed_mm_s", "speed_deg_s", "accel_mm_s2", "accel_deg_s2", "settle_s",
                "repeatability_mm", "repeatability_deg", "backlash_mm", "backlash_deg"}
_MOTION_DEFAULTS = {AxisKind.LINEAR: (20.0, 50.0, 0.005, 0.01), AxisKind.ROTARY: (5.0, 15.0, 0.002, 0.005)}


def _rig(r: ConfigReader) -> RigSpec:
    chain_d = {k: r.get(k) for k in ("axes", "ee_offset_mm") if r.has(k)}
    if "axes" not in chain_d:
        chain_d = KinematicChain.default_config() | {k: v for k, v in chain_d.items()}
    chain = KinematicChain.from_config(_reader(chain_d, r.path, r.source), extra_axis_keys=_MOTION_KEYS)
    T_world_base = Pose(rotvec_to_R(np.radians(_vec(r, "base_rotvec_deg", 3, [0.0, 0.0, 0.0]))),
                        _vec(r, "base_t_m", 3, [0.0, 0.0, 0.0]))
    motion = {}
    axes_raw = chain_d["axes"]
    for i, (j, a) in enumerate(zip(chain.joints, axes_raw)):
        ar = _reader(a, f"{r.path}.axes[{i}]", r.source)
        u = j.edge_unit
        allowed = {f"speed_{u}_s", f"accel_{u}_s2", f"repeatability_{u}", f"backlash_{u}", "settle_s"}
        for key in a:
            if key in _MOTION_KEYS and key not in allowed:
                raise ar.error(key, f"not valid for a {j.kind.value} axis (use {', '.join(sorted(allowed))})", a[key])
        sp, ac, rep, bl = _MOTION_DEFAULTS[j.kind]
        conv = j.from_edge_units
        motion[j.name] = AxisMotion(
            speed=conv(ar.getfloat(f"speed_{u}_s", sp, above=0.0)),
            accel=conv(ar.getfloat(f"accel_{u}_s2", ac, above=0.0)),
            settle_s=ar.getfloat("settle_s", 0.2, minval=0.0, maxval=60.0),
            repeatability=conv(ar.getfloat(f"repeatability_{u}", rep, minval=0.0)),
            backlash=conv(ar.getfloat(f"backlash_{u}", bl, minval=0.0)))
    return RigSpec(chain, T_world_base, motion)


def _positions(r: ConfigReader, key: str, chain: KinematicChain) -> dict[str, float]:
    t = r.getsection(key)
    out = chain.home_positions()
    for name in t.options():
        if name not in chain.names:
            raise t.error(name, f"unknown axis (axes: {', '.join(chain.names)})")
        out[name] = chain.joint(name).from_edge_units(t.getfloat(name))
    try:
        chain.check_limits(out)
    except LimitError as exc:       # a pose outside the travel limits is a scene-file error here
        raise r.error(key, str(exc)) from None
    return out


def _poses(r: ConfigReader, chain: KinematicChain) -> PosesSpec:
    ref = _positions(r, "reference_mm_deg", chain) if r.has("reference_mm_deg") else chain.home_positions()
    start = _positions(r, "start_mm_deg", chain) if r.has("start_mm_deg") else None
    pert = None
    if r.has("perturbation"):
        if start is not None:
            raise r.error("perturbation", "give either start_mm_deg or perturbation, not both")
        p = r.getsection("perturbation")
        pert = Perturbation(seed=p.getint("seed", 0, minval=0), translation_m=p.getfloat("translation_mm", minval=0.0) * 1e-3,
                            rotation_rad=math.radians(p.getfloat("rotation_deg", minval=0.0, maxval=45.0)))
        p.check_unknown()
    r.check_unknown()
    return PosesSpec(ref, start, pert)


def _change(r: ConfigReader, names: list[str]) -> ChangeSpec:
    tgt = r.getstr("target")
    if tgt not in names:
        raise r.error("target", f"no plane or object named {tgt!r}")
    size = _vec(r, "size_m", 2)
    if np.any(size <= 0):
        raise r.error("size_m", "sizes must be positive")
    ch = ChangeSpec(tgt, r.getchoice("kind", ("remove", "alter")),
                    tuple(float(x) for x in _vec(r, "center_m", 2)), tuple(float(x) for x in size), r.getint("seed", 0, minval=0))
    r.check_unknown()
    return ch


# --------------------------------------------------------------------------- entry points
def parse_scene(d: Mapping, *, source: str = "scene", base_dir: Path | None = None) -> Scene:
    """Build a Scene from an already-parsed TOML document (``source`` names it in messages)."""
    top = _reader(d, "", source)
    meta = top.getsection("scene", {})
    name = meta.getstr("name", source)
    desc = meta.getstr("description", "")
    bg = tuple(float(x) for x in _vec(meta, "background_rgb", 3, [0.05, 0.06, 0.08], minval=0.0))
    meta.check_unknown()

    planes = []
    for pr in top.getsections("planes"):
        planes.append(_plane(pr, base_dir))
        pr.check_unknown()
    objects = []
    for orr in top.getsections("objects"):
        objects.append(_object(orr, base_dir))
        orr.check_unknown()
    names = [p.name for p in planes] + [o.name for o in objects]
    for i, n in enumerate(names):
        if n in names[:i]:
            key = f"planes[{i}]" if i < len(planes) else f"objects[{i - len(planes)}]"
            raise SceneError(config_message(f"{key}.name", "duplicate name", value=n, source=source))
    if not names:
        raise top.error("planes", "a scene needs at least one plane or object")

    lr = top.getsection("lights")
    default_target = np.mean([p.center for p in planes], axis=0) if planes else np.zeros(3)
    common = {"target": _vec(lr, "target_m", 3, default_target.tolist()), "up": _vec(lr, "up", 3, [0.0, -1.0, 0.0]),
              "front": _vec(lr, "front", 3, [0.0, 0.0, -1.0]),
              "side_angle_deg": lr.getfloat("side_angle_deg", DEFAULT_SIDE_ANGLE_DEG, minval=0.0, maxval=89.0)}
    if np.linalg.norm(np.cross(common["up"], common["front"])) < 1e-6:
        raise lr.error("up", "must not be parallel to front")
    lights = {ep: _lighting(lr.getsection(ep), common) for ep in EPOCHS}
    lr.check_unknown()

    camera = _camera(top.getsection("camera"))
    rr = top.getsection("rig", {})
    rig = _rig(rr)
    rr.check_unknown()
    he = top.getsection("hand_eye", {})
    T_ee_cam = Pose(rotvec_to_R(np.radians(_vec(he, "rotvec_deg", 3, [0.0, 0.0, 0.0]))),
                    _vec(he, "t_mm", 3, [0.0, 0.0, 0.0]) * 1e-3)
    he.check_unknown()
    poses = _poses(top.getsection("poses", {}), rig.chain)
    changes = []
    for cr in top.getsections("changes"):
        changes.append(_change(cr, names))
    top.check_unknown()
    return Scene(name=name, path=None, description=desc, background=bg, planes=tuple(planes),
                 objects=tuple(objects), lights=lights, camera=camera, rig=rig, T_ee_cam=T_ee_cam,
                 poses=poses, changes=tuple(changes))


def load_scene(path: str | Path) -> Scene:
    """Read and validate a scene file; image texture paths are relative to the file."""
    p = Path(path)
    try:
        raw = read_bounded(p, FileKind.SCENE)
    except OSError as exc:
        raise SceneError(f"{p.name}: cannot read scene file ({exc.strerror})") from None
    try:
        d = tomllib.loads(raw.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise SceneError(f"{p.name}: not valid TOML ({exc})") from None
    return replace(parse_scene(d, source=p.name, base_dir=p.parent), path=p)


SCENES_DIR = Path(__file__).resolve().parent / "scenes"


SPLITS = ("tune", "validation", "test")


def shipped_scene_names(folder: str | None = None) -> list[str]:
    """Names ``shipped_scene`` accepts: top-level scenes and ``sub/name`` for scenes in sub-folders
    (``folder``: only the scenes of that sub-folder, e.g. "validation"; see scenes/SPLIT.md)."""
    root = SCENES_DIR / folder if folder else SCENES_DIR
    if folder is not None and (not _safe_name(folder) or not root.is_dir()):
        raise SceneError(f"no shipped scene folder {folder!r} (have: {', '.join(_folders())})")
    return sorted(q.relative_to(SCENES_DIR).with_suffix("").as_posix() for q in root.rglob("*.toml"))


def _folders() -> list[str]:
    return sorted(q.name for q in SCENES_DIR.iterdir() if q.is_dir() and any(q.glob("*.toml")))


def _safe_name(name: str) -> bool:
    parts = name.split("/")
    return all(part and part not in (".", "..") and "\\" not in part for part in parts)


def shipped_scene(name: str) -> Path:
    """Path of a scene shipped in twin/scenes (``name`` without .toml; ``folder/name`` for a
    scene of a sub-folder, e.g. ``validation/chapel_niche``)."""
    p = SCENES_DIR / f"{name}.toml"
    if not _safe_name(name) or not p.is_file():
        raise SceneError(f"no shipped scene {name!r} (have: {', '.join(shipped_scene_names())})")
    return p
