"""The static accuracy suite: srf renders of an undeformed store against the light stage's truth.

``srf eval STORE --suite static`` (design §14). The store
must hold a builtin scene (``attrs["scene"]["name"]``), so the virtual light stage can render the
ground truth of any camera and lights. Cases, on the store's rig:

- ``captured``: an acquisition camera under an acquisition light (a frontal-ish, well-lit pair).
  Reproduces captured data, so it checks that every stage is registered exactly; its record
  splits the error: the acquisition image decoded from the codes against the truth
  (``codes_vs_truth``, the codec's loss) and the render against that decoded image
  (``render_vs_codes``, the renderer's registration);
- ``novel_view``: a camera midway between acquisition cameras (turntable azimuth midway between
  two steps, elevation midway between two camera arcs, same distance and field of view) under
  the captured case's acquisition light;
- ``novel_light``: the captured camera under a directional light midway between acquisition
  lights (azimuth midway between two rotations, elevation midway between two arcs);
- ``novel_both``: the novel camera under the novel light;
- ``point_lights``: three colored point lights (warm key, cool fill, magenta top) 2 to 3 units
  from the object, at the novel view; ground truth with the stage's point lights;
- ``env``: the builtin ``studio`` map at the novel view (the renderer's default path, which for
  the undeformed object projects the map onto the acquisition lights), against the stage lit by
  ``env_gt_lights`` (1024 by default) directional lights sampled from the map;
- ``env_paths``: the renderer's two environment paths (``env_path="project"`` as reference,
  ``"sample"`` under test) against each other at the novel view, with the relative difference of
  their mean radiance over the object.

Every case is scored by :func:`srf.metrics.compare`: both images tone-mapped with the ground
truth's exposure k (99.5th percentile over object pixels -> 1), ``clip(srgb(k hdr), 0, 1)``,
PSNR and FLIP over the ground truth's object mask, SSIM (Gaussian, sigma 1.5) over its bounding
box. Records carry the camera, the lights, timings, the renderer's frame statistics and the
targets; :func:`write_report` writes them as JSON.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from srf.errors import InputError
from srf.eval.protocol import (
    GroundTruth,
    ProgressFn,
    error_map,
    jsonable,
    num,
    num_dict,
    per_class_psnr,
    scene_of,
    stage_lights,
)
from srf.render.envmap import EnvironmentMap
from srf.render.lights import DirectionalLight, PointLight
from srf.rig import Camera, Rig, direction_from_angles
from srf.settings import AcquireSettings

CASES = ("captured", "novel_view", "novel_light", "novel_both", "point_lights", "env", "env_paths")
"""The cases of the static suite, in the order they run."""

TARGETS: dict[str, dict[str, float]] = {
    "captured": {"psnr_db": 36.0},
    "novel_view": {"psnr_db": 30.0, "flip": 0.10},
    "novel_light": {"psnr_db": 30.0, "flip": 0.10},
    "novel_both": {"psnr_db": 30.0, "flip": 0.10},
    "point_lights": {"psnr_db": 30.0, "flip": 0.10},
    "env": {"psnr_db": 30.0, "flip": 0.10},
    "env_paths": {"psnr_db": 30.0, "mean_radiance_rel_diff": 0.02},
}
"""The targets per case (design §14): ``psnr_db`` and ``ssim`` are lower bounds, ``flip`` and
``mean_radiance_rel_diff`` upper bounds."""

_LOWER_IS_BETTER = ("flip", "mean_radiance_rel_diff")

# Where the cases sit on a turntable rig (degrees): the captured camera is the acquisition camera
# nearest this azimuth (a three-quarter front view: the doll faces +X) and elevation, and its
# light the acquisition light nearest CAPTURED_LIGHT_OFFSET from the camera (key-light style:
# a little to the side of and above the camera, so the lit side faces the camera).
CAPTURED_AZIMUTH = 30.0
CAPTURED_ELEVATION = 25.0
CAPTURED_LIGHT_OFFSET = (20.0, 30.0)  # (azimuth added to the camera's, absolute elevation)
ENV_MAP = "studio"


# --------------------------------------------------------------------------------------------
# Cases
# --------------------------------------------------------------------------------------------


@dataclass
class CameraSpec:
    """A case's camera and where it sits (degrees; ``view`` the acquisition view it is, if any)."""

    camera: Camera
    azimuth_deg: float | None
    elevation_deg: float | None
    distance: float
    fov_deg: float | None
    view: int | None

    def describe(self) -> dict:
        return {"view": self.view, "azimuth_deg": num(self.azimuth_deg),
                "elevation_deg": num(self.elevation_deg), "distance": num(self.distance),
                "fov_deg": num(self.fov_deg), "width": self.camera.width,
                "height": self.camera.height, "center": num(self.camera.center)}


