"""One frame: composes the stages; holds no mathematics of its own (DESIGN section 1).

    deformed surfels (p*, u, v)           identity until a warp is given (deformation issue)
      -> cull back faces / off-screen
      -> look-up L: object-space directions -> acquisition space (identity when undeformed)
      -> ULR camera weights (view direction, visibility bits), light weights per new light
      -> shading operations (surfel, camera, acquisition light, pixel, RGB weight)
      -> deferred execution against the chunk cache -> per-surfel radiance
      -> EWA splatting -> HDR image, alpha, depth

Every reflectance query goes through the surfel's acquisition-space position p0 and
acquisition-space directions, so deformation only changes the first two steps.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from srf import lookup, shading, splat, ulr
from srf._kernels import frame as _kf
from srf._kernels import shading as _ks
from srf.errors import InputError
from srf.lights import DirectionalLight, EnvironmentMap, PointLight
from srf.rig import Camera
from srf.store import SrfStore

#: Look-up methods (``--lookup``): the paper's rotation L, and the evaluation's baselines.
LOOKUPS = ("rotation", "none", "inverse-jacobian", "fitted-brdf")
#: A surfel whose best acquisition camera is farther than this from the wanted view direction
#: (degrees) is counted as view extrapolation (``surfels_extrapolated``).
EXTRAPOLATION_DEG = 20.0
#: Visualizations (``--viz``, paper Figs. 15 and 16).
VIZ = ("blend-cameras", "blend-lights", "anisotropy")
# the fused kernels' stand-in for "no per-surfel map" (never read)
_NO_MAP = np.zeros((1, 3, 3))


@dataclass
class RenderOptions:
    """Knobs of the renderer.

    k_cameras, k_lights: ULR neighbours. cache_mb: chunk cache budget. lowpass_px: screen-space
    low-pass radius of the splats. env_samples: directional lights an environment map is sampled
    into (the general path). env_path: "auto" (project onto the acquisition lights when the object
    is undeformed, else sample), "project" or "sample". order: "sorted" (deferred, cache-ordered)
    or "naive" (the baseline). sampling: how reflectance images are sampled at a surfel's
    projection, "nearest", "bilinear" or "auto".
    """

    k_cameras: int = 4
    # 4, not 3: on a regular light grid a query at a cell center ties its 3rd and 4th lights,
    # which zeroes the 3rd weight (measured +2.3 dB on novel_light, demo doll)
    k_lights: int = 4
    cache_mb: float = 256.0
    # 0.3 px measured +3.5 dB on the captured case and a tighter silhouette than 1 px
    lowpass_px: float = 0.3
    env_samples: int = 512
    env_path: str = "auto"
    order: str = "sorted"
    # "nearest" snaps each look-up to the center of its pixel (one tap, no bilinear blur: better
    # where surfels are denser than pixels, +0.5-3 dB on the demo doll at 0.3 px spacing);
    # "bilinear" interpolates the four nearest pixels (better for sparse surfels);
    # "auto": nearest when the impostor's spacing is at most half an acquisition pixel (also
    # when a frame magnifies the captures: at 5x, nearest still scores +0.55 dB and -0.016 FLIP
    # over bilinear on the demo doll, though it shows the capture's pixel grid)
    sampling: str = "auto"
    # how deformed object-space directions become acquisition-space ones: "rotation" (the
    # paper's L, DESIGN 9), "none" (used as if undeformed), "inverse-jacobian" (J^-1 x,
    # normalized) or "fitted-brdf" (no look-up: a per-surfel parametric BRDF, srf.brdf_fit)
    lookup: str = "rotation"
    # None (shade), or a visualization of VIZ: the camera / light blending fields (each
    # acquisition camera or light a random color, blended by its ULR weights) or the splats'
    # anisotropy (ratio of principal axes: blue 1:1, green 1:2, red 1:4 and above)
    viz: str | None = None
    seed: int = 0
    # blend over these acquisition views only (None: all); the scaling benchmark's view counts
    views: tuple[int, ...] | None = None
    # also simulate the naive (unsorted) order's cache traffic for the frame statistics
    # (naive_chunk_reads, naive_bytes_read): a what-if figure, not rendering work (~20 ms a
    # frame at the doll preset); animations and the benchmark's warm frames leave it off
    naive_stats: bool = True

    def check(self) -> None:
        if not (1 <= self.k_cameras <= 16 and 1 <= self.k_lights <= 16):
            raise InputError("k_cameras and k_lights must be between 1 and 16")
        if self.env_path not in ("auto", "project", "sample"):
            raise InputError(f"env_path must be auto, project or sample, got {self.env_path!r}")
        if self.order not in ("sorted", "naive"):
            raise InputError(f"order must be sorted or naive, got {self.order!r}")
        if self.sampling not in ("auto", "nearest", "bilinear"):
            raise InputError(f"sampling must be auto, nearest or bilinear, got {self.sampling!r}")
        if not self.cache_mb > 0:
            raise InputError("cache_mb must be positive")
        if self.lookup not in LOOKUPS:
            raise InputError(f"lookup must be one of {', '.join(LOOKUPS)}, got {self.lookup!r}")
        if self.viz is not None and self.viz not in VIZ:
            raise InputError(f"viz must be one of {', '.join(VIZ)}, got {self.viz!r}")


@dataclass
class Frame:
    """A rendered frame: rgb (H, W, 3) f32 linear HDR, alpha (H, W) f32, depth (H, W) f32
    (camera z, inf where empty), and the frame statistics (counts and per-stage milliseconds)."""

    rgb: np.ndarray
    alpha: np.ndarray
    depth: np.ndarray
    stats: dict = field(default_factory=dict)


Light = PointLight | DirectionalLight


class Renderer:
    """Renders a built store. Keeps the surfels and a warm chunk cache across frames."""

    def __init__(self, store: SrfStore, options: RenderOptions | None = None):
        self.store = store
        self.options = options or RenderOptions()
        self.options.check()
        self.rig = store.rig
        self.surfels = store.surfels()
        self.source = shading.CodeChunkSource(store)
        budget = self.options.cache_mb
        # an infinite budget: a cache that grows to what the frames touch
        self.cache = shading.ChunkCache(self.source.geometry,
                                        int(budget * 2**20) if np.isfinite(budget) else None)
        sampling = self.options.sampling
        if sampling == "auto":
            px = float(store.settings.get("surfel_spacing_px", 1.0))
            sampling = "nearest" if px <= 0.5 else "bilinear"
        self.sampling = sampling
        self._fit = None  # the fitted-brdf baseline's parameters, loaded on first use
        self._keep_all = None  # (N,) all-True keep mask of the cull, made on first use
        self._light_cand = None  # the fused light kernel's candidate tables (_light_candidates)
        self._dense_buf = None  # the buffer of the dense light weights (_dense_out)
        # the cameras ULR chooses from: all views, or a subset (its own rig and visibility bits)
        self.ulr_rig, self.ulr_vis, self.view_map = self.rig, self.surfels.vis, None
        if self.options.views is not None:
            self._restrict_views(self.options.views)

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

    def _active_ref(self, camera: Camera, p, u, v) -> np.ndarray:
        """NumPy formulation of :meth:`_active` (without ``keep``): the reference."""
        n = np.cross(u, v)
        to_eye = camera.center[None, :] - p
        front = np.einsum("ij,ij->i", n, to_eye) > 0
        xy, z = camera.project(p)
        r = np.maximum(np.linalg.norm(u, axis=1), np.linalg.norm(v, axis=1))
        margin = 2.0 + camera.K[0, 0] * r / np.maximum(z, 1e-9)
        inside = ((z > 1e-6) & (xy[:, 0] > -margin) & (xy[:, 0] < camera.width + margin)
                  & (xy[:, 1] > -margin) & (xy[:, 1] < camera.height + margin))
        return np.flatnonzero(front & inside)

    def _light_dense(self, a, p, L, lights, env_dirs, env_rgb, stats):
        """Per-surfel weights over the (shared) acquisition lights, (n, L, 3) f4: the sum over
        all new lights of (A * I) times their ULR light weights.

        a (n,) the active surfels, p (n, 3) f4 their positions (object space), L (n, 3, 3) f8
        the maps object -> acquisition space or None, lights the point / directional lights,
        env_dirs (M, 3), env_rgb (M, 3) the environment's sampled directional lights or None.
        One fused pass per surfel (:func:`srf._kernels.frame.light_dense`); the lights with one
        acquisition-space direction for all surfels (directional ones on the undeformed
        object) are weighted once. Equals :meth:`_light_dense_ref` up to float32 rounding (the
        same bits on the benchmark frame), except at a surfel exactly at a point light: there
        that light has no direction and no intensity (``PointLight.directions_at``) and adds
        nothing, where the reference stops with ulr.light_weights' zero-length InputError.
        """
        if not self.rig.shared_lights or not all(isinstance(x, (PointLight, DirectionalLight))
                                                 for x in lights):
            # per-view light sets have no dense form; other light kinds go through their own
            # directions_at: the reference formulation
            return self._light_dense_ref(a, p, L, lights, env_dirs, env_rgb, stats)
        Lr = self.rig.n_lights
        k = self.options.k_lights
        t0 = time.perf_counter()
        kind, vec, rgb, att = [], [], [], []
        uniform_d, uniform_c = [], []
        for light in lights:
            if isinstance(light, PointLight):
                kind.append(_kf.POINT)
                vec.append(light.position)
                rgb.append(light.rgb)
                att.append(light.attenuation)
            elif isinstance(light, DirectionalLight):
                # directions_at's float32 direction and intensity
                d32 = light.direction.astype(np.float32).astype(np.float64)
                c32 = light.rgb.astype(np.float32).astype(np.float64)
                if L is None:
                    uniform_d.append(d32)
                    uniform_c.append(c32)
                else:
                    kind.append(_kf.DIRECTIONAL)
                    vec.append(d32)
                    rgb.append(c32)
                    att.append(np.zeros(3))
        if env_dirs is not None:
            ed = np.asarray(env_dirs, np.float64).reshape(-1, 3)
            ec = np.asarray(env_rgb, np.float64).reshape(-1, 3)
            if L is None:
                uniform_d.extend(ed)
                uniform_c.extend(ec)
            else:
                # the scatter took the intensities as float32
                ec = ec.astype(np.float32).astype(np.float64)
                for d, c in zip(ed, ec):
                    kind.append(_kf.DIRECTIONAL)
                    vec.append(d)
                    rgb.append(c)
                    att.append(np.zeros(3))
        base = np.zeros((Lr, 3), np.float64)
        if uniform_d:
            lb = ulr.light_weights(np.asarray(uniform_d, np.float64), self.rig, k=k)
            for m in range(len(uniform_d)):
                ok = lb.light[m] >= 0
                np.add.at(base, lb.light[m][ok], lb.w[m][ok, None] * np.asarray(uniform_c[m], np.float64)[None])
        D = np.ascontiguousarray(self.rig.light_dir[0].T, np.float64)
        S = len(kind)
        L3 = np.ascontiguousarray(L, np.float64) if L is not None else _NO_MAP
        dense = self._dense_out(len(p), Lr)
        bad = _kf.light_dense(
            np.ascontiguousarray(p, np.float32), L3, L is not None, np.asarray(kind, np.int32),
            np.asarray(vec, np.float64).reshape(S, 3), np.asarray(rgb, np.float64).reshape(S, 3),
            np.asarray(att, np.float64).reshape(S, 3), base, D, k, *self._light_candidates(D, k),
            dense)
        if bad.any():
            row = int(np.argmax(bad))
            raise InputError(f"light directions l contain zero-length or non-finite directions "
                             f"(surfel {row})")
        stats["ms_light_weights"] = 1e3 * (time.perf_counter() - t0)
        return dense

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

    def _light_candidates(self, D, k):
        """(n_face, cand, count, cand_dir) of :func:`srf._kernels.frame.light_candidates` for
        the shared light directions D (3, Lr) and k, kept for the frames that follow (rebuilt
        when D or k change; the rig's DirectionIndex would hash the whole rig every frame)."""
        key = (D.tobytes(), int(k))
        if self._light_cand is None or self._light_cand[0] != key:
            n_face = ulr.DirectionIndex.for_rig(self.rig).light_cells
            self._light_cand = (key, (n_face, *_kf.light_candidates(D, n_face, k)))
        return self._light_cand[1]

    def _light_dense_ref(self, a, p, L, lights, env_dirs, env_rgb, stats):
        """The NumPy formulation of :meth:`_light_dense` (the reference): per new light its
        directions, the map, ``ulr.light_weights`` and the scatter into a float64 array."""
        n = len(a)
        Lr = self.rig.n_lights
        dense = np.zeros((n * Lr, 3), np.float64)
        t0 = time.perf_counter()
        dirs_rgb = []
        # directional lights on the undeformed object have one acquisition-space direction for
        # every surfel: their light weights are computed once (all together), not per surfel
        uniform_d, uniform_c = [], []
        for light in lights:
            if L is None and isinstance(light, DirectionalLight):
                d, c = light.directions_at(p[:1])
                uniform_d.append(d[0])
                uniform_c.append(c[0])
            else:
                dirs_rgb.append(light.directions_at(p))
        if env_dirs is not None:
            if L is None:
                uniform_d.extend(env_dirs)
                uniform_c.extend(env_rgb)
            else:
                for d, c in zip(env_dirs, env_rgb):
                    dirs_rgb.append((np.broadcast_to(d, p.shape), np.broadcast_to(c, p.shape)))
        if uniform_d:
            lb = ulr.light_weights(np.asarray(uniform_d, np.float64), self.rig, k=self.options.k_lights)
            acc = np.zeros((Lr, 3), np.float64)
            for m in range(len(uniform_d)):
                ok = lb.light[m] >= 0
                np.add.at(acc, lb.light[m][ok], lb.w[m][ok, None] * np.asarray(uniform_c[m], np.float64)[None])
            dense += np.tile(acc, (n, 1))
        dense = dense.reshape(n, Lr, 3)
        for l_obj, rgb in dirs_rgb:
            l_acq = self._map(L, np.asarray(l_obj, np.float64))
            lb = ulr.light_weights(l_acq, self.rig, k=self.options.k_lights)
            _ks.scatter_light_weights(dense, np.ascontiguousarray(lb.light, np.int32),
                                      np.ascontiguousarray(lb.w, np.float32),
                                      np.ascontiguousarray(np.broadcast_to(rgb, (n, 3)), np.float32))
        stats["ms_light_weights"] = 1e3 * (time.perf_counter() - t0)
        return dense.astype(np.float32)

    def _restrict_views(self, views) -> None:
        from srf.impostor.surfels import pack_bits, unpack_bits
        from srf.rig import Rig

        v = np.asarray(views, np.int64)
        if v.ndim != 1 or not len(v) or len(np.unique(v)) != len(v) or v.min() < 0 or v.max() >= self.rig.n_views:
            raise InputError(f"views must be distinct view indices 0..{self.rig.n_views - 1}")
        r = self.rig
        self.ulr_rig = Rig(K=r.K[v], R=r.R[v], t=r.t[v], size=r.size[v], light_dir=r.light_dir[v],
                           light_rgb=r.light_rgb[v], name=r.name, meta=r.meta)
        self.ulr_vis = pack_bits(unpack_bits(self.surfels.vis, r.n_views)[:, v])
        self.view_map = v.astype(np.int32)

    # ------------------------------------------------------------------ deformation
    def deform(self, warp, t: float = 0.0, allow_degenerate: bool = False, warn=None):
        """The store's surfels deformed by ``warp`` at time ``t`` (srf.warps): positions and
        tangent axes by the warp and its Jacobian (DESIGN 8). A Jacobian singular or flipping
        orientation at some surfels is an InputError naming the warp and the fraction affected;
        with ``allow_degenerate`` a warning, and those surfels are not rendered.
        Returns a :class:`srf.warps.Deformed` to pass as ``render(..., deformed=)``."""
        from srf import warps

        sf = self.surfels
        d = warps.deform_surfels(warp, sf.p0, sf.u0, sf.v0, t)
        d.keep = warps.check_degenerate(d, warps.describe(warp), allow=allow_degenerate, warn=warn)
        return d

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
        look-up method, or None where directions are used as they are."""
        method = self.options.lookup
        if not deformed or method in ("none", "fitted-brdf"):
            return None
        if method == "rotation":
            sf = self.surfels
            return lookup.lookup_rotation(sf.u0[a], sf.v0[a], ua, va)
        # inverse-jacobian: x -> J^-1 x (normalized where applied)
        if J is None:
            raise InputError("lookup 'inverse-jacobian' needs the warp's Jacobians (render a Deformed)")
        return np.linalg.inv(J[a])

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

    @staticmethod
    def _map(L, x):
        """Directions x (n, 3) through per-surfel maps L, unit length (the inverse Jacobian does
        not keep lengths; the rotation does)."""
        if L is None:
            return x
        y = lookup.apply(L, x)
        return y / np.maximum(np.linalg.norm(y, axis=-1, keepdims=True), 1e-30)

    # ------------------------------------------------------------------ frame
    def render(self, camera: Camera, lights: list[Light] = (), env: EnvironmentMap | None = None,
               deformed=None) -> Frame:
        """Render ``camera``'s view under ``lights`` (point/directional) and ``env``.

        deformed: None renders the undeformed object; else the deformed surfels, a
        :class:`srf.warps.Deformed` (from :meth:`deform`; carries the Jacobians and the surfels
        to keep) or a tuple (p, u, v[, J]) of (N, 3) object-space positions and tangent axes.
        """
        opt = self.options
        lights = list(lights)
        if not lights and env is None and opt.viz in (None, "blend-lights"):
            raise InputError("nothing lights the scene: give at least one light or an environment map")
        stats: dict = {"lookup": opt.lookup if deformed is not None else "identity"}
        t_all = time.perf_counter()
        t0 = time.perf_counter()
        p, u, v, J, keep = self._geometry(deformed)
        a = self._active(camera, p, u, v, keep)
        if keep is not None:
            stats["surfels_dropped"] = int(np.count_nonzero(~keep))
        pa, ua, va = _kf.gather_rows(p, u, v, a)
        stats["surfels"] = len(p)
        stats["surfels_active"] = len(a)
        stats["ms_cull"] = 1e3 * (time.perf_counter() - t0)

        t0 = time.perf_counter()
        L, v_obj, v_acq = self._lookup_view(camera, a, pa, ua, va, J, deformed is not None)
        stats["ms_lookup"] = 1e3 * (time.perf_counter() - t0)

        if opt.viz == "anisotropy":
            radiance = anisotropy_colors(ua, va)
        elif opt.lookup == "fitted-brdf" and opt.viz is None:
            radiance = self._shade_fitted(a, pa, ua, va, v_obj, lights, env, stats)
        else:
            radiance = self._shade_ulr(a, pa, L, v_acq, lights, env, deformed is not None, stats)

        if not np.all(np.isfinite(radiance)):
            bad = int(np.count_nonzero(~np.isfinite(radiance).all(axis=1)))
            raise InputError(f"the store's reflectance data is not finite: {bad} surfels got NaN or inf")
        # the codec's reconstruction can dip slightly below zero where the data is dark;
        # radiance cannot
        np.maximum(radiance, 0.0, out=radiance)
        t0 = time.perf_counter()
        img = splat.splat(camera, pa, ua, va, radiance, lowpass_px=opt.lowpass_px)
        stats["ms_splat"] = 1e3 * (time.perf_counter() - t0)
        stats["ms_total"] = 1e3 * (time.perf_counter() - t_all)
        return Frame(rgb=img.rgb, alpha=img.alpha, depth=img.depth, stats=stats)

    def _shade_ulr(self, a, pa, L, v_acq, lights, env, deformed: bool, stats) -> np.ndarray:
        """Per-surfel radiance (n, 3) f32 from the reflectance field: ULR over cameras and
        lights, deferred shading against the chunk cache (or a blending-field visualization)."""
        opt = self.options
        cb = self._camera_blend(a, v_acq, stats)
        stats["sampling"] = self.sampling
        if self.sampling == "nearest":
            # bilinear interpolation at a pixel center is exactly that pixel
            cb.xy = np.floor(cb.xy) + np.float32(0.5)
        stats["surfels_fallback"] = cb.n_fallback
        stats["surfels_no_camera"] = cb.n_empty
        if opt.viz == "blend-cameras":
            return _blend_colors(cb.cam, cb.w, palette(self.rig.n_views, opt.seed))
        if opt.viz == "blend-lights":
            return self._blend_lights(pa, L, lights, env, cb)

        env_dirs = env_rgb = None
        project_env = None
        if env is not None:
            path = opt.env_path
            if path == "auto":
                path = "project" if not deformed else "sample"
            if path == "project":
                if not self.rig.shared_lights:
                    raise InputError("env_path 'project' needs one light set shared by all views")
                # soft ULR sharing beats hard Voronoi cells by 1-3 dB at ~30 acquisition lights
                project_env = env.project_onto(self.rig.light_dir[0], soft="ulr", k=opt.k_lights)
            else:
                env_dirs, env_rgb = env.to_directional(opt.env_samples)
            stats["env_path"] = path

        t0 = time.perf_counter()
        if self.rig.shared_lights:
            dense = self._light_dense(a, pa, L, lights, env_dirs, env_rgb, stats)
            if project_env is not None:
                dense += np.asarray(project_env, np.float32)[None]
            if opt.order == "sorted":
                ops = shading.merged_from_dense(dense, cb.cam, cb.w, cb.xy)
            else:
                # the baseline executes the raw (surfel, camera, light) operations one by one
                ops = self._ops_dense(cb, dense)
        else:
            ops = self._ops_per_camera(a, pa, L, lights, env_dirs, env_rgb, cb, stats)
        # the light weights are timed on their own
        stats["ms_ops"] = 1e3 * (time.perf_counter() - t0) - stats.get("ms_light_weights", 0.0)

        t0 = time.perf_counter()
        radiance, es = shading.execute(ops, self.source, len(a), order=opt.order, cache=self.cache,
                                       simulate_naive=opt.naive_stats)
        stats["ms_execute"] = 1e3 * (time.perf_counter() - t0)
        for name in ("ops", "merged_ops", "chunks_needed", "chunk_reads", "bytes_read", "cache_hits",
                     "naive_chunk_reads", "naive_bytes_read"):
            stats[name if name != "ops" else "shading_ops"] = int(getattr(es, name))
        return radiance

    def _camera_blend(self, a, v_acq, stats) -> ulr.CameraBlend:
        """The ULR camera blend of the active surfels a (n,) with view directions v_acq (n, 3)
        f8 (acquisition space), cameras as indices of the full rig; sets ms_camera_weights and
        the view-extrapolation statistics (paper Fig. 12: surfels whose best camera looks at
        them from more than EXTRAPOLATION_DEG away from the wanted direction)."""
        sf = self.surfels
        a = np.ascontiguousarray(a, np.int64)
        t0 = time.perf_counter()
        # the queries gathered in one pass, already in the layout camera_weights wants
        p0a, visa = _kf.gather_query(sf.p0, np.ascontiguousarray(self.ulr_vis), a)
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

    def _blend_lights(self, pa, L, lights, env, cb) -> np.ndarray:
        """The light blending field of the first light (paper Fig. 16): each acquisition light a
        random color, blended by the ULR light weights of the light's mapped direction."""
        if lights:
            l_obj, _ = lights[0].directions_at(pa)
        else:
            # an environment alone: its brightest direction
            d, c = env.to_directional(64)
            l_obj = np.broadcast_to(d[int(np.argmax(c.sum(axis=1)))], pa.shape)
        l_acq = self._map(L, np.asarray(l_obj, np.float64))
        lb = ulr.light_weights(l_acq, self.rig, cams=cb.cam, k=self.options.k_lights)
        light, w = (lb.light, lb.w) if not lb.per_camera else (lb.light[:, 0], lb.w[:, 0])
        return _blend_colors(light, w, palette(self.rig.n_lights, self.options.seed + 1))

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

    def _ops_dense(self, cb: ulr.CameraBlend, dense: np.ndarray) -> shading.ShadingOps:
        """Operations from per-surfel dense light weights (n, L, 3) and camera blends."""
        n, kc = cb.cam.shape
        Lr = dense.shape[1]
        nz_s, nz_j = np.nonzero(np.abs(dense).max(axis=2) > 0)
        # for every nonzero (surfel, light) pair, one op per selected camera
        cams = cb.cam[nz_s]                      # (P, kc)
        valid = cams >= 0
        s_rep = np.repeat(nz_s, kc).reshape(-1, kc)[valid]
        j_rep = np.repeat(nz_j, kc).reshape(-1, kc)[valid]
        slot = np.broadcast_to(np.arange(kc), cams.shape)[valid]
        w = cb.w[s_rep, slot]
        keep = w > 0
        s_rep, j_rep, slot, w = s_rep[keep], j_rep[keep], slot[keep], w[keep]
        xy = cb.xy[s_rep, slot]
        rgb = dense[s_rep, j_rep] * w[:, None]
        del Lr
        return shading.ShadingOps(
            surfel=s_rep.astype(np.int32), cam=cb.cam[s_rep, slot].astype(np.int32),
            light=j_rep.astype(np.int32), x=xy[:, 0].astype(np.float32),
            y=xy[:, 1].astype(np.float32), rgb=rgb.astype(np.float32))

    def _ops_per_camera(self, a, pa, L, lights, env_dirs, env_rgb, cb, stats):
        """Operations where every view has its own light set: light weights per camera slot."""
        t0 = time.perf_counter()
        parts = []
        sources = [light.directions_at(pa) for light in lights]
        if env_dirs is not None:
            sources += [(np.broadcast_to(d, pa.shape), np.broadcast_to(c, pa.shape))
                        for d, c in zip(env_dirs, env_rgb)]
        idx = np.arange(len(a), dtype=np.int32)
        for l_obj, rgb in sources:
            l_acq = self._map(L, np.asarray(l_obj, np.float64))
            lb = ulr.light_weights(l_acq, self.rig, cams=cb.cam, k=self.options.k_lights)
            li, lw = lb.for_cameras(cb.cam.shape[1])
            parts.append(shading.collect_ops(idx, cb.cam, cb.w, cb.xy, li, lw,
                                             np.asarray(rgb, np.float32)))
        stats["ms_light_weights"] = 1e3 * (time.perf_counter() - t0)
        return shading.ShadingOps.concat(parts)


# --------------------------------------------------------------------------------------------
# Visualizations
# --------------------------------------------------------------------------------------------


def palette(n: int, seed: int = 0) -> np.ndarray:
    """n random, well-saturated colors (n, 3) f32 in [0, 1]: random hues, saturation 0.6-1."""
    rng = np.random.default_rng(seed)
    h = rng.random(n)
    s = rng.uniform(0.6, 1.0, n)
    # HSV -> RGB with value 1
    k = (np.array([5.0, 3.0, 1.0])[None, :] + 6.0 * h[:, None]) % 6.0
    rgb = 1.0 - s[:, None] * np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0)
    return rgb.astype(np.float32)


