"""Photo-consistency of the visibility bits (design §6).

The visual hull is larger than the object: where it bridges a concavity (between an arm and the
body, under a belt) or misses the surface by a pixel at an occluding edge, a camera that the hull
calls visible sees another surface at the surfel's projection (the arm instead of the belt behind
it, the dark crease beside it). Rendered, such a sample paints the wrong surface onto the surfel;
it shows once a deformation uncovers the surfel (the paper's Fig. 12: the skirt under a lifted
arm) as coloured speckle and a ghost of the occluder.

So the bits are tested against the captures themselves. Per visible (surfel, camera) pair the
camera's image is sampled at the surfel's projection under the mean of its lights (a code-space
light sum, :func:`srf.codec.relight_view`), divided by the irradiance that this view's lights
give at the surfel's rest normal (so views of different light sets compare; one shared light set
divides out). A surfel's reference colour is the median over its cameras weighted by how squarely
each sees it (``max(0, n0 . toward camera)``). A camera disagrees when its colour lies farther than
``CHROMA_TOLERANCE`` of its length from every non-negative combination of the reference colour
and white (a different hue: another surface; the surfel's own colour brighter or darker plus a
highlight's white stays inside, so specular view dependence is kept), or when it is more than ``DARK_RATIO`` times darker than the
reference (an occluder's shadowed side, a crease, the background at an edge). Its bit is cleared,
but every surfel keeps its ``MIN_CAMERAS`` most consistent cameras (all of them when it has no
more). Pairs whose sample is mostly outside the view's mask, or whose irradiance is negligible,
are not tested (and kept).

Which surfels of a frame take these bits (``moved_apart``, srf.render.Renderer): those that the
deformation moves apart from their surroundings. A smooth warp (twist, bend, sway) moves a
neighbourhood together, occluder and occluded alike, and each ray's sample stays right for the
lumigraph, as for the undeformed object: there the hull's bits keep the cameras whose samples
are merely misregistered by the hull (a textured surface's neighbouring texels), which the nearest
views need. An arm lifted away from the belt beside it is what the first-order motion of the belt's
surfels does not explain. The test looks at ``MOTION_NEIGHBOURS`` rest neighbours among every
``MOTION_SUBSAMPLE``-th surfel (a reach of several surfel spacings, across the gap between an arm and
the body) and takes the own bits where the unexplained motion exceeds ``MOVED_APART`` of the
distance.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from srf._kernels.impostor import bilinear_ref
from srf._kernels.consistency import pair_scores
from srf.impostor.surfels import Surfels, pack_bits, unpack_bits

#: A camera more than this many times darker than the surfel's reference colour disagrees.
DARK_RATIO = 4.0
#: A camera whose colour lies farther than this fraction of its length from every non-negative
#: combination of the reference colour and white disagrees.
CHROMA_TOLERANCE = 0.25
#: Every surfel keeps at least this many of its cameras (its most consistent ones).
MIN_CAMERAS = 3
#: A pair is tested only where its bilinear mask coverage is at least this.
MIN_COVERAGE = 0.5
#: Colours are compared above this fraction of the 99th percentile of all sampled values (a
#: floor that keeps the log and the chroma of near-black samples from deciding anything).
FLOOR = 0.01


#: Rest neighbours per surfel for the local-motion test, among every MOTION_SUBSAMPLE-th surfel.
MOTION_NEIGHBOURS = 16
MOTION_SUBSAMPLE = 16
#: Unexplained motion, as a fraction of the neighbour's rest distance, above which a surfel blends
#: over its own bits.
MOVED_APART = 0.5


@dataclass
class PairSamples:
    """The visible (surfel, camera) pairs, surfel-major (CSR): start (N + 1,) i8 offsets, cam
    (P,) i4, rgb (P, 3) f4 irradiance-normalized colours, weight (P,) f4 ``max(0, n0 . d)``
    (d the unit direction toward the camera), ok (P,) bool: tested (enough mask coverage and
    irradiance)."""

    start: np.ndarray
    cam: np.ndarray
    rgb: np.ndarray
    weight: np.ndarray
    ok: np.ndarray


def irradiance(rig, view: int, p: np.ndarray, n: np.ndarray) -> np.ndarray:
    """(k, 3) f8 mean over view's lights of ``rgb_j max(0, n . l_j)`` at points p (k, 3) with
    unit normals n (k, 3): directional lights, or near point lights (``rig.light_pos``) with
    ``1 / |pos - p|^2`` fall-off."""
    rgb = np.asarray(rig.light_rgb[view], np.float64)  # (L, 3)
    if rig.near:
        d = np.asarray(rig.light_pos[view], np.float64)[None, :, :] - p[:, None, :]  # (k, L, 3)
        r2 = np.maximum(np.einsum("klc,klc->kl", d, d), 1e-24)
        cos = np.maximum(np.einsum("klc,kc->kl", d, n), 0.0) / np.sqrt(r2) / r2
    else:
        cos = np.maximum(n @ np.asarray(rig.light_dir[view], np.float64).T, 0.0)  # (k, L)
    return cos @ rgb / len(rgb)


def sample_pairs(store, surfels: Surfels, progress=None) -> PairSamples:
    """Sample every visible (surfel, camera) pair of ``surfels`` in the store's codes (module
    docstring). One code-space light sum per view; memory O(pairs)."""
    from srf.codec import relight_view

    rig = store.rig
    V = rig.n_views
    vis = unpack_bits(surfels.vis, V)
    p0 = surfels.p0.astype(np.float64)
    n0 = surfels.n0.astype(np.float64)
    parts = []
    for c in range(V):
        idx = np.flatnonzero(vis[:, c])
        if idx.size == 0:
            continue
        code = store.code(c)
        img = relight_view(code, np.full(code.n_lights, 1.0 / code.n_lights, np.float32))
        mask = store.mask(c)
        cam = rig.camera(c)
        xy, _ = cam.project(p0[idx])
        x, y = xy[:, 0], xy[:, 1]
        cov = bilinear_ref(mask, x, y)
        # the images are premultiplied by coverage: the bilinear sample over the bilinear
        # coverage is the object's own colour (background drops out)
        rgb = np.stack([bilinear_ref(img[..., k], x, y) for k in range(3)], axis=1)
        rgb /= np.maximum(cov, 1e-6)[:, None]
        e = irradiance(rig, c, p0[idx], n0[idx])
        e_lum = e.mean(axis=1)
        ok = (cov >= MIN_COVERAGE) & (e_lum > 1e-6)
        rgb = np.where(ok[:, None], rgb / np.maximum(e, 1e-12), 0.0)
        d = rig.centers[c][None, :] - p0[idx]
        w = np.maximum(np.einsum("kc,kc->k", d, n0[idx]) / np.linalg.norm(d, axis=1), 0.0)
        parts.append((idx, np.full(idx.size, c, np.int32), rgb.astype(np.float32), w.astype(np.float32), ok))
        if progress:
            progress(c + 1, V)
    if not parts:
        N = len(p0)
        return PairSamples(np.zeros(N + 1, np.int64), np.zeros(0, np.int32), np.zeros((0, 3), np.float32),
                           np.zeros(0, np.float32), np.zeros(0, bool))
    s = np.concatenate([q[0] for q in parts])
    order = np.argsort(s, kind="stable")  # surfel-major, cameras ascending within a surfel
    start = np.zeros(len(p0) + 1, np.int64)
    np.cumsum(np.bincount(s, minlength=len(p0)), out=start[1:])
    return PairSamples(start=start,
                       cam=np.concatenate([q[1] for q in parts])[order],
                       rgb=np.concatenate([q[2] for q in parts])[order],
                       weight=np.concatenate([q[3] for q in parts])[order],
                       ok=np.concatenate([q[4] for q in parts])[order])


def refine_visibility(store, surfels: Surfels, progress=None) -> tuple[np.ndarray, dict]:
    """The surfels' visibility bits with the photo-inconsistent cameras cleared (module
    docstring): (packed bits (N, ceil(V/8)) u1, stats dict(pairs, tested, dropped,
    surfels_changed, seconds))."""
    t0 = time.perf_counter()
    ps = sample_pairs(store, surfels, progress)
    V = store.rig.n_views
    tested = ps.rgb[ps.ok]
    floor = FLOOR * float(np.percentile(tested.max(axis=1), 99)) if len(tested) else 1.0
    score = pair_scores(ps.start, ps.rgb, ps.weight, ps.ok, np.float32(max(floor, 1e-12)),
                        np.float32(np.log(DARK_RATIO)), np.float32(CHROMA_TOLERANCE), MIN_CAMERAS)
    drop = score > 1.0
    vis = unpack_bits(surfels.vis, V)
    s = np.repeat(np.arange(len(surfels.p0)), np.diff(ps.start))
    vis[s[drop], ps.cam[drop]] = False
    stats = {"pairs": int(len(ps.cam)), "tested": int(ps.ok.sum()), "dropped": int(drop.sum()),
             "surfels_changed": int(len(np.unique(s[drop]))), "seconds": time.perf_counter() - t0}
    return pack_bits(vis), stats


def motion_neighbours(p0: np.ndarray, seed: int = 0) -> np.ndarray:
    """(N, K) i4 rest neighbours of each surfel for the local-motion test: the
    ``MOTION_NEIGHBOURS`` nearest among a fixed random ``1 / MOTION_SUBSAMPLE`` of the surfels (all
    of them for small sets)."""
    from scipy.spatial import cKDTree

    N = len(p0)
    if N < 2:
        return np.full((N, 0), -1, np.int32)
    m = max(min(N, MOTION_NEIGHBOURS + 1), N // MOTION_SUBSAMPLE)
    sub = np.sort(np.random.default_rng(seed).choice(N, m, replace=False))
    k = min(MOTION_NEIGHBOURS, m)
    _, j = cKDTree(np.asarray(p0, np.float64)[sub]).query(np.asarray(p0, np.float64), k=k)
    return sub[np.asarray(j).reshape(N, k)].astype(np.int32)


__all__ = ["CHROMA_TOLERANCE", "DARK_RATIO", "MIN_CAMERAS", "MOTION_NEIGHBOURS", "MOTION_SUBSAMPLE", "MOVED_APART",
           "PairSamples", "irradiance", "motion_neighbours", "refine_visibility",
           "sample_pairs"]
