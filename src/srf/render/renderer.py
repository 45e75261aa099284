"""One frame: the renderer composes the stages (design §1); the mathematics lives in them.

    deformed surfels (p*, u, v)           the rest surfels when no warp is given
      -> cull back faces / off-screen      (srf._kernels.frame.cull_flags)
      -> look-up L: object-space directions -> acquisition space   (srf.render.lookup)
      -> ULR camera weights (view direction, visibility bits)      (srf.render.ulr)
      -> light weights of the new lights   (srf.render.lights, srf.render.envmap, ulr)
      -> shading operations (surfel, camera, acquisition light, pixel, RGB weight)  (ops)
      -> deferred execution against the chunk cache -> per-surfel radiance  (execute)
      -> EWA splatting -> HDR image, alpha, depth                  (srf.render.splat)

With look-ups at pixels (``RenderOptions.shade_at = "pixel"``, the default) the splatting comes
first, as a G-buffer (each pixel's dominant surfel), the weights are made for the surfels the
pixels show, and every pixel repeats its surfel's operations at its own acquisition-space point
(srf.render.gbuffer) before the execution writes the image.

Every reflectance query goes through an acquisition-space position (the surfel's p0, or the
pixel's point on its splat) and acquisition-space directions, so deformation only changes the
first two steps.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from srf import budget, viz
from srf._kernels import frame as _kf
from srf.errors import InputError
from srf.render import gbuffer, lookup, ops, splat, ulr
from srf.render.cache import ChunkCache
from srf.render.envmap import EnvironmentMap
from srf.render.execute import execute
from srf.render.lights import Light, lights_inside, pack_lights
from srf.render.options import EXTRAPOLATION_DEG, LIGHT_EXTRAPOLATION_DEG, RenderOptions

#: Per-pixel look-ups with sampling "auto" interpolate bilinearly where a frame magnifies the
#: captures more than this (pixels per unit length at the object against the acquisition's).
PIXEL_BILINEAR_MAG = 1.5
#: Per-view light sets: up to this many new lights (every point-light set and environment
#: sampling the options allow) take the fused dense per-camera weights, whose memory (n, kc,
#: L, 3) f4 does not grow with their count; the naive order takes the raw operations.
DENSE_CAMS_MAX_LIGHTS = 4096
#: A deformed object's environment samples are weighted once per cluster of surfels whose
#: direction maps agree to 1 / ENV_MAP_LEVELS of their largest entry (0: per surfel).
ENV_MAP_LEVELS = 32
from srf.render.source import CodeChunkSource
from srf.rig import Camera
from srf.settings import AcquireSettings
from srf.store import SrfStore

__all__ = ["Renderer", "Frame"]

# the fused kernels' stand-in for "no per-surfel map" (never read)
_NO_MAP = np.zeros((1, 3, 3))


def _checked_radiance(radiance: np.ndarray, what: str) -> None:
    """InputError if the execution's radiance (n, 3) is not finite (the store's data is bad);
    else clamp it at 0 in place: the codec's reconstruction can dip slightly below zero where
    the data is dark, radiance cannot."""
    if not np.all(np.isfinite(radiance)):
        bad = int(np.count_nonzero(~np.isfinite(radiance).all(axis=1)))
        raise InputError(f"the store's reflectance data is not finite: {bad} {what} got NaN or inf")
    np.maximum(radiance, 0.0, out=radiance)


@dataclass
class Frame:
    """A rendered frame: rgb (H, W, 3) f32 linear HDR, alpha (H, W) f32, depth (H, W) f32
    (camera z, inf where empty), and the frame statistics (counts and per-stage milliseconds).
    rgb is the surface's radiance where covered (straight, not multiplied by alpha); the frame
    as seen over a background composites it by alpha."""

    rgb: np.ndarray
    alpha: np.ndarray
    depth: np.ndarray
    stats: dict = field(default_factory=dict)

    @property
    def over_black(self) -> np.ndarray:
        """(H, W, 3) f32 the frame composited over black, ``rgb * alpha``: what a viewer sees,
        and the form of the captures and the light stage's images (premultiplied by coverage)."""
        return self.rgb * self.alpha[..., None]


def _silhouette_alpha(alpha: np.ndarray, pix: np.ndarray, coverage: np.ndarray, stats: dict) -> np.ndarray:
    """The frame's coverage (H, W) f4 with the captures' own at its silhouette: the covered
    pixels pix (Q,) i8 within one pixel of an uncovered one (alpha < 0.5 in the 3 x 3
    neighbourhood, outside the frame uncovered) take their look-ups' captured coverage
    (coverage (Q,), :attr:`srf.render.execute.ExecStats.coverage`: the cameras' mask samples),
    as opacity hulls do, instead of the splats' falloff; the rest keep the splats'. Inside the
    silhouette the hull projects into every mask, so the captures would say 1 there (and at an
    occlusion boundary inside the frame the surface behind covers the pixel). A pixel that this
    would leave uncovered inside covered ones keeps the splats' coverage (no new pinholes)."""
    from scipy.ndimage import convolve, minimum_filter

    out = alpha.copy()
    stats["pixels_silhouette"] = 0
    if not len(pix):
        return out
    H, W = alpha.shape
    # the covered pixels' box and a pixel around it (outside it nothing changes)
    rows, cols = np.divmod(pix, W)
    r0, r1 = max(int(rows.min()) - 1, 0), min(int(rows.max()) + 2, H)
    c0, c1 = max(int(cols.min()) - 1, 0), min(int(cols.max()) + 2, W)
    box = alpha[r0:r1, c0:c1]
    lin = (rows - r0) * (c1 - c0) + (cols - c0)  # pix in the box
    near = minimum_filter(box, size=3, mode="constant", cval=0.0).ravel()[lin] < 0.5
    q = lin[near]
    new = box.copy().ravel()
    new[q] = np.clip(coverage[near], 0.0, 1.0)
    # a pixel the captures leave uncovered but the new coverage encloses (6 of its 8
    # neighbours covered) would be a pinhole again (a thin part, minified): it keeps the splats'
    cov = (new > 0.5).reshape(box.shape)
    nbr = convolve(cov.astype(np.int8), np.ones((3, 3), np.int8), mode="constant") - cov
    back = q[~cov.reshape(-1)[q] & (nbr.reshape(-1)[q] >= 6) & (box.reshape(-1)[q] > 0.5)]
    new[back] = box.reshape(-1)[back]
    out[r0:r1, c0:c1] = new.reshape(box.shape)
    stats["pixels_silhouette"] = int(len(q) - len(back))
    return out


