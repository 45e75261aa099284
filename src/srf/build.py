"""Build: turn an acquired store into a renderable one (codes and impostor), resumably.

Stages, each recorded in ``attrs["stages"]`` only once its arrays are fully written:

- ``codes``: compress the raw images view by view (skipped when acquisition already did it);
  views already coded are skipped on a rerun.
- ``impostor``: visual hull from the masks, surfels with their local frames and camera
  visibility bits (design §6), and, for builtin scenes whose true mesh is known, the hull
  error and the visibility agreement measured against the true surface.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from srf import codec
from srf.errors import StoreError
from srf.settings import AcquireSettings, check_codec_psnr
from srf.store import SrfStore

ProgressFn = Callable[[str, int, int], None]


@dataclass
class BuildResult:
    stages_run: list[str]
    seconds: dict[str, float]


def build(path: str, force: bool = False, progress: ProgressFn | None = None,
          evaluate: bool = True, spacing_px: float | None = None,
          hull_resolution: int | None = None, max_views: int | None = None,
          scheduler: str | None = None, workers: int | None = None,
          codec_psnr_db: float | None = None,
          carve_tolerance: float | None = None,
          photo_consistency: bool | None = None) -> BuildResult:
    """Run the missing build stages of the store at ``path`` (all of them with ``force``).

    ``spacing_px`` (surfel spacing in acquisition pixels) and ``hull_resolution`` override the
    store's settings; giving either rebuilds the impostor. ``max_views`` stops the codes stage
    after coding that many views (tests use it to simulate an interruption). ``scheduler`` /
    ``workers``: compress the views on a Dask cluster (srf.cluster; each worker reads its views
    from the store, this process writes the codes). ``codec_psnr_db``: re-encode every view at
    this codec target (the store must keep its raw images). ``carve_tolerance`` in [0, 0.5): the
    fraction of the views that see a voxel it may lie outside the masks of and still be carved
    into the hull (srf.impostor.hull); recorded in the store's settings, and giving it rebuilds
    the impostor. ``photo_consistency``: test the hull's visibility bits against the captures
    (srf.impostor.consistency; the default for a new impostor); giving the other choice than the
    store's impostor was built with rebuilds it.
    """
    from srf.cluster import check_cluster_args

    check_cluster_args(scheduler, workers)
    store = SrfStore.open(path, mode="r+", require=("acquire",))
    # every check before anything changes: a refused build leaves the store as it was
    target = None
    if codec_psnr_db is not None:
        target = check_codec_psnr(codec_psnr_db)
        if not store.has("images"):
            raise StoreError(f"{path}: no raw images to re-encode from (acquire with --keep-raw)")
    if spacing_px is not None and not (0.05 <= spacing_px <= 20):
        raise StoreError(f"surfel spacing must be in [0.05, 20] pixels, got {spacing_px}")
    if hull_resolution is not None and not (16 <= hull_resolution <= 1024):
        raise StoreError(f"hull resolution must be in [16, 1024], got {hull_resolution}")
    if carve_tolerance is not None:
        carve_tolerance = _check_carve_tolerance(carve_tolerance)
    stages = store.attrs.get("stages", {})
    built_pc = bool((stages.get("impostor", {}).get("photo_consistency") or {}).get("enabled", False))
    pc_changed = photo_consistency is not None and bool(photo_consistency) != built_pc
    if (force or pc_changed or target is not None or spacing_px is not None or hull_resolution is not None
            or carve_tolerance is not None
            or not stages.get("codes", {}).get("complete") or not stages.get("impostor", {}).get("complete")):
        store.check_writable()  # a build that cannot write would stop half-way
    from srf import budget

    acq0 = AcquireSettings.from_attrs(store.settings)
    budget.check_memory(f"building {store.n_views} views of {store.width}x{store.height} pixels",
                        budget.build_bytes(store.n_views, store.n_lights, store.width, store.height,
                                           int(hull_resolution or acq0.hull_resolution)))
    # a cheap full read: checksums catch corrupted chunks before we build on them (and before a
    # complete stage is cleared for new settings)
    store.verify()
    if target is not None:
        s = store.settings
        s["target_psnr_db"] = target
        store.group.attrs["settings"] = s
        store.clear_stage("codes")
        store.group.attrs["codes_done"] = []
    if pc_changed:
        store.clear_stage("impostor")
    if spacing_px is not None or hull_resolution is not None or carve_tolerance is not None:
        s = store.settings
        if spacing_px is not None:
            s["surfel_spacing_px"] = float(spacing_px)
        if hull_resolution is not None:
            s["hull_resolution"] = int(hull_resolution)
        if carve_tolerance is not None:
            s["carve_tolerance"] = carve_tolerance
        store.group.attrs["settings"] = s
        store.clear_stage("impostor")
    run: list[str] = []
    secs: dict[str, float] = {}
    st = store.settings
    acq = AcquireSettings.from_attrs(st)

    codes = store.stage("codes") or {}
    if (force and store.has("images")) or not codes.get("complete"):
        if not store.has("images"):
            raise StoreError(f"{path}: no codes and no raw images to make them from")
        t0 = time.perf_counter()
        # a new encode invalidates what the old record says of the codes (its max_rank above all)
        store.clear_stage("codes")
        cg_done = store.group.attrs.get("codes_done", [])
        done = set(int(v) for v in cg_done) if not force else set()
        V = store.n_views
        todo = [v for v in range(V) if v not in done]
        stop = max_views is not None and len(todo) > max_views
        if max_views is not None:
            todo = todo[:max_views]
        opts = (int(acq.codec_tile), int(acq.k_max), float(acq.target_psnr_db))

        def wrote(v, code):
            store.write_code(v, code)
            done.add(v)
            store.group.attrs["codes_done"] = sorted(done)
            if progress:
                progress("codes", len(done), V)

        if scheduler is None and workers is None:
            for v in todo:
                wrote(v, _encode_view(store, v, *opts))
        elif todo:
            from distributed import as_completed

            from srf.cluster import close, dask_client

            client, cluster = dask_client(scheduler, workers)
            try:
                futs = {client.submit(_encode_stored_view, str(store.path), v, *opts, pure=False): v
                        for v in todo}
                for fut in as_completed(futs):
                    wrote(futs[fut], fut.result())
            finally:
                close(client, cluster)
        if stop:
            return BuildResult(run, secs)
        store.set_stage("codes", {"complete": True,
                                  "target_psnr_db": float(acq.target_psnr_db),
                                  "max_rank": store.max_rank()})
        secs["codes"] = time.perf_counter() - t0
        run.append("codes")

    imp = store.stage("impostor") or {}
    if force or not imp.get("complete"):
        from srf.impostor.surfels import build_impostor

        store.clear_stage("impostor")
        t0 = time.perf_counter()
        if progress:
            progress("impostor", 0, 1)
        surfels, hv, hf = build_impostor(store.rig, store.masks(),
                                         resolution=int(acq.hull_resolution),
                                         spacing_px=float(acq.surfel_spacing_px),
                                         bounds=store.attrs.get("bounds"),
                                         tolerance=float(acq.carve_tolerance))
        pc: dict = {"enabled": False}
        if photo_consistency is None or photo_consistency:
            from srf.impostor.consistency import refine_visibility

            surfels.vis_own, stats = refine_visibility(store, surfels)
            pc = {"enabled": True, **stats}
        store.write_impostor(surfels, hv, hf)
        info: dict = {"complete": True, "surfels": int(len(surfels.p0)),
                      "spacing": float(surfels.spacing), "hull_faces": int(len(hf)),
                      "photo_consistency": pc}
        from srf.eval.impostor import mask_iou

        iou = mask_iou(store.rig, store.masks(), hv, hf)
        info.update({"mask_iou_mean": float(iou.mean()), "mask_iou_worst": float(iou.min()),
                     "mask_iou_worst_view": int(iou.argmin())})
        info["seconds"] = time.perf_counter() - t0
        if progress:
            progress("impostor", 1, 1)
        from srf.capture.scenes import is_stage_scene

        if evaluate and is_stage_scene(store.attrs):
            info.update(evaluate_impostor(store, surfels))
        store.set_stage("impostor", info)
        secs["impostor"] = info["seconds"]
        run.append("impostor")
    return BuildResult(run, secs)


def _check_carve_tolerance(t) -> float:
    """A carving tolerance as a float in [0, 0.5); a one-line StoreError otherwise."""
    try:
        x = float(t)
    except (TypeError, ValueError):
        raise StoreError(f"carve tolerance must be in [0, 0.5), got {t!r}") from None
    if isinstance(t, bool) or not (0.0 <= x < 0.5):
        raise StoreError(f"carve tolerance must be in [0, 0.5), got {t!r}")
    return x


def _encode_view(store: SrfStore, v: int, tile: int, k_max: int, target_psnr_db: float):
    # a path-traced view's codes keep its recorded Monte Carlo noise floor, as at acquisition:
    # per pixel (stores since the noise array), else the view's noise level as the target
    noise = store.noise(v)
    level = ((store.stage("acquire") or {}).get("noise_psnr_db") or {}).get(str(v))
    if noise is None and level is not None:
        target_psnr_db = min(target_psnr_db, float(level))
    return codec.encode_view(store.images(v), store.mask(v), tile=tile, k_max=k_max,
                             target_psnr_db=target_psnr_db, noise=noise)


def _encode_stored_view(path: str, v: int, tile: int, k_max: int, target_psnr_db: float):
    """A worker's task: open the store read-only and encode view v."""
    return _encode_view(SrfStore.open(path, require=("acquire",)), v, tile, k_max, target_psnr_db)


