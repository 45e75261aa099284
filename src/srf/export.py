"""``srf export``: a store's decoded images with its cameras and lights in a standard layout.

The images are the codes decoded under each acquisition light, times that light's RGB intensity
(the radiance a scanner would have recorded), cropped to the capture's image size when the store
was imported, with the cameras in the capture's own frame and units (``attrs["import"]["frame"]``);
``srf import`` of the result gives the same store within codec tolerance (docs/import.md).

Formats: ``folder`` (srf's capture.json layout; float EXR, or 16-bit linear PNG),
``diligent-mv`` (DiLiGenT-MV's layout: one intrinsic matrix, 16-bit PNG, lights in each view's
camera frame) and ``nerf`` (NeRF-style OLAT transforms: one RGBA EXR per view and light, near
point lights only). 16-bit PNG cannot hold HDR values above 1: the images are scaled by one factor
that puts the brightest value at 1, folded into the light intensities the files record.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np

from srf import codec
from srf.errors import InputError
from srf.files import file_digest, write_exr, write_text
from srf.ingest import images as imgio
from srf.ingest.diligent import CALIB, GL_TO_CV, KK_TO_SRF
from srf.ingest.folder import RECORD_FILE
from srf.ingest.frame import Frame
from srf.store import SrfStore

FORMATS = ("folder", "diligent-mv", "nerf")
IMAGE_TYPES = ("exr", "png16")
MARKER = ".srf-export-partial"

ProgressFn = Callable[[int, int], None]


class _Source:
    """The store's views as a capture would hold them (crop, frame, radiance)."""

    def __init__(self, store: SrfStore, views: np.ndarray) -> None:
        from srf.render.ulr import restrict_views

        self.store = store
        self.views = views
        imp = store.attrs.get("import") or {}
        self.frame = Frame.from_attrs(imp.get("frame"))
        self.W, self.H = (int(x) for x in imp.get("image_size", (store.width, store.height)))
        rig = restrict_views(store.rig, np.zeros((1, (store.n_views + 7) // 8), np.uint8), views)[0]
        self.rig = self.frame.rig_to_capture(rig)
        self.units = imp.get("units", "scene units")

    def radiance(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """The i-th exported view: radiance (L, H, W, 3) f4 under each acquisition light, mask
        (H, W) f4."""
        v = int(self.views[i])
        mask = self.store.mask(v)
        refl = codec.decode_view(self.store.code(v), mask)
        rad = refl * self.store.rig.light_rgb[v][:, None, None, :].astype(np.float32)
        return np.maximum(rad[:, : self.H, : self.W], 0.0), mask[: self.H, : self.W].astype(np.float32)

    def bounds(self) -> list | None:
        """The object's box [lo, hi] in the capture's frame (folder layout)."""
        lo, hi = (np.asarray(b, np.float64) for b in self.store.attrs.get("bounds", ([-1.0] * 3, [1.0] * 3)))
        return [(lo / self.frame.scale + self.frame.center).tolist(), (hi / self.frame.scale + self.frame.center).tolist()]

    def scene(self) -> str | None:
        """The builtin scene the capture shows, where the stage's truth applies to it."""
        sc = self.store.attrs.get("scene") or {}
        return sc["name"] if sc.get("builtin") and self.frame.identity else None

    def peak(self, progress: ProgressFn | None) -> float:
        """The brightest decoded value over all views (a pass that decodes every view)."""
        top = 0.0
        V = len(self.views)
        for v in range(V):
            top = max(top, float(self.radiance(v)[0].max()))
            if progress:
                progress(v + 1, 2 * V)
        return top if top > 0 else 1.0


def export_store(path: str | Path, out: str | Path, fmt: str = "folder", image_type: str = "exr",
                 progress: ProgressFn | None = None, views: str | None = None, truth: bool = False,
                 truth_progress: ProgressFn | None = None) -> Path:
    """Write the store at ``path`` into the folder ``out`` in format ``fmt``; returns ``out``.
    ``views``: a subset (:func:`srf.ingest.pipeline.parse_subset`). ``truth``: also render the
    stage's ground truth of novel views, novel lights and deformed poses into ``out/truth``
    (:mod:`srf.truth`; a store of a builtin scene), ``truth_progress`` its progress."""
    from srf.ingest.pipeline import parse_subset

    if fmt not in FORMATS:
        raise InputError(f"unknown export format {fmt!r} (choose {', '.join(FORMATS)})")
    if image_type not in IMAGE_TYPES:
        raise InputError(f"unknown image type {image_type!r} (choose {', '.join(IMAGE_TYPES)})")
    if fmt == "diligent-mv" and image_type != "png16":
        raise InputError("the diligent-mv format holds 16-bit PNG images (--images png16)")
    out = Path(out).resolve()  # "." has no name to put ".partial" after
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise InputError(f"{out} is not an empty folder (export writes a new one)")
    store = SrfStore.open(path, require=("acquire", "codes"))
    src = _Source(store, parse_subset(views, store.n_views, "views"))
    if fmt == "nerf" and image_type != "exr":
        raise InputError("the nerf export writes RGBA EXR images (--images exr)")
    if fmt == "nerf" and not store.rig.near:
        raise InputError("the nerf layout holds point lights (pl_pos); this store's lights are directional "
                         "(acquire with a rig whose lights have positions, docs/rig.md)")
    if fmt == "diligent-mv" and store.rig.near:
        raise InputError("the diligent-mv format holds directional lights; this store's are near point lights")
    if fmt == "diligent-mv" and not np.allclose(src.rig.K, src.rig.K[:1]):
        raise InputError("the diligent-mv format holds one intrinsic matrix; the store's cameras differ")
    if truth:
        from srf.truth import check_truth_store

        check_truth_store(store)  # before any image is written
    # written into a sibling and renamed when complete: a failed export leaves no folder that
    # looks like a capture (the marker lets a rerun remove what an earlier one left)
    part = out.with_name(out.name + ".partial")
    if part.exists():
        if not (part / MARKER).is_file():
            raise InputError(f"{part} exists and was not written by srf export; remove it")
        shutil.rmtree(part)
    part.mkdir(parents=True)
    (part / MARKER).touch()

    def write(source, folder: Path, prog) -> None:
        scale = 1.0 / source.peak(prog) if image_type == "png16" else 1.0
        folder.mkdir(parents=True, exist_ok=True)
        {"folder": lambda: _folder(source, folder, image_type, scale, prog),
         "diligent-mv": lambda: _diligent(source, folder, scale, prog),
         "nerf": lambda: _nerf(source, folder, prog)}[fmt]()

    write(src, part, progress)
    if truth:
        from srf.truth import write_truth

        write_truth(store, part / "truth", write, truth_progress)
    (part / MARKER).unlink()
    if out.exists():
        # an existing empty folder (it may be the working directory) keeps its identity: the
        # export moves into it, its index files (capture.json, transforms) last
        for child in sorted(part.iterdir(), key=lambda c: c.suffix == ".json"):
            child.replace(out / child.name)
        part.rmdir()
    else:
        part.replace(out)
    return out


def _write(path: Path, rgb: np.ndarray, image_type: str) -> None:
    if image_type == "exr":
        write_exr(path, rgb)
    else:
        imgio.write_png16(path, rgb)


def _steps(src: _Source, image_type: str):
    V = len(src.views)
    return (V, 2 * V) if image_type == "png16" else (0, V)


def _folder(src: _Source, out: Path, image_type: str, scale: float, progress) -> None:
    rig = src.rig
    ext = "exr" if image_type == "exr" else "png"
    cameras = []
    first, total = _steps(src, image_type)
    shared = rig.shared_lights

    def light_set(v: int) -> list[dict]:
        return [{**({"position": rig.light_pos[v, i].tolist()} if rig.near
                    else {"direction": rig.light_dir[v, i].tolist()}),
                 "rgb": (rig.light_rgb[v, i] * scale).tolist()}
                for i in range(rig.n_lights)]

    for v in range(rig.n_views):
        rad, mask = src.radiance(v)
        names = [f"images/view_{v:03d}/light_{li:03d}.{ext}" for li in range(rig.n_lights)]
        for li, name in enumerate(names):
            _write(out / name, rad[li] * scale, image_type)
        mname = f"masks/view_{v:03d}.{ext}"
        if image_type == "exr":
            write_exr(out / mname, np.repeat(mask[..., None], 3, axis=2))
        else:
            imgio.write_mask_png(out / mname, mask)
        cam = {"name": f"view_{v:03d}", "K": rig.K[v].tolist(), "R": rig.R[v].tolist(), "t": rig.t[v].tolist(),
               "width": src.W, "height": src.H, "images": names, "mask": mname}
        if not shared:
            cam["lights"] = light_set(v)
        cameras.append(cam)
        if progress:
            progress(first + v + 1, total)
    doc = {"srf_capture": 1, "name": rig.name, "units": src.units, "color": {"encoding": "linear"}}
    if shared:
        doc["lights"] = light_set(0)
    doc.update(_record(src))
    doc["cameras"] = cameras
    write_text(out / "capture.json", json.dumps(doc, indent=1) + "\n")


def _record(src: _Source) -> dict:
    """The store's box, build settings and scene: capture.json's keys in the folder layout, the
    export record beside the other layouts (``srf.ingest.folder.RECORD_FILE``), so that an
    import carves its hull as the store's was."""
    doc = {}
    if src.bounds() is not None:
        doc["bounds"] = src.bounds()
    st = src.store.settings
    doc["settings"] = {k: st[k] for k in ("hull_resolution", "surfel_spacing_px") if k in st}
    if src.scene() is not None:  # the stage's truth applies to the import
        doc["scene"] = src.scene()
    if "target_psnr_db" in st:  # decoded codes encoded again: keep the store's detail
        doc["codec_psnr_db"] = float(st["target_psnr_db"])
    return doc


def _write_record(src: _Source, folder: Path, files: dict[str, Path]) -> None:
    """The export record beside a layout's ``files`` (name -> the file's path now; the names
    are relative to ``folder``, where the importer finds them)."""
    doc = {"srf_export": 1, "files": {name: file_digest(p) for name, p in files.items()}, "units": src.units,
           **_record(src)}
    write_text(folder / RECORD_FILE, json.dumps(doc, indent=1) + "\n")


def _diligent(src: _Source, out: Path, scale: float, progress) -> None:
    import scipy.io

    rig = src.rig
    obj = out / "mvpmsData" / f"{rig.name}PNG"
    first, total = _steps(src, "png16")
    mat = {"KK": rig.K[0] - KK_TO_SRF}
    for v in range(rig.n_views):
        folder = obj / f"view_{v + 1:02d}"
        rad, mask = src.radiance(v)
        for li in range(rig.n_lights):
            imgio.write_png16(folder / f"{li + 1:03d}.png", rad[li] * scale)
        imgio.write_mask_png(folder / "mask.png", mask)
        d_gl = rig.light_dir[v] @ rig.R[v].T @ GL_TO_CV  # rows: GL_TO_CV (R d)
        write_text(folder / "light_directions.txt", "".join(f"{x:.9f} {y:.9f} {z:.9f}\n" for x, y, z in d_gl))
        write_text(folder / "light_intensities.txt",
                   "".join(f"{r:.9g} {g:.9g} {b:.9g}\n" for r, g, b in rig.light_rgb[v] * scale))
        mat[f"Rc_{v + 1}"] = rig.R[v]
        mat[f"Tc_{v + 1}"] = rig.t[v].reshape(3, 1)
        if progress:
            progress(first + v + 1, total)
    obj.mkdir(parents=True, exist_ok=True)
    tmp = obj / (CALIB + ".tmp")
    scipy.io.savemat(str(tmp), mat)
    _write_record(src, obj, {CALIB: tmp})
    tmp.replace(obj / CALIB)


def _nerf(src: _Source, out: Path, progress) -> None:
    """One frame per (view, light): an RGBA EXR (alpha: the mask), the OpenGL camera-to-world
    matrix, the light's position and intensity; all views in transforms_train.json."""
    rig = src.rig
    K = rig.K
    frames = []
    same = (np.allclose(K, K[:1]) and np.isclose(K[0, 0, 0], K[0, 1, 1]) and np.isclose(K[0, 0, 2], 0.5 * src.W)
            and np.isclose(K[0, 1, 2], 0.5 * src.H))
    for v in range(rig.n_views):
        rad, mask = src.radiance(v)
        c2w = np.eye(4)
        c2w[:3, :3] = rig.R[v].T @ np.diag([1.0, -1.0, -1.0])  # OpenCV camera axes -> OpenGL
        c2w[:3, 3] = rig.camera(v).center
        for li in range(rig.n_lights):
            name = f"images/view_{v:03d}_light_{li:03d}"
            write_exr(out / f"{name}.exr", rad[li], alpha=mask)
            fr = {"file_path": name, "transform_matrix": c2w.tolist(), "pl_pos": rig.light_pos[v, li].tolist(),
                  "pl_intensity": rig.light_rgb[v, li].tolist()}
            if not same:
                fr.update({"fl_x": float(K[v, 0, 0]), "fl_y": float(K[v, 1, 1]), "cx": float(K[v, 0, 2]),
                           "cy": float(K[v, 1, 2])})
            frames.append(fr)
        if progress:
            progress(v + 1, rig.n_views)
    doc = {"w": src.W, "h": src.H}
    if same:
        doc["camera_angle_x"] = float(2.0 * np.arctan(0.5 * src.W / K[0, 0, 0]))
    doc["frames"] = frames
    tmp = out / "transforms_train.json.tmp"
    write_text(tmp, json.dumps(doc, indent=1) + "\n")
    _write_record(src, out, {"transforms_train.json": tmp})
    tmp.replace(out / "transforms_train.json")
