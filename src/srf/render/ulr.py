"""Unstructured-lumigraph blending weights over acquisition cameras and lights (design §10).

Queries live in the acquisition frame: the renderer maps object-space directions through the
look-up function L first (design §9). Per query n: a point p (the surfel's rest position p0), a
desired view direction v from p toward the (virtual) viewer and a light direction l from p toward
the light.

Cameras: candidates are the cameras whose visibility bit is set and in whose image p projects
(in front of the camera, at least ``IMAGE_MARGIN_PX`` inside the border so a bilinear look-up
stays inside); ``pen_c = angle(v, C_c - p)`` (+ ``resolution_weight * max(0, |C_c - p| -
eye_dist)``). Of the k + 1 smallest penalties the (k+1)-th is the threshold (fewer candidates:
1.1 times the largest); the k best get ``w ~ (1 - pen / thr) / pen``, normalized to sum 1. The
first factor keeps weights continuous as cameras enter and leave the selection; the second is
Buehler et al.'s epipole consistency: v exactly toward a camera center gives that camera weight
1, so an acquisition view is reproduced. A query with no candidate falls back to the in-image
cameras without the visibility test (view extrapolation) and is flagged.

Lights are cameras at infinity (paper V-B): penalty ``angle(l, d_{c,j})`` over the light set of
view c, same weighting, no visibility. With one light set shared by all views the weights are
computed once per query.

Search (``method=``): "brute" tests every camera (light) per query; "fast" takes the
candidates from a :class:`DirectionIndex` of the rig (a cube map of directions: per cell, the
cameras by a conservative angular lower bound, walked until the bound proves the k + 1 best are
found, and the lights that can be among the k + 1 best), with a per-query brute-force fallback
where its bounds do not decide. Both give the same results bit for bit (cameras, weights,
projections, fallback flags): the fast search only skips cameras and lights that provably cannot
be selected, and ranks the rest with the brute force's keys, tie rule and weighting code.
"auto" (the default) uses the fast search where the index pays: calls of at least
``AUTO_MIN_QUERIES`` queries (the index is built once per rig, in tens of milliseconds, and
shared through :meth:`DirectionIndex.for_rig`) and, for lights, rigs with at most
``AUTO_MAX_LIGHT_SETS`` distinct light sets.
"""

from __future__ import annotations

import hashlib
import threading
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from srf import validate
from srf._kernels.ulr import (
    PEN_EPS,
    THR_MARGIN,
    camera_select,
    camera_select_fast,
    camera_table,
    light_select,
    light_select_fast,
    light_select_near,
    light_table,
)
from srf.errors import InputError
from srf.rig import Rig

__all__ = [
    "AUTO_MAX_LIGHT_SETS",
    "AUTO_MIN_QUERIES",
    "IMAGE_MARGIN_PX",
    "PEN_EPS",
    "THR_MARGIN",
    "CameraBlend",
    "DirectionIndex",
    "LightBlend",
    "LightSetCandidates",
    "camera_weights",
    "light_weights",
    "projection_matrices",
]

# A candidate camera's projection of p must lie this many pixels inside the image border: with
# pixel centers at j + 0.5, x in [0.5, W - 0.5] keeps all four bilinear taps inside the image.
IMAGE_MARGIN_PX = 0.5
# method="auto" uses the rig's direction index (building it on first use, once per rig) for calls
# of at least this many queries; smaller calls take the brute force
AUTO_MIN_QUERIES = 4096
# ... and uses it for lights only with at most this many distinct light sets
AUTO_MAX_LIGHT_SETS = 16
_METHODS = ("auto", "brute", "fast")


@dataclass
class CameraBlend:
    """Camera blending weights of N queries.

    cam (N, k) i4 selected acquisition cameras in order of increasing penalty, -1 padding at the
    end; w (N, k) f4 weights, >= 0, summing to 1 over the valid entries (0 at padding); xy
    (N, k, 2) f4 the projection of p in each selected camera, continuous image coordinates
    (x = column + 0.5 at a pixel center; 0 at padding); fallback (N,) bool: no visible camera
    qualified and the nearest in-image cameras were used regardless of visibility (view
    extrapolation). A query inside no camera's image at all has only padding (and fallback set).
    """

    cam: np.ndarray
    w: np.ndarray
    xy: np.ndarray
    fallback: np.ndarray

    @property
    def n_fallback(self) -> int:
        """Number of queries that used view extrapolation (for the frame statistics)."""
        return int(np.count_nonzero(self.fallback))

    @property
    def n_empty(self) -> int:
        """Number of queries with no camera at all (p projects into no image)."""
        return int(np.count_nonzero(self.cam[:, 0] < 0)) if self.cam.shape[1] else len(self.cam)


