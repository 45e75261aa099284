"""``srf import``: stream a capture into an SRF store, view by view (docs/import.md).

Pass 1 places the object: its bounds from the cameras and the masks (given masks are read
alone; captures without masks derive them from their images), and the map into the acquisition
frame (:mod:`srf.ingest.frame`). Pass 2 reads each view (its images decoded in parallel),
linearizes it, divides it by its lights' intensities, pads it to the store's pixel tile,
compresses it at once and writes it, then flags it done: memory holds one view and never the
image stack. The store is built in ``NAME.partial`` and renamed when every view is in (as
``srf acquire``): an interrupted import never leaves a store that opens, and rerunning the same
command resumes it.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from srf import budget, codec
from srf.errors import InputError, RigError, StoreError
from srf.ingest.capture import Capture, mask_from_images
from srf.ingest.diligent import CALIB, DiligentCapture
from srf.ingest.folder import FILE as FOLDER_FILE
from srf.ingest.folder import FolderCapture, apply_record
from srf.ingest.frame import Frame, frame_for, object_bounds
from srf.ingest.nerf import NerfCapture
from srf.ingest.openillumination import OpenIlluminationCapture
from srf.rig import PRESETS, Rig
from srf.settings import AcquireSettings, check_codec_psnr
from srf.store import SrfStore, commit, is_srf_store, partial_path, remove

ProgressFn = Callable[[str, int, int], None]

#: The readers by format name; auto-detection tries them in this order.
FORMATS: dict[str, type[Capture]] = {"folder": FolderCapture, "diligent-mv": DiligentCapture,
                                     "openillumination": OpenIlluminationCapture, "nerf": NerfCapture}

#: Masks by threshold (captures without masks): coverage ramps up around this fraction of the
#: view's bright level (:func:`srf.ingest.capture.mask_from_images`).
MASK_THRESHOLD = 0.05

#: The virtual stage's object box: [-STAGE_BOX, STAGE_BOX]^3 (its scenes fit the unit sphere).
STAGE_BOX = 1.0

#: The largest value a store's float16 images hold.
HALF_MAX = float(np.finfo(np.float16).max)

#: The store's pixel tile for imports (images are padded to a multiple of it).
TILE = 16


@dataclass
class ImportResult:
    path: Path
    format: str
    views: int
    views_written: int
    lights: int
    seconds: float
    resumed: bool
    warnings: list[str] = field(default_factory=list)

    @property
    def images_per_second(self) -> float:
        return self.views_written * self.lights / self.seconds if self.seconds > 0 else 0.0


def detect(root: Path) -> str:
    """The format name of the capture at ``root``; InputError when no reader recognizes it."""
    for name, cls in FORMATS.items():
        if cls.detect(root):
            return name
    raise InputError(f"{root}: unknown capture layout (no {FOLDER_FILE}, no DiLiGenT-MV {CALIB}, no transforms*.json or "
                     f"output/transforms_*.json); "
                     f"give --format ({', '.join(FORMATS)})")


def open_capture(src: str | Path, fmt: str = "auto", light_positions: str | Path | None = None) -> Capture:
    """Open the capture at ``src`` with the reader of ``fmt`` (``auto``: detected).
    ``light_positions``: the LED positions file of an openillumination capture."""
    root = Path(src)
    if not root.exists():
        raise InputError(f"no such capture: {root}")
    if not root.is_dir():
        raise InputError(f"{root}: a capture is a folder")
    if fmt == "auto":
        fmt = detect(root)
    if fmt not in FORMATS:
        raise InputError(f"unknown format {fmt!r} (choose auto, {', '.join(FORMATS)})")
    if light_positions is not None:
        if fmt != "openillumination":
            raise InputError(f"--light-positions applies to openillumination captures; {root} is {fmt}")
        return apply_record(OpenIlluminationCapture.open(root, light_positions=Path(light_positions)))
    cap = FORMATS[fmt].open(root)
    return cap if fmt == "folder" else apply_record(cap)


def parse_subset(spec: str | None, n: int, what: str) -> np.ndarray:
    """Indices from a subset spec: None (all), ``a:b[:step]`` (Python slice) or ``i,j,k``."""
    if spec is None:
        return np.arange(n)
    s = spec.strip()
    try:
        if ":" in s:
            parts = [int(p) if p.strip() else None for p in s.split(":")]
            if len(parts) > 3 or (len(parts) == 3 and parts[2] == 0):
                raise ValueError
            idx = np.arange(n)[slice(*parts)]
        else:
            idx = np.array([int(p) for p in s.split(",")], np.int64)
    except ValueError:
        raise InputError(f"--{what} must be a slice a:b[:step] or a list i,j,k; got {spec!r}") from None
    if idx.size == 0:
        raise InputError(f"--{what} {spec!r} selects no {what} (the capture has {n})")
    if idx.min() < 0 or idx.max() >= n:
        raise InputError(f"--{what} {spec!r}: indices must lie in 0..{n - 1}")
    if len(np.unique(idx)) != len(idx):
        raise InputError(f"--{what} {spec!r} repeats an index")
    return idx.astype(np.int64)


def _check_scene(name: str | None, root: Path) -> str | None:
    """A builtin scene's name, or None; InputError for an unknown one."""
    if name is None:
        return None
    from srf.capture.scenes import SCENES

    if name not in SCENES:
        raise InputError(f"{root}: scene {name!r} is not a builtin scene (choose {', '.join(SCENES)})")
    return name


