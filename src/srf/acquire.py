"""Acquisition: run the virtual light stage over a rig and write an SRF store, view by view.

Each view is rendered under all its lights, compressed at once (so large presets never need the
raw image stack on disk), written, and only then flagged done. The store is built in a
temporary sibling ``NAME.partial`` and renamed to ``NAME`` when every view is done: an
interrupted acquisition never leaves a store that opens as valid, and rerunning the same command
resumes with the views still missing.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from srf import budget, codec
from srf.capture.scenes import builtin_scene
from srf.capture.stage import DirectionalLights, LightStage, PointLights
from srf.errors import StoreError
from srf.rig import PRESETS, Rig, get_preset
from srf.settings import AcquireSettings, check_codec_psnr  # noqa: F401 (re-exported)
from srf.store import SrfStore, commit, is_srf_store, partial_path, remove

ProgressFn = Callable[[int, int], None]


@dataclass
class AcquireResult:
    path: Path
    views: int
    views_rendered: int
    seconds: float
    rays: int
    resumed: bool
    warnings: list[str] = field(default_factory=list)


def acquire(
    out: str | Path,
    scene: str = "doll",
    preset: str | None = "demo",
    rig: Rig | None = None,
    keep_raw: bool = False,
    overwrite: bool = False,
    progress: ProgressFn | None = None,
    max_views: int | None = None,
    encode: bool = True,
    codec_psnr_db: float | None = None,
    force: bool = False,
    mesh: str | Path | None = None,
    up: str = "y",
    scale: str | float = "auto",
    warn: Callable[[str], None] | None = None,
) -> AcquireResult:
    """Acquire ``scene`` with ``rig`` (or the preset's rig) into the store ``out``.

    ``mesh``: capture the user's model in that file instead of a builtin scene, with ``up``
    and ``scale`` as :func:`srf.capture.mesh.load_mesh` takes them; the store records the
    placed model (:meth:`SrfStore.write_scene`) so its ground truth needs only the store.
    ``warn`` hears the model's warnings (missing textures, features not rendered) before the
    capture starts; the result lists them too.

    ``encode=False`` (needs ``keep_raw``) leaves compression to ``srf build``.
    ``codec_psnr_db``: the codec's PSNR target (default :data:`srf.codec.TARGET_PSNR_DB`; higher keeps more detail and
    costs more bytes, see docs/store.md).

    ``force``: run even when the acquisition is estimated to take longer than
    :data:`srf.budget.MAX_WORK_HOURS`.

    ``max_views`` stops after rendering that many views (leaving a resumable partial store);
    tests use it to simulate an interruption.
    """
    out = Path(out)
    if not encode and not keep_raw:
        raise StoreError("acquiring without codes needs --keep-raw (build makes the codes from it)")
    p = get_preset(preset) if preset is not None else None
    if rig is None:
        if p is None:
            raise StoreError("acquire needs a preset or a rig")
        rig = p.rig()
    settings = AcquireSettings.from_preset(p or PRESETS["demo"], keep_raw=keep_raw,
                                           codec_psnr_db=codec_psnr_db)
    if rig.height % settings.tile or rig.width % settings.tile:
        raise StoreError(f"image size {rig.width}x{rig.height} must be a multiple of {settings.tile}")
    warnings: list[str] = []
    if mesh is not None:  # InputError for a bad model, before touching the disk
        from srf.capture.mesh import load_mesh

        loaded = load_mesh(mesh, up=up, scale=scale)
        the_scene, warnings = loaded.scene, loaded.warnings
        for w in warnings if warn else ():
            warn(w)
        scene_attrs = {"name": the_scene.name, "builtin": False, "mesh": loaded.info}
    else:
        the_scene = builtin_scene(scene)  # SceneError for unknown names, before touching the disk
        scene_attrs = {"name": scene, "builtin": True}
    # a camera that cannot see the object would carve nothing and image nothing
    rig.check_sees(np.zeros(3), float(np.linalg.norm(the_scene.vertices, axis=1).max()))
    budget.check_memory(f"acquiring {rig.n_lights} lights of {rig.width}x{rig.height} pixels a view",
                        budget.acquire_bytes(rig.n_lights, rig.width, rig.height, settings.spp))
    budget.check_work(f"acquiring {rig.n_views} views of {rig.width}x{rig.height} pixels",
                      budget.acquire_seconds(rig.n_views, rig.width, rig.height, settings.spp), force)
    if out.exists():
        if not overwrite:
            raise StoreError(f"{out} already exists (use --overwrite to replace it)")
        if not is_srf_store(out):
            raise StoreError(f"refusing to replace {out}: it is not an SRF store")
    part = partial_path(out)
    resumed = False
    if part.exists() and not overwrite:
        try:
            store = SrfStore.open(part, mode="r+", require=())
        except StoreError:
            store = None
        ok = (
            store is not None
            and store.attrs.get("scene") == scene_attrs
            and store.attrs.get("preset") == preset
            and store.rig.same_as(rig)
            and {k: store.settings.get(k) for k in settings.as_attrs()} == settings.as_attrs()
            and bool(store.settings.get("keep_raw")) == keep_raw
            and bool(store.settings.get("encode", True)) == encode
        )
        if not ok:
            raise StoreError(
                f"{part} holds an unfinished acquisition with other settings; "
                "remove it or pass --overwrite"
            )
        resumed = True
    else:
        remove(part)
        out.parent.mkdir(parents=True, exist_ok=True)
        store = SrfStore.create(part, rig, scene=scene_attrs, preset=preset,
                                settings={**settings.as_attrs(), "encode": encode}, keep_raw=keep_raw,
                                tile=settings.tile)
        if mesh is not None:
            store.write_scene(the_scene)

    done = store.views_done()
    todo = np.flatnonzero(~done)
    stage = LightStage(the_scene, spp=settings.spp)
    t0 = time.perf_counter()
    rays = 0
    rendered = 0
    if progress:
        progress(int(done.sum()), rig.n_views)
    for v in todo:
        if max_views is not None and rendered >= max_views:
            break
        cam = rig.camera(int(v))
        # a reflectance image is the radiance per unit light intensity (docs/rig.md): the rig's
        # light_rgb describes the scanner's lamps, the renderer applies the new lights' own
        lights = (PointLights(rig.light_pos[v], np.ones_like(rig.light_rgb[v])) if rig.near
                  else DirectionalLights(rig.light_dir[v], np.ones_like(rig.light_rgb[v])))
        img = stage.render(cam, lights)
        rays += int(img.stats.get("primary_rays", 0)) + int(img.stats.get("shadow_rays", 0))
        # the codes are made from the float16 raw a store keeps, so `srf build` reproduces them
        raw = img.images.astype(np.float16)
        code = codec.encode_view(raw.astype(np.float32), img.mask, tile=settings.codec_tile,
                                 k_max=settings.k_max, target_psnr_db=settings.target_psnr_db) if encode else None
        store.write_view(int(v), img.mask, raw if keep_raw else None, code)
        rendered += 1
        if progress:
            progress(int(done.sum()) + rendered, rig.n_views)
    seconds = time.perf_counter() - t0
    prev = store.stage("acquire") or {}
    total_seconds = float(prev.get("seconds", 0.0)) + seconds
    total_rays = int(prev.get("rays", 0)) + rays
    if not store.views_done().all():
        store.set_stage("acquire", {"complete": False, "seconds": total_seconds, "rays": total_rays})
        return AcquireResult(part, rig.n_views, rendered, seconds, rays, resumed, warnings)
    store.set_stage("acquire", {
        "complete": True, "seconds": total_seconds, "rays": total_rays,
        "rays_per_second": total_rays / total_seconds if total_seconds > 0 else 0.0,
    })
    if encode:
        store.set_stage("codes", {"complete": True, "target_psnr_db": settings.target_psnr_db,
                                  "max_rank": store.max_rank()})
    if out.exists():  # --overwrite: the old store goes only once the new one is complete
        remove(out)
    commit(part, out)
    return AcquireResult(out, rig.n_views, rendered, seconds, rays, resumed, warnings)