@dataclass
class LightBlend:
    """Light blending weights.

    light (N, k) i4 when the rig's lights are shared by all views, else (N, kc, k) i4: for each
    selected camera slot, indices into that view's light set (-1 padding, and for camera slots
    that are -1); w the same shape f4, >= 0, summing to 1 over the valid entries of each row.
    gain (same shape f4) or None: for near acquisition lights (``Rig.light_pos``), r^2 of each
    selected light at the query's point (the image holds reflectance / r^2); shading uses
    ``w * gain`` (:meth:`radiometric`).
    """

    light: np.ndarray
    w: np.ndarray
    gain: np.ndarray | None = None

    def radiometric(self) -> "LightBlend":
        """The weights that shade: ``w * gain`` for near acquisition lights, else ``w``."""
        if self.gain is None:
            return self
        return LightBlend(light=self.light, w=(self.w * self.gain).astype(np.float32))

    @property
    def per_camera(self) -> bool:
        """True when the weights depend on the camera slot ((N, kc, k) arrays)."""
        return self.light.ndim == 3

    def for_cameras(self, kc: int) -> tuple[np.ndarray, np.ndarray]:
        """(light, w) as (N, kc, k) arrays: shared weights broadcast (read-only views) to kc
        camera slots; per-camera weights returned as they are (kc must match)."""
        if self.per_camera:
            if self.light.shape[1] != kc:
                raise InputError(
                    f"light weights are for {self.light.shape[1]} camera slots, not {kc}"
                )
            return self.light, self.w
        N, k = self.light.shape
        return (np.broadcast_to(self.light[:, None, :], (N, kc, k)),
                np.broadcast_to(self.w[:, None, :], (N, kc, k)))


# --------------------------------------------------------------------------------------------
# Direction index
# --------------------------------------------------------------------------------------------


