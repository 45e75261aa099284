"""Numba kernels of the impostor stage, each with a plain-NumPy reference twin (suffix ``_ref``).

- ``carve_field``: visual-hull field of a voxel grid (min over views of bilinear mask samples;
  a "closed" view, whose silhouette lies inside its image, also carves what it cannot see; with a
  tolerance, an order statistic instead of the min, so a few disagreeing views do not carve).
- ``poisson_eliminate``: greedy dart-throwing elimination of dense surface samples.
- ``closest_on_candidates``: exact point-to-triangle distance over candidate triangles.

The twins implement the same mathematics without the acceleration (early exit, grid hash); the
tests compare them. All geometry is float64 here; callers cast results.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numba import prange

from srf._kernels.pool import borrow, run_ranges

# --------------------------------------------------------------------------------------------
# Visual-hull carving
# --------------------------------------------------------------------------------------------


@numba.njit(cache=True, inline="always")
def _bilinear(img, x, y):
    """Bilinear sample of img (H, W) at continuous image coordinates (x, y) (pixel centers at
    j + 0.5, i + 0.5), clamping to the edge pixels."""
    H, W = img.shape
    fx = x - 0.5
    fy = y - 0.5
    j0 = int(math.floor(fx))
    i0 = int(math.floor(fy))
    tx = fx - j0
    ty = fy - i0
    j1 = min(max(j0 + 1, 0), W - 1)
    i1 = min(max(i0 + 1, 0), H - 1)
    j0 = min(max(j0, 0), W - 1)
    i0 = min(max(i0, 0), H - 1)
    a = img[i0, j0] * (1.0 - tx) + img[i0, j1] * tx
    b = img[i1, j0] * (1.0 - tx) + img[i1, j1] * tx
    return a * (1.0 - ty) + b * ty


#: The most views a voxel's field may disregard with a carving tolerance: the kernel keeps the
#: ``m + 1`` smallest view values in a fixed per-row buffer, m = min(floor(tolerance * n), this).
#: With tolerance < 0.5 the cap binds only for voxels constrained by more than 66 views.
MAX_DISREGARDED_VIEWS = 32


@numba.njit(cache=True, nogil=True)
def _carve_range(i0, i1, P, masks, origin, voxel, ny, nz, closed, tolerance, K, buf, out):
    """Slabs i0 <= i < i1 of :func:`carve_field`: per voxel the K smallest of its views' values,
    ascending, in buf (nx, K) f8 (scratch; K = 1 without a tolerance: the min)."""
    V, H, W = masks.shape
    P, masks, origin, closed, buf, out = borrow(P), borrow(masks), borrow(origin), borrow(closed), borrow(buf), borrow(out)
    for i in range(i0, i1):
        X = origin[0] + (i + 0.5) * voxel
        for j in range(ny):
            Y = origin[1] + (j + 0.5) * voxel
            for k in range(nz):
                Z = origin[2] + (k + 0.5) * voxel
                n = 0
                cnt = 0
                for c in range(V):
                    w = P[c, 2, 0] * X + P[c, 2, 1] * Y + P[c, 2, 2] * Z + P[c, 2, 3]
                    s = 0.0
                    if w <= 0.0:
                        if not closed[c]:
                            continue
                    else:
                        x = (P[c, 0, 0] * X + P[c, 0, 1] * Y + P[c, 0, 2] * Z + P[c, 0, 3]) / w
                        y = (P[c, 1, 0] * X + P[c, 1, 1] * Y + P[c, 1, 2] * Z + P[c, 1, 3]) / w
                        if x >= 0.0 and x <= W and y >= 0.0 and y <= H:
                            s = _bilinear(masks[c], x, y)
                        elif not closed[c]:
                            continue
                    n += 1
                    if cnt < K:
                        p = cnt
                        cnt += 1
                    elif s < buf[i, K - 1]:
                        p = K - 1
                    else:
                        continue
                    while p > 0 and buf[i, p - 1] > s:
                        buf[i, p] = buf[i, p - 1]
                        p -= 1
                    buf[i, p] = s
                    # K zeros: every order statistic the result can be (m < K) is 0 (masks >= 0)
                    if cnt == K and buf[i, K - 1] <= 0.0:
                        break
                if n == 0:
                    out[i, j, k] = 1.0
                else:
                    m = min(int(math.floor(tolerance * n)), MAX_DISREGARDED_VIEWS)
                    out[i, j, k] = buf[i, m]


def carve_field(P, masks, origin, voxel, nx, ny, nz, closed, tolerance=0.0):
    """Visual-hull field on a voxel grid.

    P (V, 3, 4) f8 projection matrices ``K [R | t]``; masks (V, H, W) f4 coverage in [0, 1];
    origin (3,) f8 the grid's lower corner (world); voxel the edge length; voxel (i, j, k) has its
    center at ``origin + (i + 0.5, j + 0.5, k + 0.5) * voxel``; closed (V,) u1 or bool, nonzero
    where the view's silhouette lies inside its image (the whole object is in front of that
    camera and inside its image); tolerance in [0, 0.5) the fraction of its constraining views a
    voxel may lie outside of.
    Returns (nx, ny, nz) f4. A view constrains a voxel with the bilinear mask value at the voxel
    center's projection; where the center is behind the camera (w <= 0) or projects outside the
    image (x < 0, x > W, y < 0 or y > H), a closed view constrains it with 0 (outside the object)
    and any other view does not constrain it. With n constraining views, the field is the
    (m + 1)-th smallest of their values, m = min(floor(tolerance * n), MAX_DISREGARDED_VIEWS)
    (tolerance 0: their min); a voxel constrained by none gets 1.
    """
    if not (tolerance >= 0.0 and tolerance < 0.5):
        raise ValueError("carve tolerance must be in [0, 0.5)")
    out = np.empty((nx, ny, nz), np.float32)
    # the K smallest values so far, ascending, one buffer row per i (no per-voxel allocation)
    K = min(int(math.floor(tolerance * masks.shape[0])), MAX_DISREGARDED_VIEWS) + 1
    buf = np.empty((nx, K), np.float64)
    run_ranges(_carve_range, 0, nx, P, masks, origin, float(voxel), ny, nz, closed, float(tolerance), K, buf, out)
    return out


def carve_field_ref(P, masks, origin, voxel, nx, ny, nz, closed, tolerance=0.0):
    """NumPy twin of :func:`carve_field` (same arguments and result, no early exit; with a
    tolerance it sorts every voxel's view values)."""
    if not (0.0 <= tolerance < 0.5):
        raise ValueError("carve tolerance must be in [0, 0.5)")
    V, H, W = masks.shape
    closed = np.asarray(closed).astype(bool)
    c0 = origin[0] + (np.arange(nx) + 0.5) * voxel
    c1 = origin[1] + (np.arange(ny) + 0.5) * voxel
    c2 = origin[2] + (np.arange(nz) + 0.5) * voxel
    X, Y, Z = np.meshgrid(c0, c1, c2, indexing="ij")
    X, Y, Z = X.ravel(), Y.ravel(), Z.ravel()
    val = np.ones(X.shape, np.float64)
    # with a tolerance: every view's value (inf where the view does not constrain)
    vals = np.full((V, X.size), np.inf) if tolerance > 0 else None
    for c in range(V):
        Pc = P[c]
        w = Pc[2, 0] * X + Pc[2, 1] * Y + Pc[2, 2] * Z + Pc[2, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            x = (Pc[0, 0] * X + Pc[0, 1] * Y + Pc[0, 2] * Z + Pc[0, 3]) / w
            y = (Pc[1, 0] * X + Pc[1, 1] * Y + Pc[1, 2] * Z + Pc[1, 3]) / w
        ok = (w > 0) & (x >= 0) & (x <= W) & (y >= 0) & (y <= H)
        s = bilinear_ref(masks[c], x[ok], y[ok])
        if vals is not None:
            vals[c, ok] = s
            if closed[c]:
                vals[c, ~ok] = 0.0
            continue
        val[ok] = np.minimum(val[ok], s)
        if closed[c]:
            val[~ok] = 0.0
    if vals is not None:
        n = np.isfinite(vals).sum(axis=0)
        m = np.minimum(np.floor(tolerance * n).astype(np.int64), MAX_DISREGARDED_VIEWS)
        srt = np.sort(vals, axis=0)
        val = np.where(n > 0, srt[m, np.arange(X.size)], 1.0)
    return val.reshape(nx, ny, nz).astype(np.float32)


def bilinear_ref(img, x, y):
    """Vectorized bilinear sample of img (H, W) at image coordinates x, y (N,), edge-clamped."""
    H, W = img.shape
    fx = x - 0.5
    fy = y - 0.5
    j0 = np.floor(fx).astype(np.int64)
    i0 = np.floor(fy).astype(np.int64)
    tx = fx - j0
    ty = fy - i0
    j1 = np.clip(j0 + 1, 0, W - 1)
    i1 = np.clip(i0 + 1, 0, H - 1)
    j0 = np.clip(j0, 0, W - 1)
    i0 = np.clip(i0, 0, H - 1)
    img = img.astype(np.float64)
    a = img[i0, j0] * (1.0 - tx) + img[i0, j1] * tx
    b = img[i1, j0] * (1.0 - tx) + img[i1, j1] * tx
    return a * (1.0 - ty) + b * ty


# --------------------------------------------------------------------------------------------
# Greedy Poisson-disk elimination
# --------------------------------------------------------------------------------------------


@numba.njit(cache=True)
def poisson_eliminate(pts, nrm, radius, cos_limit, cell, nbr):
    """Greedy dart throwing over a fixed candidate set, in index order.

    pts (M, 3) f8 candidates (already in random order), nrm (M, 3) f8 unit normals; candidate m is
    accepted unless an accepted one lies closer than ``radius`` with normal dot product above
    ``cos_limit`` (so opposite sides of a thin part do not suppress each other).
    cell (M,) i4 rank of the candidate's grid cell (cells of edge >= radius), nbr (C, 27) i4 the
    ranks of each cell's 27 neighbour cells (-1 where empty). Returns (M,) bool accepted.
    """
    M = pts.shape[0]
    C = nbr.shape[0]
    head = np.full(C, -1, np.int32)
    nxt = np.full(M, -1, np.int32)
    acc = np.zeros(M, np.bool_)
    r2 = radius * radius
    for m in range(M):
        px, py, pz = pts[m, 0], pts[m, 1], pts[m, 2]
        ok = True
        c = cell[m]
        for q in range(27):
            nb = nbr[c, q]
            if nb < 0:
                continue
            a = head[nb]
            while a >= 0:
                dx = pts[a, 0] - px
                dy = pts[a, 1] - py
                dz = pts[a, 2] - pz
                if dx * dx + dy * dy + dz * dz < r2:
                    d = nrm[a, 0] * nrm[m, 0] + nrm[a, 1] * nrm[m, 1] + nrm[a, 2] * nrm[m, 2]
                    if d > cos_limit:
                        ok = False
                        break
                a = nxt[a]
            if not ok:
                break
        if ok:
            acc[m] = True
            nxt[m] = head[c]
            head[c] = m
    return acc


def poisson_eliminate_ref(pts, nrm, radius, cos_limit):
    """NumPy twin of :func:`poisson_eliminate`: brute force against all accepted so far."""
    M = pts.shape[0]
    acc = np.zeros(M, bool)
    kept = np.empty(0, np.int64)
    r2 = radius * radius
    for m in range(M):
        if kept.size:
            d = pts[kept] - pts[m]
            d2 = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2]
            nd = nrm[kept, 0] * nrm[m, 0] + nrm[kept, 1] * nrm[m, 1] + nrm[kept, 2] * nrm[m, 2]
            if np.any((d2 < r2) & (nd > cos_limit)):
                continue
        acc[m] = True
        kept = np.append(kept, m)
    return acc


# --------------------------------------------------------------------------------------------
# Exact point-to-triangle distance
# --------------------------------------------------------------------------------------------

_TINY = 1e-300


@numba.njit(cache=True, inline="always")
def _closest_on_triangle(px, py, pz, T):
    """Closest point of triangle T (3, 3) f8 (rows a, b, c) to p (Ericson's region test)."""
    ax, ay, az = T[0, 0], T[0, 1], T[0, 2]
    abx, aby, abz = T[1, 0] - ax, T[1, 1] - ay, T[1, 2] - az
    acx, acy, acz = T[2, 0] - ax, T[2, 1] - ay, T[2, 2] - az
    apx, apy, apz = px - ax, py - ay, pz - az
    d1 = abx * apx + aby * apy + abz * apz
    d2 = acx * apx + acy * apy + acz * apz
    if d1 <= 0.0 and d2 <= 0.0:
        return ax, ay, az
    bpx, bpy, bpz = px - T[1, 0], py - T[1, 1], pz - T[1, 2]
    d3 = abx * bpx + aby * bpy + abz * bpz
    d4 = acx * bpx + acy * bpy + acz * bpz
    if d3 >= 0.0 and d4 <= d3:
        return T[1, 0], T[1, 1], T[1, 2]
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        v = d1 / max(d1 - d3, _TINY)
        return ax + v * abx, ay + v * aby, az + v * abz
    cpx, cpy, cpz = px - T[2, 0], py - T[2, 1], pz - T[2, 2]
    d5 = abx * cpx + aby * cpy + abz * cpz
    d6 = acx * cpx + acy * cpy + acz * cpz
    if d6 >= 0.0 and d5 <= d6:
        return T[2, 0], T[2, 1], T[2, 2]
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        w = d2 / max(d2 - d6, _TINY)
        return ax + w * acx, ay + w * acy, az + w * acz
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
        w = (d4 - d3) / max((d4 - d3) + (d5 - d6), _TINY)
        return (
            T[1, 0] + w * (T[2, 0] - T[1, 0]),
            T[1, 1] + w * (T[2, 1] - T[1, 1]),
            T[1, 2] + w * (T[2, 2] - T[1, 2]),
        )
    denom = 1.0 / max(va + vb + vc, _TINY)
    v = vb * denom
    w = vc * denom
    return ax + abx * v + acx * w, ay + aby * v + acy * w, az + abz * v + acz * w


@numba.njit(cache=True, parallel=True)
def closest_on_candidates(pts, tris, cand):
    """For each point, the closest point over its candidate triangles.

    pts (N, 3) f8; tris (F, 3, 3) f8 triangle corners; cand (N, K) i4 triangle indices (-1 =
    unused slot; each row needs at least one valid entry). Returns dist (N,) f8, face (N,) i4
    (first minimizer in row order), closest (N, 3) f8.
    """
    N, K = cand.shape
    dist = np.empty(N, np.float64)
    face = np.empty(N, np.int32)
    closest = np.empty((N, 3), np.float64)
    for n in prange(N):
        px, py, pz = pts[n, 0], pts[n, 1], pts[n, 2]
        best = np.inf
        bf = -1
        bx = by = bz = 0.0
        for k in range(K):
            f = cand[n, k]
            if f < 0:
                continue
            qx, qy, qz = _closest_on_triangle(px, py, pz, tris[f])
            d2 = (qx - px) ** 2 + (qy - py) ** 2 + (qz - pz) ** 2
            if d2 < best:
                best = d2
                bf = f
                bx, by, bz = qx, qy, qz
        dist[n] = math.sqrt(best)
        face[n] = bf
        closest[n, 0] = bx
        closest[n, 1] = by
        closest[n, 2] = bz
    return dist, face, closest


def closest_on_triangles_ref(p, T):
    """NumPy twin of the triangle region test: p (M, 3), T (M, 3, 3) -> closest (M, 3) f8."""
    p = np.asarray(p, np.float64)
    a, b, c = T[:, 0], T[:, 1], T[:, 2]
    ab, ac = b - a, c - a
    dot = lambda x, y: np.einsum("ij,ij->i", x, y)  # noqa: E731
    ap, bp, cp = p - a, p - b, p - c
    d1, d2 = dot(ab, ap), dot(ac, ap)
    d3, d4 = dot(ab, bp), dot(ac, bp)
    d5, d6 = dot(ab, cp), dot(ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        v_ab = d1 / np.maximum(d1 - d3, _TINY)
        w_ac = d2 / np.maximum(d2 - d6, _TINY)
        w_bc = (d4 - d3) / np.maximum((d4 - d3) + (d5 - d6), _TINY)
        den = 1.0 / np.maximum(va + vb + vc, _TINY)
    regions = [
        (d1 <= 0) & (d2 <= 0),
        (d3 >= 0) & (d4 <= d3),
        (vc <= 0) & (d1 >= 0) & (d3 <= 0),
        (d6 >= 0) & (d5 <= d6),
        (vb <= 0) & (d2 >= 0) & (d6 <= 0),
        (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0),
    ]
    points = [
        a,
        b,
        a + v_ab[:, None] * ab,
        c,
        a + w_ac[:, None] * ac,
        b + w_bc[:, None] * (c - b),
    ]
    out = a + ab * (vb * den)[:, None] + ac * (vc * den)[:, None]
    done = np.zeros(len(p), bool)
    for reg, q in zip(regions, points):
        sel = reg & ~done
        out[sel] = q[sel]
        done |= reg
    return out


def closest_on_candidates_ref(pts, tris, cand):
    """NumPy twin of :func:`closest_on_candidates`."""
    N, K = cand.shape
    f = np.where(cand < 0, 0, cand)
    q = closest_on_triangles_ref(np.repeat(pts, K, axis=0), tris[f.ravel()]).reshape(N, K, 3)
    d2 = ((q - pts[:, None, :]) ** 2).sum(axis=2)
    d2[cand < 0] = np.inf
    k = np.argmin(d2, axis=1)
    rows = np.arange(N)
    return np.sqrt(d2[rows, k]), cand[rows, k].astype(np.int32), q[rows, k]