def _uniform(J, keep) -> bool:
    """True when every kept surfel's Jacobian J (N, 3, 3) is the same matrix (to 1e-6
    relative): the warp moves the object as a whole (identity, rigid or affine), keeping what
    occludes what. Without Jacobians (None): False."""
    if J is None:
        return False
    first = 0 if keep is None else int(np.argmax(keep))
    if not len(J) or (keep is not None and not keep[first]):
        return True
    J0 = J[first]
    tol = 1e-6 * max(1.0, float(np.abs(J0).max()))
    # a deforming warp shows on a sparse sample already (no full pass over every Jacobian)
    probe = slice(first, None, 97)
    d = np.abs(J[probe] - J0).max(axis=(1, 2))
    if np.any(d[keep[probe]] > tol if keep is not None else d > tol):
        return False
    Jk = J if keep is None else J[keep]
    return bool(np.abs(Jk - J0).max() <= tol)


class Renderer:
    """Renders a built store. Keeps the surfels and a warm chunk cache across frames."""

    def __init__(self, store: SrfStore, options: RenderOptions | None = None):
        self.store = store
        self.rig = store.rig
        self.surfels = store.surfels()
        self.source = CodeChunkSource(store)
        self.options = None
        self.cache = None
        self._fit = None  # the fitted-brdf baseline's parameters, loaded on first use
        self._keep_all = None  # (N,) all-True keep mask of the cull, made on first use
        self._rest_normals = None  # (N, 3) f8 unit rest normals, made on first use (_prior_normals)
        self._light_cand = ulr.LightCandidates()  # kept across frames
        self._light_sets = ulr.LightSetCandidates()  # per-view light sets: their index tables
        self._dense_buf = None  # the buffer of the dense light weights (_dense_out)
        self._own_bits = None  # (N,) bool: surfels of this frame that blend over vis_own (render)
        self._motion_nbr = None  # rest neighbours of the local-motion test, made on first use
        self.reconfigure(options if options is not None else RenderOptions())

    def reconfigure(self, options: RenderOptions) -> None:
        """Render the next frames with ``options``, keeping the surfels and, unless the budget
        changes, the warm chunk cache (the viewer switches look-ups and visualizations this
        way). InputError for options that are not RenderOptions or do not suit the store."""
        if not isinstance(options, RenderOptions):
            raise InputError(f"options must be RenderOptions, got {type(options).__name__}")
        if options.lights is not None and options.lookup == "fitted-brdf":
            raise InputError("lookup 'fitted-brdf' uses every acquisition light (its fit); "
                             "it does not take a subset of the lights")
        old, self.options = self.options, options
        if old is not None and (old.views, old.lights) != (options.views, options.lights):
            self._light_cand = ulr.LightCandidates()  # candidates of another light set
        if old is None or old.cache_mb != options.cache_mb:
            cache_mb = options.cache_mb
            # an infinite budget: a cache that grows to what the frames touch
            self.cache = ChunkCache(self.source.geometry,
                                    int(cache_mb * 2**20) if np.isfinite(cache_mb) else None,
                                    widths=self.source.row_widths())
        sampling = options.sampling
        # (look-ups at pixels decide "auto" per frame, by its magnification: _pixel_sampling)
        if sampling == "auto" and options.shade_at == "surfel":
            px = float(AcquireSettings.from_attrs(self.store.settings).surfel_spacing_px)
            sampling = "nearest" if px <= 0.5 else "bilinear"
        self.sampling = sampling
        # the cameras ULR chooses from: all views, or a subset (its own rig and visibility bits)
        # a deformed frame takes only the cameras that see each surfel's own surface (vis_own,
        # where the store has it): a hull surfel carries its samples to a new place, and a
        # sample of another surface (an occluder beside it) would paint that surface there
        own = self.surfels.vis_own
        self.ulr_rig, self.ulr_vis, self.view_map = self.rig, self.surfels.vis, None
        self.ulr_vis_own = own
        if self.options.views is not None:
            self.ulr_rig, self.ulr_vis, self.view_map = ulr.restrict_views(
                self.rig, self.surfels.vis, self.options.views)
            if own is not None:
                self.ulr_vis_own = ulr.restrict_views(self.rig, own, self.options.views)[1]
        # the surfels whose own bits differ from the hull's: the only ones the choice concerns
        self._own_differs = None if self.ulr_vis_own is None else np.any(self.ulr_vis_own != self.ulr_vis, axis=1)
        # the lights ULR chooses from: all, or a subset (held-out lights) mapped back to the
        # store's indices before the look-ups
        self.light_rig, self.light_map = self.rig, None
        if self.options.lights is not None:
            self.light_rig, self.light_map = ulr.restrict_lights(self.rig, self.options.lights)

    def check_camera(self, camera: Camera, deformed=None) -> None:
        """InputError for a camera inside the object or one that does not see it at all (the
        deformed object when ``deformed`` is given)."""
        p = self._geometry(deformed)[0]
        lo, hi = p.min(axis=0), p.max(axis=0)
        C = camera.center
        if np.all(C > lo) and np.all(C < hi):
            raise InputError(f"camera at {np.round(C, 3).tolist()} is inside the object's bounding box")
        xy, z = camera.project(p)
        seen = (z > 0) & (xy[:, 0] >= 0) & (xy[:, 0] < camera.width) & (xy[:, 1] >= 0) & (xy[:, 1] < camera.height)
        if not seen.any():
            raise InputError("camera looks away from the object: no surfel projects into its image")

    # ------------------------------------------------------------------ pieces
    def _active(self, camera: Camera, p, u, v, keep=None) -> np.ndarray:
        """Indices (n,) i8 of the surfels facing the camera and projecting near its image (and
        kept, ``keep`` (N,) bool, where given): p, u, v (N, 3) f4 object space. One fused pass
        (:func:`srf._kernels.frame.cull_flags`)."""
        p, u, v = (np.ascontiguousarray(x, np.float32) for x in (p, u, v))
        if keep is None:
            if self._keep_all is None or len(self._keep_all) != len(p):
                self._keep_all = np.ones(len(p), np.bool_)
            keep = self._keep_all
        f = _kf.cull_flags(p, u, v, np.ascontiguousarray(camera.center, np.float64),
                           np.ascontiguousarray(camera.R, np.float64),
                           np.ascontiguousarray(camera.t, np.float64),
                           np.ascontiguousarray(camera.K, np.float64), float(camera.width),
                           float(camera.height), np.ascontiguousarray(keep, np.bool_))
        return np.flatnonzero(f)

    def _light_dense(self, a, p, L, lights, env_dirs, env_rgb, stats):
        """Per-surfel weights over the (shared) acquisition lights, (n, L, 3) f4, of the point
        and directional ``lights`` and an environment's sampled lights (env_dirs, env_rgb (M, 3)
        or None): :func:`srf.render.ulr.dense_light_weights`. a (n,) the active surfels, p
        (n, 3) f4 their positions (object space), L (n, 3, 3) f8 the maps or None."""
        t0 = time.perf_counter()
        n0 = self._prior_normals(a)
        rig, k = self.light_rig, self.options.k_lights
        out = self._dense_out(len(p), rig.n_lights)
        if env_dirs is None or (n0 is None and L is None):
            # one pass (an undeformed object's environment is uniform: weighted once)
            packed = pack_lights(lights, env_dirs, env_rgb, mapped=L is not None or n0 is not None)
            dense = ulr.dense_light_weights(p, L, packed, rig, k, self._light_cand, out, n0)
        else:
            if lights:
                dense = ulr.dense_light_weights(p, L, pack_lights(lights, mapped=True), rig, k, self._light_cand,
                                                out, n0)
            else:  # the environment alone
                dense = out
                dense.fill(0.0)
            w_env = self._env_weights(p, L, env_dirs, env_rgb, stats)
            if n0 is None:
                dense += w_env
            else:
                # the lights shaped one by one, the environment as a whole (one gain per surfel
                # and channel, as a projected environment gets: the two paths agree)
                n_env = n0 if L is None else ulr.unit_rows(np.einsum("nji,nj->ni", L, n0))  # L^T n0
                dense += w_env * ulr.env_prior_gain(n0, n_env, env_dirs, env_rgb, w_env, rig.light_dir[0])[:, None, :]
        stats["ms_light_weights"] = 1e3 * (time.perf_counter() - t0)
        return self._all_lights(dense)

    def _env_weights(self, p, L, env_dirs, env_rgb, stats) -> np.ndarray:
        """(n, Lr, 3) f4: the dense weights of an environment's sampled lights (env_dirs,
        env_rgb (M, 3), object frame) at the surfels p (n, 3), mapped by L (n, 3, 3) or None.
        They depend on the surfel only through its map, so under a map the surfels whose maps
        agree to ENV_MAP_LEVELS (:func:`srf.render.ulr.map_clusters`) share those of their
        cluster's first surfel: M selections per cluster instead of per surfel."""
        rig, k = self.light_rig, self.options.k_lights
        packed = pack_lights([], env_dirs, env_rgb, mapped=L is not None)
        if L is None or ENV_MAP_LEVELS <= 0:
            return ulr.dense_light_weights(p, L, packed, rig, k, self._light_cand,
                                           np.empty((len(p), rig.n_lights, 3), np.float32))
        rep, inv = ulr.map_clusters(L, ENV_MAP_LEVELS)
        stats["env_map_clusters"] = len(rep)
        w = ulr.dense_light_weights(p[rep], np.ascontiguousarray(L[rep]), packed, rig, k, self._light_cand,
                                    np.empty((len(rep), rig.n_lights, 3), np.float32))
        return w[inv]

    def _prior_normals(self, a) -> np.ndarray | None:
        """The unit rest normals (n, 3) f8 (acquisition space) of the active surfels a that the
        cosine prior shapes the light blend with, or None without the prior."""
        if self.options.light_prior != "cosine":
            return None
        if self._rest_normals is None:  # the store's, once: they do not move with the object
            sf = self.surfels
            n0 = np.cross(sf.u0.astype(np.float64), sf.v0.astype(np.float64))
            n0 /= np.maximum(np.linalg.norm(n0, axis=1, keepdims=True), 1e-300)
            self._rest_normals = n0
        return self._rest_normals[a]

    def _all_lights(self, w: np.ndarray) -> np.ndarray:
        """Weights (..., L_sub, 3) over the blended lights -> (..., L, 3) over the store's (zero at
        the lights left out)."""
        if self.light_map is None:
            return w
        out = np.zeros(w.shape[:-2] + (self.rig.n_lights, 3), np.float32)
        out[..., self.light_map, :] = w
        return out

    def _dense_out(self, n, Lr):
        """An (n, Lr, 3) f4 array for the dense light weights, in a buffer kept across frames:
        a fresh ~30 MB array every frame costs its page faults (measured 10-12 ms a frame on the
        benchmark whenever the kernel cannot map it with huge pages). The frame consumes the
        weights before the next one, so one buffer serves; it grows by 25% when too small."""
        size = n * Lr * 3
        buf = self._dense_buf
        if buf is None or buf.size < size:
            buf = self._dense_buf = np.empty(int(size * 1.25) + 1, np.float32)
        return buf[:size].reshape(n, Lr, 3)

    # ------------------------------------------------------------------ deformation
    def deform(self, warp, t: float = 0.0, allow_degenerate: bool = False, warn=None, subset=None):
        """The store's surfels deformed by ``warp`` at time ``t`` (srf.warps): positions and
        tangent axes by the warp and its Jacobian (design §8). A Jacobian singular or flipping
        orientation at some surfels is an InputError naming the warp and the fraction affected;
        with ``allow_degenerate`` a warning, and those surfels are not rendered.
        ``subset`` (n,) i8: deform only these surfels (a preview, with ``render(...,
        splat_scale=)``); the others keep their rest pose and are not rendered.
        Returns a :class:`srf.warps.Deformed` to pass as ``render(..., deformed=)``."""
        from srf import warps

        if not isinstance(t, (int, float, np.floating, np.integer)) or not np.isfinite(t):
            raise InputError(f"deform: time t must be a finite number, got {t!r}")
        sf = self.surfels
        if subset is None:
            d = warps.deform_surfels(warp, sf.p0, sf.u0, sf.v0, float(t))
            d.keep = warps.check_degenerate(d, warps.describe(warp), allow=allow_degenerate, warn=warn)
            return d
        idx = np.asarray(subset, np.int64)
        ds = warps.deform_surfels(warp, sf.p0[idx], sf.u0[idx], sf.v0[idx], float(t))
        ks = warps.check_degenerate(ds, warps.describe(warp), allow=allow_degenerate, warn=warn)
        N = len(sf.p0)
        p, u, v = (np.array(x, np.float32) for x in (sf.p0, sf.u0, sf.v0))
        p[idx], u[idx], v[idx] = ds.p, ds.u, ds.v
        J = np.empty((N, 3, 3))
        J[:] = np.eye(3)
        J[idx] = ds.J
        det = np.ones(N)
        det[idx] = ds.det
        keep = np.zeros(N, bool)
        keep[idx] = True if ks is None else ks
        return warps.Deformed(p=p, u=u, v=v, J=J, det=det, keep=keep)

    def _geometry(self, deformed):
        """(p, u, v, J, keep) of the surfels to render: rest surfels or the deformed ones."""
        sf = self.surfels
        if deformed is None:
            return sf.p0, sf.u0, sf.v0, None, None
        if isinstance(deformed, (tuple, list)):
            p, u, v = deformed[:3]
            J = deformed[3] if len(deformed) > 3 else None
            keep = None
        else:
            p, u, v = deformed.p, deformed.u, deformed.v
            J, keep = getattr(deformed, "J", None), getattr(deformed, "keep", None)
        N = len(sf.p0)
        out = []
        for name, x in (("p", p), ("u", u), ("v", v)):
            x = np.ascontiguousarray(x, np.float32)  # the fused kernels' layout
            if x.shape != (N, 3):
                raise InputError(f"deformed {name} must have shape ({N}, 3), got {x.shape}")
            out.append(x)
        if J is not None:
            J = np.asarray(J, np.float64)
            if J.shape != (N, 3, 3):
                raise InputError(f"deformed J must have shape ({N}, 3, 3), got {J.shape}")
        if keep is not None:
            keep = np.asarray(keep, bool)
            if keep.shape != (N,):
                raise InputError(f"deformed keep must have shape ({N},), got {keep.shape}")
        # whole-array tests first: the per-row reduction over 3 columns is the slow part, and
        # is only needed where something is not finite
        if not (np.isfinite(out[0]).all() and np.isfinite(out[1]).all() and np.isfinite(out[2]).all()):
            bad = ~np.isfinite(out[0]).all(axis=1) | ~np.isfinite(out[1]).all(axis=1) | ~np.isfinite(out[2]).all(axis=1)
            if keep is None:
                raise InputError(f"deformed surfels are not finite: {100 * bad.mean():.2f}% of them")
            keep = keep & ~bad
        return out[0], out[1], out[2], J, keep

    def _lookup(self, a, ua, va, J, deformed: bool):
        """Per-surfel direction maps (n, 3, 3) object -> acquisition space for the options'
        look-up method (:func:`srf.render.lookup.direction_maps`), or None where directions are
        used as they are."""
        if not deformed:
            return None
        sf = self.surfels
        return lookup.direction_maps(self.options.lookup, sf.u0[a], sf.v0[a], ua, va,
                                     None if J is None else J[a])

    def _lookup_view(self, camera: Camera, a, pa, ua, va, J, deformed: bool):
        """(L, v_obj, v_acq): the direction maps of :meth:`_lookup` ((n, 3, 3) f8 or None), the
        unit view directions (n, 3) f8 toward the camera (object space) and those mapped
        through L (acquisition space; v_obj itself without a map). Fused kernels of
        srf._kernels.frame for the rotation (L and directions in one pass) and the others."""
        C = np.ascontiguousarray(camera.center, np.float64)
        pa = np.ascontiguousarray(pa, np.float32)
        if deformed and self.options.lookup == "rotation":
            sf = self.surfels
            return _kf.rotation_view(sf.u0, sf.v0, np.ascontiguousarray(a, np.int64),
                                     np.ascontiguousarray(ua, np.float32),
                                     np.ascontiguousarray(va, np.float32), pa, C)
        L = self._lookup(a, ua, va, J, deformed)
        if L is None:
            v_obj, v_acq = _kf.view_dirs(pa, C, _NO_MAP, False)
        else:
            L = np.ascontiguousarray(L, np.float64)
            v_obj, v_acq = _kf.view_dirs(pa, C, L, True)
        return L, v_obj, v_acq

    # ------------------------------------------------------------------ frame
    def render(self, camera: Camera, lights: list[Light] = (), env: EnvironmentMap | None = None,
               deformed=None, keep: np.ndarray | None = None, splat_scale: float = 1.0) -> Frame:
        """Render ``camera``'s view under ``lights`` (point/directional) and ``env``.

        deformed: None renders the undeformed object; else the deformed surfels, a
        :class:`srf.warps.Deformed` (from :meth:`deform`; carries the Jacobians and the surfels
        to keep) or a tuple (p, u, v[, J]) of (N, 3) object-space positions and tangent axes.
        keep (N,) bool: render only these surfels (with the deformation's own); splat_scale:
        grow every splat by this factor (a preview drawing every k-th surfel uses sqrt(k)).
        """
        opt = self.options
        # the cache grows to its budget at most, and to the store's decoded codes at most; an
        # unbounded cache grows to what the frames touch, and checks each growth itself
        g = self.source.geometry
        cache = min(opt.cache_mb, g.n_chunks * g.slot_bytes / 2**20) if np.isfinite(opt.cache_mb) else 0.0
        budget.check_memory(f"rendering a {camera.width}x{camera.height} frame",
                            budget.render_bytes(camera.width, camera.height, len(self.surfels.p0), cache))
        lights = list(lights)
        if not lights and env is None and opt.viz in (None, "blend-lights"):
            raise InputError("nothing lights the scene: give at least one light or an environment map")
        stats: dict = {"lookup": opt.lookup if deformed is not None else "identity"}
        t_all = time.perf_counter()
        t0 = time.perf_counter()
        p, u, v, J, kept = self._geometry(deformed)
        if kept is not None and keep is None:
            stats["surfels_dropped"] = int(np.count_nonzero(~kept))
        if keep is not None:
            keep = np.asarray(keep, bool)
            if keep.shape != (len(p),):
                raise InputError(f"keep must have shape ({len(p)},), got {keep.shape}")
            kept = keep if kept is None else kept & keep
        a = self._active(camera, p, u, v, kept)
        # the cameras a frame blends over (_camera_blend): the hull's bits, or each surfel's own
        # where the deformation moves it apart from its surroundings (not where the object
        # moves as a whole, or a neighbourhood moves together)
        self._own_bits = None
        if deformed is not None and self.ulr_vis_own is not None and J is not None and not _uniform(J, kept):
            self._own_bits = self._moved_apart(p, J, a)
        pa, ua, va = _kf.gather_rows(p, u, v, a)
        stats["surfels"] = len(p)
        stats["surfels_active"] = len(a)
        stats["lights_inside"] = len(lights_inside(lights, p, u, v, kept))
        stats["ms_cull"] = 1e3 * (time.perf_counter() - t0)

        t0 = time.perf_counter()
        L, v_obj, v_acq = self._lookup_view(camera, a, pa, ua, va, J, deformed is not None)
        stats["ms_lookup"] = 1e3 * (time.perf_counter() - t0)

        unsampled = None  # surfels with no captured sample (the reflectance field's execution)
        stats["shade_at"] = "surfel"
        if opt.viz == "anisotropy":
            radiance = viz.anisotropy_colors(ua, va)
        elif opt.lookup == "fitted-brdf" and opt.viz is None:
            radiance = self._shade_fitted(a, pa, ua, va, v_obj, lights, env, stats)
        elif opt.shade_at == "pixel" and opt.viz is None:
            return self._render_pixels(camera, a, pa, ua, va, L, v_acq, lights, env, deformed is not None,
                                       splat_scale, stats, t_all)
        else:
            radiance, unsampled = self._shade_ulr(a, pa, L, v_acq, lights, env, deformed is not None, stats)

        _checked_radiance(radiance, "surfels")
        t0 = time.perf_counter()
        if unsampled is not None and len(unsampled):
            # no captured pixel under any of their samples (outside every chosen camera's
            # mask): not drawn, so that their neighbours cover them (they would be black)
            drawn = np.ones(len(pa), bool)
            drawn[unsampled] = False
            pa, ua, va, radiance = pa[drawn], ua[drawn], va[drawn], radiance[drawn]
        if splat_scale != 1.0:
            ua, va = ua * np.float32(splat_scale), va * np.float32(splat_scale)
        img = splat.splat(camera, pa, ua, va, radiance, lowpass_px=opt.lowpass_px)
        stats["pixels_pinholes"] = img.pinholes
        stats["ms_splat"] = 1e3 * (time.perf_counter() - t0)
        stats["ms_total"] = 1e3 * (time.perf_counter() - t_all)
        return Frame(rgb=img.rgb, alpha=img.alpha, depth=img.depth, stats=stats)

    def _render_pixels(self, camera, a, pa, ua, va, L, v_acq, lights, env, deformed: bool, splat_scale,
                       stats, t_all) -> Frame:
        """The frame by deferred per-pixel look-ups (:mod:`srf.render.gbuffer`): the active
        surfels a (n,) splatted into a G-buffer first; only the surfels that some pixel shows
        get camera and light weights (so the work follows min(surfels, pixels)), and each covered
        pixel repeats its dominant surfel's operations at its own acquisition-space point."""
        opt = self.options
        sf = self.surfels
        stats["shade_at"] = "pixel"
        t0 = time.perf_counter()
        u0, v0 = sf.u0[a], sf.v0[a]
        if splat_scale != 1.0:
            # grown splats (a preview): the rest frame grows with them, so that the splat
            # coordinates still carry a pixel to its own point
            ua, va = ua * np.float32(splat_scale), va * np.float32(splat_scale)
            u0, v0 = u0 * np.float32(splat_scale), v0 * np.float32(splat_scale)
        img = splat.splat(camera, pa, ua, va, np.zeros_like(pa), lowpass_px=opt.lowpass_px)
        stats["pixels_pinholes"] = img.pinholes
        stats["ms_splat"] = 1e3 * (time.perf_counter() - t0)
        t0 = time.perf_counter()
        pts = gbuffer.pixel_points(camera, img.id, pa, ua, va, sf.p0[a], u0, v0)
        # the surfels some pixel shows, ascending, and each pixel's index among them (np.unique's
        # result, by a flag per active surfel instead of a sort of the pixels)
        flag = np.zeros(len(a), bool)
        flag[pts.dom] = True
        shown = np.flatnonzero(flag)
        pts.dom = (np.cumsum(flag) - 1)[pts.dom]
        stats["surfels_shown"] = len(shown)
        stats["ms_gbuffer"] = 1e3 * (time.perf_counter() - t0)
        frame_ops = self._shade_ulr(a[shown], pa[shown], None if L is None else L[shown], v_acq[shown],
                                    lights, env, deformed, stats, execute_ops=False)
        t0 = time.perf_counter()
        if isinstance(frame_ops, ops.ShadingOps):
            g = self.source.geometry
            frame_ops = ops.merge(frame_ops, len(shown), g.n_views, g.n_lights)
        sampling = self._pixel_sampling(camera, pa)
        stats["sampling"] = sampling
        pops = gbuffer.pixel_ops(frame_ops, pts, self.rig, nearest=sampling == "nearest")
        stats["ms_gbuffer"] += 1e3 * (time.perf_counter() - t0)
        t0 = time.perf_counter()
        radiance, es = execute(pops, self.source, len(pts), order=opt.order, cache=self.cache,
                               simulate_naive=opt.naive_stats, renormalize=True, coverage=True,
                               check_entries=False)
        self._exec_stats(es, stats)
        stats["ms_execute"] = 1e3 * (time.perf_counter() - t0)
        _checked_radiance(radiance, "pixels")
        H, W = img.id.shape
        alpha = _silhouette_alpha(img.alpha, pts.pix, es.coverage, stats)
        rgb = np.zeros((H * W, 3), np.float32)
        rgb[pts.pix] = radiance
        stats["pixels_shaded"] = len(pts)
        stats["pixels_unsampled"] = len(es.unsampled)
        if len(es.unsampled):
            gbuffer.fill_unsampled(rgb, pts.pix[es.unsampled], pts.pix, W)
        stats["ms_total"] = 1e3 * (time.perf_counter() - t_all)
        return Frame(rgb=rgb.reshape(H, W, 3), alpha=alpha, depth=img.depth, stats=stats)

    def _pixel_sampling(self, camera: Camera, pa) -> str:
        """The per-pixel look-ups' sampling: the options', or with "auto" bilinear where the
        frame magnifies the captures more than PIXEL_BILINEAR_MAG times (nearest there shows
        the acquisition pixels as blocks; at the captures' own scale nearest is exact and
        sharpest). The magnification: pixels per unit length at the object's centre pa (n, 3),
        this camera's against the acquisition cameras' median."""
        if self.sampling != "auto":
            return self.sampling
        if not len(pa):
            return "nearest"
        c = pa.mean(axis=0, dtype=np.float64)
        out = camera.K[0, 0] / max(float(np.linalg.norm(camera.center - c)), 1e-12)
        acq = np.median(self.rig.K[:, 0, 0] / np.maximum(np.linalg.norm(self.rig.centers - c, axis=1), 1e-12))
        return "bilinear" if out > PIXEL_BILINEAR_MAG * acq else "nearest"

    @staticmethod
    def _exec_stats(es, stats) -> None:
        for name in ("ops", "merged_ops", "fragments", "taps", "light_terms", "chunks_needed", "chunk_reads", "bytes_read",
                     "cache_hits", "naive_chunk_reads", "naive_bytes_read", "slot_bytes", "needed_bytes",
                     "loaded_bytes"):
            stats[name if name != "ops" else "shading_ops"] = int(getattr(es, name))
        # parts of ms_execute: reading chunks from the store and decoding them into the cache
        stats["ms_read"] = 1e3 * es.seconds_read
        stats["ms_decode"] = 1e3 * es.seconds_decode

    def _shade_ulr(self, a, pa, L, v_acq, lights, env, deformed: bool, stats, execute_ops: bool = True):
        """Per-surfel radiance (n, 3) f32 from the reflectance field: ULR over cameras and
        lights, deferred shading against the chunk cache (or a blending-field visualization),
        and the surfels (k,) i8 with no captured sample (None for a visualization). Without
        ``execute_ops``, the frame's operations (keyed by active surfel) instead of the radiance
        (per-pixel look-ups execute them at the pixels' own points)."""
        opt = self.options
        cb = self._camera_blend(a, v_acq, stats, deformed)
        stats["sampling"] = self.sampling
        if self.sampling == "nearest":
            # bilinear interpolation at a pixel center is exactly that pixel
            cb.xy = np.floor(cb.xy) + np.float32(0.5)
        stats["surfels_fallback"] = cb.n_fallback
        stats["surfels_no_camera"] = cb.n_empty
        if opt.viz == "blend-cameras":
            return viz.blend_colors(cb.cam, cb.w, viz.palette(self.rig.n_views, opt.seed)), None
        if opt.viz == "blend-lights":
            return self._blend_lights(a, pa, L, lights, env, cb), None

        env_dirs = env_rgb = None
        project_env = None
        if env is not None:
            path = opt.env_path
            if path == "auto":
                # projection onto the acquisition lights needs one set of directional lights
                path = "project" if not deformed and not self.rig.near and self.rig.shared_lights else "sample"
            if path == "project":
                if not self.rig.shared_lights:
                    raise InputError("env_path 'project' needs one light set shared by all views")
                if self.rig.near:
                    raise InputError("env_path 'project' needs directional acquisition lights; this "
                                     "store's are near point lights (use env_path 'sample')")
                # soft ULR sharing beats hard Voronoi cells by 1-3 dB at ~30 acquisition lights
                project_env = self._all_lights(np.asarray(
                    env.project_onto(self.light_rig.light_dir[0], soft="ulr", k=opt.k_lights), np.float32))
            else:
                env_dirs, env_rgb = env.to_directional(opt.env_samples)
            stats["env_path"] = path

        t0 = time.perf_counter()
        if self.rig.near:
            dense = self._light_dense_near(a, pa, L, lights, env_dirs, env_rgb, cb, stats)
            frame_ops = dense if not isinstance(dense, np.ndarray) else (
                ops.merged_from_dense(dense, cb.cam, cb.w, cb.xy) if opt.order == "sorted"
                else ops.ops_from_dense(cb.cam, cb.w, cb.xy, dense))
        elif self.rig.shared_lights:
            dense = self._light_dense(a, pa, L, lights, env_dirs, env_rgb, stats)
            if project_env is not None:
                pe = np.asarray(project_env, np.float32)[None]
                if opt.light_prior == "cosine":
                    n0 = self._prior_normals(a)
                    proj = pe if self.light_map is None else pe[:, self.light_map]
                    dirs, rgb = env.to_directional(opt.env_samples)
                    pe = pe * ulr.env_prior_gain(n0, n0, dirs, rgb, proj, self.light_rig.light_dir[0])[:, None, :]
                dense += pe
            if opt.order == "sorted":
                frame_ops = ops.merged_from_dense(dense, cb.cam, cb.w, cb.xy)
            else:
                # the baseline executes the raw (surfel, camera, light) operations one by one
                frame_ops = ops.ops_from_dense(cb.cam, cb.w, cb.xy, dense)
        else:
            frame_ops = self._ops_per_camera(a, pa, L, lights, env_dirs, env_rgb, cb, stats)
        # the light weights are timed on their own
        stats["ms_ops"] = 1e3 * (time.perf_counter() - t0) - stats.get("ms_light_weights", 0.0)
        self._light_extrapolation(a, pa, L, lights, cb, stats)
        if not execute_ops:
            return frame_ops

        t0 = time.perf_counter()
        radiance, es = execute(frame_ops, self.source, len(a), order=opt.order, cache=self.cache,
                               simulate_naive=opt.naive_stats, renormalize=True, check_entries=False)
        self._exec_stats(es, stats)
        stats["surfels_unsampled"] = len(es.unsampled)
        stats["ms_execute"] = 1e3 * (time.perf_counter() - t0)
        return radiance, es.unsampled

    def _moved_apart(self, p, J, a) -> np.ndarray:
        """(N,) bool: the active surfels a (n,) whose own bits differ from the hull's and that
        the deformation (positions p (N, 3), Jacobians J (N, 3, 3)) moves apart from their
        surroundings (srf._kernels.consistency.moved_apart); they blend over their own bits (for
        the others both sets are the same, so they are not tested)."""
        from srf._kernels.consistency import moved_apart
        from srf.impostor.consistency import MOVED_APART, motion_neighbours

        sf = self.surfels
        if self._motion_nbr is None:
            self._motion_nbr = motion_neighbours(sf.p0)
        out = np.zeros(len(sf.p0), bool)
        a = np.ascontiguousarray(np.asarray(a)[self._own_differs[a]], np.int64)
        out[a] = moved_apart(np.ascontiguousarray(p, np.float32), sf.p0, np.ascontiguousarray(J, np.float64),
                             self._motion_nbr, a, float(sf.spacing), float(MOVED_APART))
        return out

    def _camera_blend(self, a, v_acq, stats, deformed: bool = False) -> ulr.CameraBlend:
        """The ULR camera blend of the active surfels a (n,) with view directions v_acq (n, 3)
        f8 (acquisition space), cameras as indices of the full rig; sets ms_camera_weights, the
        count of surfels blended over their own visibility bits (``surfels_own_bits``: those whose
        own bits differ from the hull's and that the deformation moves apart from their
        surroundings, where the store has the bits) and the
        view-extrapolation statistics (paper Fig. 12: surfels whose best camera
        looks at them from more than EXTRAPOLATION_DEG away from the wanted direction)."""
        sf = self.surfels
        a = np.ascontiguousarray(a, np.int64)
        t0 = time.perf_counter()
        # the queries gathered in one pass, already in the layout camera_weights wants
        p0a, visa = _kf.gather_query(sf.p0, np.ascontiguousarray(self.ulr_vis), a)
        own = self._own_bits[a] if deformed and self._own_bits is not None else None
        stats["surfels_own_bits"] = int(np.count_nonzero(own)) if own is not None else 0
        if stats["surfels_own_bits"]:
            visa[own] = self.ulr_vis_own[a[own]]
        cb = ulr.camera_weights(p0a, v_acq, self.ulr_rig, visa, k=self.options.k_cameras)
        if self.view_map is not None:
            cb.cam = np.where(cb.cam >= 0, self.view_map[np.maximum(cb.cam, 0)], -1).astype(np.int32)
        stats["ms_camera_weights"] = 1e3 * (time.perf_counter() - t0)
        c0 = cb.cam[:, 0] if cb.cam.shape[1] else np.full(len(a), -1, np.int32)
        _, n_ext, max_deg = _kf.extrapolation(
            np.ascontiguousarray(self.rig.centers, np.float64), sf.p0, a,
            np.ascontiguousarray(c0, np.int32), np.ascontiguousarray(v_acq, np.float64),
            EXTRAPOLATION_DEG)
        stats["surfels_extrapolated"], stats["extrapolation_max_deg"] = int(n_ext), float(max_deg)
        return cb

    def _light_extrapolation(self, a, pa, L, lights, cb, stats) -> None:
        """The light-extrapolation statistics of the point and directional ``lights`` (an
        environment's samples are left out: a map lights every side): surfels a (n,) some light
        of which lies farther than LIGHT_EXTRAPOLATION_DEG from every acquisition light of the
        set their blend draws from, above their tangent plane (srf._kernels.frame.light_extrapolation,
        the lights tried nearest first: light_order)."""
        if not lights or not len(a):
            stats["surfels_light_extrapolated"], stats["light_extrapolation_max_deg"] = 0, 0.0
            return
        from srf.render.lights import PointLight

        t0 = time.perf_counter()
        sf, rig = self.surfels, self.light_rig
        kind = np.array([1 if isinstance(x, PointLight) else 0 for x in lights], np.int32)
        vec = np.array([x.position if isinstance(x, PointLight) else x.direction for x in lights], np.float64)
        Lm = np.zeros((0, 3, 3)) if L is None else np.ascontiguousarray(L, np.float64)
        c0 = cb.cam[:, 0] if cb.cam.shape[1] else np.full(len(a), -1, np.int32)
        set_of = np.where(c0 >= 0, 0, -1) if rig.shared_lights else c0
        D = np.ascontiguousarray(rig.light_dir, np.float64)
        P = np.ascontiguousarray(rig.light_pos if rig.near else D, np.float64)
        n_far, max_deg = _kf.light_extrapolation(
            kind, vec, np.ascontiguousarray(pa, np.float32), Lm, sf.u0, sf.v0, np.ascontiguousarray(a, np.int64),
            np.ascontiguousarray(set_of, np.int32), D, P, sf.p0, bool(rig.near),
            float(np.cos(np.radians(LIGHT_EXTRAPOLATION_DEG))),
            _kf.light_order(vec, D[:1] if rig.shared_lights else D))
        stats["surfels_light_extrapolated"] = int(n_far)
        stats["light_extrapolation_max_deg"] = float(max_deg)
        stats["ms_light_extrapolation"] = 1e3 * (time.perf_counter() - t0)

    def _blend_lights(self, a, pa, L, lights, env, cb) -> np.ndarray:
        """The light blending field of the first light (paper Fig. 16): each acquisition light a
        random color, blended by the ULR light weights of the light's mapped direction."""
        if lights:
            l_obj, _ = lights[0].directions_at(pa)
        else:
            # an environment alone: its brightest direction
            d, c = env.to_directional(64)
            l_obj = np.broadcast_to(d[int(np.argmax(c.sum(axis=1)))], pa.shape)
        l_acq = lookup.map_directions(L, np.asarray(l_obj, np.float64))
        p0 = np.asarray(self.surfels.p0[a], np.float64) if self.rig.near else None
        lb = ulr.light_weights(l_acq, self.rig, cams=cb.cam, k=self.options.k_lights, p0=p0)
        light, w = (lb.light, lb.w) if not lb.per_camera else (lb.light[:, 0], lb.w[:, 0])
        return viz.blend_colors(light, w, viz.palette(self.rig.n_lights, self.options.seed + 1))

    def _shade_fitted(self, a, pa, ua, va, v_obj, lights, env, stats) -> np.ndarray:
        """Per-surfel radiance from the fitted parametric BRDF, shaded with the deformed normal
        (the explicit-model baseline; no shadows, no interreflections)."""
        from srf import brdf_fit

        t0 = time.perf_counter()
        if self._fit is None:
            self._fit = brdf_fit.fitted_for(self.store)
        stats["ms_fit_load"] = 1e3 * (time.perf_counter() - t0)
        t0 = time.perf_counter()
        n = np.cross(ua.astype(np.float64), va.astype(np.float64))
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
        srcs = [light.directions_at(pa) for light in lights]
        if env is not None:
            d, c = env.to_directional(self.options.env_samples)
            srcs += [(np.broadcast_to(dj, pa.shape), np.broadcast_to(cj, pa.shape)) for dj, cj in zip(d, c)]
        rad = self._fit.shade(a, n, v_obj, srcs)
        stats["ms_fitted_brdf"] = 1e3 * (time.perf_counter() - t0)
        return np.asarray(rad, np.float32)

    def _light_dense_near(self, a, pa, L, lights, env_dirs, env_rgb, cb, stats):
        """Near acquisition lights (``rig.light_pos``): each surfel sees them from its rest
        position p0, so every light's weights are per surfel (no shared-direction shortcut).
        A shared light set gives the dense (n, L, 3) f4 weights; per-view sets the operations."""
        t0 = time.perf_counter()
        p0 = np.asarray(self.surfels.p0[a], np.float64)
        sources = self._sources(pa, lights, env_dirs, env_rgb)
        if self.rig.shared_lights:
            out = self._all_lights(ulr.dense_light_weights_near(p0, L, sources, self.light_rig, self.options.k_lights))
        else:
            out = ops.ops_per_camera(sources, L, self.light_rig, cb.cam, cb.w, cb.xy, self.options.k_lights, p0=p0,
                                     light_map=self.light_map)
        stats["ms_light_weights"] = 1e3 * (time.perf_counter() - t0)
        return out

    @staticmethod
    def _sources(pa, lights, env_dirs, env_rgb) -> list:
        """Per new light (l_obj (n, 3) directions toward it, rgb (n, 3) intensity at each surfel),
        an environment's sampled lights included."""
        sources = [light.directions_at(pa) for light in lights]
        if env_dirs is not None:
            sources += [(np.broadcast_to(d, pa.shape), np.broadcast_to(c, pa.shape))
                        for d, c in zip(env_dirs, env_rgb)]
        return sources

    def _ops_per_camera(self, a, pa, L, lights, env_dirs, env_rgb, cb, stats):
        """Operations where every view has its own light set. Up to DENSE_CAMS_MAX_LIGHTS new
        lights in the sorted order: merged operations straight from dense weights per (surfel,
        selected camera) (:func:`srf._kernels.frame.light_dense_views`: each view's set through
        the direction index, as the shared set's); else (the naive order) the raw operations
        of :func:`srf.render.ops.ops_per_camera`. With the cosine prior, each new light's
        weights over a camera's set are scaled by the prior's gain over that set (an
        environment's samples too, one by one)."""
        t0 = time.perf_counter()
        rig, k = self.light_rig, self.options.k_lights
        n0 = self._prior_normals(a)
        n_new = len(lights) + (0 if env_dirs is None else len(env_dirs))
        if self.options.order != "sorted" or n_new > DENSE_CAMS_MAX_LIGHTS:
            sources = self._sources(pa, lights, env_dirs, env_rgb)
            out = ops.ops_per_camera(sources, L, rig, cb.cam, cb.w, cb.xy, k, light_map=self.light_map, n0=n0)
            stats["ms_light_weights"] = 1e3 * (time.perf_counter() - t0)
            return out
        n, kc = cb.cam.shape
        packed = pack_lights(lights, env_dirs, env_rgb, mapped=True)  # every source per surfel and camera
        set_of, D, n_face, cand, count = self._light_sets.get(rig, k)
        # the frame's buffer of dense weights (as the shared path's); the kernel writes every entry
        dense = self._dense_out(n * kc, rig.n_lights).reshape(n, kc, rig.n_lights, 3)
        L3 = np.ascontiguousarray(L, np.float64) if L is not None else np.zeros((1, 3, 3))
        bad = _kf.light_dense_views(np.ascontiguousarray(pa, np.float32), L3, L is not None, packed.kind, packed.vec,
                                    packed.rgb, packed.att, np.ascontiguousarray(cb.cam, np.int32), set_of, D, k,
                                    n_face, cand, count, dense,
                                    np.ascontiguousarray(n0 if n0 is not None else np.zeros((1, 3)), np.float64),
                                    n0 is not None)
        if bad.any():
            raise InputError(f"light directions l contain zero-length or non-finite directions "
                             f"(surfel {int(np.argmax(bad))})")
        dense = self._all_lights(dense)
        stats["ms_light_weights"] = 1e3 * (time.perf_counter() - t0)
        # each (surfel, slot) a row of its own: one op per row, entries its lit lights
        m = ops.merged_from_dense(dense.reshape(n * kc, -1, 3), cb.cam.reshape(-1, 1), cb.w.reshape(-1, 1),
                                  cb.xy.reshape(-1, 1, 2))
        m.surfel = (m.surfel // kc).astype(np.int32)
        return m
