"""Kernels of EWA surface splatting (``srf.render.splat``), each with a plain-NumPy twin ``*_ref``.

Three stages, all in the camera's pixel grid (pixel (i, j) has its center at (j + 0.5, i + 0.5)):

``setup``   per splat: the inverse homography from the screen to the splat's (s, t) coordinates,
            the projected center, its camera-z, the depth tolerance and the exact pixel bounding
            box of the kernel's support; or the splat is dropped (back-facing, reaching the
            camera plane, degenerate, off-screen) by an empty box.
``bin``     a counting sort of (tile, splat) pairs, splats in ascending order within a tile,
            with a copy of each pair's record in pair order (the rasterizer then reads memory
            in order; surfels come in any order, the impostor's in random order).
``raster``  per tile, two passes: (1) every (splat, pixel) of the tile is evaluated once; the
            fragments inside the support are kept, with the front depth and the depth
            threshold of every pixel; (2) the fragments within the threshold accumulate
            ``sum w c`` and ``sum w``. Each tile belongs to one thread: no races, and the result
            does not depend on the thread count.

The homography (2D Gaussian splatting style). With camera-frame axes ``uc = R u``, ``vc = R v``
and center ``pc = R p + t``, the splat point ``pc + s uc + t vc`` projects through
``H = K [uc | vc | pc]`` (columns): ``H (s, t, 1)^T = z (x, y, 1)^T`` with z its camera depth.
So for an image point (x, y), ``Hi (x, y, 1)^T = (s, t, 1) / z`` with
``Hi = [uc | vc | pc]^-1 K^-1``: the exact intersection of the pixel ray with the splat plane,
valid for skewed, stretched u, v, and its depth ``z = 1 / (third component)``. Relative to the
projected center (cx, cy), ``(dx, dy) = (x - cx, y - cy)``, the ray through the center meets the
plane at p, so ``Hi`` maps (dx, dy, 1) to ``(A dx + B dy, C dx + D dy, E dx + F dy + 1 / cz)``:
six numbers per splat.

The kernel. With ``q_obj = (s^2 + t^2) / sigma^2`` and ``q_scr = (d / lowpass)^2 / sigma^2``
(d = |(dx, dy)|, pixels), ``q = min(q_obj, q_scr)`` and the weight is the Gaussian tapered to
zero at ``qc = cutoff^2 / sigma^2``::

    w(q) = (exp(-q / 2) - exp(-qc / 2)) / (1 - exp(-qc / 2))    for q < qc, else 0

(peak 1, continuous at the cutoff). Where the screen term wins, the depth is cz (the splat is
minified; the plane's depth beyond the disk means nothing).

Per-splat record ``rec (N, 16) float32`` (one 64-byte line; the rasterizer reads splats in tile
order, not memory order)::

    0..5  A, B, C, D, E, F         the homography above (per pixel)
    6, 7  ox, oy                   cx - (j0 + 0.5), cy - (i0 + 0.5): the center relative to the
                                   box corner (small numbers, so float32 keeps them to ~1e-6 px)
    8     cz                       camera-z of p
    9     eps                      depth tolerance, camera-z
    10..12 r, g, b                 color
    13..15                         unused (0)

and ``box (N, 4) int32`` = (j0, j1, i0, i1), inclusive pixel ranges; dropped splats have
(0, -1, 0, -1). Arithmetic on the record is float64; the twins evaluate the same expressions in
the same order, so they agree to the last bit on everything but the order of summation.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from srf._kernels.pool import run_ranges

# A splat whose disk comes closer to the camera plane than this (camera-z, relative to the
# center's distance) is dropped: its screen image would be unbounded.
NEAR_REL = 1e-6
# |det [uc vc pc]| below this fraction of |uc| |vc| |pc|: the plane passes through the eye.
DEGENERATE_REL = 1e-9
REC = 16


# --------------------------------------------------------------------------------------------
# setup, Numba


@numba.njit(cache=True, nogil=True, fastmath=False)
def _setup_range(n0, n1, K, Kinv, R, t, p, u, v, color, W, H, cull, lowpass, cutoff, eps_radii, eps_abs,
                 rec, box):
    """Splats n0 <= n < n1 of :func:`setup`."""
    ic2 = 1.0 / (cutoff * cutoff)
    for n in range(n0, n1):
        for k in range(REC):
            rec[n, k] = 0.0
        box[n, 0] = 0
        box[n, 1] = -1
        box[n, 2] = 0
        box[n, 3] = -1
        # camera frame
        pc0 = R[0, 0] * p[n, 0] + R[0, 1] * p[n, 1] + R[0, 2] * p[n, 2] + t[0]
        pc1 = R[1, 0] * p[n, 0] + R[1, 1] * p[n, 1] + R[1, 2] * p[n, 2] + t[1]
        pc2 = R[2, 0] * p[n, 0] + R[2, 1] * p[n, 1] + R[2, 2] * p[n, 2] + t[2]
        u0 = R[0, 0] * u[n, 0] + R[0, 1] * u[n, 1] + R[0, 2] * u[n, 2]
        u1 = R[1, 0] * u[n, 0] + R[1, 1] * u[n, 1] + R[1, 2] * u[n, 2]
        u2 = R[2, 0] * u[n, 0] + R[2, 1] * u[n, 1] + R[2, 2] * u[n, 2]
        v0 = R[0, 0] * v[n, 0] + R[0, 1] * v[n, 1] + R[0, 2] * v[n, 2]
        v1 = R[1, 0] * v[n, 0] + R[1, 1] * v[n, 1] + R[1, 2] * v[n, 2]
        v2 = R[2, 0] * v[n, 0] + R[2, 1] * v[n, 1] + R[2, 2] * v[n, 2]
        # unnormalized normal u x v; det [uc vc pc] = pc . (u x v)
        n0 = u1 * v2 - u2 * v1
        n1 = u2 * v0 - u0 * v2
        n2 = u0 * v1 - u1 * v0
        det = pc0 * n0 + pc1 * n1 + pc2 * n2
        if cull and det >= 0.0:  # n . (p - C) >= 0: seen from behind
            continue
        lu = np.sqrt(u0 * u0 + u1 * u1 + u2 * u2)
        lv = np.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
        lp = np.sqrt(pc0 * pc0 + pc1 * pc1 + pc2 * pc2)
        if not (abs(det) > DEGENERATE_REL * lu * lv * lp):
            continue
        # the whole support (to the cutoff) must lie in front of the camera
        if pc2 - cutoff * np.sqrt(u2 * u2 + v2 * v2) <= NEAR_REL * lp:
            continue
        # H = K [uc vc pc]; rows hx, hy (the third row is (u2, v2, pc2))
        hx0 = K[0, 0] * u0 + K[0, 1] * u1 + K[0, 2] * u2
        hx1 = K[0, 0] * v0 + K[0, 1] * v1 + K[0, 2] * v2
        hx2 = K[0, 0] * pc0 + K[0, 1] * pc1 + K[0, 2] * pc2
        hy0 = K[1, 1] * u1 + K[1, 2] * u2
        hy1 = K[1, 1] * v1 + K[1, 2] * v2
        hy2 = K[1, 1] * pc1 + K[1, 2] * pc2
        # dual conic of the support s^2 + t^2 <= c^2: C* = H diag(1, 1, -1/c^2) H^T -> bounds
        cxx = hx0 * hx0 + hx1 * hx1 - hx2 * hx2 * ic2
        cyy = hy0 * hy0 + hy1 * hy1 - hy2 * hy2 * ic2
        cxw = hx0 * u2 + hx1 * v2 - hx2 * pc2 * ic2
        cyw = hy0 * u2 + hy1 * v2 - hy2 * pc2 * ic2
        icww = 1.0 / (u2 * u2 + v2 * v2 - pc2 * pc2 * ic2)  # < 0: checked above
        mx = cxw * icww
        my = cyw * icww
        hxr = np.sqrt(max(0.0, mx * mx - cxx * icww))
        hyr = np.sqrt(max(0.0, my * my - cyy * icww))
        x0 = mx - hxr
        x1 = mx + hxr
        y0 = my - hyr
        y1 = my + hyr
        px = hx2 / pc2
        py = hy2 / pc2
        if lowpass > 0.0:  # the screen filter's disk about the center
            rr = lowpass * cutoff
            x0 = min(x0, px - rr)
            x1 = max(x1, px + rr)
            y0 = min(y0, py - rr)
            y1 = max(y1, py + rr)
        # pixel centers j + 0.5 inside [x0, x1] (clamped first: no integer overflow)
        x0 = min(max(x0, -1.0), W + 1.0)
        x1 = min(max(x1, -1.0), W + 1.0)
        y0 = min(max(y0, -1.0), H + 1.0)
        y1 = min(max(y1, -1.0), H + 1.0)
        j0 = max(int(np.ceil(x0 - 0.5)), 0)
        j1 = min(int(np.floor(x1 - 0.5)), W - 1)
        i0 = max(int(np.ceil(y0 - 0.5)), 0)
        i1 = min(int(np.floor(y1 - 0.5)), H - 1)
        if j0 > j1 or i0 > i1:
            continue
        # Hi = M^-1 K^-1, M^-1 rows (v x p, p x u, u x v) / det; only its 2 x 3 linear part
        # (the constant column, applied to the center, is (0, 0, 1/cz))
        idet = 1.0 / det
        a0 = (v1 * pc2 - v2 * pc1) * idet
        a1 = (v2 * pc0 - v0 * pc2) * idet
        a2 = (v0 * pc1 - v1 * pc0) * idet
        b0 = (pc1 * u2 - pc2 * u1) * idet
        b1 = (pc2 * u0 - pc0 * u2) * idet
        b2 = (pc0 * u1 - pc1 * u0) * idet
        g0 = n0 * idet
        g1 = n1 * idet
        g2 = n2 * idet
        for c in range(2):
            rec[n, c] = a0 * Kinv[0, c] + a1 * Kinv[1, c] + a2 * Kinv[2, c]
            rec[n, 2 + c] = b0 * Kinv[0, c] + b1 * Kinv[1, c] + b2 * Kinv[2, c]
            rec[n, 4 + c] = g0 * Kinv[0, c] + g1 * Kinv[1, c] + g2 * Kinv[2, c]
        if eps_abs >= 0.0:
            e = eps_abs
        else:
            e = eps_radii * max(lu, lv)
        rec[n, 6] = px - (j0 + 0.5)
        rec[n, 7] = py - (i0 + 0.5)
        rec[n, 8] = pc2
        rec[n, 9] = e * pc2 / lp  # along the ray to the center -> camera-z
        rec[n, 10] = color[n, 0]
        rec[n, 11] = color[n, 1]
        rec[n, 12] = color[n, 2]
        box[n, 0] = j0
        box[n, 1] = j1
        box[n, 2] = i0
        box[n, 3] = i1


def setup(K, Kinv, R, t, p, u, v, color, W, H, cull, lowpass, cutoff, eps_radii, eps_abs, rec, box):
    """Per-splat screen setup.

    K, Kinv (3, 3) f8; R (3, 3) f8, t (3,) f8 world-to-camera; p, u, v (N, 3) f4 world frame;
    color (N, 3) f4; W, H image size; cull back faces (bool); lowpass screen radius (px, 0 = off);
    cutoff in disk radii; depth tolerance ``eps_abs`` (scene units along the view ray) if >= 0,
    else ``eps_radii`` times the splat's larger radius. Fills rec (N, 16) f4, box (N, 4) i4.
    """
    run_ranges(_setup_range, 0, p.shape[0], K, Kinv, R, t, p, u, v, color, W, H, cull, lowpass, cutoff,
               eps_radii, eps_abs, rec, box)


def setup_ref(K, Kinv, R, t, p, u, v, color, W, H, cull, lowpass, cutoff, eps_radii, eps_abs):
    """NumPy twin of :func:`setup`; returns (rec (N, 16) f4, box (N, 4) i4)."""
    p = np.asarray(p, np.float64)
    u = np.asarray(u, np.float64)
    v = np.asarray(v, np.float64)
    N = p.shape[0]
    pc = p @ R.T + t
    uc = u @ R.T
    vc = v @ R.T
    nrm = np.cross(uc, vc)
    det = np.einsum("ni,ni->n", pc, nrm)
    lu = np.linalg.norm(uc, axis=1)
    lv = np.linalg.norm(vc, axis=1)
    lp = np.linalg.norm(pc, axis=1)
    ok = np.abs(det) > DEGENERATE_REL * lu * lv * lp
    if cull:
        ok &= det < 0
    ok &= pc[:, 2] - cutoff * np.hypot(uc[:, 2], vc[:, 2]) > NEAR_REL * lp
    Hm = np.einsum("ij,njk->nik", K, np.stack([uc, vc, pc], axis=2))  # rows hx, hy, hw
    D = np.diag([1.0, 1.0, -1.0 / cutoff**2])
    C = np.einsum("nij,jk,nlk->nil", Hm, D, Hm)
    cww = np.where(ok, C[:, 2, 2], -1.0)
    mx, my = C[:, 0, 2] / cww, C[:, 1, 2] / cww
    hxr = np.sqrt(np.maximum(0.0, mx**2 - C[:, 0, 0] / cww))
    hyr = np.sqrt(np.maximum(0.0, my**2 - C[:, 1, 1] / cww))
    x0, x1, y0, y1 = mx - hxr, mx + hxr, my - hyr, my + hyr
    zc = np.where(ok, pc[:, 2], 1.0)
    px, py = Hm[:, 0, 2] / zc, Hm[:, 1, 2] / zc
    if lowpass > 0:
        rr = lowpass * cutoff
        x0, x1 = np.minimum(x0, px - rr), np.maximum(x1, px + rr)
        y0, y1 = np.minimum(y0, py - rr), np.maximum(y1, py + rr)
    with np.errstate(invalid="ignore"):
        x0, x1 = np.clip(x0, -1.0, W + 1.0), np.clip(x1, -1.0, W + 1.0)
        y0, y1 = np.clip(y0, -1.0, H + 1.0), np.clip(y1, -1.0, H + 1.0)
        j0 = np.maximum(np.ceil(np.where(ok, x0, 0) - 0.5), 0).astype(np.int64)
        j1 = np.minimum(np.floor(np.where(ok, x1, 0) - 0.5), W - 1).astype(np.int64)
        i0 = np.maximum(np.ceil(np.where(ok, y0, 0) - 0.5), 0).astype(np.int64)
        i1 = np.minimum(np.floor(np.where(ok, y1, 0) - 0.5), H - 1).astype(np.int64)
    ok &= (j0 <= j1) & (i0 <= i1)
    dsafe = np.where(ok, det, 1.0)[:, None, None]
    Minv = np.stack([np.cross(vc, pc), np.cross(pc, uc), nrm], axis=1) / dsafe
    Hi = Minv @ Kinv  # (N, 3, 3)
    e = np.full(N, float(eps_abs)) if eps_abs >= 0 else eps_radii * np.maximum(lu, lv)
    rec = np.zeros((N, REC), np.float32)
    rec[:, 0:2] = Hi[:, 0, :2]
    rec[:, 2:4] = Hi[:, 1, :2]
    rec[:, 4:6] = Hi[:, 2, :2]
    rec[:, 6] = px - (j0 + 0.5)
    rec[:, 7] = py - (i0 + 0.5)
    rec[:, 8] = pc[:, 2]
    rec[:, 9] = e * pc[:, 2] / np.where(ok, lp, 1.0)
    rec[:, 10:13] = color
    box = np.stack([j0, j1, i0, i1], axis=1).astype(np.int32)
    rec[~ok] = 0.0
    box[~ok] = (0, -1, 0, -1)
    return rec, box


# --------------------------------------------------------------------------------------------
# binning into tiles


@numba.njit(cache=True, nogil=True, fastmath=False)
def _bin_count(c0, c1, box, T, ntx, step, counts):
    """Chunks c0 <= c < c1 of :func:`bin_tiles`: count their (tile, splat) pairs per tile."""
    N = box.shape[0]
    for c in range(c0, c1):
        for n in range(c * step, min(N, (c + 1) * step)):
            if box[n, 0] <= box[n, 1]:
                for ty in range(box[n, 2] // T, box[n, 3] // T + 1):
                    for tx in range(box[n, 0] // T, box[n, 1] // T + 1):
                        counts[c, ty * ntx + tx] += 1


@numba.njit(cache=True, fastmath=False)
def _bin_offsets(counts):
    """The tiles' offsets (ntiles + 1,) and each chunk's first position in each tile
    (nchunks, ntiles), from the counts (nchunks, ntiles): tiles in order, chunks in order within
    a tile."""
    nchunks, ntiles = counts.shape
    off = np.zeros(ntiles + 1, np.int64)
    pos = np.zeros((nchunks, ntiles), np.int64)
    acc = 0
    for k in range(ntiles):
        off[k] = acc
        for c in range(nchunks):
            pos[c, k] = acc
            acc += counts[c, k]
    off[ntiles] = acc
    return off, pos


@numba.njit(cache=True, nogil=True, fastmath=False)
def _bin_fill(c0, c1, rec, box, T, ntx, step, pos, ids, trec, tbox):
    """Chunks c0 <= c < c1 of :func:`bin_tiles`: their pairs' splat ids, records and boxes at
    their positions (pos advances)."""
    N = box.shape[0]
    for c in range(c0, c1):
        for n in range(c * step, min(N, (c + 1) * step)):
            if box[n, 0] <= box[n, 1]:
                for ty in range(box[n, 2] // T, box[n, 3] // T + 1):
                    for tx in range(box[n, 0] // T, box[n, 1] // T + 1):
                        k = ty * ntx + tx
                        m = pos[c, k]
                        ids[m] = n
                        for r in range(rec.shape[1]):
                            trec[m, r] = rec[n, r]
                        for r in range(4):
                            tbox[m, r] = box[n, r]
                        pos[c, k] = m + 1


def bin_tiles(rec, box, T, ntx, nty, nchunks):
    """Counting sort of the (tile, splat) pairs of the splats' boxes (tiles T x T, ntx x nty of
    them, row-major; empty boxes skipped).

    Returns offsets (ntiles + 1,) i8 (the pairs of tile k are off[k]:off[k + 1]), the pairs'
    splat ids (P,) i4 (ascending within each tile) and copies of their records (P, 16) f4 and
    boxes (P, 4) i4 in pair order, so the rasterizer reads memory in order. Splats are cut into
    ``nchunks`` contiguous chunks that are counted and filled in parallel.
    """
    N = box.shape[0]
    ntiles = ntx * nty
    step = (N + nchunks - 1) // nchunks
    counts = np.zeros((nchunks, ntiles), np.int64)
    run_ranges(_bin_count, 0, nchunks, box, T, ntx, step, counts)
    off, pos = _bin_offsets(counts)
    acc = int(off[ntiles])
    ids = np.empty(acc, np.int32)
    trec = np.empty((acc, rec.shape[1]), np.float32)
    tbox = np.empty((acc, 4), np.int32)
    run_ranges(_bin_fill, 0, nchunks, rec, box, T, ntx, step, pos, ids, trec, tbox)
    return off, ids, trec, tbox


def bin_tiles_ref(box, T, ntx, nty):
    """NumPy twin of :func:`bin_tiles`: (offsets (ntiles + 1,) i8, ids (P,) i4); the records
    and boxes in pair order are ``rec[ids]``, ``box[ids]``."""
    idx = np.flatnonzero(box[:, 0] <= box[:, 1])
    b = box[idx].astype(np.int64) // T
    nx = b[:, 1] - b[:, 0] + 1
    ny = b[:, 3] - b[:, 2] + 1
    cnt = nx * ny
    rep = np.repeat(np.arange(idx.size), cnt)
    k = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    tx = b[rep, 0] + k % nx[rep]
    ty = b[rep, 2] + k // nx[rep]
    tile = ty * ntx + tx
    order = np.argsort(tile, kind="stable")  # pairs are generated in ascending splat order
    off = np.zeros(ntx * nty + 1, np.int64)
    off[1:] = np.cumsum(np.bincount(tile, minlength=ntx * nty))
    return off, idx[rep[order]].astype(np.int32)


# --------------------------------------------------------------------------------------------
# raster, Numba


@numba.njit(cache=True, inline="always", fastmath=False)
def _q_z(A, B, C, D, E, F, G, cz, dx, dy, inv_sig2, lp_inv2):
    """Kernel argument q and camera-z of a splat at offset (dx, dy) px from its center."""
    qw = E * dx + F * dy + G
    q = np.inf
    z = np.inf
    if qw > 0.0:  # the ray meets the plane in front of the camera
        qx = A * dx + B * dy
        qy = C * dx + D * dy
        z = 1.0 / qw
        q = (qx * qx + qy * qy) * (z * z) * inv_sig2
    if lp_inv2 > 0.0:
        qs = (dx * dx + dy * dy) * lp_inv2
        if qs < q:
            q = qs
            z = cz
    return q, z


@numba.njit(cache=True, nogil=True, fastmath=False)
def _raster_range(k0, k1, stride, trec, tbox, off, ids, T, ntx, nty, W, H, inv_sig2, lp_inv2, qc, out_rgb,
                  out_w, out_z, out_id):
    """Tasks k0 <= k < k1 of :func:`raster` (task k: tile (k * stride) % ntiles)."""
    ntiles = ntx * nty
    ec = np.exp(-0.5 * qc)
    norm = 1.0 / (1.0 - ec)
    for k in range(k0, k1):
        tile = (k * stride) % ntiles
        ty = tile // ntx
        tx = tile - ty * ntx
        ti0 = ty * T
        tj0 = tx * T
        th = min(T, H - ti0)
        tw = min(T, W - tj0)
        # fragment capacity: the boxes' areas within the tile
        cap = 0
        for n in range(off[tile], off[tile + 1]):
            nj = min(tbox[n, 1], tj0 + tw - 1) - max(tbox[n, 0], tj0) + 1
            ni = min(tbox[n, 3], ti0 + th - 1) - max(tbox[n, 2], ti0) + 1
            cap += nj * ni
        fa = np.empty(cap, np.int32)  # fragments: pixel in tile, pair, q, z
        fn = np.empty(cap, np.int64)
        fq = np.empty(cap)
        fz = np.empty(cap)
        zmin = np.full(th * tw, np.inf)
        thr = np.full(th * tw, np.inf)
        nf = 0
        for n in range(off[tile], off[tile + 1]):  # n: pair index
            A = np.float64(trec[n, 0])
            B = np.float64(trec[n, 1])
            C = np.float64(trec[n, 2])
            D = np.float64(trec[n, 3])
            E = np.float64(trec[n, 4])
            F = np.float64(trec[n, 5])
            ox = np.float64(trec[n, 6])
            oy = np.float64(trec[n, 7])
            cz = np.float64(trec[n, 8])
            e = np.float64(trec[n, 9])
            G = 1.0 / cz
            bj0 = tbox[n, 0]
            bi0 = tbox[n, 2]
            j0 = max(bj0, tj0)
            j1 = min(tbox[n, 1], tj0 + tw - 1)
            i0 = max(bi0, ti0)
            i1 = min(tbox[n, 3], ti0 + th - 1)
            for i in range(i0, i1 + 1):
                dy = (i - bi0) - oy
                row = (i - ti0) * tw - tj0
                for j in range(j0, j1 + 1):
                    dx = (j - bj0) - ox
                    q, z = _q_z(A, B, C, D, E, F, G, cz, dx, dy, inv_sig2, lp_inv2)
                    if q < qc:
                        a = row + j
                        zmin[a] = min(zmin[a], z)
                        thr[a] = min(thr[a], z + e)
                        fa[nf] = a
                        fn[nf] = n
                        fq[nf] = q
                        fz[nf] = z
                        nf += 1
        acc = np.zeros((th * tw, 3))
        ws = np.zeros(th * tw)
        wbest = np.zeros(th * tw)
        best = np.full(th * tw, -1, np.int32)
        for f in range(nf):
            a = fa[f]
            if fz[f] <= thr[a]:
                n = fn[f]
                w = (np.exp(-0.5 * fq[f]) - ec) * norm
                ws[a] += w
                acc[a, 0] += w * trec[n, 10]
                acc[a, 1] += w * trec[n, 11]
                acc[a, 2] += w * trec[n, 12]
                # pairs come in ascending splat id within the tile: a tie keeps the first
                if w > wbest[a]:
                    wbest[a] = w
                    best[a] = ids[n]
        for a in range(th):
            for b in range(tw):
                idx = a * tw + b
                wab = ws[idx]
                out_w[ti0 + a, tj0 + b] = wab
                out_z[ti0 + a, tj0 + b] = zmin[idx]
                out_id[ti0 + a, tj0 + b] = best[idx] if wab > 0.0 else -1
                for c in range(3):
                    out_rgb[ti0 + a, tj0 + b, c] = acc[idx, c] / wab if wab > 0.0 else 0.0


def _tile_stride(ntiles):
    """The first of a few primes coprime to ntiles (1 if none): task k renders tile
    (k * stride) % ntiles."""
    for cand in (40503, 9973, 7919, 613, 97, 7, 3, 2):
        if math.gcd(cand, ntiles) == 1:
            return cand
    return 1


def raster(trec, tbox, off, ids, T, ntx, nty, W, H, inv_sig2, lp_inv2, qc, out_rgb, out_w, out_z, out_id):
    """Two-pass fuzzy-depth splatting, one tile per task.

    trec (P, 16) f4, tbox (P, 4) i4, off (ntiles + 1,), ids (P,) i4: the records, boxes and
    splat ids of the (tile, splat) pairs in tile order, from :func:`bin_tiles`;
    inv_sig2 = 1 / sigma^2; lp_inv2 = 1 / (lowpass sigma)^2 (0: no low-pass); qc the cutoff of
    q. Writes out_rgb (H, W, 3) f4 = sum w c / sum w (0 where uncovered), out_w (H, W) f4 =
    sum w, out_z (H, W) f4 front camera-z (inf where uncovered), out_id (H, W) i4 the splat of
    largest weight among those accumulated (the smallest id of a tie; -1 where uncovered): the
    G-buffer of deferred per-pixel look-ups.

    Pass 1 evaluates every (splat, pixel) of the tile once, keeps the fragments inside the
    support (pixel, q, z, splat) and the per-pixel front depth and threshold; pass 2 accumulates
    the fragments within the threshold.
    """
    ntiles = ntx * nty
    # each thread takes a contiguous range of tasks k: a multiplicative permutation of the
    # tiles spreads busy (object) and empty (background) tiles over the threads
    run_ranges(_raster_range, 0, ntiles, _tile_stride(ntiles), trec, tbox, off, ids, T, ntx, nty, W, H,
               inv_sig2, lp_inv2, qc, out_rgb, out_w, out_z, out_id)


# --------------------------------------------------------------------------------------------
# raster, NumPy twin


def q_z_ref(rec, n, dx, dy, inv_sig2, lp_inv2):
    """NumPy twin of the per-pixel evaluation: splats n (P,) at offsets dx, dy (P,) f8 from their
    centers -> q, z (P,) f8 (same expressions, same order as the kernel)."""
    r = rec[n].astype(np.float64)
    A, B, C, D, E, F, cz = r[:, 0], r[:, 1], r[:, 2], r[:, 3], r[:, 4], r[:, 5], r[:, 8]
    G = 1.0 / cz
    qw = E * dx + F * dy + G
    front = qw > 0.0
    qx = A * dx + B * dy
    qy = C * dx + D * dy
    z = 1.0 / np.where(front, qw, 1.0)
    q = np.where(front, (qx * qx + qy * qy) * (z * z) * inv_sig2, np.inf)
    z = np.where(front, z, np.inf)
    if lp_inv2 > 0:
        qs = (dx * dx + dy * dy) * lp_inv2
        scr = qs < q
        q = np.where(scr, qs, q)
        z = np.where(scr, cz, z)
    return q, z


def raster_ref(rec, box, W, H, inv_sig2, lp_inv2, qc):
    """NumPy twin of :func:`raster` over all (splat, pixel-in-box) pairs at once (no tiles),
    from the per-splat rec, box of :func:`setup`. Returns (rgb (H, W, 3) f4, weight (H, W) f4,
    depth (H, W) f4, id (H, W) i4)."""
    idx = np.flatnonzero(box[:, 0] <= box[:, 1])
    b = box[idx].astype(np.int64)
    nx = b[:, 1] - b[:, 0] + 1
    ny = b[:, 3] - b[:, 2] + 1
    cnt = nx * ny
    rep = np.repeat(np.arange(idx.size), cnt)
    k = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    dj = k % nx[rep]
    di = k // nx[rep]
    n = idx[rep]
    dx = dj - rec[n, 6].astype(np.float64)
    dy = di - rec[n, 7].astype(np.float64)
    q, z = q_z_ref(rec, n, dx, dy, inv_sig2, lp_inv2)
    pix = (b[rep, 2] + di) * W + (b[rep, 0] + dj)
    inside = q < qc
    zmin = np.full(H * W, np.inf)
    thr = np.full(H * W, np.inf)
    np.minimum.at(zmin, pix[inside], z[inside])
    np.minimum.at(thr, pix[inside], z[inside] + rec[n[inside], 9].astype(np.float64))
    acc = inside & (z <= thr[pix])
    ec = np.exp(-0.5 * qc)
    w = (np.exp(-0.5 * q[acc]) - ec) * (1.0 / (1.0 - ec))
    pa = pix[acc]
    ws = np.bincount(pa, weights=w, minlength=H * W)
    col = rec[n[acc], 10:13].astype(np.float64)
    rgb = np.stack([np.bincount(pa, weights=w * col[:, c], minlength=H * W) for c in range(3)], 1)
    rgb = np.where(ws[:, None] > 0, rgb / np.where(ws > 0, ws, 1.0)[:, None], 0.0)
    # the dominant splat: largest weight, then smallest id
    ids = np.full(H * W, -1, np.int32)
    na = n[acc]
    o = np.lexsort((na, -w, pa))
    first = np.ones(len(o), bool)
    first[1:] = pa[o][1:] != pa[o][:-1]
    sel = o[first & (w[o] > 0)]
    ids[pa[sel]] = na[sel]
    return (rgb.reshape(H, W, 3).astype(np.float32), ws.reshape(H, W).astype(np.float32),
            zmin.reshape(H, W).astype(np.float32), ids.reshape(H, W))


# --------------------------------------------------------------------------------------------
# pinholes

# the 8 directions from a pixel, in row order
_DIRS = np.array([(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)], np.int64)


@numba.njit(cache=True, nogil=True)
def _covered_span_range(i0, i1, w, half, span):
    """Rows i0 <= i < i1: span[i] = (first, last) column with ``w > half`` ((W, -1) if none)."""
    W = w.shape[1]
    for i in range(i0, i1):
        a = W
        b = -1
        for j in range(W):
            if w[i, j] > half:
                if a == W:
                    a = j
                b = j
        span[i, 0] = a
        span[i, 1] = b


@numba.njit(cache=True, nogil=True, fastmath=False)
def _pinholes_range(i0, i1, W, H, full, min_adj, min_enc, reach, dirs, span, w, rgb, z, ids, o_w, o_n):
    """Rows i0 <= i < i1 of :func:`fill_pinholes`: decides from w (the round's input coverage),
    writes o_w and, at unreached pinholes, rgb, z and ids in place."""
    half = 0.5 * full
    for i in range(i0, i1):
        cnt = 0
        # a pinhole has covered pixels within reach: only the columns the covered pixels of the
        # rows within reach span (the background costs nothing)
        ja = W
        jb = -1
        for ii in range(max(0, i - reach), min(H, i + reach + 1)):
            ja = min(ja, span[ii, 0])
            jb = max(jb, span[ii, 1])
        for j in range(max(0, ja - reach), min(W, jb + reach + 1)):
            wp = w[i, j]
            if not wp < full:
                continue
            n_adj = 0
            n_enc = 0
            best = -1.0
            bi = -1
            bj = -1
            c0 = 0.0
            c1 = 0.0
            c2 = 0.0
            fails = 0
            for d in range(8):
                if fails > 8 - min(min_adj, min_enc):
                    break  # neither count can be reached any more
                enclosed = False
                for step in range(1, reach + 1):
                    ii = i + step * dirs[d, 0]
                    jj = j + step * dirs[d, 1]
                    if ii < 0 or ii >= H or jj < 0 or jj >= W:
                        break
                    wn = w[ii, jj]
                    if wn > half:
                        if wn > wp:
                            if step == 1:
                                n_adj += 1
                            n_enc += 1
                            c0 += rgb[ii, jj, 0]
                            c1 += rgb[ii, jj, 1]
                            c2 += rgb[ii, jj, 2]
                            if wn > best:
                                best = wn
                                bi = ii
                                bj = jj
                            enclosed = True
                        break
                if not enclosed:
                    fails += 1
            if n_adj < min_adj and n_enc < min_enc:
                continue
            o_w[i, j] = full
            cnt += 1
            if ids[i, j] < 0:
                ids[i, j] = ids[bi, bj]
                z[i, j] = z[bi, bj]
                rgb[i, j, 0] = c0 / n_enc
                rgb[i, j, 1] = c1 / n_enc
                rgb[i, j, 2] = c2 / n_enc
        o_n[i] = cnt


def fill_pinholes(rgb, w, z, ids, full, min_adj, min_enc, reach, rounds):
    """Close the splatting's coverage pinholes, in place; returns how many pixels it changed.

    rgb (H, W, 3) f4, w (H, W) f4 ``sum w``, z (H, W) f4, ids (H, W) i4: :func:`raster`'s
    outputs; full the ``sum w`` of full coverage. From a pixel below full coverage, each of the
    8 directions (rows, columns, diagonals) is walked up to ``reach`` pixels to the first
    covered one (``sum w > full / 2``; the image's edge ends the walk), which encloses it when
    its coverage exceeds the pixel's: the pixel is a pinhole when at least ``min_adj`` of its
    adjacent pixels enclose it, or ``min_enc`` directions do: it lies in a dip of coverage inside
    the surface (a silhouette's falloff rises only toward the inside), and takes full coverage,
    as the opaque surface has. A pinhole no splat reached (id -1) also takes the id and depth of
    the enclosing pixel of largest weight (the first direction in row order of a tie) and the
    mean colour of the enclosing pixels. Every decision of a round reads the image as the
    previous round left it (Jacobi passes: the result does not depend on the order of pixels);
    up to ``rounds`` rounds, each closing what the previous one's fill encloses (the rim of a
    gap wider than ``reach``)."""
    H, W = w.shape
    total = 0
    for _ in range(rounds):
        # only the coverage is read from a copy: the colour, depth and id are read from
        # enclosing pixels (covered, so some splat reached them) and written to unreached ones
        w0 = w.copy()
        n = np.zeros(H, np.int64)
        span = np.empty((H, 2), np.int64)
        run_ranges(_covered_span_range, 0, H, w0, 0.5 * float(full), span)
        run_ranges(_pinholes_range, 0, H, W, H, float(full), int(min_adj), int(min_enc), int(reach), _DIRS,
                   span, w0, rgb, z, ids, w, n)
        total += int(n.sum())
        if not n.any():
            break
    return total


def fill_pinholes_ref(rgb, w, z, ids, full, min_adj, min_enc, reach, rounds):
    """NumPy twin of :func:`fill_pinholes`."""
    total = 0
    for _ in range(rounds):
        n = _pinholes_round_ref(rgb, w, z, ids, full, min_adj, min_enc, reach)
        total += n
        if not n:
            break
    return total


def _pinholes_round_ref(rgb, w, z, ids, full, min_adj, min_enc, reach):
    """One round of :func:`fill_pinholes_ref`, in place."""
    H, W = w.shape
    R = int(reach)
    wp = np.pad(w.astype(np.float64), R, constant_values=-1.0)  # -1: outside (ends the walk)
    cp = np.pad(rgb.astype(np.float64), ((R, R), (R, R), (0, 0)))
    zp, ip = np.pad(z, R), np.pad(ids, R, constant_values=-1)
    I, J = np.indices((H, W))
    half = 0.5 * full
    n_adj = np.zeros((H, W), np.int64)
    n_enc = np.zeros((H, W), np.int64)
    col = np.zeros((H, W, 3))
    best = np.full((H, W), -1.0)
    bi, bj = np.zeros((H, W), np.int64), np.zeros((H, W), np.int64)
    for di, dj in _DIRS:
        open_ = np.ones((H, W), bool)  # still walking: nothing covered found, inside the image
        for step in range(1, R + 1):
            yy, xx = R + I + step * di, R + J + step * dj
            wn = wp[yy, xx]
            open_ &= wn >= 0.0
            found = open_ & (wn > half)
            hit = found & (wn > w)
            if step == 1:
                n_adj += hit
            n_enc += hit
            col += np.where(hit[..., None], cp[yy, xx], 0.0)
            better = hit & (wn > best)
            best = np.where(better, wn, best)
            bi, bj = np.where(better, yy, bi), np.where(better, xx, bj)
            open_ &= ~found
    hole = (w < full) & ((n_adj >= min_adj) | (n_enc >= min_enc))
    empty = hole & (ids < 0)
    rgb[empty] = (col[empty] / n_enc[empty][:, None]).astype(rgb.dtype)
    z[empty] = zp[bi, bj][empty]
    ids[empty] = ip[bi, bj][empty]
    w[hole] = np.float32(full)
    return int(hole.sum())
