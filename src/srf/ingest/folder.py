"""The ``folder`` layout: srf's own documented capture format for any scanner (docs/import.md).

A folder holds ``capture.json`` and the image files it names (paths relative to the folder)::

    {"srf_capture": 1, "name": "vase", "units": "mm",
     "color": {"encoding": "srgb"},                      # linear | srgb | gamma | response
     "lights": [{"direction": [0, 0, 1], "rgb": [1, 1, 1]}, ...],   # shared by all cameras
     "cameras": [{"K": [[...]], "R": [[...]], "t": [...],          # OpenCV world-to-camera
                  "width": 612, "height": 512,
                  "distortion": [k1, k2, p1, p2, k3],             # optional, OpenCV order
                  "images": ["img/c00_l00.png", ...],             # one per light
                  "mask": "mask/c00.png"}]}                       # optional

A camera may give ``camera_to_world`` (4x4, OpenGL/Blender axes: x right, y up, looking down -z)
instead of ``R, t``; its own ``lights`` (a light set per view, in world coordinates, as in
scanners whose lights turn with the cameras); per light an exposure bracket
``[{"file": ..., "exposure": seconds}, ...]`` instead of one file; and ``background``, images of
the empty stage laid out like ``images`` (masks then come from the difference).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Literal, Optional, Union

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from srf.errors import InputError, RigError, short_repr
from srf.files import file_digest, read_text
from srf.ingest import images as imgio
from srf.ingest import radiometry
from srf.ingest.capture import Capture, View, opengl_to_opencv, orthonormalize, per_unit_intensity, soft_threshold
from srf.rig import MAX_IMAGE_SIDE, MAX_LIGHTS, MAX_VIEWS, Rig
from srf.settings import CODEC_PSNR_RANGE

FILE = "capture.json"
FORMAT_VERSION = 1
#: srf's record beside an export in another layout (diligent-mv, nerf), whose own files have no
#: place for the object's box, the build settings or the scene (:func:`apply_record`)
RECORD_FILE = "srf_capture.json"

Num = Annotated[float, Field(allow_inf_nan=False, strict=False)]
Vec3 = tuple[Num, Num, Num]
Mat3 = tuple[Vec3, Vec3, Vec3]
Row4 = tuple[Num, Num, Num, Num]
CodecTarget = Annotated[float, Field(ge=CODEC_PSNR_RANGE[0], le=CODEC_PSNR_RANGE[1], allow_inf_nan=False)]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Exposure(_Model):
    file: str
    exposure: Annotated[float, Field(gt=0, allow_inf_nan=False)]


ImageRef = Union[str, Annotated[list[Exposure], Field(min_length=1, max_length=32)]]


class Light(_Model):
    direction: Optional[Vec3] = None
    position: Optional[Vec3] = None
    rgb: Vec3 = (1.0, 1.0, 1.0)


class CameraSpec(_Model):
    name: Optional[str] = None
    K: Mat3
    R: Optional[Mat3] = None
    t: Optional[Vec3] = None
    camera_to_world: Optional[Annotated[list[Row4], Field(min_length=3, max_length=4)]] = None
    width: Annotated[int, Field(gt=0, le=MAX_IMAGE_SIDE)]
    height: Annotated[int, Field(gt=0, le=MAX_IMAGE_SIDE)]
    distortion: Optional[Annotated[list[Num], Field(min_length=4, max_length=14)]] = None

    @field_validator("distortion")
    @classmethod
    def _opencv_lengths(cls, v):
        if v is not None and len(v) not in (4, 5, 8, 12, 14):
            raise ValueError(f"OpenCV takes 4, 5, 8, 12 or 14 distortion coefficients, got {len(v)}")
        return v
    lights: Optional[Annotated[list[Light], Field(min_length=1, max_length=MAX_LIGHTS)]] = None
    images: Annotated[list[ImageRef], Field(min_length=1, max_length=MAX_LIGHTS)]
    mask: Optional[str] = None
    background: Optional[list[ImageRef]] = None


class Color(_Model):
    encoding: Literal["linear", "srgb", "gamma", "response"] = "linear"
    gamma: Annotated[float, Field(gt=0, le=10)] = 2.2
    black_level: Annotated[float, Field(ge=0, lt=1)] = 0.0
    # CSV, 256 rows of R, G, B: the linear value of each 8-bit code; or "debevec" / "robertson":
    # recovered from the capture's own exposure brackets
    response: Optional[str] = None


class BuildSettings(_Model):
    """Build settings a capture suggests (srf's exports record the exported store's)."""

    hull_resolution: Optional[Annotated[int, Field(ge=16, le=1024)]] = None
    surfel_spacing_px: Optional[Annotated[float, Field(ge=0.05, le=20, allow_inf_nan=False)]] = None


class CaptureSpec(_Model):
    srf_capture: Literal[1]
    name: str = "capture"
    units: str = "unknown"
    color: Color = Color()
    lights: Optional[Annotated[list[Light], Field(min_length=1, max_length=MAX_LIGHTS)]] = None
    bounds: Optional[tuple[Vec3, Vec3]] = None  # the object's box (lo, hi), capture units
    settings: BuildSettings = BuildSettings()
    scene: Optional[str] = None  # the builtin scene shown (srf's exports of stage stores)
    codec_psnr_db: Optional[CodecTarget] = None  # the import's codec target (srf's exports: the store's)
    cameras: Annotated[list[CameraSpec], Field(min_length=1, max_length=MAX_VIEWS)]


class ExportRecord(_Model):
    """What ``srf export`` records beside a diligent-mv or nerf layout (:data:`RECORD_FILE`):
    the keys of capture.json that those layouts cannot hold."""

    srf_export: Literal[1]
    #: SHA-256 of the layout's files it was written with (relative path -> hex): a record whose
    #: capture was edited since (cameras moved into other units) no longer applies
    files: dict[str, str]
    units: Optional[str] = None
    bounds: Optional[tuple[Vec3, Vec3]] = None  # the object's box (lo, hi), capture units
    settings: BuildSettings = BuildSettings()
    scene: Optional[str] = None
    codec_psnr_db: Optional[CodecTarget] = None


def parse(path: Path, model: type[_Model] = CaptureSpec, what: str = "capture file"):
    """capture.json -> CaptureSpec (or another ``model``); InputError naming the file and the
    first bad key."""
    text = read_text(path, what)
    try:
        doc = json.loads(text)
        return model.model_validate(doc)
    except ValidationError as e:
        # an image entry is a file name or a bracket: report the bracket's own error, not the
        # union's "should be a string"
        errs = e.errors()
        err = next((x for x in errs if x["type"] != "string_type"), errs[0])
        key = ".".join(str(p) for p in err["loc"]) or "(top level)"
        msg = err["msg"].removeprefix("Value error, ")
        raise InputError(f"{path}: {key}: {msg} (got {short_repr(err.get('input'))})") from None
    except ValueError as e:  # JSON syntax
        raise InputError(f"{path}: not valid JSON ({e})") from None
    except RecursionError:
        raise InputError(f"{path}: nested too deeply") from None


def _light_set(lights: list[Light], what: str) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Directions (L, 3), intensities (L, 3) and, for near point lights, positions (L, 3) or
    None; every light of a capture is one kind or the other."""
    near = [li.position is not None for li in lights]
    if any(near) and not all(near):
        raise InputError(f"{what}: lights mix positions and directions (give all of one kind)")
    d = np.empty((len(lights), 3))
    rgb = np.empty((len(lights), 3))
    pos = np.empty((len(lights), 3)) if all(near) else None
    for i, li in enumerate(lights):
        if li.position is not None and li.direction is not None:
            raise InputError(f"{what}: light {i} gives both a position and a direction")
        if pos is not None:
            pos[i] = li.position
            v = pos[i]
        elif li.direction is None:
            raise InputError(f"{what}: light {i} needs a direction or a position")
        else:
            v = np.asarray(li.direction, np.float64)
        n = float(np.linalg.norm(v))
        if not n > 1e-12:
            raise InputError(f"{what}: light {i} has a zero direction" if pos is None
                             else f"{what}: light {i} sits at the origin")
        d[i] = v / n
        rgb[i] = li.rgb
        if not all(c > 0 for c in li.rgb):
            raise InputError(f"{what}: light {i} has intensity {list(li.rgb)} (each channel must be > 0)")
    return d, rgb, pos