@dataclass
class Case:
    """One case: what the renderer gets and what the light stage renders as ground truth.

    ``lights`` (srf.render.lights objects) and ``env`` go to the renderer; ``gt`` is "directional",
    "point" or "env" (the stage's lights are built from ``lights`` / ``env``); ``reference`` is
    the renderer's options for the reference image of ``env_paths`` (None: the stage).
    """

    name: str
    cam: CameraSpec
    lights: list = field(default_factory=list)
    env: EnvironmentMap | None = None
    gt: str = "directional"
    options: dict = field(default_factory=dict)
    reference: dict | None = None
    light_info: list = field(default_factory=list)


def resize_camera(cam: Camera, width: int, height: int) -> Camera:
    """The same camera (pose, field of view) with an image of ``width x height`` pixels."""
    sx, sy = width / cam.width, height / cam.height
    K = cam.K.copy()
    K[0] *= sx
    K[1] *= sy
    return Camera(K=K, R=cam.R, t=cam.t, width=int(width), height=int(height))


def _turntable(rig: Rig) -> dict:
    tt = rig.meta.get("turntable") if rig.meta else None
    if not tt:
        raise InputError("the static suite needs a turntable rig (store.rig.meta['turntable']); "
                         "this store's rig has none")
    return tt


def _nearest(values, x) -> int:
    return int(np.argmin(np.abs(np.asarray(values, np.float64) - x)))


def _wrap_dist(a, b) -> float:
    return abs((a - b + 180.0) % 360.0 - 180.0)


def _midway_index(values, i: int) -> tuple[float, int]:
    """Midpoint between values[i] and its neighbour (the next one, or the previous at the end)."""
    j = i + 1 if i + 1 < len(values) else i - 1
    if j < 0:
        return float(values[i]), i
    return 0.5 * (float(values[i]) + float(values[j])), j


