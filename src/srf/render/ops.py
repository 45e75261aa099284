"""Shading operations (paper Table II, design §12): what a frame asks of the reflectance field.

A shading operation is one reflectance look-up: (surfel, acquisition camera, acquisition
light, pixel position (x, y) in that camera, RGB weight), the weight folding in
``w_camera * w_light * A * I``. :class:`ShadingOps` holds them unmerged; :class:`MergedOps`
holds them merged in code space (the operations of one (surfel, camera, x, y) that differ only
in the light become one operation with several light entries: the codec is linear in the light
weights). ``srf.render.execute`` runs either against the chunk cache.

Builders: :func:`collect_ops` (queries with their camera and light blends, any light sets),
:func:`merged_from_dense` (dense per-surfel light weights over one shared light set, straight
to merged form), :func:`ops_from_dense` (the same as unmerged operations: the naive order's
input) and :func:`ops_per_camera` (per-view light sets: light weights per selected camera).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from srf._kernels import shading as _k
from srf.errors import InputError

__all__ = ["ShadingOps", "MergedOps", "collect_ops", "merge", "merged_from_dense", "ops_from_dense",
           "ops_per_camera"]


@dataclass
class ShadingOps:
    """M shading operations (paper Table II), structure of arrays.

    surfel (M,) i4, cam (M,) i4 acquisition camera (view), light (M,) i4 index into that view's
    light set, x, y (M,) f4 continuous image position in camera cam, rgb (M, 3) f4 weight
    (``w_c * w_l * A * I``). Arrays are converted to these dtypes on construction.
    """

    surfel: np.ndarray
    cam: np.ndarray
    light: np.ndarray
    x: np.ndarray
    y: np.ndarray
    rgb: np.ndarray

    def __post_init__(self):
        for name, dt in (("surfel", np.int32), ("cam", np.int32), ("light", np.int32),
                         ("x", np.float32), ("y", np.float32), ("rgb", np.float32)):
            setattr(self, name, np.ascontiguousarray(getattr(self, name), dt))
        M = self.surfel.shape[0] if self.surfel.ndim == 1 else -1
        for name in ("surfel", "cam", "light", "x", "y"):
            if getattr(self, name).shape != (M,):
                raise InputError(f"ShadingOps: {name} must be (M,), got {getattr(self, name).shape} (M = {M})")
        if self.rgb.shape != (M, 3):
            raise InputError(f"ShadingOps: rgb must be ({M}, 3), got {self.rgb.shape}")

    def __len__(self) -> int:
        return int(self.surfel.shape[0])

    @classmethod
    def empty(cls) -> "ShadingOps":
        z = np.zeros(0)
        return cls(z, z, z, z, z, np.zeros((0, 3)))

    @classmethod
    def concat(cls, parts: "list[ShadingOps]") -> "ShadingOps":
        """The operations of several collections (e.g. of several new lights), in order."""
        if not parts:
            return cls.empty()
        return cls(*(np.concatenate([getattr(p, n) for p in parts])
                     for n in ("surfel", "cam", "light", "x", "y", "rgb")))

    def take(self, idx) -> "ShadingOps":
        """The operations at idx (an index array or a boolean mask)."""
        return ShadingOps(self.surfel[idx], self.cam[idx], self.light[idx], self.x[idx], self.y[idx],
                          self.rgb[idx])

    def check(self, n_surfels: int, n_views: int, n_lights: int) -> None:
        """Raise :class:`InputError` unless indices are in range and values finite."""
        for name, hi in (("surfel", n_surfels), ("cam", n_views), ("light", n_lights)):
            a = getattr(self, name)
            if a.size and (int(a.min()) < 0 or int(a.max()) >= hi):
                raise InputError(f"shading ops: {name} indices must lie in 0..{hi - 1}, "
                                 f"got {int(a.min())}..{int(a.max())}")
        for name in ("x", "y", "rgb"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise InputError(f"shading ops: {name} contains non-finite values")


@dataclass
class MergedOps:
    """Operations already merged in code space (what :func:`execute` merges ShadingOps into):
    G ops with surfel, cam (G,) i4 and x, y (G,) f4, and light entries ``ent_start[h] <= e <
    ent_start[h + 1]`` of their entry group h (ent_start (H + 1,) i8): light ent_light (E,) i4,
    RGB weight ent_w (E, 3) f4. ``ent_of`` (G,) i8 names each op's group; None: op g has group
    g (H = G). ``op_w`` (G,) f4 multiplies the weights of each op's entries (None: 1). Shared
    groups are a surfel's light entries: its ops in its several cameras share them, each
    with its camera's ULR weight as op_w (:func:`merged_from_dense`), and so do per-pixel
    look-ups (:mod:`srf.render.gbuffer`): every pixel of a surfel looks up its own position with
    that surfel's light entries. ``len()`` is the number of (op, light) look-ups they stand
    for."""

    surfel: np.ndarray
    cam: np.ndarray
    x: np.ndarray
    y: np.ndarray
    ent_start: np.ndarray
    ent_light: np.ndarray
    ent_w: np.ndarray
    ent_of: np.ndarray | None = None
    op_w: np.ndarray | None = None

    def __len__(self) -> int:
        if self.ent_of is None:
            return int(self.ent_light.shape[0])
        return int(np.diff(self.ent_start)[self.ent_of].sum())

    @property
    def op_ent(self) -> np.ndarray:
        """(G,) i8 the entry group of each op."""
        if self.ent_of is None:
            return np.arange(self.n_ops, dtype=np.int64)
        return self.ent_of

    @property
    def n_ops(self) -> int:
        return int(self.surfel.shape[0])

    def check(self, n_surfels: int, n_views: int, n_lights: int, entries: bool = True) -> None:
        """Raise :class:`InputError` unless indices are in range, values finite and the entry
        ranges consistent (one pass over each array: :func:`srf._kernels.shading.scan_merged`).
        ``entries=False`` leaves out the scan of the light entries' lights and weights (for
        entries the renderer built from the store's own light set: their lights are its
        indices by construction, and a non-finite weight gives a non-finite radiance, which
        the renderer refuses); the ops' own arrays, which index memory, are still tested."""
        G = self.n_ops
        Hg = G if self.ent_of is None else len(self.ent_start) - 1
        skip = not entries
        arrs = [np.ascontiguousarray(a).reshape(-1) for a in
                (self.surfel, self.cam, self.ent_light[:0] if skip else self.ent_light,
                 np.zeros(0, np.int64) if self.ent_of is None else self.ent_of,
                 self.ent_start, self.x, self.y, self.ent_w[:0] if skip else self.ent_w)]
        for a in arrs[:5]:
            if a.dtype.kind not in "iu":
                raise InputError("merged ops: indices and entry offsets must be integer arrays")
        for a in arrs[5:]:
            if a.dtype.kind != "f":
                raise InputError("merged ops: x, y and ent_w must be float arrays")
        lo, hi, mono, fin_x, fin_y, fin_w = _k.scan_merged(*arrs)
        if self.ent_start.shape != (Hg + 1,) or int(self.ent_start[-1]) != len(self.ent_light) or not mono:
            raise InputError("merged ops: ent_start must be (groups + 1,), non-decreasing, ending at E")
        if self.ent_of is not None and (self.ent_of.shape != (G,) or (G and (lo[3] < 0 or hi[3] >= Hg))):
            raise InputError(f"merged ops: ent_of must be ({G},) with groups in 0..{Hg - 1}")
        for k, (name, a, top) in enumerate((("surfel", self.surfel, n_surfels), ("cam", self.cam, n_views),
                                            ("light", self.ent_light, n_lights))):
            if a.size and (lo[k] < 0 or hi[k] >= top):
                raise InputError(f"merged ops: {name} indices must lie in 0..{top - 1}")
        for name, ok in (("x", fin_x), ("y", fin_y), ("ent_w", fin_w)):
            if not ok:
                raise InputError(f"merged ops: {name} contains non-finite values")
        if self.op_w is not None:
            w = np.asarray(self.op_w)
            if w.shape != (G,) or w.dtype.kind != "f":
                raise InputError(f"merged ops: op_w must be ({G},) floats, got {w.shape} {w.dtype}")
            if not np.all(np.isfinite(w)):
                raise InputError("merged ops: op_w contains non-finite values")