class DirectionIndex:
    """Precomputed direction structure of a rig for the fast ULR search (see srf._kernels.ulr,
    "Direction index"): candidate cameras and lights per cube-map cell of the query direction.

    cells: cube-map cells per face side for cameras (6 cells^2 cells); light_cells the same for
    lights; prefix: camera entries kept per cell (default min(V, 128); a query whose list runs
    out before its bound decides goes to the brute force); center: the object's center o the
    camera bounds are taken about (the acquisition frame's origin by convention). Each part is
    built on first use: the camera lists, the distinct light sets, the light tables per k.
    :meth:`for_rig` shares one index per rig between calls (the renderer's frames).
    """

    _cache: "OrderedDict[str, DirectionIndex]" = OrderedDict()
    _cache_lock = threading.Lock()
    CACHE_SIZE = 8

    def __init__(self, rig: Rig, cells: int = 16, light_cells: int = 16, prefix: int | None = None,
                 center=(0.0, 0.0, 0.0)):
        if not isinstance(rig, Rig):
            raise InputError(f"rig must be a srf.rig.Rig, got {type(rig).__name__}")
        for name, n in (("cells", cells), ("light_cells", light_cells)):
            if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 1 <= n <= 256:
                raise InputError(f"{name} must be an integer in 1..256, got {n!r}")
        V = rig.n_views
        prefix = 128 if prefix is None else validate.positive_int(prefix, "prefix")
        self.cells = int(cells)
        self.light_cells = int(light_cells)
        self.prefix = min(int(prefix), V)
        self.center = validate.vec3(center, "center")
        self.key = _rig_key(rig)
        self.n_views = V
        self._C = np.ascontiguousarray(rig.centers.T)
        self._light_dir = rig.light_dir.copy()  # the rig may be edited later
        self._lock = threading.Lock()
        self._cams: tuple[np.ndarray, np.ndarray, float] | None = None
        self._sets: tuple[list[np.ndarray], np.ndarray] | None = None
        self._light_tables: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def camera_tables(self) -> tuple[np.ndarray, np.ndarray, float]:
        """(cell_cams (6 n^2, prefix) i4, cell_lb (6 n^2, prefix) f4, r_min): the cameras of
        each cell by increasing lower bound on their angle, and the smallest camera distance
        from the center (see :func:`srf._kernels.ulr.camera_table`)."""
        with self._lock:
            if self._cams is None:
                self._cams = camera_table(self._C, self.center, self.cells, self.prefix)
            return self._cams

    def _light_sets(self) -> tuple[list[np.ndarray], np.ndarray]:
        with self._lock:
            if self._sets is None:
                V = self.n_views
                uniq, inv = np.unique(self._light_dir.reshape(V, -1), axis=0, return_inverse=True)
                sets = [np.ascontiguousarray(u.reshape(-1, 3).T) for u in uniq]  # (3, L) each
                self._sets = (sets, np.ascontiguousarray(np.asarray(inv).ravel(), np.int32))
            return self._sets

    @property
    def n_light_sets(self) -> int:
        """Number of distinct light sets among the views."""
        return len(self._light_sets()[0])

    @property
    def set_of(self) -> np.ndarray:
        """(V,) i4: the distinct light set (table) of each view."""
        return self._light_sets()[1]

    @property
    def set_dirs(self) -> np.ndarray:
        """(T, 3, L) f8: the light directions of each distinct light set (components along axis 1)."""
        return np.ascontiguousarray(np.stack(self._light_sets()[0]), np.float64)

    @property
    def nbytes(self) -> int:
        """Memory held by the tables built so far."""
        n = 0 if self._cams is None else self._cams[0].nbytes + self._cams[1].nbytes
        return int(n + sum(c.nbytes + m.nbytes for c, m in self._light_tables.values()))

    def light_tables(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(cand (T, 6 n^2, Kc) i4, count (T, 6 n^2) i4): the light candidates for k lights per
        query of each cell, one table per distinct light set (see
        :func:`srf._kernels.ulr.light_table`)."""
        k = validate.positive_int(k, "light count k")
        sets, _ = self._light_sets()
        with self._lock:
            got = self._light_tables.get(k)
            if got is None:
                tabs = [light_table(D, self.light_cells, k) for D in sets]
                Kc = max(c.shape[1] for c, _ in tabs)
                cand = np.full((len(tabs), tabs[0][0].shape[0], Kc), -1, np.int32)
                for t, (c, _) in enumerate(tabs):
                    cand[t, :, : c.shape[1]] = c
                got = (cand, np.ascontiguousarray(np.stack([m for _, m in tabs]), np.int32))
                self._light_tables[k] = got
            return got

    @classmethod
    def for_rig(cls, rig: Rig) -> "DirectionIndex":
        """The index of ``rig`` with the default resolution, from a small cache (the last
        CACHE_SIZE rigs) keyed by a hash of the rig's camera poses and light directions, so an
        edited rig gets a new one."""
        if not isinstance(rig, Rig):
            raise InputError(f"rig must be a srf.rig.Rig, got {type(rig).__name__}")
        key = _rig_key(rig)
        with cls._cache_lock:
            idx = cls._cache.get(key)
            if idx is not None:
                cls._cache.move_to_end(key)
                return idx
            idx = cls(rig)
            cls._cache[key] = idx
            while len(cls._cache) > cls.CACHE_SIZE:
                cls._cache.popitem(last=False)
            return idx

    @classmethod
    def cached(cls, rig: Rig) -> "DirectionIndex | None":
        """The cached index of ``rig``, or None (builds nothing)."""
        with cls._cache_lock:
            return cls._cache.get(_rig_key(rig))

    @classmethod
    def clear_cache(cls) -> None:
        with cls._cache_lock:
            cls._cache.clear()


def _rig_key(rig: Rig) -> str:
    """Content hash of what an index depends on: camera poses and light directions."""
    h = hashlib.blake2b(digest_size=16)
    for a in (rig.R, rig.t, rig.light_dir):
        a = np.ascontiguousarray(a, np.float64)
        h.update(str(a.shape).encode())
        h.update(a.data)
    return h.hexdigest()


def _method(method) -> str:
    if not isinstance(method, str) or method not in _METHODS:
        raise InputError(f"method must be one of {', '.join(map(repr, _METHODS))}, got {method!r}")
    return method


def _index_for(rig: Rig, method: str, index, N: int) -> "DirectionIndex | None":
    """The index a call uses, None for the brute force: the given one (checked against the
    rig), else the rig's shared one for "fast", and for "auto" from AUTO_MIN_QUERIES queries."""
    if index is not None:
        if not isinstance(index, DirectionIndex):
            raise InputError(f"index must be a DirectionIndex, got {type(index).__name__}")
        if index.key != _rig_key(rig):
            raise InputError("index was built for a different rig")
    if method == "brute" or (method == "auto" and N < AUTO_MIN_QUERIES):
        return None
    return index if index is not None else DirectionIndex.for_rig(rig)


def projection_matrices(rig: Rig) -> np.ndarray:
    """(V, 3, 4) f8 ``K [R | t]`` of every camera (world to homogeneous image coordinates)."""
    Rt = np.concatenate([rig.R, rig.t[:, :, None]], axis=2)
    return np.ascontiguousarray(np.einsum("vij,vjk->vik", rig.K, Rt))


# --------------------------------------------------------------------------------------------
# Public API
# --------------------------------------------------------------------------------------------


def camera_weights(
    p,
    v,
    rig: Rig,
    vis,
    k: int = 4,
    eye_dist=None,
    resolution_weight: float = 0.0,
    method: str = "auto",
    index: DirectionIndex | None = None,
) -> CameraBlend:
    """ULR camera weights of N acquisition-space queries.

    p (N, 3) query points (surfel rest positions p0), v (N, 3) nonzero view directions from p
    toward the viewer (unit in practice; only their direction matters), acquisition frame;
    vis (N, ceil(V/8)) u1 packed visibility bits of p (``Surfels.vis``); k cameras per query;
    eye_dist None, a scalar or (N,) distances |eye - p*| from the (deformed) surfel to the eye,
    used by the resolution term ``resolution_weight * max(0, |C_c - p| - eye_dist)`` (radians
    per scene unit) added to the angular penalty when resolution_weight > 0.
    method "auto" | "brute" | "fast" and index (a :class:`DirectionIndex` of this rig; default
    ``DirectionIndex.for_rig(rig)``) choose the search (see the module notes); the results do
    not depend on them.
    """
    method = _method(method)
    if not isinstance(rig, Rig):
        raise InputError(f"rig must be a srf.rig.Rig, got {type(rig).__name__}")
    p = validate.points(p, "query points p")
    N = p.shape[0]
    v = validate.points(v, "view directions v", N)
    validate.nonzero_rows(v, "view directions v")
    k = validate.positive_int(k, "camera count k")
    V = rig.n_views
    vis = np.asarray(vis)
    if vis.dtype != np.uint8 or vis.shape != (N, (V + 7) // 8):
        raise InputError(
            f"vis must be packed bits (N, ceil(V/8)) = ({N}, {(V + 7) // 8}) uint8, "
            f"got {vis.shape} {vis.dtype}"
        )
    vis = np.ascontiguousarray(vis)
    rw = float(resolution_weight)
    if not (np.isfinite(rw) and rw >= 0):
        raise InputError(f"resolution_weight must be finite and >= 0, got {resolution_weight!r}")
    if rw > 0:
        if eye_dist is None:
            raise InputError("resolution_weight > 0 needs eye_dist (distance from surfel to eye)")
        eye = np.asarray(eye_dist, np.float64)
        if eye.ndim == 0:
            eye = np.full(N, float(eye))
        if eye.shape != (N,) or not np.all(np.isfinite(eye)) or np.any(eye < 0):
            raise InputError(f"eye_dist must be a non-negative scalar or ({N},) array")
        eye = np.ascontiguousarray(eye)
    else:
        eye = np.zeros(N)
    C = np.ascontiguousarray(rig.centers.T)
    args = (p, v, C, projection_matrices(rig), float(rig.width), float(rig.height),
            IMAGE_MARGIN_PX, vis, k, eye, rw)
    idx = _index_for(rig, method, index, N)
    if idx is None:
        cam, w, xy, fb = camera_select(*args)
    else:
        cell_cams, cell_lb, r_min = idx.camera_tables()
        cam, w, xy, fb, _ = camera_select_fast(*args, idx.cells, cell_cams, cell_lb, idx.center,
                                               r_min)
    return CameraBlend(cam=cam, w=w, xy=xy, fallback=fb)


def light_weights(l, rig: Rig, cams=None, k: int = 3, method: str = "auto",
                  index: DirectionIndex | None = None, p0=None) -> LightBlend:
    """ULR light weights of N acquisition-space light directions.

    Near acquisition lights (``rig.near``) are seen from each query's point ``p0`` (N, 3)
    (acquisition frame; required then): their directions are ``normalize(q - p0)``, and the
    blend carries the gains r^2 (:func:`srf._kernels.ulr.light_select_near`; brute force).

    l (N, 3) nonzero directions from p toward the light (the mapped L(l*)), acquisition frame;
    cams (N, kc) i4 the selected cameras (``CameraBlend.cam``, -1 padding), needed only when the
    rig's light sets differ per view; k lights per query (and camera). Shared light sets give
    (N, k) arrays, per-view ones (N, kc, k) (see :class:`LightBlend`). method and index as
    for :func:`camera_weights` ("auto" keeps the brute force for rigs with more than
    ``AUTO_MAX_LIGHT_SETS`` distinct light sets).
    """
    method = _method(method)
    if not isinstance(rig, Rig):
        raise InputError(f"rig must be a srf.rig.Rig, got {type(rig).__name__}")
    l = validate.points(l, "light directions l")
    validate.nonzero_rows(l, "light directions l")
    N = l.shape[0]
    k = validate.positive_int(k, "light count k")
    if cams is not None:
        cams = np.asarray(cams)
        if cams.ndim != 2 or cams.shape[0] != N or not np.issubdtype(cams.dtype, np.integer):
            raise InputError(
                f"cams must be an integer array of shape ({N}, kc), got {cams.shape} {cams.dtype}"
            )
        if cams.size and (cams.min() < -1 or cams.max() >= rig.n_views):
            raise InputError(f"cams must hold camera indices 0..{rig.n_views - 1} or -1")
    shared = rig.shared_lights
    if not shared and cams is None:
        raise InputError("this rig's light sets differ per view: pass the selected cameras (cams)")
    if rig.near:
        if p0 is None:
            raise InputError("this rig's lights are near point lights: pass the query points (p0)")
        p0 = validate.points(p0, "query points p0")
        if p0.shape != l.shape:
            raise InputError(f"p0 must have shape {l.shape}, got {p0.shape}")
        Q = np.ascontiguousarray(rig.light_pos[:1] if shared else rig.light_pos, np.float64)
        sets = np.zeros((N, 1), np.int32) if shared else np.ascontiguousarray(cams, np.int32)
        light, w, gain = light_select_near(np.ascontiguousarray(l, np.float64), p0, Q, sets, k)
        if shared:
            return LightBlend(light=light[:, 0], w=w[:, 0], gain=gain[:, 0])
        return LightBlend(light=light, w=w, gain=gain)
    idx = _index_for(rig, method, index, N)
    if idx is not None and method == "auto" and idx.n_light_sets > AUTO_MAX_LIGHT_SETS:
        idx = None
    if shared:
        D = np.ascontiguousarray(np.swapaxes(rig.light_dir[:1], 1, 2))
        sets = np.zeros((N, 1), np.int32)
        set_of = idx.set_of[:1] if idx is not None else None
    else:
        D = np.ascontiguousarray(np.swapaxes(rig.light_dir, 1, 2))
        sets = np.ascontiguousarray(cams, np.int32)
        set_of = idx.set_of if idx is not None else None
    if idx is None:
        light, w = light_select(l, D, sets, k)
    else:
        cand, count = idx.light_tables(k)
        light, w = light_select_fast(l, D, sets, k, idx.light_cells, set_of, cand, count)
    if shared:
        return LightBlend(light=light[:, 0], w=w[:, 0])
    return LightBlend(light=light, w=w)


# --------------------------------------------------------------------------------------------
# Dense per-surfel light weights (one light set shared by all views)
# --------------------------------------------------------------------------------------------


class LightCandidates:
    """The fused light kernel's candidate tables (``srf._kernels.frame.light_candidates``) for
    a rig's shared light set and k, kept across frames: rebuilt only when the light directions
    or k change (``DirectionIndex.for_rig`` would hash the whole rig every frame)."""

    def __init__(self) -> None:
        self._key = None
        self._tables = None

    def get(self, rig: Rig, k: int) -> tuple:
        """(D, n_face, cand, count, cand_dir): D (3, Lr) f8 the shared light directions."""
        from srf._kernels import frame as _kf

        D = np.ascontiguousarray(rig.light_dir[0].T, np.float64)
        key = (D.tobytes(), int(k))
        if self._key != key:
            n_face = DirectionIndex.for_rig(rig).light_cells
            self._tables = (D, n_face, *_kf.light_candidates(D, n_face, k))
            self._key = key
        return self._tables


class LightSetCandidates:
    """The direction index's candidate tables of every distinct light set of a rig whose views
    have their own (:func:`srf._kernels.frame.light_dense_views`), for k, kept across frames:
    rebuilt only when the light directions or k change."""

    def __init__(self) -> None:
        self._key = None
        self._tables = None

    def get(self, rig: Rig, k: int) -> tuple:
        """(set_of (V,) i4, D (T, 3, Lr) f8, n_face, cand (T, G, Kc) i4, count (T, G) i4)."""
        key = (np.ascontiguousarray(rig.light_dir).tobytes(), int(k))
        if self._key != key:
            idx = DirectionIndex.for_rig(rig)
            cand, count = idx.light_tables(int(k))
            self._tables = (np.ascontiguousarray(idx.set_of, np.int32), idx.set_dirs, idx.light_cells,
                            np.ascontiguousarray(cand, np.int32), np.ascontiguousarray(count, np.int32))
            self._key = key
        return self._tables


def dense_light_weights(p, L, packed, rig: Rig, k: int, candidates: LightCandidates,
                        out: np.ndarray, n0=None) -> np.ndarray:
    """Per-surfel weights (n, Lr, 3) f4 over the rig's shared acquisition lights: the sum over
    all new lights of their intensity (A * I) times their ULR light weights (design §10, §11).

    p (n, 3) f4 surfel positions (object space); L (n, 3, 3) f8 the maps object -> acquisition
    space, or None (undeformed); packed the new lights (``srf.render.lights.pack_lights`` with
    ``mapped = L is not None``); candidates the kept candidate tables; out an (n, Lr, 3) f4
    buffer that receives the result; n0 (n, 3) the surfels' unit rest normals (acquisition
    space) to shape the blend with the cosine prior (design §10; None: linear blending). One
    fused pass per surfel (:func:`srf._kernels.frame.light_dense`); the uniform sources are
    weighted once (the prior needs every source per surfel: pack them with ``mapped``). Equals
    :func:`dense_light_weights_ref` up to float32 rounding (the same bits on the benchmark
    frame), except at a surfel exactly at a point light: there that light has no direction
    and no intensity and adds nothing, where the reference stops with light_weights'
    zero-length InputError.
    """
    from srf._kernels import frame as _kf

    D, n_face, cand, count, cand_dir = candidates.get(rig, k)
    base = np.zeros((rig.n_lights, 3), np.float64)
    if n0 is not None and len(packed.uniform_dir):
        raise InputError("the cosine prior weighs every light per surfel: pack the lights with mapped=True")
    if len(packed.uniform_dir):
        lb = light_weights(packed.uniform_dir, rig, k=k)
        for m in range(len(packed.uniform_dir)):
            ok = lb.light[m] >= 0
            np.add.at(base, lb.light[m][ok], lb.w[m][ok, None] * packed.uniform_rgb[m][None])
    L3 = np.ascontiguousarray(L, np.float64) if L is not None else np.zeros((1, 3, 3))
    bad = _kf.light_dense(np.ascontiguousarray(p, np.float32), L3, L is not None, packed.kind,
                          packed.vec, packed.rgb, packed.att, base, D, k, n_face, cand, count,
                          cand_dir, out, np.zeros((1, 3)) if n0 is None else np.ascontiguousarray(n0, np.float64),
                          n0 is not None)
    if bad.any():
        raise InputError(f"light directions l contain zero-length or non-finite directions "
                         f"(surfel {int(np.argmax(bad))})")
    return out


def map_clusters(L: np.ndarray, levels: int) -> tuple[np.ndarray, np.ndarray]:
    """Surfels whose direction maps agree: L (n, 3, 3) each scaled by its largest |entry| (a
    map acts on directions up to scale) and rounded to ``levels`` (1..63) steps per unit, so
    that the 9 entries pack into one int64 key. Returns rep (c,) i8 the first surfel of each
    cluster and inv (n,) i8 each surfel's cluster (``rep[inv[i]]`` agrees with i)."""
    levels = int(levels)
    if not 1 <= levels <= 63:
        raise InputError(f"map cluster levels must be in 1..63, got {levels}")
    Lf = np.asarray(L, np.float64).reshape(len(L), 9)
    top = np.abs(Lf).max(axis=1, keepdims=True)
    q = np.rint(Lf * (levels / np.where(top > 0, top, 1.0))).astype(np.int64) + 64  # 1..127
    key = np.zeros(len(L), np.int64)
    for i in range(9):
        key |= q[:, i] << (7 * i)
    _, rep, inv = np.unique(key, return_index=True, return_inverse=True)
    return rep.astype(np.int64), inv.astype(np.int64).ravel()


def unit_rows(x: np.ndarray) -> np.ndarray:
    """Rows of x (n, 3) scaled to unit length."""
    return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-300)


def env_prior_gain(n0, n_env, dirs, rgb, w_env, D) -> np.ndarray:
    """The cosine prior of an environment as a whole (design §10), (n, 3) f4 per surfel and
    channel: the map's irradiance at the surfel (its sampled lights dirs, rgb (M, 3), object
    frame, seen by the unit normal n_env (n, 3) in that frame) over its blend w_env ((n or 1),
    Lr, 3) of the acquisition lights' cosines at the rest normal n0 (n, 3) (D (Lr, 3) the
    acquisition light directions), clamped like a light's gain."""
    from srf._kernels.frame import PRIOR_MAX_GAIN, PRIOR_MIN_COS

    e_new = np.maximum(n_env @ np.asarray(dirs, np.float64).T, 0.0) @ np.asarray(rgb, np.float64)
    cos_d = np.maximum(np.asarray(n0, np.float64) @ np.asarray(D, np.float64).T, 0.0)  # (n, Lr)
    w = np.asarray(w_env, np.float32)
    # sums over the lights as (1, Lr) x (Lr, 3) products (NumPy's reduction over the middle
    # axis of (n, Lr, 3) is several times slower), in float32 like the weights
    e_blend = np.matmul(cos_d.astype(np.float32)[:, None, :], w)[:, 0].astype(np.float64)
    total = np.matmul(np.ones((1, 1, w.shape[1]), np.float32), w)[:, 0]  # the blend's intensity, (n or 1, 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        g = np.where(e_blend < PRIOR_MIN_COS * np.maximum(total, 1e-300), 1.0,
                     np.minimum(e_new / np.maximum(e_blend, 1e-300), PRIOR_MAX_GAIN))
    return g.astype(np.float32)


