"""The reference store: one directory of verified, atomically written bundles per site.

Layout under ``root``::

    <site>/current                      the id of the current reference (replaced atomically)
    <site>/references/<id>/             one reference bundle (never edited once written)
        manifest.json                   schema version + SHA-256 and size of every member
        bundle.json                     intrinsics, stage translation, axis positions, metadata
        image.png, aux_image.png        lossless 8-bit PNG, full resolution
        change_image.png                the reference fused with a shorter exposure where it
                                        clips (what the change map compares), optional
        features.npz, aux_features.npz  Features.to_bytes()
        planes.png                      16-bit PNG of plane labels (scale in bundle.json), optional
        depth.npz                       sparse depth (idx, depth), optional
        survey.npz                      the reference survey (estimation/survey.py arrays), optional
    <site>/results/<id>/                one inspection result: result.json, final.png, manifest.json
    rig.hand_eye/<id>/                  the rig's hand-eye X = T_ee_cam, learned or calibrated:
                                        hand_eye.json, manifest.json (the '.' keeps it apart from sites)

Ids are ``<6-digit sequence>-<UTC time>`` so history sorts by the order of saving even if the
rig computer's clock jumps back (no RTC). A bundle is written in a temporary directory
(``.tmp-*``), every file and the directory fsynced, renamed into place, and the parent fsynced:
a crash leaves the old or the new bundle, never half of one; ``recover()`` removes the leftovers.
Loading verifies the manifest, the schema version and every checksum and refuses a bad bundle
with CorruptBundleError; it never repairs. One process (the daemon) writes; readers may be many.

Frames: ``aux_translation_ee`` is the known stage translation from the reference to the aux
image, in the end-effector frame, metres (as in daemon/records.py).
"""
from __future__ import annotations

import datetime as _dt
import hashlib
import importlib.metadata
import io
import json
import logging
import os
import re
import secrets
import shutil
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from acr.estimation.camera_model import Intrinsics
from acr.estimation.depth import ReferenceDepth
from acr.estimation.errors import EstimationError, InputError
from acr.fileio.limits import FileKind, decode_image, read_bounded
from acr.estimation.survey import survey_from_arrays, survey_to_arrays
from acr.estimation.types import Features, PlaneSegmentation

from .errors import CorruptBundleError, StoreError, disk_error
from .records import InspectionResult, ReferenceData

log = logging.getLogger(__name__)

# 2: references may carry survey.npz (the reference survey). Schema 1 bundles (one aux pair, no
# survey) are read as they are; a later schema is refused with what to do.
SCHEMA_VERSION = 2
READABLE_SCHEMAS = (1, 2)
SITE_NAME = re.compile(r"[A-Za-z0-9_-]{1,64}")
BUNDLE_ID = re.compile(r"(\d{6})-(\d{8}T\d{6}Z)")
TMP_PREFIX = ".tmp-"
MANIFEST = "manifest.json"
REQUIRED_REFERENCE_MEMBERS = ("bundle.json", "image.png", "aux_image.png", "features.npz", "aux_features.npz")
REQUIRED_RESULT_MEMBERS = ("result.json",)
HAND_EYE_DIR = "rig.hand_eye"
HAND_EYE_MEMBER = "hand_eye.json"
# 16-bit PNG holds labels 0..65535; PlaneSegmentation uses int16, so 32767 planes at most.
MAX_PLANE_LABEL = np.iinfo(np.int16).max


def software_version() -> str:
    try:
        return importlib.metadata.version("acr")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def validate_site(site: str) -> str:
    if not isinstance(site, str) or not SITE_NAME.fullmatch(site):
        raise StoreError(f"invalid site name {site!r}: use 1-64 of A-Z a-z 0-9 _ -",
                         hint="site names are directory names; no '/', '.', or spaces")
    return site


def _validate_id(bundle_id: str) -> str:
    if not isinstance(bundle_id, str) or not BUNDLE_ID.fullmatch(bundle_id):
        raise StoreError(f"invalid bundle id {bundle_id!r}: expected NNNNNN-YYYYMMDDTHHMMSSZ",
                         hint="`acr history SITE` lists the ids")
    return bundle_id


# ---------------------------------------------------------------- durable file system primitives