def merged_from_dense(dense, cam, w, xy, impl: str = "numba") -> MergedOps:
    """Merged operations of n surfels from their dense light weights (n, L, 3) (one light set
    shared by all views) and camera blends cam, w (n, kc), xy (n, kc, 2): one op per surfel and
    selected camera, the surfel's lit lights its entry group (``ent_w = dense``), shared by its
    ops, each with its camera's weight as ``op_w``. The same operations :func:`execute` would
    merge from the (surfel, camera, light) ShadingOps (whose weights are ``dense * w_camera``),
    without making and sorting those."""
    k = _k.dense_merged_ops_ref if impl == "ref" else _k.dense_merged_ops
    args = (np.ascontiguousarray(dense, np.float32), np.ascontiguousarray(cam, np.int32),
            np.ascontiguousarray(w, np.float32), np.ascontiguousarray(xy, np.float32))
    surfel, cam_, x, y, ent_start, ent_light, ent_w, op_ent, op_w = k(*args)
    return MergedOps(surfel, cam_, x, y, ent_start, ent_light, ent_w, ent_of=op_ent, op_w=op_w)


def merge(o: ShadingOps, n_surfels: int, n_views: int, n_lights: int) -> MergedOps:
    """``o`` merged in code space (:func:`srf._kernels.shading.merge_ops`): the operations of one
    (surfel, camera, x, y) become one with a light entry per light."""
    if not len(o):
        z = np.zeros(0, np.int32)
        return MergedOps(z, z, z.astype(np.float32), z.astype(np.float32), np.zeros(1, np.int64), z,
                         np.zeros((0, 3), np.float32))
    first, ent_start, ent_light, ent_w = _k.merge_ops(o.surfel, o.cam, o.x, o.y, o.light, o.rgb,
                                                      int(n_surfels), int(n_views), int(n_lights))
    return MergedOps(o.surfel[first], o.cam[first], o.x[first], o.y[first], ent_start, ent_light, ent_w)


