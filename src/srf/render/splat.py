"""EWA surface splatting: deformed surfels -> HDR image, coverage and depth (design §13).

A surfel is the ellipse ``x(s, t) = p + s u + t v``, ``s^2 + t^2 <= 1``, world frame; u, v are
its (possibly skewed, stretched) tangent axes after deformation, |u| and |v| its splat radii.

Per pixel of a splat's exact screen bounding box, the pixel ray is intersected with the splat
plane exactly (the homography from (s, t) to the screen, as in 2D Gaussian splatting), giving
(s, t) and the camera depth. The reconstruction kernel is a Gaussian in (s, t) of standard
deviation ``SIGMA`` (disk radii), tapered to zero at ``cutoff`` (default: a little beyond the
disk), peak 1. It is combined with a screen-space low-pass filter about the projected center,
the same profile with ``lowpass_px`` pixels in place of the disk radius, by taking the smaller of
the two normalized distances (so minified splats still cover about a pixel and do not alias).

Visibility is a fuzzy z-buffer in two passes, so the result does not depend on the surfels'
order: (1) per pixel, the front depth ``z_f = min z_i`` and the threshold ``min (z_i + eps_i)``
over the splats covering it; (2) the splats with ``z_i <= threshold`` accumulate ``sum w c`` and
``sum w``. A splat clearly in front of another thus replaces it, one clearly behind is discarded,
and splats of one surface (within eps_i, 1.5 radii along the view ray) blend.

Outputs: ``rgb = sum w c / sum w`` where covered (0 elsewhere) and coverage
``alpha = min(1, sum w / full_weight)``. With the defaults alpha is 1 inside any surface whose
surfels overlap as the impostor's do (radius 1.25 spacing h, Poisson-disk positions) and falls
off smoothly over about one spacing at silhouettes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from srf import validate
from srf._kernels import splat as _k
from srf.errors import InputError
from srf.rig import Camera

SIGMA = 0.5
"""Standard deviation of the Gaussian kernel in (s, t), disk radii (the disk's edge is 2 sigma).
The screen-space filter has the same profile scaled by ``lowpass_px``: sigma = lowpass_px / 2 px."""
DEFAULT_CUTOFF = 1.2
"""Kernel support, disk radii: ``s^2 + t^2 < cutoff^2`` (and a screen disk of radius
``cutoff * lowpass_px``). A little beyond the disk: the impostor's Poisson-disk surfels (radius
1.25 h) leave gaps up to ~1.2 h from the nearest center, right at the disks' edges; there the
taper of a kernel cut at the disk would leave holes in the coverage. Neighbours at spacing 0.8
radius blend with ~1 % ripple of ``sum w``."""
DEPTH_EPS_RADII = 1.5
"""Default fuzzy-depth tolerance: this many times a splat's larger radius, along the view ray."""
FULL_WEIGHT = 0.3
"""Default ``sum w`` that counts as full coverage (alpha = 1); the kernel's peak is 1 and a
surface of impostor surfels accumulates ~1.9 on average and at least 0.37 (the minimum over 12
seeds of the impostor's sampler on a square); a lone splat is opaque out to 0.74 radius."""
TILE = 16
"""Side of the square pixel tiles the Numba rasterizer works on."""
PINHOLE_MIN_ADJACENT = 6
PINHOLE_MIN_ENCLOSED = 7
PINHOLE_REACH = 2
PINHOLE_ROUNDS = 2
"""Pinholes: the gaps the surfels' Poisson-disk spacing leaves between splats where a
deformation stretches them apart. A pixel below full coverage is one when at least
``PINHOLE_MIN_ADJACENT`` of its 8 neighbours are covered (``sum w`` above half the full
weight) and more than it, or when a covered pixel lies within ``PINHOLE_REACH`` pixels in at least
``PINHOLE_MIN_ENCLOSED`` of the 8 directions (a gap up to 2 x 2 pixels; a second of
``PINHOLE_ROUNDS`` rounds closes the rim the first one's fill encloses): it lies inside an
opaque surface (:func:`srf._kernels.splat.fill_pinholes`). It takes full coverage and, if no
splat reached it, a neighbour's splat, as the image-space hole filling of point rendering does.
Only covered pixels of higher coverage than the pixel's count, so a silhouette's falloff (which
rises only inward) is left alone: a straight silhouette's pixels have at most 3 such neighbours
and 3 such directions, at a concave right-angle corner 5."""


