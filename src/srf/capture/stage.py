"""The virtual light stage: renders reflectance images of a builtin scene (design §5).

Direct lighting only, with shadow rays, ray cast by Embree. Per view: ``spp x spp`` stratified
primary rays per pixel (shared by all lights), then per hit sample and light a shadow ray; all
shadow rays of a batch of lights go to Embree in one call. A pixel's value is the sum of its hit
samples' radiance over the number of samples (premultiplied over a black background), its mask
the fraction of samples that hit.

Radiance of a hit sample under one light: ``brdf_cos(wi, wo) * rgb * A * unoccluded`` with
``A = 1`` for directional lights and ``A(d) = 1 / (c + l d + q d^2)`` for point lights. Under
unit-intensity directional lights (the rig's acquisition lights) the images are the reflectance
images ``R[c, l]`` of design §3.

Shading details: the geometric normal decides the lit side (``ng . wi <= 0`` is unlit, so smooth
normals do not light the far side of the terminator); shadow rays start ``1e-5 * diagonal``
off the surface along the geometric normal; a shading normal that faces away from the camera
(silhouettes of smooth normals) is bent just enough toward the viewer for the BRDF to be
defined; surfaces seen from behind are shaded two-sided.
"""

from __future__ import annotations

import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from srf import validate
from srf._kernels import stage as _k
from srf.capture.maps import shade_inputs
from srf.capture.materials import MaterialTable, albedo_at, brdf_cos
from srf.capture.scenes import Scene, any_tangents, orthogonal_tangents
from srf.errors import InputError
from srf.raycast import RayCaster
from srf.rig import Camera, Rig

# Bound on the (sample, light) pairs of one shading batch (about 40 bytes each, plus the
# BRDF inputs gathered for the unoccluded ones): bounds the memory of one batch.
_MAX_PAIRS = 1 << 21
# Bound on the float32 values of the per-light image planes of one batch.
_MAX_PLANE_FLOATS = 1 << 24
# Shadow batches below this size are not worth splitting across threads.
_MIN_SPLIT = 1 << 15
# Smallest n . wo a shading normal may have (bent toward the viewer below it).
_MIN_COS_VIEW = 1e-3


# --------------------------------------------------------------------------------------------
# Lights and results
# --------------------------------------------------------------------------------------------


@dataclass
class DirectionalLights:
    """Directional lights: directions (L, 3) f8 unit vectors from the object toward the light
    (world frame; normalized here), rgb (L, 3) f8 intensities (irradiance at normal incidence)."""

    directions: np.ndarray
    rgb: np.ndarray | None = None

    def __post_init__(self) -> None:
        d = np.asarray(self.directions, np.float64)
        if d.ndim == 1:
            d = d[None]
        if d.ndim != 2 or d.shape[1] != 3 or d.shape[0] < 1:
            raise InputError(f"light directions must have shape (L, 3), got {d.shape}")
        nrm = np.linalg.norm(d, axis=1)
        if not np.all(np.isfinite(d)) or np.any(nrm < 1e-12):
            raise InputError("light directions must be finite nonzero vectors")
        self.directions = d / nrm[:, None]
        self.rgb = validate.rgb_rows(np.ones(3) if self.rgb is None else self.rgb, len(d), "directional light rgb")

    def __len__(self) -> int:
        return len(self.directions)

    @staticmethod
    def from_rig(rig: Rig, view: int) -> "DirectionalLights":
        """The acquisition lights of one view of a rig."""
        if not 0 <= view < rig.n_views:
            raise InputError(f"view {view} out of range 0..{rig.n_views - 1}")
        return DirectionalLights(rig.light_dir[view], rig.light_rgb[view])


@dataclass
class PointLights:
    """Point lights: positions (L, 3) f8 world frame, rgb (L, 3) f8 intensities, attenuation
    (3,) = (constant, linear, quadratic): ``A(d) = 1 / (c + l d + q d^2)``, default 1 / d^2."""

    positions: np.ndarray
    rgb: np.ndarray | None = None
    attenuation: tuple[float, float, float] = (0.0, 0.0, 1.0)

    def __post_init__(self) -> None:
        p = np.asarray(self.positions, np.float64)
        if p.ndim == 1:
            p = p[None]
        if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 1:
            raise InputError(f"point light positions must have shape (L, 3), got {p.shape}")
        if not np.all(np.isfinite(p)):
            raise InputError("point light positions must be finite")
        self.positions = p
        self.rgb = validate.rgb_rows(np.ones(3) if self.rgb is None else self.rgb, len(p), "point light rgb")
        a = np.asarray(self.attenuation, np.float64)
        if a.shape != (3,) or not np.all(np.isfinite(a)) or np.any(a < 0) or not np.any(a > 0):
            raise InputError(
                f"attenuation must be 3 non-negative numbers (constant, linear, quadratic), "
                f"not all zero; got {self.attenuation!r}"
            )
        self.attenuation = tuple(float(x) for x in a)

    def __len__(self) -> int:
        return len(self.positions)