def collect_ops(surfel, cams, cam_w, xy, lights, light_w, rgb) -> ShadingOps:
    """The shading operations of N queries (one surfel under one new light, in acquisition space).

    surfel (N,) i4; cams (N, kc) i4 selected acquisition cameras (-1: none), cam_w (N, kc) f4
    their weights, xy (N, kc, 2) f4 the surfel's projection in each (continuous image
    coordinates); lights (N, kl) (one light set for all views) or (N, kc, kl) (per selected
    camera) i4 acquisition lights (-1: none), light_w the same shape f4; rgb (N, 3) f4 the
    query's RGB weight (``A * I``). Operation (n, c, j) has weight ``rgb[n] * cam_w[n, c] *
    light_w[n, (c,) j]``; entries with a -1 index or zero weight are dropped. Operations come in
    query-major order (then camera slot, then light slot). The caller concatenates the
    operations of all new lights (:meth:`ShadingOps.concat`) or passes all queries at once.
    """
    surfel = np.asarray(surfel)
    N = surfel.shape[0] if surfel.ndim == 1 else -1
    cams = np.asarray(cams)
    if surfel.ndim != 1 or cams.ndim != 2 or cams.shape[0] != N:
        raise InputError(f"collect_ops: surfel must be (N,) and cams (N, kc), got {surfel.shape}, {cams.shape}")
    kc = cams.shape[1]
    cam_w = np.asarray(cam_w, np.float32)
    xy = np.asarray(xy, np.float32)
    lights = np.asarray(lights)
    light_w = np.asarray(light_w, np.float32)
    rgb = np.asarray(rgb, np.float32)
    if cam_w.shape != (N, kc) or xy.shape != (N, kc, 2):
        raise InputError(f"collect_ops: cam_w must be ({N}, {kc}) and xy ({N}, {kc}, 2), got {cam_w.shape}, {xy.shape}")
    if lights.ndim == 2:
        if lights.shape[0] != N:
            raise InputError(f"collect_ops: lights must be ({N}, kl) or ({N}, {kc}, kl), got {lights.shape}")
        lights = np.broadcast_to(lights[:, None, :], (N, kc, lights.shape[1]))
        if light_w.shape != (N, lights.shape[2]):
            raise InputError(f"collect_ops: light_w must have the shape of lights, got {light_w.shape}")
        light_w = np.broadcast_to(light_w[:, None, :], lights.shape)
    elif lights.ndim != 3 or lights.shape[:2] != (N, kc) or light_w.shape != lights.shape:
        raise InputError(f"collect_ops: lights must be ({N}, kl) or ({N}, {kc}, kl) with light_w alike, "
                         f"got {lights.shape}, {light_w.shape}")
    if rgb.shape != (N, 3):
        raise InputError(f"collect_ops: rgb must be ({N}, 3), got {rgb.shape}")
    for name, a in (("surfel", surfel), ("cams", cams), ("lights", lights)):
        if a.size and not np.issubdtype(a.dtype, np.integer):
            raise InputError(f"collect_ops: {name} must be integers, got {a.dtype}")
    for name, a in (("cam_w", cam_w), ("light_w", light_w), ("rgb", rgb)):
        if not np.all(np.isfinite(a)):
            raise InputError(f"collect_ops: {name} contains non-finite values")
    w = cam_w[:, :, None] * light_w  # (N, kc, kl)
    keep = (cams[:, :, None] >= 0) & (lights >= 0) & (w != 0) & np.any(rgb != 0, axis=1)[:, None, None]
    n, c, j = np.nonzero(keep)
    pos = xy[n, c]
    if not np.all(np.isfinite(pos)):
        raise InputError("collect_ops: xy contains non-finite values at selected cameras")
    return ShadingOps(surfel=surfel[n], cam=cams[n, c], light=lights[n, c, j], x=pos[:, 0], y=pos[:, 1],
                      rgb=rgb[n] * w[n, c, j][:, None])