def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_file(path: Path, data: bytes) -> None:
    with open(path, "xb") as f:     # 'x': a temp directory is ours alone; never overwrite
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _write_bundle(parent: Path, bundle_id: str, members: dict[str, bytes]) -> Path:
    """Write ``members`` plus a manifest as parent/<bundle_id>, atomically. Returns the path.
    A full or read-only disk raises DiskError naming the file; nothing half-written stays."""
    try:
        return _write_bundle_io(parent, bundle_id, members)
    except OSError as exc:
        raise disk_error(getattr(exc, "filename", None) or parent, exc) from None


def _write_bundle_io(parent: Path, bundle_id: str, members: dict[str, bytes]) -> Path:
    if not parent.is_dir():
        # A new site: the new directory entries must be durable too, or a crash could lose
        # the whole site although its bundle was fsynced.
        parent.mkdir(parents=True, exist_ok=True)
        _fsync_dir(parent.parent)
        _fsync_dir(parent.parent.parent)
    final = parent / bundle_id
    tmp = parent / f"{TMP_PREFIX}{bundle_id}-{os.getpid()}-{secrets.token_hex(4)}"
    tmp.mkdir()
    try:
        for name, data in members.items():
            _write_file(tmp / name, data)
        manifest = {
            "schema_version": SCHEMA_VERSION,
            "id": bundle_id,
            "members": {n: {"sha256": _sha256(d), "bytes": len(d)} for n, d in sorted(members.items())},
        }
        # The manifest is written last: a directory without one was never finished.
        _write_file(tmp / MANIFEST, json.dumps(manifest, indent=1).encode())
        _fsync_dir(tmp)
        try:
            os.rename(tmp, final)   # fails (EEXIST/ENOTEMPTY) rather than replacing a bundle
        except OSError as exc:
            raise StoreError(f"{final}: cannot put bundle in place ({exc.strerror})") from None
        _fsync_dir(parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


def _replace_pointer(site_dir: Path, bundle_id: str) -> None:
    tmp = site_dir / f"{TMP_PREFIX}current-{os.getpid()}-{secrets.token_hex(4)}"
    try:
        _write_file(tmp, (bundle_id + "\n").encode())
        os.replace(tmp, site_dir / "current")
        _fsync_dir(site_dir)
    except OSError as exc:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass
        raise disk_error(site_dir / "current", exc) from None


def _readable() -> str:
    older = ", ".join(str(v) for v in READABLE_SCHEMAS if v != SCHEMA_VERSION)
    return f"{SCHEMA_VERSION} (and {older})" if older else str(SCHEMA_VERSION)


def _read_verified(bundle_dir: Path, required: tuple[str, ...]) -> dict[str, bytes]:
    """Every member's bytes, after checking manifest, schema version and checksums."""
    mpath = bundle_dir / MANIFEST
    try:
        raw = read_bounded(mpath, FileKind.BUNDLE_JSON)
    except FileNotFoundError:
        raise CorruptBundleError(str(mpath), "missing member", "no manifest.json in the bundle") from None
    except OSError as exc:
        raise StoreError(f"{mpath}: cannot read ({exc.strerror})") from None
    try:
        manifest = json.loads(raw)
        members = manifest["members"]
        version = manifest["schema_version"]
        if not isinstance(members, dict):
            raise TypeError("'members' is not an object")
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CorruptBundleError(str(mpath), "manifest", f"not valid JSON (truncated?): {exc}") from None
    except (KeyError, TypeError) as exc:
        raise CorruptBundleError(str(mpath), "manifest", f"malformed: {exc}") from None
    if version not in READABLE_SCHEMAS:
        raise CorruptBundleError(str(mpath), "schema version",
                                 f"bundle has schema {version!r}, this acr reads {_readable()}",
                                 hint="migrate the bundle with the acr version that wrote it, or capture anew")
    for name in required:
        if name not in members:
            raise CorruptBundleError(str(bundle_dir / name), "missing member", "not listed in manifest.json")
    out: dict[str, bytes] = {}
    for name, entry in members.items():
        path = bundle_dir / name
        if "/" in name or name.startswith("."):
            raise CorruptBundleError(str(mpath), "manifest", f"member name {name!r} is not a plain file name")
        try:
            data = read_bounded(path, FileKind.BUNDLE_MEMBER)
        except FileNotFoundError:
            raise CorruptBundleError(str(path), "missing member", "listed in manifest.json but absent") from None
        except OSError as exc:          # too large, not a regular file, unreadable
            raise CorruptBundleError(str(path), "content", exc.strerror or str(exc)) from None
        try:
            expected = entry["sha256"]
        except (KeyError, TypeError):
            raise CorruptBundleError(str(mpath), "manifest", f"no sha256 for {name}") from None
        actual = _sha256(data)
        if actual != expected:
            raise CorruptBundleError(str(path), "checksum",
                                     f"SHA-256 {actual[:12]}... != manifest {str(expected)[:12]}... ({len(data)} bytes)")
        out[name] = data
    return out


# ---------------------------------------------------------------- encoding of members

def _png(image: np.ndarray, what: str) -> bytes:
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise StoreError(f"{what}: PNG encoding failed for shape {image.shape} dtype {image.dtype}")
    return buf.tobytes()


def _unpng(data: bytes, path: Path) -> np.ndarray:
    try:
        return decode_image(data, "PNG")
    except InputError as exc:
        raise CorruptBundleError(str(path), "content", str(exc)) from None


def _check_image(image: np.ndarray, what: str) -> np.ndarray:
    a = np.asarray(image)
    if a.dtype != np.uint8 or not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] == 3)) or a.size == 0:
        raise StoreError(f"{what}: expected an HxW or HxWx3 uint8 image, got shape {a.shape} dtype {a.dtype}")
    return a