def static_cases(rig: Rig, size: tuple[int, int] | None = None, seed: int = 0,
                 env_gt_lights: int = 1024) -> list[Case]:
    """The cases of the suite on ``rig`` (a turntable rig), images of ``size`` (W, H) pixels
    (default: the acquisition size)."""
    tt = _turntable(rig)
    els = [float(e) for e in tt["camera_elevations_deg"]]
    steps = int(tt["steps"])
    az0 = float(tt["azimuth0_deg"])
    dist, fov = float(tt["distance"]), float(tt["fov_deg"])
    lel = [float(e) for e in tt["light_elevations_deg"]]
    rots = int(tt["light_rotations"])
    laz0 = float(tt["light_azimuth0_deg"])
    W, H = (rig.width, rig.height) if size is None else (int(size[0]), int(size[1]))
    if W < 8 or H < 8:
        raise InputError(f"image size must be at least 8 x 8, got {W} x {H}")

    # captured: the acquisition camera nearest (CAPTURED_AZIMUTH, CAPTURED_ELEVATION)
    step_deg = 360.0 / steps
    cam_az = [az0 + step_deg * s for s in range(steps)]
    s_c = int(np.argmin([_wrap_dist(a, CAPTURED_AZIMUTH) for a in cam_az]))
    e_c = _nearest(els, CAPTURED_ELEVATION)
    view = s_c * len(els) + e_c
    cap_cam = CameraSpec(resize_camera(rig.camera(view), W, H), cam_az[s_c], els[e_c], dist, fov, view)

    # its light: the acquisition light nearest the key-light direction
    want = direction_from_angles(cam_az[s_c] + CAPTURED_LIGHT_OFFSET[0], CAPTURED_LIGHT_OFFSET[1])
    ldirs = rig.light_dir[view]
    j_c = int(np.argmax(ldirs @ want))
    r_c, le_c = divmod(j_c, len(lel))
    if rig.near:
        # a near capture's image is lit by its lamp at a finite distance: the captured case is
        # that lamp (a directional light along its direction is a novel light there)
        cap_light = PointLight(rig.light_pos[view, j_c], rig.light_rgb[view, j_c])
        cap_info = [{"kind": "point", "acquisition_light": j_c, "position": num(rig.light_pos[view, j_c]),
                     "azimuth_deg": laz0 + 360.0 * r_c / rots, "elevation_deg": lel[le_c],
                     "rgb": num(rig.light_rgb[view, j_c])}]
    else:
        cap_light = DirectionalLight(ldirs[j_c], rig.light_rgb[view, j_c])
        cap_info = [{"kind": "directional", "acquisition_light": j_c, "direction": num(ldirs[j_c]),
                     "azimuth_deg": laz0 + 360.0 * r_c / rots, "elevation_deg": lel[le_c],
                     "rgb": num(rig.light_rgb[view, j_c])}]

    # novel camera: azimuth midway to the next step, elevation midway to a neighbouring arc
    nv_az = cam_az[s_c] + 0.5 * step_deg
    nv_el, _ = _midway_index(els, e_c)
    nv_cam = CameraSpec(Camera.orbit(nv_az, nv_el, dist, fov, W, H), nv_az, nv_el, dist, fov, None)

    # novel light: azimuth midway to the next rotation, elevation midway to a neighbouring arc
    l_az = laz0 + 360.0 * r_c / rots + 0.5 * 360.0 / rots
    l_el, _ = _midway_index(lel, le_c)
    nl_dir = direction_from_angles(l_az, l_el)
    nl = DirectionalLight(nl_dir)
    nl_info = [{"kind": "directional", "direction": num(nl_dir), "azimuth_deg": l_az,
                "elevation_deg": l_el, "rgb": [1.0, 1.0, 1.0],
                "nearest_acquisition_light_deg": float(np.degrees(np.arccos(np.clip(
                    np.max(ldirs @ nl_dir), -1.0, 1.0))))}]

    # point lights around the novel view: (azimuth offset, elevation, distance, color)
    pts = []
    p_info = []
    for name, daz, el, d, rgb in (("warm key", 35.0, 35.0, 2.5, (1.0, 0.72, 0.45)),
                                  ("cool fill", -50.0, 10.0, 3.0, (0.35, 0.55, 1.0)),
                                  ("magenta top", -10.0, 65.0, 2.2, (0.8, 0.25, 0.7))):
        pos = d * direction_from_angles(nv_az + daz, el)
        # intensity so each light gives its color's irradiance at the object's center
        I = np.asarray(rgb) * d * d
        pts.append(PointLight(pos, I))
        p_info.append({"kind": "point", "name": name, "position": num(pos), "rgb": num(I),
                       "distance": d, "attenuation": [0.0, 0.0, 1.0]})

    env = EnvironmentMap.builtin(ENV_MAP)
    env_info = [{"kind": "environment", "map": ENV_MAP, "gt_directional_lights": int(env_gt_lights),
                 "gt_seed": int(seed) + 1}]
    return [
        Case("captured", cap_cam, [cap_light], light_info=cap_info),
        Case("novel_view", nv_cam, [cap_light], light_info=cap_info),
        Case("novel_light", cap_cam, [nl], light_info=nl_info),
        Case("novel_both", nv_cam, [nl], light_info=nl_info),
        Case("point_lights", nv_cam, pts, gt="point", light_info=p_info),
        Case("env", nv_cam, env=env, gt="env", light_info=env_info),
        Case("env_paths", nv_cam, env=env, gt="none", options={"env_path": "sample"},
             reference={"env_path": "project"}, light_info=[{"kind": "environment", "map": ENV_MAP}]),
    ]


# --------------------------------------------------------------------------------------------
# Ground truth
# --------------------------------------------------------------------------------------------


def _case_lights(case: Case, seed: int, env_gt_lights: int):
    """The stage's lights for a case's ground truth: its lights, or its environment sampled
    into ``env_gt_lights`` directional lights."""
    from srf.capture.stage import DirectionalLights

    if case.gt in ("directional", "point"):
        return stage_lights(case.lights)
    if case.gt == "env":
        dirs, rgb = case.env.to_directional(int(env_gt_lights), seed=int(seed) + 1)
        return DirectionalLights(dirs, rgb)
    raise InputError(f"case {case.name}: no stage lights for ground truth {case.gt!r}")