#: Per-view light sets that agree within this (directions, positions relative to their size,
#: intensities relative) are one shared set: calibrations in camera frames (DiLiGenT-MV's, nine
#: decimals) give a shared set back with rounding (measured 1.2e-9 on the demo doll), and a
#: shared set takes the renderer's fast light path and the environment projection. 1e-6 is
#: 0.2 arc seconds: no capture has distinct sets that close.
SHARED_LIGHTS_TOL = 1e-6


def _stage_preset(rig: Rig) -> str | None:
    """The builtin preset whose cameras and light directions ``rig`` has, within rounding (an
    export of a stage store, in the stage's frame); None when no preset matches."""
    for name, preset in PRESETS.items():
        p = preset.rig()
        if (p.n_views, p.n_lights, p.width, p.height) != (rig.n_views, rig.n_lights, rig.width, rig.height):
            continue
        if (np.allclose(p.K, rig.K, rtol=1e-9, atol=1e-6) and np.allclose(p.R, rig.R, rtol=0, atol=1e-6)
                and np.allclose(p.t, rig.t, rtol=0, atol=1e-6)
                and np.allclose(p.light_dir, rig.light_dir, rtol=0, atol=1e-6)):
            return name
    return None


def _subset_rig(rig: Rig, views: np.ndarray, lights: np.ndarray, width: int, height: int) -> Rig:
    arrays = {"light_dir": rig.light_dir[views][:, lights], "light_rgb": rig.light_rgb[views][:, lights]}
    if rig.near:
        arrays["light_pos"] = rig.light_pos[views][:, lights]
    scale = {k: max(float(np.abs(a).max()), 1e-300) for k, a in arrays.items()}
    if all(np.abs(a - a[:1]).max() <= SHARED_LIGHTS_TOL * scale[k] for k, a in arrays.items()):
        arrays = {k: np.broadcast_to(a[:1], a.shape).copy() for k, a in arrays.items()}
    return Rig(K=rig.K[views], R=rig.R[views], t=rig.t[views],
               size=np.tile([width, height], (len(views), 1)), name=rig.name, meta=rig.meta,
               light_dir=arrays["light_dir"], light_rgb=arrays["light_rgb"], light_pos=arrays.get("light_pos"))


def _pad(a: np.ndarray, H: int, W: int, mode: str) -> np.ndarray:
    """Pad the two image axes (axes -2, -1 of a mask, -3, -2 of images) at the bottom and right."""
    if a.ndim == 2:
        pad = [(0, H - a.shape[0]), (0, W - a.shape[1])]
    else:
        pad = [(0, 0)] * (a.ndim - 3) + [(0, H - a.shape[-3]), (0, W - a.shape[-2]), (0, 0)]
    return np.pad(a, pad, mode=mode)