@dataclass
class StageImage:
    """One rendered view.

    images (L, H, W, 3) f4 linear radiance per light, or (H, W, 3) when lights were combined;
    mask (H, W) f4 coverage in [0, 1] (anti-aliased alpha, 1 = object);
    depth (H, W) f4 camera z of the pixel-center hit, inf on background;
    material (H, W) i4 material index of the pixel-center hit, -1 on background;
    part (H, W) i4 part index of the pixel-center hit, -1 on background;
    stats: primary_rays, shadow_rays, seconds (wall time of the render).
    """

    images: np.ndarray
    mask: np.ndarray
    depth: np.ndarray
    material: np.ndarray
    part: np.ndarray
    stats: dict = field(default_factory=dict)


# --------------------------------------------------------------------------------------------
# The stage
# --------------------------------------------------------------------------------------------

_POOLS: dict[int, ThreadPoolExecutor] = {}


def _pool(threads: int) -> ThreadPoolExecutor:
    # one shared pool per size: stages are cheap to create and must not leak threads
    if threads not in _POOLS:
        _POOLS[threads] = ThreadPoolExecutor(threads, thread_name_prefix="srf-stage")
    return _POOLS[threads]


@dataclass
class _Surface:
    """Attributes of N hit samples ((N, 3) f8 unless noted)."""

    p: np.ndarray  # positions
    ng: np.ndarray  # geometric normals, facing the viewer
    n: np.ndarray  # shading normals, n . wo >= _MIN_COS_VIEW
    n32: np.ndarray  # the same, (N, 3) f4
    tangent: np.ndarray  # (N, 3) f4 shading tangents, orthogonal to n
    wo: np.ndarray  # (N, 3) f4 toward the camera
    mat: np.ndarray  # (N,) i4
    albedo: np.ndarray  # (N, 3) f4
    pbr: np.ndarray | None = None  # (N, 3) f4 (metallic, alpha_t, alpha_b) of PBR samples


