"""The deformation suite: appearance preservation under warps, against the light stage's truth.

``srf eval STORE [STORE ...] --suite deform`` (design §14; the
quantitative version of the paper's Fig. 13). For each store of a builtin scene and each warp of
:data:`WARPS`, the virtual light stage renders the deformed mesh (:meth:`Scene.deformed`:
normals from the warped mesh, tangents carried by the Jacobian, textures at rest positions) at a
novel view (between acquisition cameras) under the static suite's three colored point lights;
srf renders the deformed surfels with each look-up method of :data:`METHODS`:

- ``rotation``: the paper's look-up function L (design §9), the default;
- ``none``: object-space directions used as if undeformed;
- ``inverse-jacobian``: directions mapped by J^-1 and normalized;
- ``fitted-brdf``: a per-surfel parametric BRDF fitted to the reflectance data, shaded with the
  deformed normal (srf.brdf_fit);
- ``undeformed``: a reference, not a method: the undeformed object under the same camera and
  lights against its own ground truth (for the rigid warp, the camera and lights moved back by
  the inverse motion, which is the same relative configuration), i.e. what interpolation alone
  costs.

Each (scene, warp, method) is scored with :func:`srf.metrics.compare_regions`: the static
suite's LDR protocol (exposure k from the ground truth), over the object and over each material
class's pixels. The camera orbits the deformed object's bounding-box center at the static suite's
novel azimuth and elevation, farther out when the warp makes the object larger, so it stays
framed; the point lights keep their places relative to that center.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from srf.errors import InputError
from srf.eval.protocol import GroundTruth, ProgressFn, class_regions, error_map, jsonable, num, num_dict, scene_of
from srf.eval.static import static_cases
from srf.render.lights import PointLight
from srf.rig import Camera
from srf.settings import AcquireSettings

#: Look-up methods compared, then the undeformed reference.
METHODS = ("rotation", "none", "inverse-jacobian", "fitted-brdf")
REFERENCE = "undeformed"


@dataclass(frozen=True)
class WarpCase:
    """A warp of the suite: its label, CLI spec (srf.warps syntax) and the scenes it applies to
    (None: all)."""

    name: str
    spec: str
    rigid: bool = False
    scenes: tuple[str, ...] | None = None


#: The suite's warps: a rigid motion, a 2:1 stretch, the paper's sinusoid, a
#: twist, a bend, and the doll's arm lift (linear-blend skinning). Strong enough that the look-up
#: matters beyond the ~0.5 dB spread of novel-view interpolation: the sinusoid's slope
#: 2 pi a / wavelength is 0.63 and the bend starts below the hem. The stretch is along z (a 2:1
#: stretch along y is reported in the README: there `none` wins on the doll's braids).
WARPS = (
    WarpCase("rigid", "rigid:axis=1/0.5/2,angle=40,translate=0.05/-0.04/0.03", rigid=True),
    WarpCase("stretch", "stretch:factor=2,axis=z"),
    WarpCase("sinusoid", "sinusoid:amplitude=0.1,wavelength=1.0"),
    WarpCase("twist", "twist:angle=90"),
    WarpCase("bend", "bend:angle=75,z0=-1.0,z1=0.8"),
    WarpCase("arm_lift", "skin:rig=doll,arm=left,angle=80", scenes=("doll",)),
)

#: Material classes whose margins the suite's conditions check.
CHECKED_CLASSES = ("specular", "anisotropic")


def _frame(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Bounding-box center and the largest distance of ``points`` from it."""
    c = 0.5 * (points.min(axis=0) + points.max(axis=0))
    return c, float(np.linalg.norm(points - c, axis=1).max())


def _view(base_cam, base_lights, center, scale):
    """The static suite's novel camera and point lights, moved to orbit ``center`` at ``scale``
    times their distance."""
    az, el, dist, fov = (base_cam.azimuth_deg, base_cam.elevation_deg, base_cam.distance,
                         base_cam.fov_deg)
    cam = Camera.orbit(az, el, dist * scale, fov, base_cam.camera.width, base_cam.camera.height,
                       target=center)
    lights = [PointLight(center + scale * np.asarray(l.position), np.asarray(l.rgb) * scale * scale,
                         attenuation=l.attenuation) for l in base_lights]
    return cam, lights