class FolderCapture(Capture):
    format = "folder"

    @classmethod
    def detect(cls, root: Path) -> bool:
        return (root / FILE).is_file()

    @classmethod
    def open(cls, root: Path) -> "FolderCapture":
        spec = parse(root / FILE)
        warnings: list[str] = []
        K, R, t, dirs, rgbs, poss = [], [], [], [], [], []
        sizes = {(c.width, c.height) for c in spec.cameras}
        if len(sizes) > 1:
            raise InputError(f"{root / FILE}: cameras have different image sizes {sorted(sizes)} "
                             "(srf takes one size per capture)")
        for v, c in enumerate(spec.cameras):
            what = f"{root / FILE}: camera {v}"
            Kv = np.asarray(c.K, np.float64)
            if c.camera_to_world is not None:
                if c.R is not None or c.t is not None:
                    raise InputError(f"{what}: give either R and t or camera_to_world, not both")
                Rv, tv = opengl_to_opencv(np.asarray(c.camera_to_world), what)
            elif c.R is not None and c.t is not None:
                Rv, tv = np.asarray(c.R, np.float64), np.asarray(c.t, np.float64)
            else:
                raise InputError(f"{what}: needs R and t (OpenCV) or camera_to_world (OpenGL)")
            Rv = orthonormalize(Rv, what, 1e-6, 1e-2, warnings)
            lights = c.lights or spec.lights
            if lights is None:
                raise InputError(f"{what}: no lights (give 'lights' for the capture or the camera)")
            d, rgb, pos = _light_set(lights, what)
            if len(c.images) != len(lights):
                raise InputError(f"{what}: {len(c.images)} images for {len(lights)} lights")
            if c.background is not None and len(c.background) != len(lights):
                raise InputError(f"{what}: {len(c.background)} background images for {len(lights)} lights")
            K.append(Kv), R.append(Rv), t.append(tv), dirs.append(d), rgbs.append(rgb), poss.append(pos)
        n_l = {len(d) for d in dirs}
        if len(n_l) > 1:
            raise InputError(f"{root / FILE}: cameras have different numbers of lights {sorted(n_l)}")
        if len({p is None for p in poss}) > 1:
            raise InputError(f"{root / FILE}: some cameras' lights have positions, others directions")
        light_pos = None if poss[0] is None else np.stack(poss)
        if light_pos is not None:  # directions from the capture's origin; srf re-centres them later
            from srf.rig import directions_of

            try:
                dirs = list(directions_of(light_pos))
            except RigError:
                raise InputError(f"{root / FILE}: a light sits at the capture's origin: srf needs the "
                                 "lights away from it (move the origin into the object)") from None
        try:
            rig = Rig(K=np.stack(K), R=np.stack(R), t=np.stack(t),
                      size=np.array([[c.width, c.height] for c in spec.cameras]),
                      light_dir=np.stack(dirs), light_rgb=np.stack(rgbs), name=spec.name,
                      meta={"imported": "folder"}, light_pos=light_pos)
        except RigError as e:
            raise InputError(f"{root / FILE}: {e}") from None
        response = None
        if spec.color.encoding == "response":
            if spec.color.response in RESPONSE_METHODS:
                response = _response_from_brackets(root, spec, spec.color.response)
            else:
                response = _read_response(root, spec.color.response)
        kinds = {"given" if c.mask else "background plates" if c.background else "threshold" for c in spec.cameras}
        cap = cls(root=root, rig=rig, units=spec.units, mask_source=" and ".join(sorted(kinds)),
                  warnings=warnings, details={"encoding": spec.color.encoding})
        _apply(cap, spec, root / FILE)
        cap.spec = spec
        cap.response = response
        return cap

    # -- pixels ------------------------------------------------------------------------------
    def _path(self, rel: str) -> Path:
        p = Path(rel)
        return p if p.is_absolute() else self.root / p

    def _linear(self, ref, what: str) -> tuple[np.ndarray, np.ndarray]:
        """One light's image (a file or a bracket) -> linear (H, W, 3) f4 and saturated (H, W)."""
        col = self.spec.color
        kw = {"encoding": col.encoding, "gamma": col.gamma, "black_level": col.black_level,
              "response": self.response}
        if isinstance(ref, str):
            img = imgio.read_image(self._path(ref))
            return radiometry.linearize(img, **kw), radiometry.saturated(img)
        imgs = [imgio.read_image(self._path(e.file)) for e in ref]
        return radiometry.merge_brackets(imgs, [e.exposure for e in ref], **kw)

    def _undistort(self, v: int, a: np.ndarray) -> np.ndarray:
        c = self.spec.cameras[v]
        if not c.distortion or not any(c.distortion):
            return a
        import cv2

        if not hasattr(self, "_maps"):
            self._maps = {}
        if v not in self._maps:
            # OpenCV puts pixel centres at integers, srf at j + 0.5 (docs/rig.md)
            K = np.asarray(c.K, np.float64) - np.array([[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]])
            try:
                self._maps[v] = cv2.initUndistortRectifyMap(K, np.asarray(c.distortion, np.float64), None, K,
                                                            (c.width, c.height), cv2.CV_32FC1)
            except cv2.error as e:
                raise InputError(f"{self.root / FILE}: camera {v}: OpenCV refuses its distortion "
                                 f"({' '.join(str(e).split())[:120]})") from None
        mx, my = self._maps[v]
        return cv2.remap(np.ascontiguousarray(a, np.float32), mx, my, cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    def _check_size(self, a: np.ndarray, v: int, what: str) -> None:
        c = self.spec.cameras[v]
        if a.shape[:2] != (c.height, c.width):
            raise InputError(f"{what}: image is {a.shape[1]}x{a.shape[0]}, camera {v} is {c.width}x{c.height}")

    def read_view(self, v: int, lights: np.ndarray) -> View:
        from concurrent.futures import ThreadPoolExecutor

        c = self.spec.cameras[v]
        refs = [c.images[int(li)] for li in lights]

        def one(ref):
            what = str(self._path(ref if isinstance(ref, str) else ref[0].file))
            lin, sat = self._linear(ref, what)
            self._check_size(lin, v, what)
            return self._undistort(v, lin), self._undistort(v, sat.astype(np.float32)) > 0.5

        with ThreadPoolExecutor(max_workers=4) as ex:  # decoders release the GIL
            got = list(ex.map(one, refs))
        rad = np.stack([g[0] for g in got])
        sat = np.stack([g[1] for g in got])
        images = per_unit_intensity(rad, self.rig.light_rgb[v, lights], f"camera {v}")
        mask = self.read_mask(v)
        if mask is None and c.background:
            bg = np.stack([one(c.background[int(li)])[0] for li in lights])
            mask = mask_from_background(rad, bg)
        return View(images=images, mask=mask, saturated=sat)


    def read_mask(self, v: int) -> np.ndarray | None:
        c = self.spec.cameras[v]
        if not c.mask:
            return None
        mask = imgio.read_mask(self._path(c.mask))
        self._check_size(mask, v, str(self._path(c.mask)))
        return np.clip(self._undistort(v, mask), 0.0, 1.0)


#: Response calibrations srf runs on a capture's brackets (``color.response``).
RESPONSE_METHODS = ("debevec", "robertson")
#: At most this many brackets (with the most common exposure times) feed the calibration.
RESPONSE_BRACKETS = 8


def _apply(cap: Capture, spec: "CaptureSpec | ExportRecord", path: Path) -> None:
    """The box, build settings and scene of a capture file or an export record -> ``cap``."""
    if spec.bounds is not None:
        lo, hi = (np.asarray(b, np.float64) for b in spec.bounds)
        if not np.all(hi > lo):
            raise InputError(f"{path}: bounds must be [lo, hi] with hi > lo on every axis")
        cap.bounds = (lo, hi)
    cap.settings = spec.settings.model_dump(exclude_none=True)
    cap.scene = spec.scene
    cap.codec_psnr_db = spec.codec_psnr_db


def apply_record(cap: Capture) -> Capture:
    """Read srf's export record (:data:`RECORD_FILE`) beside a capture of another layout, where
    there is one: an export of a store then imports with the store's own box, build settings and
    scene, so that the hull is carved as the store's was (a box found again from the masks moves
    it, and the renders with it). Returns ``cap``."""
    path = cap.root / RECORD_FILE
    if not path.is_file():
        return cap
    rec = parse(path, ExportRecord, "srf export record")
    for name, digest in rec.files.items():
        f = cap.root / name
        if not f.is_file() or file_digest(f) != digest:
            cap.warnings.append(f"{path}: ignored ({name} changed since srf export wrote it); the object's box "
                                "is found from the cameras and the masks")
            return cap
    _apply(cap, rec, path)
    if rec.units is not None:
        cap.units = rec.units
    cap.details["srf_export_record"] = RECORD_FILE
    return cap


def _response_from_brackets(root: Path, spec: CaptureSpec, method: str) -> np.ndarray:
    """The inverse response recovered from the capture's own 8-bit brackets: up to
    RESPONSE_BRACKETS of those taken at the most common exposure times, spread over the
    cameras (:func:`srf.ingest.radiometry.response_from_brackets`)."""
    from collections import Counter

    brackets = [ref for c in spec.cameras for ref in c.images if not isinstance(ref, str) and len(ref) >= 2]
    if not brackets:
        raise InputError(f"{root / FILE}: color.response {method!r} needs exposure brackets (images given as "
                         "lists of {{file, exposure}})")
    times, _ = Counter(tuple(e.exposure for e in ref) for ref in brackets).most_common(1)[0]
    same = [ref for ref in brackets if tuple(e.exposure for e in ref) == times]
    pick = same[:: max(1, len(same) // RESPONSE_BRACKETS)][:RESPONSE_BRACKETS]
    stacks = []
    for ref in pick:
        imgs = [imgio.read_image(root / e.file) for e in ref]
        if any(im.kind != "uint8" for im in imgs):
            raise InputError(f"{root / FILE}: color.response {method!r} calibrates 8-bit images; "
                             f"{root / ref[0].file} is {imgs[0].kind}")
        stacks.append(imgs)
    return radiometry.response_from_brackets(stacks, list(times), method=method)


def _read_response(root: Path, rel: str | None) -> np.ndarray:
    if not rel:
        raise InputError(f"{root / FILE}: color.encoding 'response' needs color.response (a CSV file, "
                         "'debevec' or 'robertson')")
    p = root / rel
    text = read_text(p, "response curve")
    try:
        r = np.loadtxt(text.splitlines(), delimiter=",", dtype=np.float64, ndmin=2)
    except ValueError as e:
        raise InputError(f"{p}: not a CSV table of numbers ({e})") from None
    if r.shape != (256, 3) or not np.all(np.isfinite(r)) or np.any(np.diff(r, axis=0) < 0):
        raise InputError(f"{p}: a response curve is 256 rows of 3 finite, non-decreasing values, got shape {r.shape}")
    return r.astype(np.float32)


#: Background-plate masks: a pixel is object where it differs from the plate by more than this
#: fraction of the view's bright level under at least one light (ramped, :func:`soft_threshold`).
PLATE_THRESHOLD = 0.02


def mask_from_background(images: np.ndarray, plates: np.ndarray) -> np.ndarray:
    """Masks from background plates: images and plates (L, H, W, 3) linear -> (H, W) f4."""
    diff = np.abs(images - plates).max(axis=(0, 3))
    return soft_threshold(diff, float(np.percentile(images.max(axis=(0, 3)), 99.5)), PLATE_THRESHOLD)