class LightStage:
    """Renders a scene from any camera under directional or point lights.

    Builds the Embree scene and the material table once; ``render`` may be called for many
    views. ``spp``: stratified samples per pixel side (spp x spp primary rays per pixel).
    ``threads``: threads for the shadow rays (Embree releases the GIL), default all cores.
    """

    def __init__(self, scene: Scene, spp: int = 2, threads: int | None = None):
        if not isinstance(scene, Scene):
            raise InputError(f"expected a Scene, got {type(scene).__name__}")
        if not isinstance(spp, (int, np.integer)) or not 1 <= spp <= 16:
            raise InputError(f"spp must be an integer in 1..16, got {spp!r}")
        self.scene = scene
        self.spp = int(spp)
        self.caster = RayCaster(scene.vertices, scene.faces)
        self.table = MaterialTable.from_materials(scene.materials)
        # interpolate on Embree's float32 vertices so hit points lie on the traced triangles
        self._v = self.caster.vertices.astype(np.float64)
        self._f = scene.faces.astype(np.int64)
        tri = self._v[self._f]
        fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        ln = np.linalg.norm(fn, axis=1, keepdims=True)
        self._fn = np.divide(fn, ln, out=np.zeros_like(fn), where=ln > 0)
        self._eps = 1e-5 * scene.diagonal
        self._threads = max(1, threads if threads is not None else (os.cpu_count() or 1))
        self._pool = _pool(self._threads) if self._threads > 1 else None

    # -- public -----------------------------------------------------------------------------
    def render(self, camera: Camera, lights, combine: bool = False) -> StageImage:
        """Render one view under ``lights`` (DirectionalLights or PointLights).

        Returns per-light images (L, H, W, 3), or their sum (H, W, 3) when ``combine`` (the
        L images are never all held at once then).
        """
        t0 = time.perf_counter()
        if not isinstance(camera, Camera):
            raise InputError(f"expected a Camera, got {type(camera).__name__}")
        if isinstance(lights, DirectionalLights):
            light, is_point, atten = lights.directions, False, np.zeros(3)
        elif isinstance(lights, PointLights):
            light, is_point, atten = lights.positions, True, np.asarray(lights.attenuation)
        else:
            raise InputError(f"lights must be DirectionalLights or PointLights, got {type(lights).__name__}")
        rgb = lights.rgb
        H, W = camera.height, camera.width
        S = self.spp * self.spp
        L = len(light)

        # primary rays, shared by all lights
        o, d = camera.pixel_rays(self.spp)
        o, d = o.reshape(-1, 3), d.reshape(-1, 3)
        hits = self.caster.intersect(o, d)
        hit = hits.face >= 0
        mask = hit.reshape(H * W, S).mean(axis=1, dtype=np.float64).astype(np.float32).reshape(H, W)
        n_primary = len(o)

        # pixel-center attributes (depth, ids)
        if self.spp % 2 == 1:
            c = (self.spp // 2) * self.spp + self.spp // 2
            cface = hits.face.reshape(H * W, S)[:, c]
            ct = hits.t.reshape(H * W, S)[:, c]
            cd = d.reshape(H * W, S, 3)[:, c]
        else:
            jj, ii = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5, indexing="xy")
            co, cd = camera.rays_through(jj, ii)
            cd = cd.reshape(-1, 3)
            ch = self.caster.intersect(co.reshape(-1, 3), cd)
            cface, ct = ch.face, ch.t
            n_primary += len(cd)
        chit = cface >= 0
        depth = np.full(H * W, np.inf, np.float32)
        depth[chit] = (ct[chit] * (cd[chit] @ camera.forward)).astype(np.float32)
        material = np.full(H * W, -1, np.int32)
        part = np.full(H * W, -1, np.int32)
        material[chit] = self.scene.face_material[cface[chit]]
        part[chit] = self.scene.face_part[cface[chit]]

        idx = np.flatnonzero(hit)
        surf = self._surface(o[idx], d[idx], hits.t[idx], hits.face[idx], hits.u[idx], hits.v[idx])
        sample_pixel = (idx // S).astype(np.int64)

        # shade in batches of lights bounded by pair count and plane memory
        Lc = max(1, min(L, _MAX_PAIRS // max(1, len(idx)), _MAX_PLANE_FLOATS // (3 * H * W)))
        live = np.any(rgb > 0, axis=1)
        out = np.zeros((H, W, 3), np.float32) if combine else np.zeros((L, H, W, 3), np.float32)
        n_shadow = 0
        for l0 in range(0, L, Lc):
            l1 = min(L, l0 + Lc)
            # per-light planes of this batch (the output itself unless combining)
            if combine:
                planes = np.zeros((l1 - l0, H * W, 3), np.float32)
            else:
                planes = out[l0:l1].reshape(-1, H * W, 3)
            n_shadow += self._shade(surf, sample_pixel, light[l0:l1], rgb[l0:l1], live[l0:l1],
                                    is_point, atten, 1.0 / S, planes)
            if combine:
                out += planes.sum(axis=0).reshape(H, W, 3)
        stats = {"primary_rays": n_primary, "shadow_rays": n_shadow,
                 "seconds": time.perf_counter() - t0}
        return StageImage(images=out, mask=mask, depth=depth.reshape(H, W),
                          material=material.reshape(H, W), part=part.reshape(H, W), stats=stats)

    def render_rig_view(self, rig: Rig, view: int, combine: bool = False) -> StageImage:
        """One acquisition view of a rig under its own lights (reflectance images when the
        rig's intensities are 1)."""
        return self.render(rig.camera(view), DirectionalLights.from_rig(rig, view), combine)

    # -- internals --------------------------------------------------------------------------
    def _surface(self, o, d, t, face, u, v) -> _Surface:
        f = self._f[face]
        b1 = u.astype(np.float64)[:, None]
        b2 = v.astype(np.float64)[:, None]
        b0 = 1.0 - b1 - b2

        def interp(a):
            return b0 * a[f[:, 0]] + b1 * a[f[:, 1]] + b2 * a[f[:, 2]]

        sc = self.scene
        p = interp(self._v)
        wo = -np.asarray(d, np.float64)
        ng = self._fn[face].copy()
        n = interp(sc.vertex_normals)
        tg = interp(sc.vertex_tangents)
        p_rest = interp(sc.rest_vertices)
        # two-sided: a face seen from behind shades as its front
        back = np.sum(ng * wo, axis=1) < 0
        ng[back] *= -1.0
        n[back] *= -1.0
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
        mat = sc.face_material[face].astype(np.int32)
        albedo = albedo_at(self.table, mat, p_rest)
        pbr = None
        if self.table.has_pbr:  # a user mesh: texture maps, normal maps, anisotropy directions
            tg = orthogonal_tangents(tg, n)
            albedo, pbr, n, tg = shade_inputs(sc.maps, self.table, mat, face, np.hstack([b0, b1, b2]),
                                              self._f, n, tg, albedo)
        # bend shading normals that face away from the viewer (smooth-normal silhouettes)
        cv = np.sum(n * wo, axis=1)
        bend = cv < _MIN_COS_VIEW
        if bend.any():
            n[bend] += (_MIN_COS_VIEW - cv[bend])[:, None] * wo[bend]
            n[bend] /= np.linalg.norm(n[bend], axis=1, keepdims=True)
        tg -= np.sum(tg * n, axis=1, keepdims=True) * n
        tl = np.linalg.norm(tg, axis=1)
        bad = tl < 1e-6
        tg[~bad] /= tl[~bad, None]
        if bad.any():
            tg[bad] = any_tangents(n[bad])
        # the BRDF inputs in float32 (what brdf_cos takes): cheaper gathers per light
        f32 = np.float32
        return _Surface(p=p, ng=ng, n=n, n32=n.astype(f32), tangent=tg.astype(f32), wo=wo.astype(f32),
                        mat=mat, albedo=albedo, pbr=pbr)

    def _occluded(self, org, dirs, tfar) -> np.ndarray:
        P = len(org)
        if self._pool is None or P < _MIN_SPLIT:
            return self.caster.occluded(org, dirs, tfar)
        bounds = np.linspace(0, P, self._threads + 1).astype(int)
        parts = self._pool.map(
            lambda ab: self.caster.occluded(org[ab[0]:ab[1]], dirs[ab[0]:ab[1]], tfar[ab[0]:ab[1]]),
            list(zip(bounds[:-1], bounds[1:])),
        )
        return np.concatenate(list(parts))

    def _shade(self, surf: _Surface, sample_pixel, light, rgb, live, is_point, atten, scale, planes) -> int:
        """Add the radiance of one batch of lights into planes (Lb, H*W, 3); returns #shadow rays."""
        ps, pl, org, dirs, tfar, att, start = _k.shadow_rays(
            surf.p, surf.ng, surf.n, np.ascontiguousarray(light, np.float64), live, bool(is_point),
            atten, self._eps,
        )
        if len(ps) == 0:
            return 0
        keep = ~self._occluded(org, dirs, tfar)
        ps, pl, att, wi = ps[keep], pl[keep], att[keep], dirs[keep]
        start = np.searchsorted(pl, np.arange(len(light) + 1)).astype(np.int64)
        f = brdf_cos(self.table, surf.mat[ps], surf.albedo[ps], surf.n32[ps], surf.tangent[ps], wi,
                     surf.wo[ps], None if surf.pbr is None else surf.pbr[ps])
        _k.accumulate(f, att, ps, start, sample_pixel, np.ascontiguousarray(rgb, np.float64), scale, planes)
        return len(org)


def render_view(scene: Scene, camera: Camera, lights, spp: int = 2, warp=None, t: float = 0.0,
                combine: bool = False) -> StageImage:
    """Render one view of ``scene`` (deformed by ``warp`` at time ``t`` when given).

    The deformed scene is :meth:`Scene.deformed` (normals from the warped mesh, tangents by the
    Jacobian, textures at rest positions): the ground truth of a deformed render.
    """
    if warp is not None:
        scene = scene.deformed(warp, t)
    return LightStage(scene, spp).render(camera, lights, combine=combine)


def stage_for(scene, settings: dict | None = None, spp: int | None = None):
    """The capture backend a store's ``settings`` name (``backend``: ``stage``, the default, or
    ``mitsuba`` with its ``mitsuba`` settings: spp, max_depth, variant, light_size_deg) for ``scene``: a
    :class:`LightStage` of ``spp`` samples per pixel side (default the settings' ``spp``) or a
    :class:`srf.capture.mitsuba.MitsubaStage`. The truth of a store comes from the backend that
    captured it."""
    settings = settings or {}
    if settings.get("backend", "stage") == "mitsuba":
        from srf.capture.mitsuba import MitsubaStage

        from srf.capture.mitsuba import llvm19_found

        m = settings.get("mitsuba") or {}
        variant = str(m.get("variant", "auto"))
        if variant == "llvm_ad_rgb" and not llvm19_found():  # the same images up to noise
            variant = "scalar_rgb"
        return MitsubaStage(scene, spp=int(m.get("spp", 64)), max_depth=int(m.get("max_depth", 8)),
                            variant=variant, light_size_deg=float(m.get("light_size_deg", 0.0)))
    return LightStage(scene, spp=int(spp if spp is not None else settings.get("spp", 2)))