@dataclass
class SplatImage:
    """One splatted frame, image layout ``[H, W]``, row 0 at the top.

    rgb (H, W, 3) f32 linear HDR, ``sum(w c) / sum(w)`` where covered, 0 elsewhere;
    alpha (H, W) f32 coverage in [0, 1]; depth (H, W) f32 camera-z of the front surface, inf where
    empty; weight (H, W) f32 the accumulated ``sum(w)`` of the front surface (diagnostics);
    id (H, W) i4 the index of the front surface's splat of largest weight at each pixel (the
    smallest index of a tie), -1 where empty: the G-buffer of per-pixel look-ups.
    pinholes: how many pixels the pinhole filling changed (:data:`PINHOLE_MIN_ADJACENT`).
    """

    rgb: np.ndarray
    alpha: np.ndarray
    depth: np.ndarray
    weight: np.ndarray
    id: np.ndarray
    pinholes: int = 0


# --------------------------------------------------------------------------------------------
# the kernel


def kernel_weight(rho2, cutoff: float = DEFAULT_CUTOFF) -> np.ndarray:
    """Reconstruction kernel at ``rho2 = s^2 + t^2`` (any shape, f8): the Gaussian of standard
    deviation SIGMA tapered to zero at ``cutoff``; 1 at the center, 0 at and beyond the cutoff."""
    rho2 = np.asarray(rho2, np.float64)
    ec = math.exp(-0.5 * cutoff**2 / SIGMA**2)
    w = (np.exp(-0.5 * rho2 / SIGMA**2) - ec) / (1.0 - ec)
    return np.where(rho2 < cutoff**2, w, 0.0)


def kernel_integral(cutoff: float = DEFAULT_CUTOFF) -> float:
    """``integral of kernel_weight(s^2 + t^2) ds dt`` over the plane, analytically.

    A surface carrying splats at a density of D per unit of (s, t) area (D = |u x v| / area
    per surfel) accumulates ``sum w`` of about ``D * kernel_integral()``.
    """
    ec = math.exp(-0.5 * cutoff**2 / SIGMA**2)
    return 2.0 * math.pi * SIGMA**2 - math.pi * cutoff**2 * ec / (1.0 - ec)


# --------------------------------------------------------------------------------------------
# validation


def _check_camera(camera) -> None:
    if not isinstance(camera, Camera):
        raise InputError(f"splat needs a srf.rig.Camera, got {type(camera).__name__}")
    if camera.width < 1 or camera.height < 1:
        raise InputError(
            f"camera image size must be positive, got {camera.width} x {camera.height}")


def _check_params(lowpass_px, depth_eps, cutoff, full_weight):
    if not (np.isfinite(lowpass_px) and lowpass_px >= 0):
        raise InputError(f"splat: lowpass_px must be a finite number >= 0, got {lowpass_px}")
    if not (np.isfinite(cutoff) and 0 < cutoff <= 4):
        raise InputError(f"splat: cutoff must lie in (0, 4] disk radii, got {cutoff}")
    if depth_eps is not None and not (np.isfinite(depth_eps) and depth_eps >= 0):
        raise InputError(f"splat: depth_eps must be None or a finite number >= 0, got {depth_eps}")
    if not (np.isfinite(full_weight) and full_weight > 0):
        raise InputError(f"splat: full_weight must be a finite number > 0, got {full_weight}")