def _blend_colors(idx: np.ndarray, w: np.ndarray, colors: np.ndarray) -> np.ndarray:
    """sum_k w[n, k] colors[idx[n, k]] over valid (idx >= 0) entries: (n, 3) f32."""
    valid = idx >= 0
    c = colors[np.where(valid, idx, 0)] * np.where(valid, w, 0.0)[..., None]
    return c.sum(axis=1).astype(np.float32)


#: Anisotropy color ramp over log2(ratio): 1:1 blue, 1:2 green, 1:4 and above red.
_ANISO_RAMP = np.array([[0.1, 0.25, 1.0], [0.1, 0.85, 0.2], [1.0, 0.1, 0.1]], np.float32)


def anisotropy_ratio(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Ratio (n,) >= 1 of the principal axes of splats spanned by tangent axes u, v (n, 3):
    the singular values of [u v], from the eigenvalues of its 2 x 2 Gram matrix."""
    u = np.asarray(u, np.float64)
    v = np.asarray(v, np.float64)
    a, b, c = (u * u).sum(1), (u * v).sum(1), (v * v).sum(1)
    m, d = 0.5 * (a + c), np.sqrt(np.maximum(0.25 * (a - c) ** 2 + b * b, 0.0))
    lo = np.maximum(m - d, 0.0)
    return np.sqrt((m + d) / np.maximum(lo, 1e-300))


def anisotropy_colors(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(n, 3) f32 colors of the splats' anisotropy: blue 1:1, green 1:2, red 1:4 and above,
    interpolated in log2 of the ratio."""
    x = np.clip(np.log2(anisotropy_ratio(u, v)), 0.0, 2.0)
    i = np.minimum(np.floor(x).astype(int), 1)
    t = (x - i)[:, None].astype(np.float32)
    return _ANISO_RAMP[i] * (1 - t) + _ANISO_RAMP[i + 1] * t
