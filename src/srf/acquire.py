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
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from srf import budget, codec
from srf.capture import MITSUBA_SCENES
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


#: Mitsuba settings of builtin scenes that need other defaults: the mug's refraction needs
#: longer paths, and finite lights, which a path tracer can reach through glass and beer
#: (ideal lights are seen through refraction never: docs/mitsuba.md).
SCENE_MITSUBA = {"mug": {"max_depth": 16, "light_size_deg": 8.0}}


def default_backend(scene: str | None) -> str:
    """The backend a capture of the builtin ``scene`` (None: a user's model) gets by default:
    ``mitsuba`` for :data:`srf.capture.MITSUBA_SCENES`, else the light stage."""
    return "mitsuba" if scene in MITSUBA_SCENES else "stage"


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
    backend: str | None = None,
    mitsuba_spp: int | None = None,
    max_depth: int | None = None,
    mitsuba_variant: str = "auto",
    mitsuba_scene: str | Path | None = None,
    light_size_deg: float | None = None,
    scheduler: str | None = None,
    workers: int | None = None,
) -> AcquireResult:
    """Acquire ``scene`` with ``rig`` (or the preset's rig) into the store ``out``.

    ``mesh``: capture the user's model in that file instead of a builtin scene, with ``up``
    and ``scale`` as :func:`srf.capture.mesh.load_mesh` takes them; the store records the
    placed model (:meth:`SrfStore.write_scene`) so its ground truth needs only the store.
    ``warn`` hears the model's warnings (missing textures, features not rendered) before the
    capture starts; the result lists them too.

    ``backend="mitsuba"`` renders with Mitsuba 3's path tracer (:mod:`srf.capture.mitsuba`):
    ``mitsuba_spp`` samples per pixel (default 64), ``max_depth`` (default 8; 2 = direct light
    only), ``mitsuba_variant``, ``light_size_deg`` the acquisition lights' angular diameter
    (default 0: ideal lights); the builtin scenes of :data:`srf.capture.MITSUBA_SCENES` (the
    mug) default to this backend and to their own :data:`SCENE_MITSUBA` settings.
    ``mitsuba_scene`` captures a Mitsuba XML scene file as it is
    (its sensors, emitters and integrator replaced by the rig's). Each view's Monte Carlo noise
    per pixel is the codec's floor (``codec.encode_view(noise=)``, kept in the store's ``noise``
    array) so the codes do not fit noise; its level is recorded (:func:`noise_psnr_db`).

    ``encode=False`` (needs ``keep_raw``) leaves compression to ``srf build``.
    ``codec_psnr_db``: the codec's PSNR target (default :data:`srf.codec.TARGET_PSNR_DB`; higher keeps more detail and
    costs more bytes, see docs/store.md).

    ``force``: run even when the acquisition is estimated to take longer than
    :data:`srf.budget.MAX_WORK_HOURS`.

    ``scheduler`` / ``workers``: render and encode views on a Dask cluster (an address, or a
    local cluster of that many processes); each task opens the partial store and renders from
    what it records, this process writes every view.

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
    from srf.cluster import check_cluster_args

    check_cluster_args(scheduler, workers)
    builtin = scene if mesh is None and mitsuba_scene is None else None
    if backend is None:
        backend = default_backend(builtin)
    if backend not in ("stage", "mitsuba"):
        raise StoreError(f"unknown backend {backend!r} (choose stage or mitsuba)")
    if backend != "mitsuba" and (mitsuba_scene is not None or mitsuba_spp is not None or max_depth is not None
                                 or light_size_deg is not None):
        raise StoreError("--mitsuba-scene, --spp, --max-depth and --light-size need --backend mitsuba")
    if backend != "mitsuba" and builtin in MITSUBA_SCENES:
        raise StoreError(f"the {builtin} needs the Mitsuba backend (its glass and beer refract): --backend mitsuba")
    if mitsuba_scene is not None and mesh is not None:
        raise StoreError("--mitsuba-scene conflicts with --mesh (the Mitsuba scene is the scene)")
    if mitsuba_scene is not None:
        mitsuba_scene = Path(mitsuba_scene)
        if not mitsuba_scene.is_file():
            raise StoreError(f"{mitsuba_scene}: no such Mitsuba scene file")
        from srf.files import file_digest

        the_scene = None
        scene_attrs = {"name": mitsuba_scene.stem, "builtin": False,
                       "mitsuba_scene": {"source": str(mitsuba_scene.resolve()), "sha256": file_digest(mitsuba_scene)}}
    elif mesh is not None:  # InputError for a bad model, before touching the disk
        from srf.capture.mesh import load_mesh

        loaded = load_mesh(mesh, up=up, scale=scale)
        the_scene, warnings = loaded.scene, loaded.warnings
        for w in warnings if warn else ():
            warn(w)
        scene_attrs = {"name": the_scene.name, "builtin": False, "mesh": loaded.info}
    else:
        the_scene = builtin_scene(scene)  # SceneError for unknown names, before touching the disk
        scene_attrs = {"name": scene, "builtin": True}
    backend_attrs = {}
    if backend == "mitsuba":  # built here: a bad setting or scene file is refused before the disk is touched
        from srf.capture.mitsuba import DEFAULT_MAX_DEPTH, DEFAULT_SPP, MitsubaStage, choose_variant

        own = SCENE_MITSUBA.get(builtin, {})
        m = {"spp": int(mitsuba_spp if mitsuba_spp is not None else DEFAULT_SPP),
             "max_depth": int(max_depth if max_depth is not None else own.get("max_depth", DEFAULT_MAX_DEPTH)),
             "variant": choose_variant(mitsuba_variant)}
        size = light_size_deg if light_size_deg is not None else own.get("light_size_deg", 0.0)
        if size:  # recorded only when finite (stores of ideal lights stay as they were)
            m["light_size_deg"] = float(size)
        mstage = MitsubaStage(the_scene if the_scene is not None else mitsuba_scene, spp=m["spp"],
                              max_depth=m["max_depth"], variant=m["variant"], light_size_deg=float(size))
        backend_attrs = {"backend": "mitsuba", "mitsuba": m}
    # a camera that cannot see the object would carve nothing and image nothing
    radius = float(np.linalg.norm(the_scene.vertices, axis=1).max()) if the_scene is not None else 1.0
    rig.check_sees(np.zeros(3), radius)
    budget.check_memory(f"acquiring {rig.n_lights} lights of {rig.width}x{rig.height} pixels a view",
                        budget.acquire_bytes(rig.n_lights, rig.width, rig.height, settings.spp, views=2))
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
            and {k: store.settings.get(k) for k in backend_attrs} == backend_attrs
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
                                settings={**settings.as_attrs(), "encode": encode, **backend_attrs}, keep_raw=keep_raw,
                                tile=settings.tile)
        if mesh is not None:
            store.write_scene(the_scene)

    done = store.views_done()
    todo = np.flatnonzero(~done)
    stage = mstage if backend == "mitsuba" else LightStage(the_scene, spp=settings.spp)
    prev_noise = (store.stage("acquire") or {}).get("noise_psnr_db") or {}
    noise = {str(k): v for k, v in prev_noise.items()} if isinstance(prev_noise, dict) else {}
    t0 = time.perf_counter()
    rays = 0
    rendered = 0
    if progress:
        progress(int(done.sum()), rig.n_views)
    if max_views is not None:
        todo = todo[:max_views]

    def wrote(v: int, view: "CapturedView") -> None:
        nonlocal rays, rendered
        rays += view.rays
        if view.noise_db is not None or backend == "mitsuba":
            noise[str(v)] = view.noise_db
        store.write_view(v, view.mask, view.raw if keep_raw else None, view.code, view.noise)
        rendered += 1
        if progress:
            progress(int(done.sum()) + rendered, rig.n_views)

    if scheduler is None and workers is None:
        # the next view renders while a thread encodes the last (the encoder's NumPy and the
        # stage's ray casting each leave a core idle much of the time)
        with ThreadPoolExecutor(1) as pool:
            pending = None
            for v in todo:
                img = render_for_capture(stage, rig, int(v))
                fut = pool.submit(encode_capture, img, settings, encode)
                if pending is not None:
                    wrote(pending[0], pending[1].result())
                pending = (int(v), fut)
            if pending is not None:
                wrote(pending[0], pending[1].result())
    elif len(todo):
        from distributed import as_completed

        from srf.cluster import close, dask_client

        client, cluster = dask_client(scheduler, workers)
        try:
            futs = {client.submit(_capture_stored_view, str(part), int(v), encode, pure=False): int(v) for v in todo}
            for fut in as_completed(futs):
                wrote(futs[fut], fut.result())
        finally:
            close(client, cluster)
    seconds = time.perf_counter() - t0
    prev = store.stage("acquire") or {}
    total_seconds = float(prev.get("seconds", 0.0)) + seconds
    total_rays = int(prev.get("rays", 0)) + rays
    extra = {"noise_psnr_db": noise} if backend == "mitsuba" else {}
    if not store.views_done().all():
        store.set_stage("acquire", {"complete": False, "seconds": total_seconds, "rays": total_rays, **extra})
        return AcquireResult(part, rig.n_views, rendered, seconds, rays, resumed, warnings)
    store.set_stage("acquire", {
        "complete": True, "seconds": total_seconds, "rays": total_rays,
        "rays_per_second": total_rays / total_seconds if total_seconds > 0 else 0.0, **extra,
    })
    if encode:
        store.set_stage("codes", {"complete": True, "target_psnr_db": settings.target_psnr_db,
                                  "max_rank": store.max_rank()})
    if out.exists():  # --overwrite: the old store goes only once the new one is complete
        remove(out)
    commit(part, out)
    return AcquireResult(out, rig.n_views, rendered, seconds, rays, resumed, warnings)


def noise_psnr_db(images: np.ndarray, mask: np.ndarray, noise_mse: float) -> float:
    """A view's Monte Carlo noise as a PSNR in the codec's definition (:func:`srf.codec.psnr_db`:
    the peak is the 99.5th percentile of the object's values): images (L, H, W, 3), mask (H, W),
    noise_mse the per-value noise variance over the object. inf without noise."""
    obj = np.asarray(mask) > 0
    if noise_mse <= 0 or not obj.any():
        return float("inf")
    peak = float(np.percentile(images[:, obj], codec.PSNR_PEAK_PERCENTILE))
    return 10.0 * np.log10(peak * peak / noise_mse) if peak > 0 else float("inf")


@dataclass
class CapturedView:
    """One view rendered and encoded: mask (H, W) f4, raw (L, H, W, 3) f2, code (a ViewCode or
    None), rays (or path samples) spent, noise_db (the Monte Carlo noise PSNR, or None), noise
    (H, W) f4 the per-pixel noise energy (a path-traced view; the codec's floor), or None."""

    mask: np.ndarray
    raw: np.ndarray
    code: object
    rays: int
    noise_db: float | None
    noise: np.ndarray | None = None


def capture_view(stage, rig: Rig, v: int, settings: AcquireSettings, encode: bool) -> CapturedView:
    """Render view v of ``rig`` under its lights at unit intensity with ``stage`` (either
    backend) and encode it; the codec target drops to the view's noise floor (a Mitsuba capture)."""
    return encode_capture(render_for_capture(stage, rig, v), settings, encode)


def render_for_capture(stage, rig: Rig, v: int):
    """View v of ``rig`` rendered by ``stage`` under its lights at unit intensity (a StageImage)."""
    cam = rig.camera(v)
    # a reflectance image is the radiance per unit light intensity (docs/rig.md): the rig's
    # light_rgb describes the scanner's lamps, the renderer applies the new lights' own
    lights = (PointLights(rig.light_pos[v], np.ones_like(rig.light_rgb[v])) if rig.near
              else DirectionalLights(rig.light_dir[v], np.ones_like(rig.light_rgb[v])))
    return stage.render(cam, lights)


def encode_capture(img, settings: AcquireSettings, encode: bool) -> CapturedView:
    """A rendered view (:func:`render_for_capture`) kept as float16 raw and encoded."""
    rays = int(img.stats.get("primary_rays", 0)) + int(img.stats.get("shadow_rays", 0)) + int(img.stats.get("samples", 0))
    # the codes are made from the float16 raw a store keeps, so `srf build` reproduces them
    raw = img.images.astype(np.float16)
    target, n_db, noise = settings.target_psnr_db, None, img.stats.get("noise_map")
    if "noise_mse" in img.stats:  # Monte Carlo noise: the codec spends no bytes below its floor
        n = noise_psnr_db(raw.astype(np.float32), img.mask, img.stats["noise_mse"])
        if np.isfinite(n):
            n_db = float(n)
            if noise is None:  # no per-pixel floor: the view's target drops to its noise level
                target = min(target, n_db)
    code = codec.encode_view(raw.astype(np.float32), img.mask, tile=settings.codec_tile,
                             k_max=settings.k_max, target_psnr_db=target, noise=noise) if encode else None
    return CapturedView(img.mask, raw, code, rays, n_db, noise)


_WORKER_STAGES: dict = {}


def _capture_stored_view(path: str, v: int, encode: bool) -> CapturedView:
    """A Dask worker's task: view v of the (partial) store at ``path``, from what the store
    records (rig, settings, backend, scene); the stage is built once per worker process."""
    store = SrfStore.open(path, require=())
    settings = AcquireSettings.from_attrs(store.settings)
    key = (path, store.attrs.get("created"))
    if key not in _WORKER_STAGES:
        from srf.capture.stage import stage_for

        sc = store.attrs.get("scene") or {}
        if isinstance(sc.get("mitsuba_scene"), dict):
            scene = Path(sc["mitsuba_scene"]["source"])
        else:
            from srf.capture.scenes import stage_scene

            scene = stage_scene(store)[1]
        _WORKER_STAGES.clear()
        _WORKER_STAGES[key] = stage_for(scene, store.settings)
    return capture_view(_WORKER_STAGES[key], store.rig, v, settings, encode)
