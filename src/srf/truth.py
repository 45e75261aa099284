"""``srf export --truth``: the virtual stage's ground truth beside an export (docs/import.md).

For a store of a builtin scene in the stage's frame, the export also writes, under
``DIR/truth/``, three captures in the export's own layout, rendered by the stage (the same scene,
samples per pixel and image size as the store's acquisition), so that another relighting method
trained on ``DIR`` can be scored on views, lights and poses it never saw:

- ``novel_views/``: :data:`NOVEL_VIEWS` cameras, each midway between a spread acquisition camera
  and its nearest neighbour (same distance from the object's centre, same intrinsics), under that
  acquisition camera's lights;
- ``novel_lights/``: :data:`NOVEL_VIEWS` spread acquisition cameras, each under
  :data:`NOVEL_LIGHTS` lights midway between a spread acquisition light of its set and that
  light's nearest neighbour (directions, or near positions at their mean distance);
- ``poses/<warp>/``: the scene deformed by each of the deform suite's warps
  (:data:`srf.eval.deform.WARPS`, at t = 0) at :data:`POSE_VIEWS` spread acquisition cameras
  under :data:`POSE_LIGHTS` spread acquisition lights, with ``warp.json`` (srf's warp spec,
  ``srf.warps.parse_warp``; the rest frame is the exported capture's).

``truth/truth.json`` lists them, with the rules above and the acquisition indices each camera
and light comes from.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np

from srf.errors import InputError
from srf.export import _Source
from srf.files import write_text
from srf.ingest.frame import IDENTITY
from srf.rig import Camera, Rig, RigError

NOVEL_VIEWS = 8
NOVEL_LIGHTS = 4
POSE_VIEWS = 4
POSE_LIGHTS = 4


def _spread(n: int, k: int) -> np.ndarray:
    """k indices spread evenly over 0..n-1 (all of them when n <= k)."""
    return np.unique(np.linspace(0, n - 1, min(k, n)).round().astype(np.int64))


def _nearest_other(dirs: np.ndarray, i: int) -> int:
    c = dirs @ dirs[i]
    c[i] = -np.inf
    return int(np.argmax(c))


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _midway_camera(rig: Rig, v: int, u: int) -> Camera:
    """A camera midway (in direction about the origin, in distance) between views v and u,
    looking at the origin, with view v's intrinsics and image size."""
    Cv, Cu = rig.centers[v], rig.centers[u]
    d = _unit(_unit(Cv) + _unit(Cu))
    eye = d * 0.5 * (np.linalg.norm(Cv) + np.linalg.norm(Cu))
    W, H = int(rig.size[v, 0]), int(rig.size[v, 1])
    for up in ((0.0, 0.0, 1.0), (0.0, 1.0, 0.0)):
        try:
            cam = Camera.look_at(eye, up=up, width=W, height=H)
            break
        except RigError:
            continue
    return dataclasses.replace(cam, K=np.array(rig.K[v], np.float64))