def _npz(**arrays: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()


def _check_depth(depth: ReferenceDepth, n_features: int) -> None:
    if depth.idx is None:
        raise StoreError("depth: a reference keeps depth at its keypoints (idx), got points without indices")
    idx = np.asarray(depth.idx)
    d = np.asarray(depth.depth, dtype=np.float64)
    if idx.ndim != 1 or d.shape != idx.shape or not np.issubdtype(idx.dtype, np.integer):
        raise StoreError(f"depth: idx and depth must be equal-length 1-D arrays (integer idx), "
                         f"got {idx.shape} {idx.dtype} and {d.shape}")
    if idx.size and (idx.min() < 0 or idx.max() >= n_features):
        raise StoreError(f"depth: idx outside the {n_features} reference features")
    if not np.all(np.isfinite(d) & (d > 0)):
        raise StoreError("depth: every depth must be finite and positive (metres)")


def _utc_now() -> _dt.datetime:
    return _dt.datetime.now(_dt.timezone.utc)


@dataclass(frozen=True)
class ReferenceInfo:
    """One entry of a site's history (read from bundle.json; checksums verified only on load)."""

    id: str
    site: str
    saved_utc: str
    software_version: str
    note: str
    has_planes: bool
    has_depth: bool
    current: bool
    problem: str = ""     # non-empty when the bundle's description cannot be read


@dataclass(frozen=True)
class ResultInfo:
    id: str
    site: str
    reference_id: str
    outcome: str
    afd_px: float
    iterations: int
    started: float
    path: str
    problem: str = ""
    changes: dict | None = None      # the result's change regions (estimation.changes), if computed


@dataclass(frozen=True)
class SiteInfo:
    site: str
    current: str | None
    references: int
    results: int
    current_reference: ReferenceInfo | None
    last_result: ResultInfo | None


class ReferenceStore:
    """Reference bundles and inspection results per site under ``root`` (see module doc)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        try:
            self.root.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise StoreError(f"{self.root}: cannot create the store directory ({exc.strerror})") from None

    # -------------------------------------------------------------- paths and ids

    def _site_dir(self, site: str) -> Path:
        return self.root / validate_site(site)

    def _next_id(self, parent: Path) -> str:
        seqs = [int(m.group(1)) for p in (parent.iterdir() if parent.is_dir() else ())
                if (m := BUNDLE_ID.fullmatch(p.name))]
        return f"{max(seqs, default=0) + 1:06d}-{_utc_now():%Y%m%dT%H%M%SZ}"

    def _ids(self, parent: Path) -> list[str]:
        if not parent.is_dir():
            return []
        return sorted((p.name for p in parent.iterdir() if BUNDLE_ID.fullmatch(p.name) and p.is_dir()),
                      key=lambda i: int(i[:6]))

    def current_id(self, site: str) -> str | None:
        """The id the 'current' pointer names, None for a site without one."""
        ptr = self._site_dir(site) / "current"
        try:
            text = read_bounded(ptr, FileKind.POINTER).decode("ascii").strip()
        except FileNotFoundError:
            return None
        except (OSError, UnicodeDecodeError) as exc:
            raise CorruptBundleError(str(ptr), "content", f"unreadable pointer ({exc})") from None
        if not BUNDLE_ID.fullmatch(text):
            raise CorruptBundleError(str(ptr), "content", f"pointer holds {text[:40]!r}, not a bundle id")
        return text

    # -------------------------------------------------------------- references

    def save_reference(self, ref: ReferenceData, note: str = "") -> str:
        """Write ``ref`` as a new bundle, make it current, return its id."""
        site_dir = self._site_dir(ref.site)
        image = _check_image(ref.image, "reference image")
        aux = _check_image(ref.aux_image, "aux image")
        t = np.asarray(ref.aux_translation_ee, dtype=np.float64).reshape(-1)
        if t.shape != (3,) or not np.all(np.isfinite(t)):
            raise StoreError(f"aux_translation_ee must be a finite 3-vector in metres, got {t.shape}")
        meta = dict(ref.meta)
        meta.pop("reference_id", None)    # set on load from the directory name, never stored
        meta.update(saved_utc=_utc_now().isoformat(timespec="seconds"), software_version=software_version())
        if note or "note" not in meta:
            meta["note"] = note
        members = {
            "image.png": _png(image, "reference image"),
            "aux_image.png": _png(aux, "aux image"),
            "features.npz": ref.features.to_bytes(),
            "aux_features.npz": ref.aux_features.to_bytes(),
        }
        desc: dict = {
            "site": ref.site,
            "aux_translation_ee_m": t.tolist(),
            "intrinsics": ref.intrinsics.to_dict(),
            "axis_positions": {k: float(v) for k, v in ref.axis_positions.items()},
            "planes": None,
            "depth": None,
            "survey": None,
        }
        if ref.planes is not None:
            labels = np.asarray(ref.planes.labels)
            if labels.ndim != 2 or labels.size == 0 or labels.min() < 0 or labels.max() > MAX_PLANE_LABEL:
                raise StoreError(f"planes: labels must be a 2-D array of 0..{MAX_PLANE_LABEL}, got shape {labels.shape}")
            members["planes.png"] = _png(labels.astype(np.uint16), "plane labels")
            desc["planes"] = {"scale": float(ref.planes.scale), "source": ref.planes.source}
        if ref.depth is not None:
            _check_depth(ref.depth, len(ref.features))
            members["depth.npz"] = _npz(idx=np.asarray(ref.depth.idx, np.int64),
                                        depth=np.asarray(ref.depth.depth, np.float64))
            desc["depth"] = {"source": ref.depth.source, "points": int(np.asarray(ref.depth.idx).size)}
        if ref.change_image is not None:
            members["change_image.png"] = _png(_check_image(ref.change_image, "change image"), "change image")
        desc["change_image"] = ref.change_image is not None
        if ref.survey is not None:
            members["survey.npz"] = _npz(**survey_to_arrays(ref.survey))
            desc["survey"] = {"views": int(len(ref.survey.t_ee_m)), "planes": len(ref.survey.planes),
                              "coverage": round(ref.survey.coverage(), 4)}
        desc["meta"] = meta
        try:
            members["bundle.json"] = json.dumps(desc, indent=1, allow_nan=False).encode()
        except (TypeError, ValueError) as exc:
            raise StoreError(f"reference meta is not plain JSON: {exc}") from None
        return self._commit_reference(site_dir, members)

    def _commit_reference(self, site_dir: Path, members: dict[str, bytes]) -> str:
        refs = site_dir / "references"
        bundle_id = self._next_id(refs)
        _write_bundle(refs, bundle_id, members)
        _replace_pointer(site_dir, bundle_id)
        log.debug("stored reference %s/%s", site_dir.name, bundle_id)   # the daemon logs the job line
        return bundle_id

    def _bundle_dir(self, site: str, bundle_id: str | None) -> tuple[Path, str]:
        site_dir = self._site_dir(site)
        from_pointer = bundle_id is None
        if bundle_id is None:
            bundle_id = self.current_id(site)
            if bundle_id is None:
                raise StoreError(f"site '{site}' has no reference", hint="capture one with `acr reference capture SITE`")
        path = site_dir / "references" / _validate_id(bundle_id)
        if not path.is_dir():
            if from_pointer:
                raise CorruptBundleError(str(site_dir / "current"), "content", f"names {bundle_id}, which is not in references/")
            raise StoreError(f"site '{site}' has no reference {bundle_id}", hint="`acr history SITE` lists the ids")
        return path, bundle_id

    def load_reference(self, site: str, id: str | None = None) -> ReferenceData:
        """The verified bundle ``id`` (default: current). ``meta['reference_id']`` names it."""
        path, bundle_id = self._bundle_dir(site, id)
        m = _read_verified(path, REQUIRED_REFERENCE_MEMBERS)
        try:
            desc = json.loads(m["bundle.json"])
            intr = Intrinsics.from_dict(desc["intrinsics"], source=str(path / "bundle.json"))
            features = Features.from_bytes(m["features.npz"])
            aux_features = Features.from_bytes(m["aux_features.npz"])
            t = np.asarray(desc["aux_translation_ee_m"], dtype=np.float64).reshape(3)
            axes = {str(k): float(v) for k, v in desc["axis_positions"].items()}
            meta = dict(desc["meta"])
            if desc["site"] != site:
                raise ValueError(f"bundle belongs to site {desc['site']!r}")
            planes = depth = survey = None
            if desc.get("survey") is not None:       # schema 1 bundles have no survey
                with np.load(io.BytesIO(m["survey.npz"]), allow_pickle=False) as z:
                    survey = survey_from_arrays({k: z[k] for k in z.files}, intr)
            if desc["planes"] is not None:
                labels = _unpng(m["planes.png"], path / "planes.png").astype(np.int16)
                planes = PlaneSegmentation(labels, float(desc["planes"]["scale"]), str(desc["planes"]["source"]))
            if desc["depth"] is not None:
                with np.load(io.BytesIO(m["depth.npz"]), allow_pickle=False) as z:
                    depth = ReferenceDepth.at_keypoints(features, z["idx"].astype(np.int64),
                                                        z["depth"].astype(np.float64), str(desc["depth"]["source"]))
        except (KeyError, TypeError, ValueError, AttributeError, OSError, EstimationError) as exc:
            raise CorruptBundleError(str(path), "content", f"{type(exc).__name__}: {exc}") from None
        meta["reference_id"] = bundle_id
        change_image = _unpng(m["change_image.png"], path / "change_image.png") if desc.get("change_image") else None
        return ReferenceData(
            site=site, image=_unpng(m["image.png"], path / "image.png"),
            aux_image=_unpng(m["aux_image.png"], path / "aux_image.png"), aux_translation_ee=t,
            intrinsics=intr, axis_positions=axes, features=features, aux_features=aux_features,
            planes=planes, depth=depth, meta=meta, survey=survey, change_image=change_image,
        )

    # -------------------------------------------------------------- listing

    def list_sites(self) -> list[str]:
        return sorted(p.name for p in self.root.iterdir()
                      if p.is_dir() and SITE_NAME.fullmatch(p.name)
                      and ((p / "references").is_dir() or (p / "results").is_dir()))

    def _info(self, site: str, bundle_id: str, current: str | None) -> ReferenceInfo:
        path = self._site_dir(site) / "references" / bundle_id
        try:
            manifest = json.loads(read_bounded(path / MANIFEST, FileKind.BUNDLE_JSON))
            raw = read_bounded(path / "bundle.json", FileKind.BUNDLE_JSON)
            if _sha256(raw) != manifest["members"]["bundle.json"]["sha256"]:
                raise ValueError("bundle.json checksum mismatch")
            if manifest["schema_version"] not in READABLE_SCHEMAS:
                raise ValueError(f"schema version {manifest['schema_version']!r}")
            desc = json.loads(raw)
            meta = desc["meta"]
            return ReferenceInfo(bundle_id, site, str(meta.get("saved_utc", "")), str(meta.get("software_version", "")),
                                 str(meta.get("note", "")), desc["planes"] is not None, desc["depth"] is not None,
                                 bundle_id == current)
        except (OSError, KeyError, TypeError, ValueError) as exc:
            return ReferenceInfo(bundle_id, site, "", "", "", False, False, bundle_id == current,
                                 problem=f"{type(exc).__name__}: {exc}")

    def history(self, site: str) -> list[ReferenceInfo]:
        """Every reference of ``site``, oldest first."""
        refs = self._site_dir(site) / "references"
        try:
            current = self.current_id(site)
        except CorruptBundleError as exc:      # history is where the hint sends the operator
            log.warning("%s", exc)
            current = None
        return [self._info(site, i, current) for i in self._ids(refs)]

    def site_info(self, site: str) -> SiteInfo:
        site_dir = self._site_dir(site)
        if not (site_dir / "references").is_dir() and not (site_dir / "results").is_dir():
            raise StoreError(f"unknown site '{site}'", hint="`acr sites` lists the known sites")
        hist = self.history(site)
        res = self.results(site)
        current = self.current_id(site)
        cur = next((h for h in hist if h.id == current), None)
        return SiteInfo(site, current, len(hist), len(res), cur, res[-1] if res else None)

    # -------------------------------------------------------------- results

    def save_result(self, site: str, result: InspectionResult, reference_id: str | None = None) -> str:
        """Store result JSON (+ final image PNG) beside the reference it used (default: current)."""
        site_dir = self._site_dir(site)
        if result.site != site:
            raise StoreError(f"result is for site '{result.site}', not '{site}'")
        if reference_id is None:
            reference_id = self.current_id(site) or ""
        elif not (site_dir / "references" / _validate_id(reference_id)).is_dir():
            raise StoreError(f"site '{site}' has no reference {reference_id}")
        doc = result.to_json()
        doc["reference_id"] = reference_id
        members = {}
        if result.final_image is not None:
            members["final.png"] = _png(_check_image(result.final_image, "final image"), "final image")
        if result.change_map is not None:
            members["change_map.png"] = _png(np.asarray(result.change_map, bool).astype(np.uint8) * 255, "change map")
        try:
            members["result.json"] = json.dumps(doc, indent=1, allow_nan=True).encode()
        except (TypeError, ValueError) as exc:
            raise StoreError(f"result is not plain JSON: {exc}") from None
        parent = site_dir / "results"
        result_id = self._next_id(parent)
        _write_bundle(parent, result_id, members)
        log.debug("stored result %s/%s (%s)", site, result_id, result.outcome.value)   # the daemon logs the result line
        return result_id

    def results(self, site: str) -> list[ResultInfo]:
        """Every stored result of ``site``, oldest first (result.json checksum verified)."""
        parent = self._site_dir(site) / "results"
        out = []
        for rid in self._ids(parent):
            path = parent / rid
            try:
                doc = json.loads(_read_verified_one(path, "result.json"))
                out.append(ResultInfo(rid, site, str(doc.get("reference_id", "")), str(doc["outcome"]),
                                      float(doc["afd_px"]), int(doc["iterations"]), float(doc["started"]), str(path),
                                      changes=doc.get("changes")))
            except (CorruptBundleError, KeyError, TypeError, ValueError) as exc:
                out.append(ResultInfo(rid, site, "", "", float("nan"), 0, 0.0, str(path), problem=str(exc)))
        return out

    def delete_result(self, site: str, result_id: str) -> None:
        """Remove one result bundle (retention): renamed to a ``.tmp-`` name first, so a crash
        mid-removal leaves a leftover that ``recover()`` clears, never half a result."""
        parent = self._site_dir(site) / "results"
        path = parent / _validate_id(result_id)
        if not path.is_dir():
            raise StoreError(f"site '{site}' has no result {result_id}")
        doomed = parent / f"{TMP_PREFIX}deleted-{result_id}-{secrets.token_hex(4)}"
        os.rename(path, doomed)
        _fsync_dir(parent)
        shutil.rmtree(doomed)

    def load_result(self, site: str, result_id: str) -> tuple[dict, np.ndarray | None]:
        """(result JSON, final image or None), verified."""
        path = self._site_dir(site) / "results" / _validate_id(result_id)
        if not path.is_dir():
            raise StoreError(f"site '{site}' has no result {result_id}")
        m = _read_verified(path, REQUIRED_RESULT_MEMBERS)
        try:
            doc = json.loads(m["result.json"])
        except ValueError as exc:
            raise CorruptBundleError(str(path / "result.json"), "content", str(exc)) from None
        image = _unpng(m["final.png"], path / "final.png") if "final.png" in m else None
        return doc, image

    # -------------------------------------------------------------- the rig's hand-eye

    def save_hand_eye(self, doc: dict) -> str:
        """Store one hand-eye record (JSON: the estimate, how and where it was obtained) as the
        newest; returns its id. Earlier records stay (history of the mount)."""
        if not isinstance(doc, dict) or "X" not in doc or "cov" not in doc:
            raise StoreError("hand-eye record must be an object with 'X' and 'cov'")
        doc = {**doc, "saved_utc": _utc_now().isoformat(timespec="seconds"), "software_version": software_version()}
        try:
            data = json.dumps(doc, indent=1, allow_nan=False).encode()
        except (TypeError, ValueError) as exc:
            raise StoreError(f"hand-eye record is not plain finite JSON: {exc}") from None
        parent = self.root / HAND_EYE_DIR
        he_id = self._next_id(parent)
        _write_bundle(parent, he_id, {HAND_EYE_MEMBER: data})
        log.info("stored hand-eye %s (%s)", he_id, doc.get("source", ""))
        return he_id

    def load_hand_eye(self) -> tuple[str, dict] | None:
        """(id, record) of the newest hand-eye record, verified; None when none was stored.
        A corrupt newest record raises CorruptBundleError (never an older one in its place)."""
        ids = self._ids(self.root / HAND_EYE_DIR)
        if not ids:
            return None
        path = self.root / HAND_EYE_DIR / ids[-1]
        data = _read_verified(path, (HAND_EYE_MEMBER,))[HAND_EYE_MEMBER]
        try:
            doc = json.loads(data)
        except ValueError as exc:
            raise CorruptBundleError(str(path / HAND_EYE_MEMBER), "content", str(exc)) from None
        if not isinstance(doc, dict):
            raise CorruptBundleError(str(path / HAND_EYE_MEMBER), "content", "not a JSON object")
        return ids[-1], doc

    # -------------------------------------------------------------- crash recovery

    def recover(self) -> list[Path]:
        """Remove leftovers of interrupted writes (``.tmp-*``); point a site whose first save
        was interrupted after its rename at its newest bundle. Returns what was removed."""
        removed: list[Path] = []
        for site_dir in sorted(self.root.iterdir()):
            if not site_dir.is_dir() or not (SITE_NAME.fullmatch(site_dir.name) or site_dir.name == HAND_EYE_DIR):
                continue
            for parent in (site_dir, site_dir / "references", site_dir / "results"):
                if not parent.is_dir():
                    continue
                leftovers = [p for p in parent.iterdir() if p.name.startswith(TMP_PREFIX)]
                for p in leftovers:
                    if p.is_dir() and not p.is_symlink():
                        shutil.rmtree(p)
                    else:
                        p.unlink()
                    removed.append(p)
                    log.warning("recover: removed unfinished write %s", p)
                if leftovers:
                    _fsync_dir(parent)
            ids = self._ids(site_dir / "references")
            if ids and not (site_dir / "current").exists():
                _replace_pointer(site_dir, ids[-1])
                log.warning("recover: site %s had no current pointer; set to %s", site_dir.name, ids[-1])
        return removed


def _read_verified_one(bundle_dir: Path, name: str) -> bytes:
    """One member, checked against the manifest (cheap listing of results)."""
    mpath = bundle_dir / MANIFEST
    try:
        manifest = json.loads(read_bounded(mpath, FileKind.BUNDLE_JSON))
        expected = manifest["members"][name]["sha256"]
        version = manifest["schema_version"]
    except FileNotFoundError:
        raise CorruptBundleError(str(mpath), "missing member", "no manifest.json") from None
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise CorruptBundleError(str(mpath), "manifest", f"{type(exc).__name__}: {exc}") from None
    if version not in READABLE_SCHEMAS:
        raise CorruptBundleError(str(mpath), "schema version", f"bundle has schema {version!r}, this acr reads {_readable()}")
    path = bundle_dir / name
    try:
        data = read_bounded(path, FileKind.BUNDLE_MEMBER)
    except FileNotFoundError:
        raise CorruptBundleError(str(path), "missing member", "listed in manifest.json but absent") from None
    except OSError as exc:
        raise CorruptBundleError(str(path), "content", exc.strerror or str(exc)) from None
    if _sha256(data) != expected:
        raise CorruptBundleError(str(path), "checksum", "SHA-256 does not match manifest.json")
    return data


__all__ = ["ReferenceStore", "ReferenceInfo", "ResultInfo", "SiteInfo", "SCHEMA_VERSION", "validate_site",
           "software_version"]