def dense_light_weights_ref(p, L, lights, env_dirs, env_rgb, rig: Rig, k: int, n0=None) -> np.ndarray:
    """The NumPy formulation of :func:`dense_light_weights` (the reference), from the lights
    themselves: per new light its directions (``directions_at``), the map, :func:`light_weights`
    and the scatter into a float64 array; directional lights on the undeformed object (and an
    environment's lights) weighted once for all surfels, except with the cosine prior (n0, the
    unit rest normals), whose gain max(0, n0.l) / sum_j w_j max(0, n0.d_j) is per surfel and
    light, and for an environment per surfel and channel (:func:`env_prior_gain`)."""
    if n0 is not None and env_dirs is not None:
        dense = dense_light_weights_ref(p, L, lights, None, None, rig, k, n0).astype(np.float64)
        w_env = dense_light_weights_ref(p, L, [], env_dirs, env_rgb, rig, k).astype(np.float64)
        n_env = n0 if L is None else unit_rows(np.einsum("nji,nj->ni", L, n0))
        g = env_prior_gain(n0, n_env, env_dirs, env_rgb, w_env, rig.light_dir[0])
        return (dense + w_env * g[:, None, :]).astype(np.float32)
    from srf._kernels import shading as _ks
    from srf.render.lights import DirectionalLight
    from srf.render.lookup import map_directions

    n = len(p)
    Lr = rig.n_lights
    dense = np.zeros((n * Lr, 3), np.float64)
    dirs_rgb, uniform_d, uniform_c = [], [], []
    uniform_ok = L is None and n0 is None
    for light in lights:
        if uniform_ok and isinstance(light, DirectionalLight):
            d, c = light.directions_at(p[:1])
            uniform_d.append(d[0])
            uniform_c.append(c[0])
        else:
            dirs_rgb.append(light.directions_at(p))
    if env_dirs is not None:
        if uniform_ok:
            uniform_d.extend(env_dirs)
            uniform_c.extend(env_rgb)
        else:
            dirs_rgb += [(np.broadcast_to(d, p.shape), np.broadcast_to(c, p.shape))
                         for d, c in zip(env_dirs, env_rgb)]
    if uniform_d:
        lb = light_weights(np.asarray(uniform_d, np.float64), rig, k=k)
        acc = np.zeros((Lr, 3), np.float64)
        for m in range(len(uniform_d)):
            ok = lb.light[m] >= 0
            np.add.at(acc, lb.light[m][ok], lb.w[m][ok, None] * np.asarray(uniform_c[m], np.float64)[None])
        dense += np.tile(acc, (n, 1))
    dense = dense.reshape(n, Lr, 3)
    for l_obj, rgb in dirs_rgb:
        la = map_directions(L, np.asarray(l_obj, np.float64))
        lb = light_weights(la, rig, k=k)
        w = np.ascontiguousarray(lb.w, np.float32)
        if n0 is not None:
            from srf._kernels.frame import prior_gain_ref

            D = np.asarray(rig.light_dir[0], np.float64)
            g = prior_gain_ref(n0, la, D[np.maximum(lb.light, 0)], w, lb.light >= 0)
            # the gain goes on the intensities (the scatter takes float32 weights)
            rgb = np.broadcast_to(rgb, (n, 3)).astype(np.float64) * g[:, None]
        _ks.scatter_light_weights(dense, np.ascontiguousarray(lb.light, np.int32), w,
                                  np.ascontiguousarray(np.broadcast_to(rgb, (n, 3)), np.float32))
    return dense.astype(np.float32)