def _prepare(camera, p, u, v, color, lowpass_px, depth_eps, cutoff, full_weight):
    _check_camera(camera)
    _check_params(lowpass_px, depth_eps, cutoff, full_weight)
    p = validate.points(p, "splat: p", dtype=np.float32)
    N = p.shape[0]
    u = validate.points(u, "splat: u", N, dtype=np.float32)
    v = validate.points(v, "splat: v", N, dtype=np.float32)
    color = validate.points(color, "splat: color", N, dtype=np.float32)
    K = np.ascontiguousarray(camera.K, np.float64)
    Kinv = np.linalg.inv(K)
    R = np.ascontiguousarray(camera.R, np.float64)
    t = np.ascontiguousarray(camera.t, np.float64)
    eps_abs = -1.0 if depth_eps is None else float(depth_eps)
    return p, u, v, color, K, Kinv, R, t, eps_abs


def _consts(lowpass_px, cutoff):
    inv_sig2 = 1.0 / SIGMA**2
    lp_inv2 = 1.0 / (lowpass_px * SIGMA) ** 2 if lowpass_px > 0 else 0.0
    qc = cutoff**2 / SIGMA**2
    return inv_sig2, lp_inv2, qc


def _finish(rgb, w, z, ids, full_weight, fill_pinholes, impl) -> SplatImage:
    n = 0
    if fill_pinholes:
        k = _k.fill_pinholes_ref if impl == "ref" else _k.fill_pinholes
        n = k(rgb, w, z, ids, float(full_weight), PINHOLE_MIN_ADJACENT, PINHOLE_MIN_ENCLOSED, PINHOLE_REACH,
              PINHOLE_ROUNDS)
    alpha = np.minimum(w / np.float32(full_weight), np.float32(1.0)).astype(np.float32)
    return SplatImage(rgb=rgb, alpha=alpha, depth=z, weight=w, id=ids, pinholes=n)


# --------------------------------------------------------------------------------------------
# public API


