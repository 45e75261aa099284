"""Unstructured-lumigraph blending weights over acquisition cameras and lights (DESIGN 10).

Queries live in the acquisition frame: the renderer maps object-space directions through the
look-up function L first (DESIGN 9). Per query n: a point p (the surfel's rest position p0), a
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
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from srf._kernels.ulr import PEN_EPS, THR_MARGIN, camera_select, light_select
from srf.errors import InputError
from srf.rig import Rig

__all__ = [
    "IMAGE_MARGIN_PX",
    "PEN_EPS",
    "THR_MARGIN",
    "CameraBlend",
    "LightBlend",
    "camera_weights",
    "light_weights",
    "projection_matrices",
]

# A candidate camera's projection of p must lie this many pixels inside the image border: with
# pixel centers at j + 0.5, x in [0.5, W - 0.5] keeps all four bilinear taps inside the image.
IMAGE_MARGIN_PX = 0.5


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
    """

    light: np.ndarray
    w: np.ndarray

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
# Validation
# --------------------------------------------------------------------------------------------


def _vec3(a, name: str, N: int | None = None) -> np.ndarray:
    arr = np.asarray(a)
    if arr.ndim != 2 or arr.shape[1] != 3 or (N is not None and arr.shape[0] != N):
        want = f"({N}, 3)" if N is not None else "(N, 3)"
        raise InputError(f"{name} must have shape {want}, got {arr.shape}")
    arr = np.ascontiguousarray(arr, np.float64)
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name} contains non-finite values")
    return arr


def _nonzero(a: np.ndarray, name: str) -> None:
    n2 = np.einsum("ij,ij->i", a, a)
    if np.any(n2 < 1e-24):
        row = int(np.argmax(n2 < 1e-24))
        raise InputError(f"{name} contains zero-length directions (row {row})")


def _count(k, name: str) -> int:
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise InputError(f"{name} must be a positive integer, got {k!r}")
    return int(k)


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
) -> CameraBlend:
    """ULR camera weights of N acquisition-space queries.

    p (N, 3) query points (surfel rest positions p0), v (N, 3) nonzero view directions from p
    toward the viewer (unit in practice; only their direction matters), acquisition frame;
    vis (N, ceil(V/8)) u1 packed visibility bits of p (``Surfels.vis``); k cameras per query;
    eye_dist None, a scalar or (N,) distances |eye - p*| from the (deformed) surfel to the eye,
    used by the resolution term ``resolution_weight * max(0, |C_c - p| - eye_dist)`` (radians
    per scene unit) added to the angular penalty when resolution_weight > 0.
    """
    if not isinstance(rig, Rig):
        raise InputError(f"rig must be a srf.rig.Rig, got {type(rig).__name__}")
    p = _vec3(p, "query points p")
    N = p.shape[0]
    v = _vec3(v, "view directions v", N)
    _nonzero(v, "view directions v")
    k = _count(k, "camera count k")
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
    cam, w, xy, fb = camera_select(p, v, C, projection_matrices(rig), float(rig.width),
                                   float(rig.height), IMAGE_MARGIN_PX, vis, k, eye, rw)
    return CameraBlend(cam=cam, w=w, xy=xy, fallback=fb)


def light_weights(l, rig: Rig, cams=None, k: int = 3) -> LightBlend:
    """ULR light weights of N acquisition-space light directions.

    l (N, 3) nonzero directions from p toward the light (the mapped L(l*)), acquisition frame;
    cams (N, kc) i4 the selected cameras (``CameraBlend.cam``, -1 padding), needed only when the
    rig's light sets differ per view; k lights per query (and camera). Shared light sets give
    (N, k) arrays, per-view ones (N, kc, k) (see :class:`LightBlend`).
    """
    if not isinstance(rig, Rig):
        raise InputError(f"rig must be a srf.rig.Rig, got {type(rig).__name__}")
    l = _vec3(l, "light directions l")
    _nonzero(l, "light directions l")
    N = l.shape[0]
    k = _count(k, "light count k")
    if cams is not None:
        cams = np.asarray(cams)
        if cams.ndim != 2 or cams.shape[0] != N or not np.issubdtype(cams.dtype, np.integer):
            raise InputError(
                f"cams must be an integer array of shape ({N}, kc), got {cams.shape} {cams.dtype}"
            )
        if cams.size and (cams.min() < -1 or cams.max() >= rig.n_views):
            raise InputError(f"cams must hold camera indices 0..{rig.n_views - 1} or -1")
    if rig.shared_lights:
        D = np.ascontiguousarray(np.swapaxes(rig.light_dir[:1], 1, 2))
        light, w = light_select(l, D, np.zeros((N, 1), np.int32), k)
        return LightBlend(light=light[:, 0], w=w[:, 0])
    if cams is None:
        raise InputError("this rig's light sets differ per view: pass the selected cameras (cams)")
    D = np.ascontiguousarray(np.swapaxes(rig.light_dir, 1, 2))
    light, w = light_select(l, D, np.ascontiguousarray(cams, np.int32), k)
    return LightBlend(light=light, w=w)