# --------------------------------------------------------------------------------------------
# Suite
# --------------------------------------------------------------------------------------------


def _meets(case: str, rec: dict) -> bool | None:
    t = TARGETS.get(case)
    if not t:
        return None
    ok = True
    for key, bound in t.items():
        val = rec.get(key)
        if val is None or not np.isfinite(val):
            return False
        ok &= (val <= bound) if key in _LOWER_IS_BETTER else (val >= bound)
    return bool(ok)


def _mean_radiance(img: np.ndarray, mask: np.ndarray) -> np.ndarray:
    m = mask > 0.5
    return np.asarray(img, np.float64)[m].mean(axis=0) if m.any() else np.full(3, np.nan)


def _luma(rgb) -> float:
    return float(np.dot(np.asarray(rgb, np.float64), [0.2126, 0.7152, 0.0722]))


def run_static_suite(store_path, size: tuple[int, int] | None = None, cases=None, seed: int = 0,
                     progress: ProgressFn | None = None, figure_dir=None, options=None,
                     env_gt_lights: int = 1024, spp: int | None = None) -> list[dict]:
    """Run the static accuracy suite on the store at ``store_path``; one record per case.

    size: (W, H) of the images (default: the acquisition size). cases: names from
    :data:`CASES` (default all, in that order). seed: seeds the ground truth's sampling of the
    environment map (``to_directional(env_gt_lights, seed + 1)``). progress(case, done, total)
    is called before each case and once at the end. figure_dir: write ``<case>.png`` there
    (ground truth | render | error map, tone-mapped with the case's k). options: a
    :class:`srf.render.RenderOptions` for the renderer (the cases' own settings override its
    ``env_path``). env_gt_lights: directional lights of the environment's ground truth (fewer
    than 512 leave the truth's own sampling error visible).
    spp: samples per pixel side of the stage (default: the store's acquisition setting).

    Each record: ``case``, ``psnr_db``, ``ssim``, ``flip``, ``exposure_k``, ``mask_pixels``,
    ``camera`` (where it sits), ``lights``, ``options`` (the renderer's), ``timing``
    (``gt_s``, ``render_s``, seconds), ``stats`` (the renderer's frame statistics),
    ``targets`` and ``meets_targets``; env_paths adds ``mean_radiance_*``.
    """
    from srf.metrics import compare, exposure_of
    from srf.render import Renderer, RenderOptions
    from srf.store import SrfStore

    names = list(CASES) if cases is None else [str(c) for c in cases]
    bad = [c for c in names if c not in CASES]
    if bad:
        raise InputError(f"unknown case(s) {', '.join(bad)}; choose from {', '.join(CASES)}")
    if not names:
        raise InputError("no cases to run")
    if size is not None:
        if len(size) != 2 or not all(isinstance(s, (int, np.integer)) and s >= 8 for s in size):
            raise InputError(f"size must be two integers (W, H) >= 8, got {size!r}")
    if not isinstance(env_gt_lights, (int, np.integer)) or env_gt_lights < 1:
        raise InputError(f"env_gt_lights must be a positive integer, got {env_gt_lights!r}")
    base = RenderOptions() if options is None else options
    if not isinstance(base, RenderOptions):
        raise InputError(f"options must be a RenderOptions, got {type(base).__name__}")

    store = SrfStore.open(store_path, require=("acquire", "codes", "impostor"))
    # env_paths compares the projection, which needs one set of directional acquisition lights
    if "env_paths" in names and (store.rig.near or not store.rig.shared_lights):
        if cases is None:
            names.remove("env_paths")
        else:
            raise InputError("case env_paths compares the environment projection, which needs one set of "
                             "directional acquisition lights; this store has "
                             f"{'near point lights' if store.rig.near else 'a light set per view'}")
    scene_name, scene = scene_of(store)
    all_cases = {c.name: c for c in static_cases(store.rig, size, seed, env_gt_lights)}
    todo = [all_cases[n] for n in names]
    gt_spp = int(spp if spp is not None else AcquireSettings.from_attrs(store.settings).spp)
    gt = GroundTruth(scene, gt_spp, store.settings)
    if figure_dir is not None:
        figure_dir = Path(figure_dir)
        figure_dir.mkdir(parents=True, exist_ok=True)

    renderers: dict[str, Renderer] = {}

    def renderer(over: dict) -> tuple[Renderer, RenderOptions]:
        opt = replace(base, **over)
        key = json.dumps(asdict(opt), sort_keys=True)
        if key not in renderers:
            renderers[key] = Renderer(store, opt)
        return renderers[key], opt

    # compile the kernels once, outside the timings (cached by Numba across runs)
    t0 = time.perf_counter()
    r0, _ = renderer({})
    warm_cam = resize_camera(todo[0].cam.camera, 16, 16)
    r0.render(warm_cam, lights=[DirectionalLight([0.0, 0.0, 1.0])])
    warmup_s = time.perf_counter() - t0

    records = []
    for i, case in enumerate(todo):
        if progress:
            progress(case.name, i, len(todo))
        cam = case.cam.camera
        rec: dict = {"case": case.name}
        t0 = time.perf_counter()
        material = None
        if case.reference is None:
            g = gt.render(cam, _case_lights(case, seed, env_gt_lights))
            ref_img, mask, material = g.images, g.mask, g.material
            ref_black = ref_img  # the stage's images are premultiplied by coverage
            gt_stats = {k: num(v) for k, v in g.stats.items()}
            ref_label = "light stage"
        else:
            rr, ropt = renderer(case.reference)
            rf = rr.render(cam, lights=case.lights, env=case.env)
            ref_img, mask = rf.rgb, gt.mask(cam)
            ref_black = rf.over_black
            material = gt.material(cam)
            gt_stats = {"reference_options": asdict(ropt), "reference_stats": num_dict(rf.stats)}
            ref_label = f"renderer {case.reference}"
        gt_s = time.perf_counter() - t0

        r, opt = renderer(case.options)
        t0 = time.perf_counter()
        frame = r.render(cam, lights=case.lights, env=case.env)
        render_s = time.perf_counter() - t0

        k = exposure_of(ref_img, mask)
        sc = compare(ref_img, frame.rgb, mask, k=k)
        rec.update(sc.as_dict())
        # the frame as a viewer sees it, composited by its coverage: the silhouettes' and the
        # coverage's errors count too (the scores above take the radiance where covered)
        rec["over_black"] = compare(ref_black, frame.over_black, mask, k=k).as_dict()
        rec.update({
            "scene": scene_name, "store": str(store_path), "reference": ref_label,
            "exposure_k": float(k), "mask_pixels": int(np.count_nonzero(mask > 0.5)),
            "coverage_iou": _iou(frame.alpha, mask),
            "per_material": per_class_psnr(ref_img, frame.rgb, mask, material, k, scene),
            "camera": case.cam.describe(), "lights": case.light_info,
            "options": asdict(opt),
            "timing": {"gt_s": gt_s, "render_s": render_s, "warmup_s": warmup_s if i == 0 else 0.0},
            "gt_stats": gt_stats, "stats": num_dict(frame.stats),
        })
        split = _codec_split(store, case, ref_img, frame.rgb, mask, k)
        if split is not None:
            rec.update(split)
        if case.name == "env_paths":
            mp, ms = _mean_radiance(ref_img, mask), _mean_radiance(frame.rgb, mask)
            rec["mean_radiance_project"] = num(mp)
            rec["mean_radiance_sample"] = num(ms)
            rec["mean_radiance_rel_diff"] = abs(_luma(ms) - _luma(mp)) / max(_luma(mp), 1e-30)
            rec["mean_radiance_rel_diff_rgb"] = num(np.abs(ms - mp) / np.maximum(mp, 1e-30))
        rec["targets"] = TARGETS.get(case.name, {})
        rec["meets_targets"] = _meets(case.name, rec)
        for key in ("psnr_db", "ssim", "flip"):
            rec[key] = float(rec[key])
        if figure_dir is not None:
            path = figure_dir / f"{case.name}.png"
            write_figure(path, ref_img, frame.rgb, mask, k)
            rec["figure"] = str(path)
        records.append(rec)
    if progress:
        progress("done", len(todo), len(todo))
    return records