def splat(
    camera: Camera,
    p,
    u,
    v,
    color,
    *,
    cull_backfaces: bool = True,
    lowpass_px: float = 1.0,
    depth_eps: float | None = None,
    cutoff: float = DEFAULT_CUTOFF,
    full_weight: float = FULL_WEIGHT,
    fill_pinholes: bool = True,
) -> SplatImage:
    """Splat N elliptical surfels into ``camera``'s image (Numba, parallel over pixel tiles).

    p (N, 3) centers, u, v (N, 3) tangent axes (lengths = splat radii, skew allowed), all world
    frame; color (N, 3) linear HDR. Splats whose normal ``u x v`` faces away from the camera are
    culled when ``cull_backfaces``; splats whose disk reaches the camera plane are dropped.
    lowpass_px: size of the screen-space low-pass filter: the screen analogue of the disk
    radius, pixels (standard deviation SIGMA * lowpass_px; 0 turns it off). The default, one
    pixel, is the classic EWA filter; the renderer passes ``RenderOptions.lowpass_px``.
    depth_eps: fuzzy-depth tolerance in scene units along the view ray; None: DEPTH_EPS_RADII
    times each splat's larger radius. cutoff: kernel support in disk radii. full_weight: the
    ``sum w`` at which alpha reaches 1. fill_pinholes: close the coverage's pinholes
    (:data:`PINHOLE_MIN_ADJACENT`; :func:`srf._kernels.splat.fill_pinholes`).
    """
    p, u, v, color, K, Kinv, R, t, eps_abs = _prepare(
        camera, p, u, v, color, lowpass_px, depth_eps, cutoff, full_weight)
    W, H = int(camera.width), int(camera.height)
    N = p.shape[0]
    rec = np.empty((N, _k.REC), np.float32)
    box = np.empty((N, 4), np.int32)
    _k.setup(K, Kinv, R, t, p, u, v, color, W, H, bool(cull_backfaces), float(lowpass_px),
             float(cutoff), DEPTH_EPS_RADII, eps_abs, rec, box)
    ntx, nty = -(-W // TILE), -(-H // TILE)
    nchunks = max(1, min(4 * numba.get_num_threads(), N // 2048))
    off, ids, trec, tbox = _k.bin_tiles(rec, box, TILE, ntx, nty, nchunks)
    inv_sig2, lp_inv2, qc = _consts(lowpass_px, cutoff)
    rgb = np.empty((H, W, 3), np.float32)
    w = np.empty((H, W), np.float32)
    z = np.empty((H, W), np.float32)
    dom = np.empty((H, W), np.int32)
    _k.raster(trec, tbox, off, ids, TILE, ntx, nty, W, H, inv_sig2, lp_inv2, qc, rgb, w, z, dom)
    return _finish(rgb, w, z, dom, full_weight, fill_pinholes, "numba")


def splat_ref(
    camera: Camera,
    p,
    u,
    v,
    color,
    *,
    cull_backfaces: bool = True,
    lowpass_px: float = 1.0,
    depth_eps: float | None = None,
    cutoff: float = DEFAULT_CUTOFF,
    full_weight: float = FULL_WEIGHT,
    fill_pinholes: bool = True,
) -> SplatImage:
    """Plain-NumPy twin of :func:`splat` (same arguments and result; all (splat, pixel) pairs
    at once, memory ~ 100 bytes per pair: for small images)."""
    p, u, v, color, K, Kinv, R, t, eps_abs = _prepare(
        camera, p, u, v, color, lowpass_px, depth_eps, cutoff, full_weight)
    W, H = int(camera.width), int(camera.height)
    rec, box = _k.setup_ref(K, Kinv, R, t, p, u, v, color, W, H, bool(cull_backfaces),
                            float(lowpass_px), float(cutoff), DEPTH_EPS_RADII, eps_abs)
    inv_sig2, lp_inv2, qc = _consts(lowpass_px, cutoff)
    rgb, w, z, dom = _k.raster_ref(rec, box, W, H, inv_sig2, lp_inv2, qc)
    return _finish(rgb, w, z, dom, full_weight, fill_pinholes, "ref")


def splat_coords(camera: Camera, p, u, v, x, y, *, cull_backfaces: bool = True):
    """Where pixel rays meet splats: the splat coordinates (s, t) and camera-z of the
    intersection of the ray through image point ``(x[n], y[n])`` with the plane of splat n.

    p, u, v (N, 3) world frame; x, y (N,) continuous image coordinates. Returns s, t, z (N,) f8,
    NaN where the splat is dropped (culled, crossing the camera plane, entirely off-screen) or the
    ray meets its plane behind the camera. Uses the renderer's own setup and evaluation.
    """
    _check_camera(camera)
    p = validate.points(p, "splat: p", dtype=np.float32)
    N = p.shape[0]
    u = validate.points(u, "splat: u", N, dtype=np.float32)
    v = validate.points(v, "splat: v", N, dtype=np.float32)
    x = np.asarray(x, np.float64).reshape(-1)
    y = np.asarray(y, np.float64).reshape(-1)
    if x.shape != (N,) or y.shape != (N,):
        raise InputError(f"splat_coords: x and y must have shape ({N},)")
    K = np.ascontiguousarray(camera.K, np.float64)
    rec = np.empty((N, _k.REC), np.float32)
    box = np.empty((N, 4), np.int32)
    _k.setup(K, np.linalg.inv(K), np.ascontiguousarray(camera.R, np.float64),
             np.ascontiguousarray(camera.t, np.float64), p, u, v, np.zeros_like(p),
             int(camera.width), int(camera.height), bool(cull_backfaces), 0.0, DEFAULT_CUTOFF,
             DEPTH_EPS_RADII, -1.0, rec, box)
    r = rec.astype(np.float64)
    live = box[:, 0] <= box[:, 1]
    cz = np.where(live, r[:, 8], 1.0)
    dx = x - (box[:, 0] + 0.5 + r[:, 6])
    dy = y - (box[:, 2] + 0.5 + r[:, 7])
    qw = r[:, 4] * dx + r[:, 5] * dy + 1.0 / cz
    ok = live & (qw > 0)
    qws = np.where(ok, qw, 1.0)
    s = np.where(ok, (r[:, 0] * dx + r[:, 1] * dy) / qws, np.nan)
    t = np.where(ok, (r[:, 2] * dx + r[:, 3] * dy) / qws, np.nan)
    z = np.where(ok, 1.0 / qws, np.nan)
    return s, t, z