def _moved_back(cam: Camera, lights, Q: np.ndarray, tr: np.ndarray):
    """Camera and point lights seeing the undeformed object as ``cam``/``lights`` see it moved by
    x -> Q x + tr (x_cam = R x + t with x = Q x0 + tr gives R' = R Q, t' = R tr + t)."""
    R = cam.R @ Q
    t = cam.R @ tr + cam.t
    cam0 = Camera(K=cam.K, R=R, t=t, width=cam.width, height=cam.height)
    lights0 = [PointLight(Q.T @ (np.asarray(l.position) - tr), l.rgb, attenuation=l.attenuation)
               for l in lights]
    return cam0, lights0


def run_deform_suite(store_paths, size: tuple[int, int] | None = None, warps=None,
                     methods=METHODS, seed: int = 0, progress: ProgressFn | None = None,
                     figure_dir=None, options=None, spp: int | None = None) -> list[dict]:
    """Run the deformation suite on each store; one record per (scene, warp, material class,
    method), class ``all`` for the whole object.

    size: (W, H) (default: the acquisition size). warps: names from :data:`WARPS` (default all
    that apply to the scene). methods: look-up methods from :data:`METHODS` (the undeformed
    reference is always added). figure_dir: write ``deform_<scene>_<warp>.png`` there (ground
    truth and each method, error maps below). options: base :class:`RenderOptions`.
    """
    from srf import warps as W
    from srf.metrics import compare_regions, exposure_of
    from srf.render import Renderer, RenderOptions
    from srf.store import SrfStore

    if isinstance(store_paths, (str, os.PathLike)):
        store_paths = [store_paths]
    names = [w.name for w in WARPS]
    chosen = names if warps is None else [str(w) for w in warps]
    bad = [w for w in chosen if w not in names]
    if bad:
        raise InputError(f"unknown warp case(s) {', '.join(bad)}; choose from {', '.join(names)}")
    methods = [str(m) for m in methods]
    bad = [m for m in methods if m not in METHODS]
    if bad:
        raise InputError(f"unknown lookup method(s) {', '.join(bad)}; choose from {', '.join(METHODS)}")
    base = RenderOptions() if options is None else options
    if figure_dir is not None:
        figure_dir = Path(figure_dir)
        figure_dir.mkdir(parents=True, exist_ok=True)

    jobs = []
    stores = []
    for path in store_paths:
        store = SrfStore.open(path, require=("acquire", "codes", "impostor"))
        scene_name, scene = scene_of(store)
        stores.append((path, store, scene_name, scene))
        for wc in WARPS:
            if wc.name in chosen and (wc.scenes is None or scene_name in wc.scenes):
                jobs.append((len(stores) - 1, wc))
    if not jobs:
        raise InputError("no warp case applies to these stores")

    records: list[dict] = []
    renderers: dict[tuple[int, str], Renderer] = {}
    for i, (si, wc) in enumerate(jobs):
        path, store, scene_name, scene = stores[si]
        if progress:
            progress(f"{scene_name}/{wc.name}", i, len(jobs))
        gt_spp = int(spp if spp is not None else AcquireSettings.from_attrs(store.settings).spp)
        case = {c.name: c for c in static_cases(store.rig, size, seed)}["point_lights"]
        warp = W.parse_warp(wc.spec)
        dscene = scene.deformed(warp, 0.0)
        c0, r0 = _frame(scene.vertices)
        c1, r1 = _frame(dscene.vertices)
        cam, lights = _view(case.cam, case.lights, c1, max(1.0, r1 / r0))

        t0 = time.perf_counter()
        g = GroundTruth(dscene, gt_spp, store.settings).render(cam, lights)
        gt_s = time.perf_counter() - t0
        mask, k = g.mask, exposure_of(g.images, g.mask)
        regions = class_regions(scene, g.material)
        moved = classes_moved(scene, dscene)
        shown = {}

        def score(method, img, stats, extra, mask=mask, k=k, regions=regions, ref=g.images):
            sc = compare_regions(ref, img, mask, regions, k=k)
            for cls, s in sc.items():
                rec = {"scene": scene_name, "warp": wc.name, "spec": wc.spec, "material": cls,
                       "lookup": method, **{key: float(v) for key, v in s.as_dict().items()},
                       "class_moved": bool(moved.get(cls, True)),
                       "pixels": int(np.count_nonzero((mask > 0.5) & (regions[cls] if cls != "all" else True)))}
                if cls == "all":
                    rec.update({"store": str(path), "exposure_k": float(k), "camera_center": num(cam.center),
                                "stats": num_dict(stats), **extra})
                records.append(rec)

        for method in methods:
            key = (si, method)
            if key not in renderers:
                renderers[key] = Renderer(store, replace(base, lookup=method))
            r = renderers[key]
            d = r.deform(warp, 0.0)
            t0 = time.perf_counter()
            frame = r.render(cam, lights, deformed=d)
            score(method, frame.rgb, frame.stats, {"timing": {"gt_s": gt_s, "render_s": time.perf_counter() - t0}})
            shown[method] = frame.rgb

        # the reference: the undeformed object in the same relative configuration
        rr = renderers.get((si, "rotation")) or Renderer(store, base)
        if wc.rigid:
            x0 = np.zeros((1, 3))
            Q, tr = warp.jacobian(x0, 0.0)[0], warp(x0, 0.0)[0]
            cam0, lights0 = _moved_back(cam, lights, Q, tr)
        else:
            cam0, lights0 = cam, lights
        g0 = GroundTruth(scene, gt_spp, store.settings).render(cam0, lights0)
        f0 = rr.render(cam0, lights0)
        k0 = exposure_of(g0.images, g0.mask)
        score(REFERENCE, f0.rgb, f0.stats, {}, mask=g0.mask, k=k0, regions=class_regions(scene, g0.material),
              ref=g0.images)

        if figure_dir is not None:
            fig = figure_dir / f"deform_{scene_name}_{wc.name}.png"
            write_deform_figure(fig, g.images, [shown[m] for m in methods], mask, k)
    if progress:
        progress("done", len(jobs), len(jobs))
    return records