def import_capture(
    src: str | Path,
    out: str | Path,
    fmt: str = "auto",
    views: str | None = None,
    lights: str | None = None,
    overwrite: bool = False,
    progress: ProgressFn | None = None,
    codec_psnr_db: float | None = None,
    keep_raw: bool = False,
    mask_threshold: float | None = None,
    max_views: int | None = None,
    on_open: Callable[[Capture], None] | None = None,
    light_positions: str | Path | None = None,
    scene: str | None = None,
) -> ImportResult:
    """Import the capture at ``src`` into the store ``out`` (then ``srf build out``).

    ``views`` / ``lights``: subsets (:func:`parse_subset`) for a quick look. ``mask_threshold``:
    the threshold of derived masks where the capture has none. ``max_views`` stops after that
    many views (a resumable partial store; tests use it). ``on_open`` is called with the opened
    capture (the CLI prints its format and warnings before the long part). ``light_positions``:
    the LED positions of an openillumination capture (found beside it by default). ``scene``:
    the builtin scene the capture shows (an export of a stage store, in the stage's frame), so
    that ``srf eval --suite static`` scores the import against the stage's truth; srf's
    ``folder`` exports record it themselves.
    """
    out = Path(out)
    mask_threshold = MASK_THRESHOLD if mask_threshold is None else float(mask_threshold)
    if not (0.0 < mask_threshold < 1.0):
        raise InputError(f"--mask-threshold must be in (0, 1), got {mask_threshold:g}")
    if codec_psnr_db is not None:
        check_codec_psnr(codec_psnr_db)
    if out.exists() and not overwrite:  # before the capture is read
        raise StoreError(f"{out} already exists (use --overwrite to replace it)")
    cap = open_capture(src, fmt, light_positions=light_positions)
    # an export of a store asks for that store's codec target: its images are decoded codes, and
    # a lower target would lose detail the store kept
    target = check_codec_psnr(next(x for x in (codec_psnr_db, cap.codec_psnr_db, codec.TARGET_PSNR_DB)
                                   if x is not None))
    if scene is None and cap.scene is not None:
        # a capture's own record of its scene (srf's folder exports) holds while its box is in
        # the stage's frame; one moved into other units since is a capture of its own
        if cap.bounds is not None and frame_for(*cap.bounds).identity:
            scene = cap.scene
        else:
            cap.warnings.append(f"{cap.root}: the capture records the scene {cap.scene!r}, but its bounds are not "
                                "in the stage's frame; imported as a capture of its own")
    scene = _check_scene(scene, cap.root)
    if on_open:
        on_open(cap)
    vsel = parse_subset(views, cap.rig.n_views, "views")
    lsel = parse_subset(lights, cap.rig.n_lights, "lights")
    W0, H0 = cap.rig.width, cap.rig.height
    Wp, Hp = -(-W0 // TILE) * TILE, -(-H0 // TILE) * TILE
    try:
        rig = _subset_rig(cap.rig, vsel, lsel, Wp, Hp)
    except RigError as e:
        raise InputError(f"{cap.root}: {e}") from None
    # an export of a stage store (a scene named, the cameras of a preset): the suites need the
    # preset's turntable layout and its samples per pixel (the truth is rendered alike)
    preset = _stage_preset(rig) if scene is not None else None
    spp = PRESETS[preset].spp if preset is not None else 1
    settings = AcquireSettings(spp=spp, tile=TILE, keep_raw=keep_raw, target_psnr_db=target, **cap.settings)
    L, V = len(lsel), len(vsel)
    budget.check_memory(f"importing {V} views of {L} lights of {W0}x{H0} pixels",
                        budget.acquire_bytes(L, Wp, Hp, 1) + 6.0 * 4 * L * H0 * W0 * 3 + 4.0 * V * Hp * Wp)
    record = {**cap.describe(), "source": str(Path(src).resolve()), "image_size": [W0, H0],
              "views": vsel.tolist(), "lights": lsel.tolist(), "scene": scene, "stage_preset": preset,
              "masks": cap.mask_source.replace("threshold", f"threshold {mask_threshold:g}")}

    def mask_of(view, where: str) -> np.ndarray:
        mask = view.mask if view.mask is not None else mask_from_images(view.images, mask_threshold)
        if not np.all(np.isfinite(mask)) or not float(mask.max()) > 0:
            raise InputError(f"{cap.root}: {where}: the mask is empty (the camera does not see the object)")
        return _pad(np.asarray(mask, np.float32), Hp, Wp, "edge")

    if out.exists() and not is_srf_store(out):
        raise StoreError(f"refusing to replace {out}: it is not an SRF store")
    part = partial_path(out)
    resumed = False
    if part.exists() and not overwrite:
        store, frame = _resume(part, rig, record, settings, keep_raw)
        resumed = True
    else:
        remove(part)
        # pass 1: the object's place from the cameras and the masks, before any image is
        # written (a near light's images depend on the frame's units)
        if cap.bounds is not None:
            lo, hi = cap.bounds
        else:
            masks = np.empty((V, Hp, Wp), np.float32)
            for i, v in enumerate(vsel):
                m = cap.read_mask(int(v))
                where = f"view {int(v)}"
                if m is not None and not float(np.max(m)) > 0:
                    raise InputError(f"{cap.root}: {where}: the mask is empty (the camera does not see the object)")
                masks[i] = (_pad(np.asarray(m, np.float32), Hp, Wp, "edge") if m is not None
                            else mask_of(cap.read_view(int(v), lsel), where))
                if progress:
                    progress("masks", i + 1, V)
            lo, hi = object_bounds(rig, masks)
            del masks
        frame = frame_for(lo, hi)
        if scene is not None:
            if not frame.identity:
                raise InputError(f"{cap.root}: the capture is said to show the stage's {scene}, but its box "
                                 f"{np.round(lo, 3).tolist()}..{np.round(hi, 3).tolist()} is not in the stage's "
                                 "frame (import it without --scene)")
            if cap.bounds is None:  # the stage's box, which srf acquire carves in
                lo, hi = np.full(3, -STAGE_BOX), np.full(3, STAGE_BOX)
        if rig.near:
            inside = np.all((rig.light_pos >= np.asarray(lo)) & (rig.light_pos <= np.asarray(hi)), axis=-1)
            if inside.any():
                v, j = np.argwhere(inside)[0]
                raise InputError(f"{cap.root}: view {int(vsel[v])}: light {int(lsel[j])} lies inside the object's "
                                 "bounds (a point light must be outside the object)")
        out.parent.mkdir(parents=True, exist_ok=True)
        scene_attrs = ({"name": scene, "builtin": True, "imported": True} if scene is not None
                       else {"name": rig.name, "builtin": False})
        srig = frame.rig_to_store(rig)
        if preset is not None:  # the suites read the turntable's layout from the rig's meta
            srig.meta = {**PRESETS[preset].rig().meta, **srig.meta}
        store = SrfStore.create(part, srig, scene=scene_attrs,
                                preset=None, settings={**settings.as_attrs(), "encode": True},
                                keep_raw=keep_raw, tile=TILE)
        store.group.attrs["import"] = {**record, "frame": frame.to_attrs(),
                                       "bounds_capture": [np.asarray(lo).tolist(), np.asarray(hi).tolist()]}
        store.group.attrs["bounds"] = [((np.asarray(lo) - frame.center) * frame.scale).tolist(),
                                       ((np.asarray(hi) - frame.center) * frame.scale).tolist()]
    # images per unit intensity of the store's lights: a near light's intensity scales with the
    # frame's units (srf.ingest.frame.Frame.gain), a directional light's does not
    unit = 1.0 / frame.gain if rig.near else 1.0
    done = store.views_done()
    todo = np.flatnonzero(~done)
    t0 = time.perf_counter()
    written = 0
    prev_stage = store.stage("acquire") or {}
    saturated = int(prev_stage.get("saturated_pixels", 0))
    if progress:
        progress("import", int(done.sum()), V)
    if max_views is not None:
        todo = todo[:max_views]
    created = not resumed
    # the next view is read (decoded in parallel) while this one is compressed
    reader = ThreadPoolExecutor(max_workers=1)
    ahead = reader.submit(cap.read_view, int(vsel[todo[0]]), lsel) if len(todo) else None
    try:
        for i, v in enumerate(todo):
            view = ahead.result()
            ahead = reader.submit(cap.read_view, int(vsel[todo[i + 1]]), lsel) if i + 1 < len(todo) else None
            saturated += _write_view(store, int(v), int(vsel[v]), view, cap, mask_of, unit, settings,
                                     (Hp, Wp, H0, W0), keep_raw)
            written += 1
            if progress:
                progress("import", int(done.sum()) + written, V)
    except BaseException:
        if ahead is not None:
            ahead.cancel()
        reader.shutdown(wait=True)
        if created and written == 0:  # stopped at its first view: nothing worth resuming
            remove(part)
        raise
    finally:
        if ahead is not None:
            ahead.cancel()
        reader.shutdown(wait=True)
    seconds = time.perf_counter() - t0
    seconds = time.perf_counter() - t0
    total = float(prev_stage.get("seconds", 0.0)) + seconds
    info = {"complete": False, "seconds": total, "saturated_pixels": saturated}
    if not store.views_done().all():
        store.set_stage("acquire", info)
        return ImportResult(part, cap.format, V, written, L, seconds, resumed, cap.warnings)
    store.set_stage("acquire", {**info, "complete": True, "images_per_second": V * L / total if total > 0 else 0.0})
    store.set_stage("codes", {"complete": True, "target_psnr_db": settings.target_psnr_db,
                              "max_rank": store.max_rank()})
    if out.exists():  # --overwrite: the old store goes only once the new one is complete
        remove(out)
    commit(part, out)
    return ImportResult(out, cap.format, V, written, L, seconds, resumed, cap.warnings)


def _write_view(store: SrfStore, v: int, src_v: int, view, cap: Capture, mask_of, unit: float,
                settings: AcquireSettings, sizes: tuple, keep_raw: bool) -> int:
    """Compress and write store view v (capture view src_v); returns its saturated pixels."""
    Hp, Wp, H0, W0 = sizes
    where = f"view {src_v}"
    if not np.all(np.isfinite(view.images)):
        raise InputError(f"{cap.root}: {where}: the images hold non-finite values")
    mask = mask_of(view, where)
    sat = 0 if view.saturated is None else int((view.saturated & (mask[:H0, :W0] > 0)[None]).sum())
    # the padding repeats the border pixels (a mask touching the border keeps touching it, and
    # a look-up there finds the border's colour rather than black)
    images = _pad(view.images * np.float32(unit), Hp, Wp, "edge")
    peak = float(np.abs(images).max())
    if peak > HALF_MAX:
        raise InputError(f"{cap.root}: {where}: reflectance up to {peak:.3g} per unit light intensity, beyond "
                         f"what a store holds ({HALF_MAX:g}): the lights' intensities are too small for "
                         "the images (give them in the images' units and the capture's length units)")
    raw = images.astype(np.float16)  # the codes are made from what a store keeps (as acquire)
    code = codec.encode_view(raw.astype(np.float32), mask, tile=settings.codec_tile,
                             k_max=settings.k_max, target_psnr_db=settings.target_psnr_db)
    store.write_view(v, mask, raw if keep_raw else None, code)
    return sat


def _resume(part: Path, rig: Rig, record: dict, settings: AcquireSettings, keep_raw: bool):
    """The partial store of the same import, and its frame; StoreError when it is another's."""
    try:
        store = SrfStore.open(part, mode="r+", require=())
    except StoreError:
        store = None
    prev = dict(store.attrs.get("import", {})) if store is not None else {}
    frame_attrs = prev.pop("frame", None)
    prev.pop("bounds_capture", None)
    frame = Frame.from_attrs(frame_attrs) if frame_attrs else None
    if not (store is not None and frame is not None and prev == record
            and store.rig.same_as(frame.rig_to_store(rig), tol=1e-12)
            and {k: store.settings.get(k) for k in settings.as_attrs()} == settings.as_attrs()
            and bool(store.settings.get("keep_raw")) == keep_raw):
        raise StoreError(f"{part} holds an unfinished import with other settings; remove it or pass --overwrite")
    return store, frame