def _codec_split(store, case: Case, ref, test, mask, k) -> dict | None:
    """For a case that is one acquisition image (an acquisition camera at the acquisition size
    under one acquisition light): that image decoded straight from the store's codes, scored
    against the ground truth (``codes_vs_truth``: what the codec alone loses) and as the reference
    for the render (``render_vs_codes``: what camera selection, look-up, shading and splatting
    lose, i.e. how exactly the stages are registered). Same protocol and k as the case. None for
    any other case."""
    from srf.codec import relight_view
    from srf.metrics import compare

    cam, v = case.cam.camera, case.cam.view
    info = case.light_info
    if (v is None or len(info) != 1 or "acquisition_light" not in info[0]
            or (cam.width, cam.height) != (store.width, store.height)):
        return None
    j = int(info[0]["acquisition_light"])
    w = np.zeros((store.n_lights, 3), np.float32)
    w[j] = store.rig.light_rgb[v, j]
    decoded = relight_view(store.code(v), w)
    return {"codes_vs_truth": compare(ref, decoded, mask, k=k).as_dict(),
            "render_vs_codes": compare(decoded, test, mask, k=k).as_dict()}


def _iou(alpha: np.ndarray, mask: np.ndarray) -> float:
    a, m = np.asarray(alpha) > 0.5, np.asarray(mask) > 0.5
    u = np.count_nonzero(a | m)
    return float(np.count_nonzero(a & m) / u) if u else float("nan")