def classes_moved(scene, dscene) -> dict[str, bool]:
    """Material class -> whether the warp moves any vertex of that class's faces (by more than
    1e-9 of the scene's diagonal): a class it leaves in place has nothing to compare."""
    classes = scene.material_classes
    moved = np.linalg.norm(dscene.vertices - scene.vertices, axis=1) > 1e-9 * scene.diagonal
    out = {}
    for c in dict.fromkeys(classes):
        ids = [i for i, k in enumerate(classes) if k == c]
        verts = np.unique(scene.faces[np.isin(scene.face_material, ids)])
        out[c] = bool(moved[verts].any())
    return out


def write_deform_figure(path, gt_hdr, tests, mask, k, gap: int = 2) -> None:
    """PNG: top row ground truth then each test image (exposure k); bottom row the error maps
    under each test image (black under the ground truth)."""
    from srf.files import write_png
    from srf.viz import to_ldr

    g = to_ldr(gt_hdr, k)
    H, W = mask.shape
    cols = 1 + len(tests)
    sheet = np.full((2 * H + gap, cols * W + (cols - 1) * gap, 3), 0.5, np.float32)
    sheet[:H, :W] = g
    sheet[H + gap:, :W] = 0.0
    for c, img in enumerate(tests, start=1):
        t = to_ldr(np.nan_to_num(img, nan=0.0, posinf=0.0, neginf=0.0), k)
        x0 = c * (W + gap)
        sheet[:H, x0:x0 + W] = t
        sheet[H + gap:, x0:x0 + W] = error_map(g, t, mask)
    write_png(path, sheet)


# --------------------------------------------------------------------------------------------
# Conditions, tables, report
# --------------------------------------------------------------------------------------------


def _lookup_table(records):
    return {(r["scene"], r["warp"], r["material"], r["lookup"]): r for r in records}