def dense_light_weights_near(p0, L, sources, rig: Rig, k: int) -> np.ndarray:
    """Per-surfel weights (n, Lr, 3) f4 over a shared set of near acquisition lights
    (``rig.light_pos``): for every new light its ULR weights from the surfel's rest position
    p0 (n, 3) f8 (acquisition frame), times the lights' gains r^2 and the new light's intensity.
    sources: per new light (l_obj (n, 3) object-space directions toward it, rgb (n, 3)
    intensity at each surfel); L (n, 3, 3) the direction maps or None."""
    from srf._kernels import shading as _ks
    from srf.render.lookup import map_directions

    n = len(p0)
    dense = np.zeros((n, rig.n_lights, 3), np.float64)
    for l_obj, rgb in sources:
        l_acq = map_directions(L, np.asarray(l_obj, np.float64))
        lit = np.linalg.norm(l_acq, axis=1) > 0  # a surfel at a new point light gets nothing from it
        if not lit.all():
            l_acq = np.where(lit[:, None], l_acq, 1.0)
        lb = light_weights(l_acq, rig, k=k, p0=p0).radiometric()
        c = np.where(lit[:, None], np.broadcast_to(rgb, (n, 3)), 0.0)
        _ks.scatter_light_weights(dense, np.ascontiguousarray(lb.light, np.int32),
                                  np.ascontiguousarray(lb.w, np.float32), np.ascontiguousarray(c, np.float32))
    return dense.astype(np.float32)