# --------------------------------------------------------------------------------------------
# Output
# --------------------------------------------------------------------------------------------

def write_figure(path, gt_hdr: np.ndarray, test_hdr: np.ndarray, mask: np.ndarray, k: float,
                 gap: int = 2) -> None:
    """PNG: ground truth | render | error map, both images tone-mapped with exposure k."""
    from srf.files import write_png
    from srf.viz import to_ldr

    g = to_ldr(gt_hdr, k)
    t = to_ldr(np.nan_to_num(test_hdr, nan=0.0, posinf=0.0, neginf=0.0), k)
    H, W = mask.shape
    sheet = np.full((H, 3 * W + 2 * gap, 3), 0.5, np.float32)
    for c, img in enumerate((g, t, error_map(g, t, mask))):
        sheet[:, c * (W + gap):c * (W + gap) + W] = img
    write_png(path, sheet)


def summary(records: list[dict]) -> dict:
    """Case -> (psnr_db, ssim, flip, meets_targets), and whether every case met its targets."""
    rows = {r["case"]: {k: num(r.get(k)) for k in ("psnr_db", "ssim", "flip", "meets_targets")}
            for r in records}
    return {"cases": rows, "all_met": all(r.get("meets_targets") is not False for r in records)}


def write_report(records: list[dict], json_path) -> Path:
    """Write the records (and a summary) as JSON to ``json_path``, atomically; non-finite numbers
    become null. Returns the path."""
    path = Path(json_path)
    doc = {"suite": "static", "protocol": "ldr = clip(srgb(k * hdr), 0, 1), k: gt p99.5 over the "
           "object -> 1; PSNR and FLIP over the gt mask, SSIM (gaussian, sigma 1.5) over its bbox",
           "summary": summary(records), "records": jsonable(records)}
    from srf.files import write_text

    return write_text(path, json.dumps(doc, indent=2, allow_nan=False) + "\n")


def format_table(records: list[dict]) -> str:
    """A plain-text table of the records (case, PSNR, SSIM, FLIP, target met)."""
    lines = [f"{'case':<14} {'psnr_db':>8} {'ssim':>7} {'flip':>7}  target"]
    for r in records:
        met = {True: "met", False: "MISSED", None: "-"}[r.get("meets_targets")]
        extra = ""
        if "mean_radiance_rel_diff" in r:
            extra = f"  (mean radiance {100 * r['mean_radiance_rel_diff']:.2f} %)"
        lines.append(f"{r['case']:<14} {r['psnr_db']:>8.2f} {r['ssim']:>7.4f} {r['flip']:>7.4f}"
                     f"  {met}{extra}")
    black = [f"{r['case']} {r['over_black']['psnr_db']:.2f}" for r in records if "over_black" in r]
    if black:
        lines.append("over black (the frame composited by its coverage), dB: " + ", ".join(black))
    for r in records:
        if "codes_vs_truth" in r:
            lines.append(f"{r['case']}: codes alone {r['codes_vs_truth']['psnr_db']:.2f} dB; "
                         f"render vs codes {r['render_vs_codes']['psnr_db']:.2f} dB (registration)")
    return "\n".join(lines)