class _StageSource:
    """A truth capture as the export writers read a store (``srf.export._Source``): its rig
    (stage frame), and per view the stage's radiance under each of its lights."""

    def __init__(self, store, scene, rig: Rig, spp: int, cache: Path, rest: bool) -> None:
        self.store, self.scene_, self.rig, self.spp, self.rest = store, scene, rig, spp, rest
        self.views = np.arange(rig.n_views)
        self.frame = IDENTITY
        self.W, self.H = rig.width, rig.height
        self.units = "scene units"
        self.cache = cache
        self._stage = None

    def _render(self, v: int):
        from srf.capture.stage import DirectionalLights, PointLights, stage_for

        rig = self.rig
        ones = np.ones((rig.n_lights, 3))
        lights = (PointLights(rig.light_pos[v], ones) if rig.near else DirectionalLights(rig.light_dir[v], ones))
        if self._stage is None:
            self._stage = stage_for(self.scene_, self.store.settings, self.spp)
        img = self._stage.render(rig.camera(v), lights)
        rad = img.images * rig.light_rgb[v][:, None, None, :].astype(np.float32)
        return np.maximum(rad, 0.0).astype(np.float32), img.mask.astype(np.float32)

    def bounds(self) -> list | None:
        """The store's box for the rest scene; none for a deformed pose (it may leave the box:
        an import finds it from the masks)."""
        return self.store.attrs.get("bounds") if self.rest else None

    def scene(self) -> str | None:
        """The rest scene's name (an import of the capture is scored against the stage's
        truth); none for a deformed pose."""
        return (self.store.attrs.get("scene") or {}).get("name") if self.rest else None

    def radiance(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """View i's radiance (L, H, W, 3) f4 and mask (H, W) f4, rendered once (a second read,
        the 16-bit PNG writers' scale pass, comes from the cache)."""
        f = self.cache / f"{i}.npz"
        if f.is_file():
            z = np.load(f)
            return z["rad"], z["mask"]
        rad, mask = self._render(i)
        self.cache.mkdir(parents=True, exist_ok=True)
        np.savez(f, rad=rad, mask=mask)
        return rad, mask

    # the scale pass of the 16-bit PNG writers, as for a store
    peak = _Source.peak


def _sub_rig(rig: Rig, views, K=None, R=None, t=None, light_dir=None, light_rgb=None, light_pos=None) -> Rig:
    v = np.asarray(views)
    return Rig(K=rig.K[v] if K is None else K, R=rig.R[v] if R is None else R, t=rig.t[v] if t is None else t,
               size=rig.size[v], light_dir=rig.light_dir[v] if light_dir is None else light_dir,
               light_rgb=rig.light_rgb[v] if light_rgb is None else light_rgb, name=rig.name,
               meta={"truth": True}, light_pos=(rig.light_pos[v] if rig.near else None) if light_pos is None else light_pos)


def novel_views_rig(rig: Rig) -> tuple[Rig, list[dict]]:
    """The novel-view truth's rig and, per camera, where it comes from."""
    dirs = _unit(rig.centers)
    vs = _spread(rig.n_views, NOVEL_VIEWS)
    cams, info = [], []
    for v in vs:
        u = _nearest_other(dirs, int(v))
        cams.append(_midway_camera(rig, int(v), u))
        info.append({"between_views": [int(v), u], "lights_of_view": int(v)})
    sub = _sub_rig(rig, vs, K=np.stack([c.K for c in cams]), R=np.stack([c.R for c in cams]),
                   t=np.stack([c.t for c in cams]))
    return sub, info


def novel_lights_rig(rig: Rig) -> tuple[Rig, list[dict]]:
    """The novel-light truth's rig: spread acquisition cameras, each under NOVEL_LIGHTS lights
    midway between acquisition lights of its set."""
    vs = _spread(rig.n_views, NOVEL_VIEWS)
    js = _spread(rig.n_lights, NOVEL_LIGHTS)
    D, P, RGB, info = [], [], [], []
    for v in vs:
        d = rig.light_dir[v]
        row_d, row_p, row_c, row_i = [], [], [], []
        for j in js:
            k = _nearest_other(d, int(j))
            nd = _unit(d[j] + d[k])
            row_d.append(nd)
            if rig.near:
                row_p.append(nd * 0.5 * (np.linalg.norm(rig.light_pos[v, j]) + np.linalg.norm(rig.light_pos[v, k])))
            row_c.append(0.5 * (rig.light_rgb[v, j] + rig.light_rgb[v, k]))
            row_i.append([int(j), k])
        D.append(row_d), P.append(row_p), RGB.append(row_c), info.append({"view": int(v), "between_lights": row_i})
    sub = _sub_rig(rig, vs, light_dir=np.array(D), light_rgb=np.array(RGB),
                   light_pos=np.array(P) if rig.near else None)
    return sub, info


def pose_rig(rig: Rig) -> tuple[Rig, dict]:
    vs = _spread(rig.n_views, POSE_VIEWS)
    js = _spread(rig.n_lights, POSE_LIGHTS)
    sub = _sub_rig(rig, vs, light_dir=rig.light_dir[vs][:, js], light_rgb=rig.light_rgb[vs][:, js],
                   light_pos=rig.light_pos[vs][:, js] if rig.near else None)
    return sub, {"views": vs.tolist(), "lights": js.tolist()}


def check_truth_store(store) -> str:
    """The stage scene's name of a store the truth can be rendered for (a builtin scene or a
    recorded user mesh); InputError otherwise."""
    from srf.capture.scenes import is_stage_scene

    sc = store.attrs.get("scene") or {}
    imp = store.attrs.get("import") or {}
    if not is_stage_scene(store.attrs):
        raise InputError("--truth needs a store of a builtin scene or a user mesh (made by srf acquire); this one "
                         f"holds {sc.get('name')!r}")
    if imp and IDENTITY.to_attrs() != imp.get("frame", IDENTITY.to_attrs()):
        raise InputError("--truth needs a store in the stage's frame; this import was rescaled")
    return str(sc["name"])


def write_truth(store, out: Path, writer, progress=None) -> dict:
    """Render and write the truth captures under ``out`` (the export's ``truth`` folder) with
    ``writer(src, folder)`` (the export's layout); returns the description written to
    ``truth.json``."""
    from srf import warps as W
    from srf.capture.scenes import stage_scene
    from srf.eval.deform import WARPS
    from srf.settings import AcquireSettings

    name = check_truth_store(store)
    scene = stage_scene(store)[1]
    spp = int(AcquireSettings.from_attrs(store.settings).spp)
    rig = store.rig
    jobs = []
    nv, nv_info = novel_views_rig(rig)
    jobs.append(("novel_views", scene, nv, {"cameras": nv_info}))
    nl, nl_info = novel_lights_rig(rig)
    jobs.append(("novel_lights", scene, nl, {"cameras": nl_info}))
    pr, p_info = pose_rig(rig)
    for wc in WARPS:
        if wc.scenes is not None and name not in wc.scenes:
            continue
        jobs.append((f"poses/{wc.name}", scene.deformed(W.parse_warp(wc.spec), 0.0), pr,
                     {**p_info, "warp": wc.spec, "t": 0.0}))
    doc = {"scene": name, "spp": spp, "rules": {
        "novel_views": f"{NOVEL_VIEWS} cameras, each midway between a spread acquisition camera and its nearest "
                       "neighbour (direction about the origin and distance), that camera's intrinsics and lights",
        "novel_lights": f"{NOVEL_VIEWS} spread acquisition cameras under {NOVEL_LIGHTS} lights, each midway between a "
                        "spread acquisition light and its nearest neighbour",
        "poses": f"the deform suite's warps (srf warp specs, t = 0) at {POSE_VIEWS} spread acquisition cameras under "
                 f"{POSE_LIGHTS} spread acquisition lights"}, "captures": {}}
    total = sum(r.n_views for _, _, r, _ in jobs)
    done = [0]
    for sub, sc, r, info in jobs:
        folder = out / sub
        src = _StageSource(store, sc, r, spp, out / ".cache" / sub.replace("/", "_"), rest="warp" not in info)

        def step(d, t, _n=r.n_views):
            if progress:
                progress(done[0] + min(_n, round(d * _n / max(t, 1))), total)

        writer(src, folder, step)
        done[0] += r.n_views
        if "warp" in info:
            write_text(folder / "warp.json", json.dumps({"warp": info["warp"], "t": info["t"]}, indent=1) + "\n")
        doc["captures"][sub] = info
    shutil.rmtree(out / ".cache", ignore_errors=True)
    write_text(out / "truth.json", json.dumps(doc, indent=1) + "\n")
    return doc