# --------------------------------------------------------------------------------------------
# Blending over a subset of the views
# --------------------------------------------------------------------------------------------


def restrict_views(rig: Rig, vis: np.ndarray, views) -> tuple[Rig, np.ndarray, np.ndarray]:
    """The rig and packed visibility bits (N, ceil(V/8)) u1 of acquisition views ``views``
    only (distinct indices), and the map (n_sub,) i4 from their indices back to the rig's:
    ULR over a subset of the cameras (the scaling benchmark's view counts)."""
    from srf.impostor.surfels import pack_bits, unpack_bits

    v = np.asarray(views, np.int64)
    if v.ndim != 1 or not len(v) or len(np.unique(v)) != len(v) or v.min() < 0 or v.max() >= rig.n_views:
        raise InputError(f"views must be distinct view indices 0..{rig.n_views - 1}")
    sub = Rig(K=rig.K[v], R=rig.R[v], t=rig.t[v], size=rig.size[v], light_dir=rig.light_dir[v],
              light_rgb=rig.light_rgb[v], name=rig.name,
              meta={k: m for k, m in rig.meta.items() if k != "turntable"},  # a subset is no turntable
              light_pos=rig.light_pos[v] if rig.near else None)
    return sub, pack_bits(unpack_bits(vis, rig.n_views)[:, v]), v.astype(np.int32)


def restrict_lights(rig: Rig, lights) -> tuple[Rig, np.ndarray]:
    """The rig with acquisition lights ``lights`` only (distinct indices, in every view's set)
    and the map (L_sub,) i4 from their indices back to the rig's: ULR over a subset of the
    lights (held-out lights, ``srf eval --leave-out-lights``)."""
    j = np.asarray(lights, np.int64)
    if j.ndim != 1 or not len(j) or len(np.unique(j)) != len(j) or j.min() < 0 or j.max() >= rig.n_lights:
        raise InputError(f"lights must be distinct light indices 0..{rig.n_lights - 1}")
    sub = Rig(K=rig.K, R=rig.R, t=rig.t, size=rig.size, light_dir=rig.light_dir[:, j],
              light_rgb=rig.light_rgb[:, j], name=rig.name,
              meta={k: m for k, m in rig.meta.items() if k != "turntable"},  # a subset is no turntable
              light_pos=rig.light_pos[:, j] if rig.near else None)
    return sub, j.astype(np.int32)