def evaluate_impostor(store: SrfStore, surfels) -> dict:
    """Hull error and visibility agreement against the stage scene's true mesh (a builtin
    scene or the recorded user mesh)."""
    from srf.capture.scenes import stage_scene
    from srf.eval.impostor import hull_error, visibility_agreement

    t0 = time.perf_counter()
    scene = stage_scene(store)[1]
    err = hull_error(surfels.p0, scene.vertices, scene.faces)
    agree = visibility_agreement(surfels, store.rig, scene.vertices, scene.faces)
    return {
        "hull_error_mean": float(err["mean"]),
        "hull_error_p95": float(err["p95"]),
        "hull_error_max": float(err["max"]),
        "vis_agreement": float(agree),
        "eval_seconds": time.perf_counter() - t0,
    }


def store_info(store: SrfStore) -> dict:
    """The figures `srf info` prints (also its --json output)."""
    a = store.attrs
    stages = a.get("stages", {})
    acq = stages.get("acquire", {})
    imp = stages.get("impostor", {})
    d: dict = {
        "path": store.path,
        "srf_format": a.get("srf_format"),
        "created_by": a.get("created_by"),
        "scene": a.get("scene", {}).get("name"),
        "preset": a.get("preset"),
        "views": store.n_views,
        "lights": store.n_lights,
        "height": store.height,
        "width": store.width,
        "shared_lights": store.rig.shared_lights,
        "near_lights": store.rig.near,
        "raw_images": store.has("images"),
        "surfels": store.n_surfels,
        "store_bytes": store.store_bytes(),
        "acquire_seconds": acq.get("seconds"),
        "rays_per_second": acq.get("rays_per_second"),
        "stages": {k: bool(v.get("complete")) for k, v in stages.items()},
    }
    st = a.get("settings") or {}
    d["backend"] = st.get("backend", "stage")
    if d["backend"] == "mitsuba":  # the path tracer's settings and the noise it left per view
        d["mitsuba"] = st.get("mitsuba")
        noise = [x for x in (acq.get("noise_psnr_db") or {}).values() if x is not None]
        if noise:
            d["noise_psnr_db_mean"], d["noise_psnr_db_min"] = float(np.mean(noise)), float(np.min(noise))
    mesh = (a.get("scene") or {}).get("mesh")
    if isinstance(mesh, dict):  # srf acquire --mesh: where the model came from and how it was placed
        d["mesh"] = {k: mesh.get(k) for k in ("source", "format", "up", "center", "scale", "vertices", "faces")}
    src = a.get("import")
    if src:
        d.update({"import_format": src.get("format"), "import_source": src.get("source"),
                  "image_size": src.get("image_size"), "units": src.get("units"), "masks": src.get("masks")})
    cs = store.codec_stats()
    if cs:
        d.update(cs)
    for k in ("hull_error_mean", "hull_error_p95", "hull_error_max", "vis_agreement", "spacing",
              "mask_iou_mean", "mask_iou_worst", "mask_iou_worst_view"):
        if k in imp:
            d[k] = imp[k]
    if "seconds" in imp:
        d["impostor_seconds"] = imp["seconds"]
    pc = imp.get("photo_consistency")
    if isinstance(pc, dict) and pc.get("enabled") and pc.get("pairs"):
        # the share of visible (surfel, camera) pairs a deformed frame does not blend (design §6)
        d["photo_inconsistent_pairs"] = float(pc["dropped"]) / float(pc["pairs"])
    for k, v in list(d.items()):
        if isinstance(v, (np.floating, np.integer)):
            d[k] = v.item()
    return d