def conditions(records: list[dict]) -> list[dict]:
    """The suite's conditions, one row per check with its margin (dB) and whether it is met:

    - rigid warp: ``rotation`` within 0.5 dB of the undeformed reference (same relative
      configuration) and ``none`` clearly worse (by more than 1 dB), over the whole object;
    - every other warp: ``rotation`` beats ``none`` and ``inverse-jacobian`` on the specular and
      anisotropic classes (margin = PSNR difference).
    """
    T = _lookup_table(records)
    out = []
    for scene, warp in dict.fromkeys((r["scene"], r["warp"]) for r in records):
        rigid = any(w.rigid for w in WARPS if w.name == warp)
        if rigid:
            rot, ref, none = (T.get((scene, warp, "all", m)) for m in ("rotation", REFERENCE, "none"))
            if rot and ref:
                d = rot["psnr_db"] - ref["psnr_db"]
                out.append({"scene": scene, "warp": warp, "material": "all",
                            "check": "rotation within 0.5 dB of undeformed", "margin_db": d,
                            "met": bool(abs(d) <= 0.5)})
            if rot and none:
                d = rot["psnr_db"] - none["psnr_db"]
                out.append({"scene": scene, "warp": warp, "material": "all",
                            "check": "none clearly worse (> 1 dB)", "margin_db": d, "met": bool(d > 1.0)})
            continue
        for cls in CHECKED_CLASSES:
            rot = T.get((scene, warp, cls, "rotation"))
            for other in ("none", "inverse-jacobian"):
                o = T.get((scene, warp, cls, other))
                if rot and o:
                    d = rot["psnr_db"] - o["psnr_db"]
                    # a class the warp leaves in place (the arm lift: the belt, the braids)
                    # has nothing to compare: no vertex of it moves, or (records without that
                    # flag) it renders the same with every method
                    same = rot.get("class_moved") is False or (
                        abs(d) < 1e-3 and abs(rot["flip"] - o["flip"]) < 1e-4)
                    out.append({"scene": scene, "warp": warp, "material": cls,
                                "check": f"rotation beats {other}", "margin_db": d,
                                "met": None if same else bool(d > 0)})
    return out


def format_markdown(records: list[dict]) -> str:
    """Markdown: PSNR (dB) / FLIP per (scene, warp, material class) and method, then the
    conditions with their margins."""
    T = _lookup_table(records)
    methods = [m for m in (*METHODS, REFERENCE) if any(r["lookup"] == m for r in records)]
    lines = ["| scene | warp | class | " + " | ".join(methods) + " |",
             "|---|---|---|" + "---:|" * len(methods)]
    for scene, warp, cls in dict.fromkeys((r["scene"], r["warp"], r["material"]) for r in records):
        cells = []
        for m in methods:
            r = T.get((scene, warp, cls, m))
            cells.append("-" if r is None else f"{r['psnr_db']:.2f} / {r['flip']:.3f}")
        name = f"**{cls}**" if cls == "all" else cls
        lines.append(f"| {scene} | {warp} | {name} | " + " | ".join(cells) + " |")
    lines += ["", "PSNR dB / FLIP (LDR protocol of the static suite, novel view, three colored point "
              "lights). `undeformed`: the undeformed object in the same relative configuration.", "",
              "| scene | warp | class | check | margin dB | met |", "|---|---|---|---|---:|---|"]
    for c in conditions(records):
        met = {True: "yes", False: "NO", None: "n/a (not moved)"}[c["met"]]
        lines.append(f"| {c['scene']} | {c['warp']} | {c['material']} | {c['check']} | "
                     f"{c['margin_db']:+.2f} | {met} |")
    return "\n".join(lines) + "\n"


def format_table(records: list[dict]) -> str:
    """Plain text: PSNR per (scene, warp, class) and method."""
    T = _lookup_table(records)
    methods = [m for m in (*METHODS, REFERENCE) if any(r["lookup"] == m for r in records)]
    head = f"{'scene':<10} {'warp':<9} {'class':<12}" + "".join(f" {m[:16]:>16}" for m in methods)
    lines = [head]
    for scene, warp, cls in dict.fromkeys((r["scene"], r["warp"], r["material"]) for r in records):
        row = f"{scene:<10} {warp:<9} {cls:<12}"
        for m in methods:
            r = T.get((scene, warp, cls, m))
            row += f" {'-':>16}" if r is None else f" {r['psnr_db']:>8.2f} {r['flip']:>7.3f}"
        lines.append(row)
    met = conditions(records)
    n = [c for c in met if c["met"] is not None]
    lines.append(f"conditions met: {sum(bool(c['met']) for c in n)} of {len(n)}"
                 f" ({len(met) - len(n)} not applicable)")
    return "\n".join(lines)


def write_report(records: list[dict], json_path=None, markdown_path=None) -> None:
    """JSON (records, conditions) and/or the markdown table, each written atomically."""
    from srf.files import write_text as atomic

    if json_path is not None:
        doc = {"suite": "deform", "protocol": "static suite's LDR protocol per material class; "
               "SSIM and FLIP as means of their per-pixel maps over the class's pixels",
               "conditions": conditions(records), "records": jsonable(records)}
        atomic(json_path, json.dumps(doc, indent=2, allow_nan=False) + "\n")
    if markdown_path is not None:
        atomic(markdown_path, format_markdown(records))