def ops_from_dense(cam, w, xy, dense) -> ShadingOps:
    """Unmerged operations from dense per-surfel light weights ``dense`` (n, L, 3) (one light
    set shared by all views) and camera blends cam, w (n, kc), xy (n, kc, 2): one operation per
    (surfel, selected camera, lit light), in surfel order. The naive order's input; the sorted
    order uses :func:`merged_from_dense`."""
    kc = cam.shape[1]
    nz_s, nz_j = np.nonzero(np.abs(dense).max(axis=2) > 0)
    # for every nonzero (surfel, light) pair, one op per selected camera
    cams = cam[nz_s]                      # (P, kc)
    valid = cams >= 0
    s_rep = np.repeat(nz_s, kc).reshape(-1, kc)[valid]
    j_rep = np.repeat(nz_j, kc).reshape(-1, kc)[valid]
    slot = np.broadcast_to(np.arange(kc), cams.shape)[valid]
    wc = w[s_rep, slot]
    keep = wc > 0
    s_rep, j_rep, slot, wc = s_rep[keep], j_rep[keep], slot[keep], wc[keep]
    p = xy[s_rep, slot]
    return ShadingOps(surfel=s_rep.astype(np.int32), cam=cam[s_rep, slot].astype(np.int32),
                      light=j_rep.astype(np.int32), x=p[:, 0].astype(np.float32),
                      y=p[:, 1].astype(np.float32),
                      rgb=(dense[s_rep, j_rep] * wc[:, None]).astype(np.float32))


def ops_per_camera(sources, L, rig, cam, w, xy, k: int, p0=None, light_map=None, n0=None) -> ShadingOps:
    """Operations where every view has its own light set: light weights per selected camera.

    sources: per new light (l_obj (n, 3) object-space unit directions toward it, rgb (n, 3)
    its intensity at each surfel); L (n, 3, 3) the direction maps or None; rig the store's rig;
    cam, w (n, kc), xy (n, kc, 2) the camera blends; k lights per query; p0 (n, 3) the surfels'
    rest positions (near acquisition lights: weights times their gains r^2); light_map (L_rig,)
    i4 the store's index of each of the rig's lights (a rig of some of them), or None; n0 (n, 3)
    unit rest normals: the cosine prior's gain per (surfel, camera) over its weights
    (:func:`srf._kernels.ulr.prior_gain_cams_ref`; directional acquisition lights), or None."""
    from srf._kernels.ulr import prior_gain_cams_ref
    from srf.render import ulr
    from srf.render.lookup import map_directions

    idx = np.arange(len(cam), dtype=np.int32)
    D = np.swapaxes(rig.light_dir, 1, 2) if n0 is not None else None
    parts = []
    for l_obj, rgb in sources:
        l_acq = map_directions(L, np.asarray(l_obj, np.float64))
        lb = ulr.light_weights(l_acq, rig, cams=cam, k=k, p0=p0).radiometric()
        li, lw = lb.for_cameras(cam.shape[1])
        if n0 is not None and p0 is None:
            g = prior_gain_cams_ref(n0, l_acq, D, cam, li, lw)
            lw = (lw * g[..., None]).astype(np.float32)
        if light_map is not None:
            li = np.where(li >= 0, np.asarray(light_map)[np.maximum(li, 0)], -1).astype(li.dtype)
        parts.append(collect_ops(idx, cam, w, xy, li, lw, np.asarray(rgb, np.float32)))
    return ShadingOps.concat(parts)
