"""Numba kernels of the unstructured-lumigraph stage (DESIGN 10), each with a NumPy twin (``_ref``).

- ``camera_select``: per query, the k best acquisition cameras by angular penalty among those
  that see the point and in whose image it projects (fallback: in-image only), their blending
  weights and the point's projection in each.
- ``light_select``: per query (and per selected camera where light sets differ per view), the k
  best acquisition lights by angular penalty and their blending weights.

Both share the ULR weighting of :func:`blend_weights`: with the k + 1 smallest penalties sorted,
the threshold ``thr`` is the (k+1)-th (fewer candidates: ``THR_MARGIN`` times the largest), and
``w_i ~ (1 - pen_i / thr) / pen_i`` for the k best, normalized to sum 1. The ``1 - pen / thr``
factor goes to zero as a camera reaches the threshold, so weights stay continuous while the set
changes; the ``1 / pen`` factor (Buehler et al.'s epipole consistency) makes a query exactly on
a camera's ray (pen = 0) take weight 1 on that camera.

Brute force over all cameras per query (a direction structure can replace pass 1 later):
pass 1 computes a float32 ranking key for every camera in one SIMD loop, +inf where the
visibility bit is clear (the packed row is expanded with a byte table): ``-cos |cos|`` of the
angle to the camera (monotone in the angle; no sqrt, no trig), or with the resolution term the
penalty itself with a polynomial acos. Pass 2 takes the minimum key of interleaved chunks of 8
cameras, bounds the search by the (k+1)-th smallest chunk minimum (at least k + 1 cameras lie
below it) and keeps the k + 1 smallest (key, index) pairs by insertion; only those are projected
(a camera outside its image or inside the margin is dropped and the search redone). The k + 1
are then re-sorted by their exact float64 penalties (atan2, accurate near 0), which give the
weights; float32 ranking can only swap cameras whose angles differ by less than its rounding.
Lights: the same over each light set (L is small: one key loop and a scan, float64).

The twins compute the same keys densely over (N, V) (the same float32 operations, so the same
bits) and select with stable argsorts: ties keep the lower index, as the kernels' (key, index)
comparisons do.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numba import prange

# Penalties (rad) are floored at this value in the 1 / pen factor; a threshold at or below it
# means every selected penalty is ~0 (coincident cameras): uniform weights.
PEN_EPS = 1e-12
# With fewer than k + 1 candidates the threshold is this factor times the largest penalty, so
# the worst candidate keeps a small positive weight.
THR_MARGIN = 1.1
# queries per parallel task (the per-task scratch buffers are allocated once per block)
_BLOCK = 256


# --------------------------------------------------------------------------------------------
# Weights from sorted penalties
# --------------------------------------------------------------------------------------------


@numba.njit(cache=True, error_model="numpy")
def blend_weights(pen, m, k, out):
    """ULR weights of the k best of ``m`` candidates.

    pen (>= min(m, k+1),) f8 penalties of the selected candidates in rank order (the (k+1)-th,
    if m > k, is the threshold); out (k,) f8 receives the weights of the first min(m, k), which
    are >= 0 and sum to 1 (entries beyond are set to 0).
    """
    for i in range(k):
        out[i] = 0.0
    if m <= 0:
        return
    nsel = min(m, k)
    if m > k:
        thr = pen[k]
    else:
        thr = pen[0]
        for i in range(1, m):
            if pen[i] > thr:
                thr = pen[i]
        thr *= THR_MARGIN
    s = 0.0
    if thr > PEN_EPS:
        for i in range(nsel):
            r = 1.0 - pen[i] / thr
            if r < 0.0:
                r = 0.0
            wi = r / max(pen[i], PEN_EPS)
            out[i] = wi
            s += wi
    if s > 0.0:
        for i in range(nsel):
            out[i] /= s
    else:  # all selected penalties equal the threshold or are ~0: uniform
        for i in range(nsel):
            out[i] = 1.0 / nsel


def blend_weights_ref(pen, m, k):
    """NumPy twin of :func:`blend_weights` over a batch.

    pen (N, >= k+1) f8 penalties in rank order (entries at rank >= m[n] are ignored), m (N,)
    number of candidates. Returns (N, k) f8 weights.
    """
    pen = np.asarray(pen, np.float64)
    N = pen.shape[0]
    m = np.asarray(m, np.int64)
    rank = np.arange(pen.shape[1])[None, :]
    live = rank < m[:, None]
    pmax = np.where(live, pen, -np.inf).max(axis=1, initial=-np.inf)
    full = m > k
    thr = np.where(full, pen[:, k] if pen.shape[1] > k else 0.0, THR_MARGIN * pmax)
    p = pen[:, :k]
    sel = rank[:, :k] < np.minimum(m, k)[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.clip(1.0 - p / thr[:, None], 0.0, None)
        wt = np.where(sel & (thr[:, None] > PEN_EPS), r / np.maximum(p, PEN_EPS), 0.0)
    s = wt.sum(axis=1)
    nsel = np.maximum(np.minimum(m, k), 1)
    uniform = np.where(sel, 1.0 / nsel[:, None], 0.0)
    w = np.where((s > 0)[:, None], wt / np.where(s > 0, s, 1.0)[:, None], uniform)
    w[m <= 0] = 0.0
    return w.reshape(N, k)


# --------------------------------------------------------------------------------------------
# Cameras
# --------------------------------------------------------------------------------------------


# Ranking keys are float32 (8 SIMD lanes); padding and invisible cameras get +inf. Entries with
# a key above KEY_MAX (i.e. +inf) never enter a selection.
KEY_MAX = np.float32(np.finfo(np.float32).max)

# _EXPAND64[b]: the 8 bits of byte b as 8 bytes of 0/1, in camera order (c & 7), read as one
# native uint64 so a packed visibility row expands with one store per byte.
_EXPAND64 = np.ascontiguousarray(
    np.unpackbits(np.arange(256, dtype=np.uint8)[:, None], axis=1, bitorder="little")
).view(np.uint64).ravel()

# Abramowitz & Stegun 4.4.46: acos(x) = sqrt(1 - x) * sum_i a_i x^i on [0, 1], |error| <= 2e-8
_ACOS = np.array([1.5707963050, -0.2145988016, 0.0889789874, -0.0501743046, 0.0308918810,
                  -0.0170881256, 0.0066700901, -0.0012624911], np.float32)


@numba.njit(cache=True, error_model="numpy")
def _acos32(x, a):
    """acos of float32 x in [-1, 1] (clamped) by the A&S polynomial a (8,) f4; branch-free so
    a loop over cameras vectorizes (the f32 rounding of x dominates the error)."""
    ax = min(abs(x), np.float32(1.0))
    r = ((((((a[7] * ax + a[6]) * ax + a[5]) * ax + a[4]) * ax + a[3]) * ax + a[2]) * ax
         + a[1]) * ax + a[0]
    r = math.sqrt(np.float32(1.0) - ax) * r
    return r if x >= np.float32(0.0) else np.float32(math.pi) - r


@numba.njit(cache=True, error_model="numpy")
def _camera_keys(C32, p, v, eye, res_w, visrow, use_vis, mask, key):
    """Pass 1, float32: the ranking key of every camera into key (8 B,), +inf where the vis bit
    is clear (use_vis). Angle only (res_w = 0): ``-cos |cos| |v|^2`` of the angle between v and
    C_c - p (monotone in the angle; no sqrt, no trig). With the resolution term: the penalty
    ``acos32(cos) + res_w max(0, |C_c - p| - eye)`` with v normalized first."""
    V = C32.shape[1]
    px = np.float32(p[0])
    py = np.float32(p[1])
    pz = np.float32(p[2])
    if use_vis:
        m64 = mask.view(np.uint64)
        for b in range(visrow.shape[0]):
            m64[b] = _EXPAND64[visrow[b]]
    else:
        for c in range(V):
            mask[c] = 1
    if res_w > 0.0:
        inv = 1.0 / math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
        vx = np.float32(v[0] * inv)
        vy = np.float32(v[1] * inv)
        vz = np.float32(v[2] * inv)
        rw = np.float32(res_w)
        e = np.float32(eye)
        for c in range(V):
            dx = C32[0, c] - px
            dy = C32[1, c] - py
            dz = C32[2, c] - pz
            dist = math.sqrt(dx * dx + dy * dy + dz * dz)
            ang = _acos32((vx * dx + vy * dy + vz * dz) / dist, _ACOS)
            kc = ang + rw * max(np.float32(0.0), dist - e)
            key[c] = kc if mask[c] != 0 else np.float32(np.inf)
    else:
        vx = np.float32(v[0])
        vy = np.float32(v[1])
        vz = np.float32(v[2])
        for c in range(V):
            dx = C32[0, c] - px
            dy = C32[1, c] - py
            dz = C32[2, c] - pz
            dot = vx * dx + vy * dy + vz * dz
            kc = -(dot * abs(dot)) / (dx * dx + dy * dy + dz * dz)
            key[c] = kc if mask[c] != 0 else np.float32(np.inf)


@numba.njit(cache=True, error_model="numpy")
def _chunk_min(key, cm):
    """cm[j] = min over q < 8 of key[q * S + j], S = len(cm) (key (8 S,)). Interleaved chunks:
    the min is vertical, so it vectorizes without reassociation."""
    S = cm.shape[0]
    for j in range(S):
        cm[j] = key[j]
    for q in range(1, 8):
        o = q * S
        for j in range(S):
            a = key[o + j]
            cm[j] = a if a < cm[j] else cm[j]


@numba.njit(cache=True, error_model="numpy")
def _kth_smallest(a, kk, buf):
    """The kk-th smallest value of a (+inf when a has fewer); buf (>= kk,) scratch."""
    m = 0
    worst = np.float32(np.inf)
    for j in range(a.shape[0]):
        x = a[j]
        if not x < worst:
            continue
        i = m if m < kk else kk - 1
        while i > 0 and buf[i - 1] > x:
            buf[i] = buf[i - 1]
            i -= 1
        buf[i] = x
        if m < kk:
            m += 1
        if m == kk:
            worst = buf[kk - 1]
    return worst


@numba.njit(cache=True, error_model="numpy")
def _top_keys(key, cm, hi, sk, sc):
    """Pass 2: the (up to len(sk)) cameras of smallest (key, index) with key <= hi, in that
    order, into sk (keys) and sc (cameras). Chunks whose minimum cannot enter are skipped.
    Returns how many were found."""
    S = cm.shape[0]
    kk = sk.shape[0]
    m = 0
    worst = hi
    wid = 8 * S  # index of the worst entry; while not full, keys equal to hi enter
    for j in range(S):
        if not cm[j] <= worst:
            continue
        for q in range(8):
            c = q * S + j
            kc = key[c]
            if not (kc < worst or (kc == worst and c < wid)):
                continue
            i = m if m < kk else kk - 1
            while i > 0 and (sk[i - 1] > kc or (sk[i - 1] == kc and sc[i - 1] > c)):
                sk[i] = sk[i - 1]
                sc[i] = sc[i - 1]
                i -= 1
            sk[i] = kc
            sc[i] = c
            if m < kk:
                m += 1
            if m == kk:
                worst = sk[kk - 1]
                wid = sc[kk - 1]
    return m


@numba.njit(cache=True, error_model="numpy")
def _project(P, c, px, py, pz, width, height, margin):
    """(ok, x, y): projection of p in camera c, ok when in front and inside the image with the
    margin."""
    z = P[c, 2, 0] * px + P[c, 2, 1] * py + P[c, 2, 2] * pz + P[c, 2, 3]
    if not z > 0.0:
        return False, 0.0, 0.0
    x = (P[c, 0, 0] * px + P[c, 0, 1] * py + P[c, 0, 2] * pz + P[c, 0, 3]) / z
    y = (P[c, 1, 0] * px + P[c, 1, 1] * py + P[c, 1, 2] * pz + P[c, 1, 3]) / z
    ok = x >= margin and x <= width - margin and y >= margin and y <= height - margin
    return ok, x, y


@numba.njit(cache=True, error_model="numpy")
def _select_valid(key, cm, kbuf, P, p, width, height, margin, sk, sc, sx, sy):
    """The (up to len(sk)) cameras of smallest (key, index) whose projection is valid, with
    their projections. First among keys <= the (k+1)-th smallest chunk minimum (at least k + 1
    cameras lie there); a selected camera that fails the projection test gets key +inf and the
    selection is redone over all keys (cm stays a valid lower bound). Returns the count."""
    kk = sk.shape[0]
    hi = _kth_smallest(cm, kk, kbuf)
    if hi > KEY_MAX:
        hi = KEY_MAX
    px, py, pz = p[0], p[1], p[2]
    while True:
        m = _top_keys(key, cm, hi, sk, sc)
        bad = False
        for i in range(m):
            ok, x, y = _project(P, sc[i], px, py, pz, width, height, margin)
            if ok:
                sx[i] = x
                sy[i] = y
            else:
                key[sc[i]] = np.float32(np.inf)
                bad = True
        if not bad:
            return m
        hi = KEY_MAX


@numba.njit(cache=True, error_model="numpy")
def _angle(vx, vy, vz, dx, dy, dz):
    """Angle (rad) between v and d (neither needs to be unit): atan2(|v x d|, v . d)."""
    cx = vy * dz - vz * dy
    cy = vz * dx - vx * dz
    cz = vx * dy - vy * dx
    return math.atan2(math.sqrt(cx * cx + cy * cy + cz * cz), vx * dx + vy * dy + vz * dz)


@numba.njit(cache=True, parallel=True, error_model="numpy")
def camera_select(p, v, C, P, width, height, margin, vis, k, eye, res_w):
    """The k best cameras per query, their ULR weights and the query's projections.

    p (N, 3) f8 query points, v (N, 3) f8 desired view directions (nonzero; need not be unit),
    acquisition frame; C (3, V) f8 camera centers (rows x, y, z); P (V, 3, 4) f8 projection
    matrices ``K [R | t]``; width, height the image size; margin (px): valid when z > 0 and
    ``margin <= x <= width - margin`` (same for y); vis (N, ceil(V/8)) u1 packed visibility
    bits; eye (N,) f8 distances |eye - p*| and res_w >= 0 the weight of the resolution term
    ``max(0, |C - p| - eye)`` (res_w = 0: angle only).

    Candidates are ranked by float32 keys (see :func:`_camera_keys`); the k + 1 selected are
    re-sorted by their exact float64 penalties, which give the weights.
    Returns cam (N, k) i4 (-1 padding), w (N, k) f4 (sum 1 over valid entries), xy (N, k, 2) f4
    (0 at padding), fallback (N,) bool (no visible valid camera: valid cameras were ranked
    without the visibility test).
    """
    N = p.shape[0]
    V = C.shape[1]
    B = vis.shape[1]
    kk = k + 1
    C32 = C.astype(np.float32)
    cam = np.full((N, k), -1, np.int32)
    w = np.zeros((N, k), np.float32)
    xy = np.zeros((N, k, 2), np.float32)
    fb = np.zeros(N, np.bool_)
    use_res = res_w > 0.0
    nblk = (N + _BLOCK - 1) // _BLOCK
    for b in prange(nblk):
        key = np.full(8 * B, np.inf, np.float32)  # padding stays +inf
        mask = np.zeros(8 * B, np.uint8)
        cm = np.empty(B, np.float32)
        kbuf = np.empty(kk, np.float32)
        sk = np.empty(kk, np.float32)
        sc = np.empty(kk, np.int64)
        sx = np.empty(kk)
        sy = np.empty(kk)
        pen = np.empty(kk)
        wb = np.empty(k)
        for n in range(b * _BLOCK, min(N, (b + 1) * _BLOCK)):
            _camera_keys(C32, p[n], v[n], eye[n], res_w, vis[n], True, mask, key)
            _chunk_min(key, cm)
            m = _select_valid(key, cm, kbuf, P, p[n], width, height, margin, sk, sc, sx, sy)
            if m == 0:  # view extrapolation: rank without the visibility test
                fb[n] = True
                _camera_keys(C32, p[n], v[n], eye[n], res_w, vis[n], False, mask, key)
                _chunk_min(key, cm)
                m = _select_valid(key, cm, kbuf, P, p[n], width, height, margin, sk, sc, sx, sy)
            # exact penalties of the selected few, then re-sort by them (stable)
            px, py, pz = p[n, 0], p[n, 1], p[n, 2]
            vx, vy, vz = v[n, 0], v[n, 1], v[n, 2]
            for i in range(m):
                c = sc[i]
                dx = C[0, c] - px
                dy = C[1, c] - py
                dz = C[2, c] - pz
                pi = _angle(vx, vy, vz, dx, dy, dz)
                if use_res:
                    pi += res_w * max(0.0, math.sqrt(dx * dx + dy * dy + dz * dz) - eye[n])
                ci, xi, yi = sc[i], sx[i], sy[i]
                j = i
                while j > 0 and pen[j - 1] > pi:
                    pen[j] = pen[j - 1]
                    sc[j] = sc[j - 1]
                    sx[j] = sx[j - 1]
                    sy[j] = sy[j - 1]
                    j -= 1
                pen[j] = pi
                sc[j] = ci
                sx[j] = xi
                sy[j] = yi
            blend_weights(pen, m, k, wb)
            for i in range(min(m, k)):
                cam[n, i] = sc[i]
                w[n, i] = wb[i]
                xy[n, i, 0] = sx[i]
                xy[n, i, 1] = sy[i]
    return cam, w, xy, fb


def _angle_ref(v, d):
    """Angles (...) between v and d (..., 3), broadcast: atan2(|v x d|, v . d)."""
    cx = v[..., 1] * d[..., 2] - v[..., 2] * d[..., 1]
    cy = v[..., 2] * d[..., 0] - v[..., 0] * d[..., 2]
    cz = v[..., 0] * d[..., 1] - v[..., 1] * d[..., 0]
    dot = v[..., 0] * d[..., 0] + v[..., 1] * d[..., 1] + v[..., 2] * d[..., 2]
    return np.arctan2(np.sqrt(cx * cx + cy * cy + cz * cz), dot)


def _acos32_ref(x):
    a = _ACOS
    ax = np.minimum(np.abs(x), np.float32(1.0))
    r = ((((((a[7] * ax + a[6]) * ax + a[5]) * ax + a[4]) * ax + a[3]) * ax + a[2]) * ax
         + a[1]) * ax + a[0]
    r = np.sqrt(np.float32(1.0) - ax) * r
    return np.where(x >= 0, r, np.float32(np.pi) - r)


def _camera_keys_ref(C, p, v, eye, res_w):
    """(N, V) f4 ranking keys of :func:`_camera_keys` (without the visibility mask)."""
    C32 = C.astype(np.float32)
    p32 = p.astype(np.float32)
    d = [C32[i][None, :] - p32[:, i : i + 1] for i in range(3)]
    if res_w > 0:
        inv = 1.0 / np.sqrt(v[:, 0] * v[:, 0] + v[:, 1] * v[:, 1] + v[:, 2] * v[:, 2])
        vn = (v * inv[:, None]).astype(np.float32)
        dist = np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
        cos = (vn[:, 0:1] * d[0] + vn[:, 1:2] * d[1] + vn[:, 2:3] * d[2]) / dist
        e32 = eye.astype(np.float32)[:, None]
        res = np.float32(res_w) * np.maximum(np.float32(0.0), dist - e32)
        return _acos32_ref(cos) + res
    v32 = v.astype(np.float32)
    dot = v32[:, 0:1] * d[0] + v32[:, 1:2] * d[1] + v32[:, 2:3] * d[2]
    return -(dot * np.abs(dot)) / (d[0] * d[0] + d[1] * d[1] + d[2] * d[2])


def camera_select_ref(p, v, C, P, width, height, margin, vis, k, eye, res_w):
    """NumPy twin of :func:`camera_select` (same arguments and results), dense over (N, V):
    keys, validity, a stable argsort, then a stable re-sort of the k + 1 by exact penalty."""
    p = np.asarray(p, np.float64)
    v = np.asarray(v, np.float64)
    N, V = p.shape[0], C.shape[1]
    kk = k + 1
    key = _camera_keys_ref(C, p, v, eye, res_w)
    X, Y, Z = p[:, 0:1], p[:, 1:2], p[:, 2:3]

    def row(r):
        return P[None, :, r, 0] * X + P[None, :, r, 1] * Y + P[None, :, r, 2] * Z + P[None, :, r, 3]

    z = row(2)
    with np.errstate(divide="ignore", invalid="ignore"):
        x = row(0) / z
        y = row(1) / z
    inimg = (z > 0) & (x >= margin) & (x <= width - margin) & (y >= margin) & (y <= height - margin)
    bits = np.unpackbits(np.asarray(vis, np.uint8), axis=1, count=V, bitorder="little").astype(bool)
    valid = bits & inimg
    fb = ~valid.any(axis=1)
    valid[fb] = inimg[fb]
    kv = np.where(valid, key, np.inf)
    order = np.argsort(kv, axis=1, kind="stable")[:, :kk]
    if order.shape[1] < kk:
        order = np.concatenate([order, np.zeros((N, kk - order.shape[1]), order.dtype)], axis=1)
    m = np.minimum(valid.sum(axis=1), kk)
    rows = np.arange(N)[:, None]
    live = np.arange(kk)[None, :] < m[:, None]
    d = C.T[order] - p[:, None, :]  # (N, kk, 3)
    pen = _angle_ref(v[:, None, :], d)
    if res_w > 0:
        dist = np.sqrt(d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2])
        pen = pen + res_w * np.maximum(0.0, dist - eye[:, None])
    resort = np.argsort(np.where(live, pen, np.inf), axis=1, kind="stable")
    order = order[rows, resort]
    pen = pen[rows, resort]
    wgt = blend_weights_ref(pen, m, k)
    sel = live[:, :k]
    cam = np.where(sel, order[:, :k], -1).astype(np.int32)
    xy = np.stack([x[rows, order[:, :k]], y[rows, order[:, :k]]], axis=-1)
    xy = np.where(sel[..., None], xy, 0.0).astype(np.float32)
    return cam, wgt.astype(np.float32), xy, fb


# --------------------------------------------------------------------------------------------
# Lights
# --------------------------------------------------------------------------------------------


@numba.njit(cache=True, parallel=True, error_model="numpy")
def light_select(l, D, sets, k):
    """The k best lights per (query, light set) and their ULR weights.

    l (N, 3) f8 light directions toward the light (nonzero; need not be unit), acquisition frame;
    D (S, 3, L) f8 unit light directions of each light set, components along axis 1 (contiguous
    rows for SIMD); sets (N, kc) i4 the light set of each slot (a selected camera's view), -1
    for none. Returns light (N, kc, k) i4 (-1 padding), w (N, kc, k) f4 (sum 1 over valid
    entries).
    """
    N, kc = sets.shape
    L = D.shape[2]
    kk = k + 1
    light = np.full((N, kc, k), -1, np.int32)
    w = np.zeros((N, kc, k), np.float32)
    nblk = (N + _BLOCK - 1) // _BLOCK
    for b in prange(nblk):
        key = np.empty(L)
        sk = np.empty(kk)
        sc = np.empty(kk, np.int64)
        pen = np.empty(kk)
        wb = np.empty(k)
        for n in range(b * _BLOCK, min(N, (b + 1) * _BLOCK)):
            lx, ly, lz = l[n, 0], l[n, 1], l[n, 2]
            for i in range(kc):
                s = sets[n, i]
                if s < 0:
                    continue
                # unit d: -l.d ranks by angle (smaller is better)
                for j in range(L):
                    key[j] = -(lx * D[s, 0, j] + ly * D[s, 1, j] + lz * D[s, 2, j])
                m = 0
                worst = np.inf
                for j in range(L):
                    kj = key[j]
                    if not kj < worst:  # index order + strict test: ties keep the lower index
                        continue
                    q = m if m < kk else kk - 1
                    while q > 0 and sk[q - 1] > kj:
                        sk[q] = sk[q - 1]
                        sc[q] = sc[q - 1]
                        q -= 1
                    sk[q] = kj
                    sc[q] = j
                    if m < kk:
                        m += 1
                    if m == kk:
                        worst = sk[kk - 1]
                for q in range(m):
                    j = sc[q]
                    pen[q] = _angle(lx, ly, lz, D[s, 0, j], D[s, 1, j], D[s, 2, j])
                blend_weights(pen, m, k, wb)
                for q in range(min(m, k)):
                    light[n, i, q] = sc[q]
                    w[n, i, q] = wb[q]
    return light, w


def _take_ranked(key, kk):
    """Stable ranking by key of each row: (N, kk) column ids (padded with 0) and counts."""
    N, L = key.shape
    order = np.argsort(key, axis=1, kind="stable")[:, :kk]
    if order.shape[1] < kk:
        order = np.concatenate([order, np.zeros((N, kk - order.shape[1]), order.dtype)], axis=1)
    return order, np.full(N, min(L, kk))


def light_select_ref(l, D, sets, k):
    """NumPy twin of :func:`light_select` (same arguments and results), dense over (N, kc, L)."""
    l = np.asarray(l, np.float64)
    N, kc = sets.shape
    L = D.shape[2]
    kk = k + 1
    ok = sets >= 0
    Ds = np.swapaxes(D, 1, 2)[np.where(ok, sets, 0)]  # (N, kc, L, 3)
    lb = l[:, None, None, :]
    key = -(lb[..., 0] * Ds[..., 0] + lb[..., 1] * Ds[..., 1] + lb[..., 2] * Ds[..., 2])
    key = key.reshape(N * kc, L)
    order, m = _take_ranked(key, kk)
    dsel = Ds.reshape(N * kc, L, 3)[np.arange(N * kc)[:, None], order]
    pen = _angle_ref(np.repeat(l, kc, axis=0)[:, None, :], dsel)
    wgt = blend_weights_ref(pen, m, k)
    live = (np.arange(k)[None, :] < np.minimum(m, k)[:, None]) & ok.reshape(-1, 1)
    light = np.where(live, order[:, :k], -1).astype(np.int32).reshape(N, kc, k)
    wgt = np.where(live, wgt, 0.0).astype(np.float32).reshape(N, kc, k)
    return light, wgt
