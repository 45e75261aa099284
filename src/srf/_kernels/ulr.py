"""Numba kernels of the unstructured-lumigraph stage (design §10), each with a NumPy twin (``_ref``).

- ``camera_select``: per query, the k best acquisition cameras by angular penalty among those
  that see the point and in whose image it projects (fallback: in-image only), their blending
  weights and the point's projection in each.
- ``light_select``: per query (and per selected camera where light sets differ per view), the k
  best acquisition lights by angular penalty and their blending weights.
- ``camera_select_fast``, ``light_select_fast``: the same results bit for bit, with candidates
  from a direction index (a cube map of directions; see "Direction index" below) instead of all
  cameras and lights; queries the index cannot decide go to the brute force.

All light kernels (these two and ``srf._kernels.frame.light_dense``) select with one routine,
:func:`_rank_lights` (the k + 1 smallest (key, index) among a list of candidates, in any order),
and finish with one, :func:`_weigh_lights` (exact penalties and :func:`blend_weights`); in
the selection they differ only in the candidates they pass (all lights, or a direction-index
cell's list).

Both share the ULR weighting of :func:`blend_weights`: with the k + 1 smallest penalties sorted,
the threshold ``thr`` is the (k+1)-th (fewer candidates: ``THR_MARGIN`` times the largest), and
``w_i ~ (1 - pen_i / thr) / pen_i`` for the k best, normalized to sum 1. The ``1 - pen / thr``
factor goes to zero as a camera reaches the threshold, so weights stay continuous while the set
changes; the ``1 / pen`` factor (Buehler et al.'s epipole consistency) makes a query exactly on
a camera's ray (pen = 0) take weight 1 on that camera.

Brute force over all cameras per query: pass 1 computes a float32 ranking key for every camera
in one SIMD loop, +inf where the visibility bit is clear (the packed row is expanded with a
byte table): ``-cos |cos|`` of the angle to the camera (monotone in the angle; no sqrt, no
trig), or with the resolution term the penalty itself with a polynomial acos. Pass 2 takes
the minimum key of interleaved chunks of 8 cameras, bounds the search by the (k+1)-th smallest
chunk minimum (at least k + 1 cameras lie below it) and keeps the k + 1 smallest (key, index)
pairs by insertion; only those are projected (a camera outside its image or inside the margin
is dropped and the search redone). The k + 1
are then re-sorted by their exact float64 penalties (atan2, accurate near 0), which give the
weights; float32 ranking can only swap cameras whose angles differ by less than its rounding.
Lights (L is small): per light set, float64 keys ``-l . d_j`` of the candidates in one loop and
the k + 1 smallest (key, index) by insertion, then exact atan2 penalties in rank order.

The twins compute the same keys densely over (N, V) (the same float32 operations, so the same
bits) and select with stable argsorts: ties keep the lower index, as the kernels' (key, index)
comparisons do. The fast kernels' twins restrict the same dense ranking to the candidates their
index provides and decide, as the kernels do, where the index's bounds settle a query.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from srf._kernels.pool import borrow, keep, run_ranges

# Penalties (rad) are floored at this value in the 1 / pen factor; a threshold at or below it
# means every selected penalty is ~0 (coincident cameras): uniform weights.
PEN_EPS = 1e-12
# With fewer than k + 1 candidates the threshold is this factor times the largest penalty, so
# the worst candidate keeps a small positive weight.
THR_MARGIN = 1.1
# queries per parallel task (the per-task scratch buffers are allocated once per block)
_BLOCK = 256


def _n_blocks(n):
    """Blocks of _BLOCK items that cover n."""
    return (int(n) + _BLOCK - 1) // _BLOCK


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


def blend_weights_ref(pen, m, k, epipole=True):
    """NumPy twin of :func:`blend_weights` over a batch, and the ULR weights of NumPy callers.

    pen (N, Q) f8 penalties in rank order (entries at rank >= m[n] are ignored), m (N,) <= Q
    number of candidates. epipole: the ``1 / pen`` factor (the kernels' formula); False drops
    it, ``w_i ~ 1 - pen_i / thr`` (the projection of srf.render.envmap). Returns (N, k) f8
    weights.
    """
    pen = np.asarray(pen, np.float64)
    N = pen.shape[0]
    m = np.asarray(m, np.int64)
    if pen.shape[1] < k + 1:  # pad: ranks >= m are ignored
        pen = np.concatenate([pen, np.zeros((N, k + 1 - pen.shape[1]))], axis=1)
    rank = np.arange(pen.shape[1])[None, :]
    live = rank < m[:, None]
    pmax = np.where(live, pen, -np.inf).max(axis=1, initial=-np.inf)
    full = m > k
    thr = np.where(full, pen[:, k], THR_MARGIN * pmax)
    p = pen[:, :k]
    sel = rank[:, :k] < np.minimum(m, k)[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.clip(1.0 - p / thr[:, None], 0.0, None)
        wt = np.where(sel & (thr[:, None] > PEN_EPS), r / np.maximum(p, PEN_EPS) if epipole else r,
                      0.0)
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
def _rank_insert_by_id(sk, sc, m, kk, kc, c):
    """Insert key kc of camera c into the top-kk lists (sk, sc) that hold m entries, ordered by
    (key, camera index); returns the new count."""
    i = m if m < kk else kk - 1
    while i > 0 and (sk[i - 1] > kc or (sk[i - 1] == kc and sc[i - 1] > c)):
        sk[i] = sk[i - 1]
        sc[i] = sc[i - 1]
        i -= 1
    sk[i] = kc
    sc[i] = c
    return m + 1 if m < kk else m


@numba.njit(cache=True, error_model="numpy", inline="always")
def _offer_by_id(sk, sc, m, kk, worst, wid, kc, c):
    """Offer key kc of id c to the top-kk lists (sk, sc) holding m entries whose worst entry
    is (worst, wid): it enters when (kc, c) ranks before it. Returns (m, worst, wid)."""
    if not (kc < worst or (kc == worst and c < wid)):
        return m, worst, wid
    m = _rank_insert_by_id(sk, sc, m, kk, kc, c)
    if m == kk:
        worst = sk[kk - 1]
        wid = sc[kk - 1]
    return m, worst, wid


@numba.njit(cache=True, error_model="numpy")
def _top_keys(key, cm, hi, sk, sc):
    """Pass 2: the (up to len(sk)) cameras of smallest (key, index) with key <= hi, in that
    order, into sk (keys) and sc (cameras). Chunks whose minimum cannot enter are skipped.
    Returns how many were found."""
    S = cm.shape[0]
    kk = sk.shape[0]
    m = np.int64(0)  # not the literal 0: one compiled _rank_insert_by_id for the loop's m
    worst = hi
    wid = 8 * S  # index of the worst entry; while not full, keys equal to hi enter
    for j in range(S):
        if not cm[j] <= worst:
            continue
        for q in range(8):
            c = q * S + j
            m, worst, wid = _offer_by_id(sk, sc, m, kk, worst, wid, key[c], c)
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


#: atan(x) = x f(x^2) for |x| <= tan(pi / 8): f's coefficients, constant term first (a
#: least-squares Chebyshev fit of atan(x) / x in x^2, degree 9, converted to powers). With the
#: reduction of :func:`_atan2_pos` the angle is within 1e-15 rad of atan2 everywhere (tested),
#: at a tenth of libm's cost: the penalties of every ULR selection.
ATAN_COEF = (0.9999999999999984, -0.3333333333322409, 0.1999999997891548,
             -0.14285712696000594, 0.11111049941633049, -0.09089549054383926,
             0.07673731024199579, -0.06507146060587528, 0.050284827816462124, -0.02536598705810831)
_A0, _A1, _A2, _A3, _A4, _A5, _A6, _A7, _A8, _A9 = ATAN_COEF  # Horner, unrolled
_TAN_PI8 = math.tan(math.pi / 8)


@numba.njit(cache=True, error_model="numpy", inline="always")
def _atan2_pos(s, c):
    """atan2(s, c) for s >= 0, in [0, pi]: the ratio of the smaller of s, |c| to the larger
    (or, above tan(pi/8), (min - max) / (min + max): atan of it plus pi/4) through ATAN_COEF,
    then mirrored into its octant; 0 at s = c = 0."""
    a = abs(c)
    mn = min(s, a)
    mx = max(s, a)
    big = mn > _TAN_PI8 * mx
    num = mn - mx if big else mn
    den = mn + mx if big else mx
    x = num / den if den > 0.0 else 0.0
    z = x * x
    # Estrin's scheme: a shorter dependency chain than Horner's (the penalties of one selection
    # are computed back to back)
    z2 = z * z
    z4 = z2 * z2
    p = (((_A0 + _A1 * z) + (_A2 + _A3 * z) * z2) + ((_A4 + _A5 * z) + (_A6 + _A7 * z) * z2) * z4
         + (_A8 + _A9 * z) * (z4 * z4))
    r = x * p + (0.25 * math.pi if big else 0.0)
    if s > a:
        r = 0.5 * math.pi - r
    if c < 0.0:
        r = math.pi - r
    return r


def _atan2_pos_ref(s, c):
    """NumPy twin of :func:`_atan2_pos` (the same operations, so the same values), broadcast."""
    s = np.asarray(s, np.float64)
    c = np.asarray(c, np.float64)
    a = np.abs(c)
    mn = np.minimum(s, a)
    mx = np.maximum(s, a)
    big = mn > _TAN_PI8 * mx
    num = np.where(big, mn - mx, mn)
    den = np.where(big, mn + mx, mx)
    with np.errstate(divide="ignore", invalid="ignore"):
        x = np.where(den > 0.0, num / np.where(den > 0.0, den, 1.0), 0.0)
    z = x * x
    z2 = z * z
    z4 = z2 * z2
    p = (((_A0 + _A1 * z) + (_A2 + _A3 * z) * z2) + ((_A4 + _A5 * z) + (_A6 + _A7 * z) * z2) * z4
         + (_A8 + _A9 * z) * (z4 * z4))
    r = x * p + np.where(big, 0.25 * math.pi, 0.0)
    r = np.where(s > a, 0.5 * math.pi - r, r)
    return np.where(c < 0.0, math.pi - r, r)


@numba.njit(cache=True, error_model="numpy")
def _angle(vx, vy, vz, dx, dy, dz):
    """Angle (rad) between v and d (neither needs to be unit): atan2(|v x d|, v . d)
    (:func:`_atan2_pos`: accurate near 0, where the cosine's is not)."""
    cx = vy * dz - vz * dy
    cy = vz * dx - vx * dz
    cz = vx * dy - vy * dx
    return _atan2_pos(math.sqrt(cx * cx + cy * cy + cz * cz), vx * dx + vy * dy + vz * dz)


@numba.njit(cache=True, error_model="numpy")
def _brute_query(C32, P, p, v, eye, res_w, visrow, width, height, margin, mask, key, cm, kbuf,
                 sk, sc, sx, sy):
    """Brute-force selection of one query over all cameras (passes 1 and 2, then the
    view-extrapolation fallback): the (up to len(sk)) valid cameras of smallest (key, index)
    into sk, sc, sx, sy. Returns (count, fallback)."""
    # runtime flags, not literals: one compiled specialization of _camera_keys, not two
    vis_on = key.shape[0] >= 0
    _camera_keys(C32, p, v, eye, res_w, visrow, vis_on, mask, key)
    _chunk_min(key, cm)
    m = _select_valid(key, cm, kbuf, P, p, width, height, margin, sk, sc, sx, sy)
    if m > 0:
        return m, False
    # view extrapolation: rank without the visibility test
    _camera_keys(C32, p, v, eye, res_w, visrow, not vis_on, mask, key)
    _chunk_min(key, cm)
    m = _select_valid(key, cm, kbuf, P, p, width, height, margin, sk, sc, sx, sy)
    return m, True


@numba.njit(cache=True, error_model="numpy")
def _finish_query(C, p, v, eye, res_w, m, sc, sx, sy, pen, wb, k, n, cam, w, xy):
    """Exact float64 penalties of the m selected cameras, a stable re-sort by them, the ULR
    weights, and row n of the outputs."""
    px, py, pz = p[0], p[1], p[2]
    vx, vy, vz = v[0], v[1], v[2]
    for i in range(m):
        c = sc[i]
        dx = C[0, c] - px
        dy = C[1, c] - py
        dz = C[2, c] - pz
        pi = _angle(vx, vy, vz, dx, dy, dz)
        if res_w > 0.0:
            pi += res_w * max(0.0, math.sqrt(dx * dx + dy * dy + dz * dz) - eye)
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


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _camera_select_blocks(b0, b1, p, v, C, C32, P, width, height, margin, vis, k, eye, res_w, cam, w, xy, fb):
    """Blocks b0 <= b < b1 of _BLOCK queries of :func:`camera_select` into its outputs."""
    N = p.shape[0]
    B = vis.shape[1]
    kk = k + 1
    # the arrays and scratch buffers borrowed (srf._kernels.pool.borrow)
    p, v, C, C32, P, vis, eye = borrow(p), borrow(v), borrow(C), borrow(C32), borrow(P), borrow(vis), borrow(eye)
    cam, w, xy, fb = borrow(cam), borrow(w), borrow(xy), borrow(fb)
    for b in range(b0, b1):
        own = (np.full(8 * B, np.inf, np.float32), np.zeros(8 * B, np.uint8), np.empty(B, np.float32),  # padding: +inf
               np.empty(kk, np.float32), np.empty(kk, np.float32), np.empty(kk, np.int64), np.empty(kk),
               np.empty(kk), np.empty(kk), np.empty(k))
        key, mask, cm, kbuf = borrow(own[0]), borrow(own[1]), borrow(own[2]), borrow(own[3])
        sk, sc, sx, sy = borrow(own[4]), borrow(own[5]), borrow(own[6]), borrow(own[7])
        pen, wb = borrow(own[8]), borrow(own[9])
        for n in range(b * _BLOCK, min(N, (b + 1) * _BLOCK)):
            m, fbn = _brute_query(C32, P, p[n], v[n], eye[n], res_w, vis[n], width, height,
                                  margin, mask, key, cm, kbuf, sk, sc, sx, sy)
            fb[n] = fbn
            _finish_query(C, p[n], v[n], eye[n], res_w, m, sc, sx, sy, pen, wb, k, n, cam, w, xy)
        keep(own)


def camera_select(p, v, C, P, width, height, margin, vis, k, eye, res_w):
    """The k best cameras per query, their ULR weights and the query's projections (brute
    force over all cameras: the reference for :func:`camera_select_fast`).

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
    cam = np.full((N, k), -1, np.int32)
    w = np.zeros((N, k), np.float32)
    xy = np.zeros((N, k, 2), np.float32)
    fb = np.zeros(N, np.bool_)
    run_ranges(_camera_select_blocks, 0, _n_blocks(N), p, v, C, np.ascontiguousarray(C, np.float32), P, width, height,
               margin, vis, k, eye, res_w, cam, w, xy, fb)
    return cam, w, xy, fb


def _angle_ref(v, d):
    """Angles (...) between v and d (..., 3), broadcast: atan2(|v x d|, v . d) (as
    :func:`_angle`)."""
    cx = v[..., 1] * d[..., 2] - v[..., 2] * d[..., 1]
    cy = v[..., 2] * d[..., 0] - v[..., 0] * d[..., 2]
    cz = v[..., 0] * d[..., 1] - v[..., 1] * d[..., 0]
    dot = v[..., 0] * d[..., 0] + v[..., 1] * d[..., 1] + v[..., 2] * d[..., 2]
    return _atan2_pos_ref(np.sqrt(cx * cx + cy * cy + cz * cz), dot)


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


def _camera_dense_ref(p, v, C, P, width, height, margin, vis, eye, res_w):
    """(N, V) keys, projections x, y, in-image flags and visibility bits of every camera."""
    V = C.shape[1]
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
    return key, x, y, inimg, bits


def _camera_rank_ref(p, v, C, key, x, y, valid, k, eye, res_w):
    """The k + 1 smallest (key, index) of the valid cameras of each row, re-sorted by exact
    penalty, and their weights: (cam, w, xy) as :func:`camera_select`."""
    N = p.shape[0]
    kk = k + 1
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
    return cam, wgt.astype(np.float32), xy


def camera_select_ref(p, v, C, P, width, height, margin, vis, k, eye, res_w):
    """NumPy twin of :func:`camera_select` (same arguments and results), dense over (N, V):
    keys, validity, a stable argsort, then a stable re-sort of the k + 1 by exact penalty."""
    p = np.asarray(p, np.float64)
    v = np.asarray(v, np.float64)
    key, x, y, inimg, bits = _camera_dense_ref(p, v, C, P, width, height, margin, vis, eye, res_w)
    valid = bits & inimg
    fb = ~valid.any(axis=1)
    valid[fb] = inimg[fb]
    cam, w, xy = _camera_rank_ref(p, v, C, key, x, y, valid, k, eye, res_w)
    return cam, w, xy, fb


# --------------------------------------------------------------------------------------------
# Lights
# --------------------------------------------------------------------------------------------


@numba.njit(cache=True, error_model="numpy", inline="always")
def _rank_lights(lx, ly, lz, D, ids, nc, gather, kk, kb, sk, sc):
    """The light selection of every light kernel: among candidates ids[:nc] of one light set,
    the min(nc, kk) of smallest (key, id), key ``-l . d`` (float64; unit d: ranks by angle),
    in that order, into sk (kk,) f8 (keys) and sc (kk,) i8 (ids). Returns the count.

    l = (lx, ly, lz); candidate r's direction is column ids[r] of D (3, L) f8 (gather) or
    column r (not gather: D holds the candidates' directions as contiguous rows, as
    light_dense's per-cell tables, and the key loop vectorizes). ids (>= nc,) int in any
    order (the result does not depend on it); kb (>= nc,) f8 scratch. A key that is nan or
    +inf never enters.
    """
    if gather:
        for r in range(nc):
            j = ids[r]
            kb[r] = -(lx * D[0, j] + ly * D[1, j] + lz * D[2, j])
    else:
        for r in range(nc):  # contiguous rows: vectorizes
            kb[r] = -(lx * D[0, r] + ly * D[1, r] + lz * D[2, r])
    m = np.int64(0)  # not the literal 0: one compiled _rank_insert_by_id (and blend_weights)
    worst = np.inf
    wid = np.int64(-1)  # no id ranks before it: while not full, exactly the keys < +inf enter
    for r in range(nc):
        m, worst, wid = _offer_by_id(sk, sc, m, kk, worst, wid, kb[r], np.int64(ids[r]))
    return m


@numba.njit(cache=True, error_model="numpy", inline="always")
def _light_penalties(lx, ly, lz, D, sc, m, pen):
    """Exact penalties (the angle, accurate near 0) of the m ranked lights sc (ids of columns
    of D (3, L) f8) for direction l = (lx, ly, lz) into pen (>= m,) f8."""
    for q in range(m):
        j = sc[q]
        pen[q] = _angle(lx, ly, lz, D[0, j], D[1, j], D[2, j])


@numba.njit(cache=True, error_model="numpy", inline="always")
def _weigh_lights(lx, ly, lz, D, sc, m, k, pen, wb):
    """The finish of every light kernel: the penalties (:func:`_light_penalties`) into pen and
    their ULR weights (:func:`blend_weights`) into wb (k,) f8."""
    _light_penalties(lx, ly, lz, D, sc, m, pen)
    blend_weights(pen, m, k, wb)


@numba.njit(cache=True, error_model="numpy", inline="always")
def _store_lights(m, k, sc, wb, light, w, n, i):
    """Row (n, i) of the outputs of light_select and light_select_fast: the min(m, k) best
    lights sc and their weights wb."""
    for q in range(min(m, k)):
        light[n, i, q] = sc[q]
        w[n, i, q] = wb[q]


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _light_select_blocks(b0, b1, l, D, sets, k, light, w):
    """Blocks b0 <= b < b1 of _BLOCK queries of :func:`light_select` into its outputs."""
    N, kc = sets.shape
    L = D.shape[2]
    kk = k + 1
    # the arrays and scratch buffers borrowed (srf._kernels.pool.borrow)
    l, D, sets, light, w = borrow(l), borrow(D), borrow(sets), borrow(light), borrow(w)
    own_ids = np.arange(L).astype(np.int32)
    all_ids = borrow(own_ids)
    for b in range(b0, b1):
        own = (np.empty(L), np.empty(kk), np.empty(kk, np.int64), np.empty(kk), np.empty(k))
        kb, sk, sc, pen, wb = borrow(own[0]), borrow(own[1]), borrow(own[2]), borrow(own[3]), borrow(own[4])
        for n in range(b * _BLOCK, min(N, (b + 1) * _BLOCK)):
            lx, ly, lz = l[n, 0], l[n, 1], l[n, 2]
            for i in range(kc):
                s = sets[n, i]
                if s < 0:
                    continue
                Ds = D[s]
                m = _rank_lights(lx, ly, lz, Ds, all_ids, L, False, kk, kb, sk, sc)
                _weigh_lights(lx, ly, lz, Ds, sc, m, k, pen, wb)
                _store_lights(m, k, sc, wb, light, w, n, i)
        keep(own)
    keep(own_ids)


def light_select(l, D, sets, k):
    """The k best lights per (query, light set) and their ULR weights.

    l (N, 3) f8 light directions toward the light (nonzero; need not be unit), acquisition frame;
    D (S, 3, L) f8 unit light directions of each light set, components along axis 1 (contiguous
    rows for SIMD); sets (N, kc) i4 the light set of each slot (a selected camera's view), -1
    for none. Returns light (N, kc, k) i4 (-1 padding), w (N, kc, k) f4 (sum 1 over valid
    entries).
    """
    N, kc = sets.shape
    light = np.full((N, kc, k), -1, np.int32)
    w = np.zeros((N, kc, k), np.float32)
    run_ranges(_light_select_blocks, 0, _n_blocks(N), l, D, sets, k, light, w)
    return light, w


#: The cosine prior's gain is at most this (a new light far brighter on the surfel than the
#: blend of its acquisition lights: their own gain would be unbounded near the horizon) ...
PRIOR_MAX_GAIN = 4.0
#: ... and it is left at 1 where the blended cosine is below this (all of the blended lights at
#: or below the surfel's horizon: nothing to shape).
PRIOR_MIN_COS = 1e-3


@numba.njit(cache=True, inline="always")
def _prior_gain(nx, ny, nz, lx, ly, lz, D, sc, m, k, wb):
    """The cosine prior's gain of one new light: max(0, n.l) over the blend of the max(0, n.d_j)
    of its k weighted acquisition lights, clamped (PRIOR_MAX_GAIN, PRIOR_MIN_COS)."""
    cb = 0.0
    for r in range(min(m, k)):
        j = sc[r]
        c = nx * D[0, j] + ny * D[1, j] + nz * D[2, j]
        if c > 0.0:
            cb += np.float64(np.float32(wb[r])) * c
    if cb < PRIOR_MIN_COS:
        return 1.0
    cn = max(0.0, nx * lx + ny * ly + nz * lz)
    return min(cn / cb, PRIOR_MAX_GAIN)


def prior_gain_cams_ref(n0, l, D, sets, light, w) -> np.ndarray:
    """The cosine prior's gains (N, kc) f8 of one new light per (query, camera slot): unit rest
    normals n0 (N, 3), the light's directions l (N, 3) (acquisition frame), D (S, 3, L) the light
    sets, sets (N, kc) each slot's set, light (N, kc, k) i4 and w (N, kc, k) the slot's selected
    lights (-1: none) and weights (:func:`light_select_ref`). As :func:`_prior_gain`:
    ``max(0, n0.l) / sum_q w_q max(0, n0.d_q)``, at most PRIOR_MAX_GAIN, 1 where the blended
    cosine is below PRIOR_MIN_COS."""
    nn = np.asarray(n0, np.float64)
    ok = light >= 0
    Dt = np.swapaxes(np.asarray(D, np.float64), 1, 2)  # (S, L, 3)
    d = Dt[np.maximum(sets, 0)[:, :, None], np.maximum(light, 0)]  # (N, kc, k, 3)
    cd = np.maximum(np.einsum("nc,nikc->nik", nn, d), 0.0)
    cb = np.sum(np.where(ok, np.asarray(w, np.float32).astype(np.float64) * cd, 0.0), axis=2)
    cn = np.maximum(np.einsum("nc,nc->n", nn, np.asarray(l, np.float64)), 0.0)[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(cb < PRIOR_MIN_COS, 1.0, np.minimum(cn / cb, PRIOR_MAX_GAIN))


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


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _light_select_near_blocks(b0, b1, l, p0, Q, sets, k, light, w, gain):
    """Blocks b0 <= b < b1 of _BLOCK queries of :func:`light_select_near` into its outputs."""
    N, kc = sets.shape
    L = Q.shape[1]
    kk = k + 1
    # the arrays and scratch buffers borrowed (srf._kernels.pool.borrow)
    l, p0, Q, sets = borrow(l), borrow(p0), borrow(Q), borrow(sets)
    light, w, gain = borrow(light), borrow(w), borrow(gain)
    own_ids = np.arange(L).astype(np.int32)
    all_ids = borrow(own_ids)
    for b in range(b0, b1):
        own = (np.empty(L), np.empty(kk), np.empty(kk, np.int64), np.empty(kk), np.empty(k), np.empty((3, L)),
               np.empty(L))
        kb, sk, sc, pen, wb = borrow(own[0]), borrow(own[1]), borrow(own[2]), borrow(own[3]), borrow(own[4])
        D, r2 = borrow(own[5]), borrow(own[6])
        for n in range(b * _BLOCK, min(N, (b + 1) * _BLOCK)):
            lx, ly, lz = l[n, 0], l[n, 1], l[n, 2]
            px, py, pz = p0[n, 0], p0[n, 1], p0[n, 2]
            for i in range(kc):
                s = sets[n, i]
                if s < 0:
                    continue
                for j in range(L):
                    dx, dy, dz = Q[s, j, 0] - px, Q[s, j, 1] - py, Q[s, j, 2] - pz
                    rr = dx * dx + dy * dy + dz * dz
                    r2[j] = rr
                    if rr > 0.0:
                        inv = 1.0 / math.sqrt(rr)
                        D[0, j], D[1, j], D[2, j] = dx * inv, dy * inv, dz * inv
                    else:  # a nan key never enters the ranking
                        D[0, j], D[1, j], D[2, j] = np.nan, np.nan, np.nan
                m = _rank_lights(lx, ly, lz, D, all_ids, L, False, kk, kb, sk, sc)
                _weigh_lights(lx, ly, lz, D, sc, m, k, pen, wb)
                _store_lights(m, k, sc, wb, light, w, n, i)
                for q in range(min(m, k)):
                    gain[n, i, q] = r2[sc[q]]
        keep(own)
    keep(own_ids)


def light_select_near(l, p0, Q, sets, k):
    """The k best near (point) acquisition lights per (query, light set), their ULR weights and
    their gains.

    As :func:`light_select`, but an acquisition light j of set s is seen from the query's point
    p0 (N, 3) f8 (acquisition frame) in the direction ``(Q[s, j] - p0) / r`` with
    ``r = |Q[s, j] - p0|``; Q (S, L, 3) f8 light positions. Returns light (N, kc, k) i4 (-1
    padding), w (N, kc, k) f4 (sum 1 over valid entries) and gain (N, kc, k) f4 = r^2: an
    acquisition image holds the reflectance times 1 / r^2, so its radiance for a unit
    irradiance is the image times r^2. A light at p0 itself (r = 0) never enters.
    """
    N, kc = sets.shape
    light = np.full((N, kc, k), -1, np.int32)
    w = np.zeros((N, kc, k), np.float32)
    gain = np.zeros((N, kc, k), np.float32)
    run_ranges(_light_select_near_blocks, 0, _n_blocks(N), l, p0, Q, sets, k, light, w, gain)
    return light, w, gain


def light_select_near_ref(l, p0, Q, sets, k):
    """NumPy twin of :func:`light_select_near` (same arguments and results), dense over
    (N, kc, L)."""
    l = np.asarray(l, np.float64)
    N, kc = sets.shape
    L = Q.shape[1]
    kk = k + 1
    ok = sets >= 0
    d = Q[np.where(ok, sets, 0)] - np.asarray(p0, np.float64)[:, None, None, :]  # (N, kc, L, 3)
    r2 = np.einsum("nclx,nclx->ncl", d, d)
    with np.errstate(divide="ignore", invalid="ignore"):
        Ds = np.where(r2[..., None] > 0, d / np.sqrt(r2)[..., None], np.nan)
    lb = l[:, None, None, :]
    key = -(lb[..., 0] * Ds[..., 0] + lb[..., 1] * Ds[..., 1] + lb[..., 2] * Ds[..., 2])
    key = np.where(np.isnan(key), np.inf, key).reshape(N * kc, L)
    order, _ = _take_ranked(key, kk)
    m = np.minimum(np.isfinite(key).sum(axis=1), kk)
    dsel = Ds.reshape(N * kc, L, 3)[np.arange(N * kc)[:, None], order]
    pen = _angle_ref(np.repeat(l, kc, axis=0)[:, None, :], dsel)
    wgt = blend_weights_ref(pen, m, k)
    live = (np.arange(k)[None, :] < np.minimum(m, k)[:, None]) & ok.reshape(-1, 1)
    light = np.where(live, order[:, :k], -1).astype(np.int32).reshape(N, kc, k)
    wgt = np.where(live, wgt, 0.0).astype(np.float32).reshape(N, kc, k)
    g = r2.reshape(N * kc, L)[np.arange(N * kc)[:, None], order[:, :k]]
    gain = np.where(live, g, 0.0).astype(np.float32).reshape(N, kc, k)
    return light, wgt, gain


# --------------------------------------------------------------------------------------------
# Direction index: candidate cameras and lights from a cube map of directions
# --------------------------------------------------------------------------------------------
#
# Directions are binned on a cube map: face f by the dominant axis and its sign (+x, -x, +y,
# -y, +z, -z), then an n x n grid over the gnomonic coordinates (a, b) = (the two other
# components) / |dominant| in [-1, 1] (x face: (y, z); y face: (x, z); z face: (x, y)). A cell
# is a convex spherical quadrilateral; its radius rho (the largest angle from its center to a
# corner, plus a margin for the rounding of the binning) bounds the angle from the center to
# any direction binned into it.
#
# Lights (at infinity): the brute force ranks by key -l.d_j = -|l| |d_j| cos(angle(l, d_j))
# (stored directions are unit only to 1e-6, so |d_j| matters near angle 0). For a query l in
# cell g the angle lies in [a_gj - rho, a_gj + rho] (a_gj = angle(center_g, d_j), rho the cell
# radius plus LIGHT_MARGIN for the rounding of a_gj), so key / |l| lies in [lo_gj, hi_gj] =
# [-|d_j| cos(max(0, a_gj - rho)), -|d_j| cos(min(pi, a_gj + rho))]; the (k+1)-th smallest key
# is at most H_g |l|, H_g the (k+1)-th smallest hi_gj, and a light with lo_gj > H_g can never be
# among the k + 1 best. Each cell lists the others (in index order), so ranking them with the
# brute force's keys and (key, index) order gives its result (LIGHT_KEY_MARGIN covers the
# float64 rounding of the keys).
#
# Cameras: directions d_c = (C_c - o) / |C_c - o| from the object's center o. For a point p at
# r = |p - o| < |C_c - o| = R_c, the direction from p to C_c is within asin(r / R_c) <= delta =
# asin(r / R_min) of d_c, so angle(v, C_c - p) >= lb_gc - delta with lb_gc = max(0, a_gc -
# rho_g). Each cell lists the cameras by increasing lb (the n_prefix smallest). A query walks
# its cell's list, ranking the visible cameras with the brute force's float32 keys in (key,
# index) order, and stops at the first entry whose bound proves that no camera from there on
# can beat the current (k+1)-th key (camera_stop_angle, which allows for the float32 rounding
# of the keys: KEY_EPS_REL, KEY_EPS_ANGLE). Only the k + 1 selected are tested against their
# images; one that fails is excluded and the walk redone (as the brute force redoes its
# search). A list that runs out before its bound decides (sparse visibility, no visible
# camera) sends the query to the brute force, unless it holds every camera (n_prefix >= V),
# when running out is a complete search (and an empty one falls back to the in-image cameras
# without visibility). Queries too far from o (r >= R_FAR R_min) or with an extreme |v| go to
# the brute force too. Either way the k + 1 selected, and their order, equal the brute force's,
# and the rest (exact penalties, weights, projections) is the same code: the outputs are
# bit-for-bit equal.

# relative bound on the float32 rounding of the angle-only key -cos|cos| |v|^2 (in units of
# |v|^2; about 21 float32 ulps by a first-order error analysis, taken 3x)
KEY_EPS_REL = 64.0 * 2.0**-24
# absolute bound (rad) on the error of the float32 key acos32(cos) of the resolution-term mode
# (cosine rounding, at most ~1.6e-3 rad through acos near +-1; polynomial and sum rounding)
KEY_EPS_ANGLE = 5e-3
# margins (rad) on angles computed in float64 (binning, cell radii, bounds)
ANGLE_MARGIN = 1e-7
LIGHT_MARGIN = 1e-7
# margin on the light keys -l.d / |l| (float64 rounding of the keys and of the bounds)
LIGHT_KEY_MARGIN = 1e-12
# queries at r >= R_FAR * R_min from the center use the brute force (the bound degenerates)
R_FAR = 0.999
# query directions with |v|^2 (float32) outside these bounds use the brute force (no float32
# underflow or overflow in the keys); same for |l|^2 of light queries
VV_MIN, VV_MAX = 1e-8, 1e8
LL_MIN, LL_MAX = 1e-100, 1e100
# path codes of camera_select_fast
PATH_FAST, PATH_EXHAUSTED, PATH_FAR = 0, 1, 2


@numba.njit(cache=True, error_model="numpy")
def cube_cell(x, y, z, n):
    """Cube-map cell (0 .. 6 n^2 - 1) of the nonzero direction (x, y, z) on an n x n grid per
    face (see the section notes)."""
    ax = abs(x)
    ay = abs(y)
    az = abs(z)
    if ax >= ay and ax >= az:
        f = 0 if x > 0 else 1
        m, a, b = ax, y, z
    elif ay >= az:
        f = 2 if y > 0 else 3
        m, a, b = ay, x, z
    else:
        f = 4 if z > 0 else 5
        m, a, b = az, x, y
    i = int((a / m + 1.0) * 0.5 * n)
    j = int((b / m + 1.0) * 0.5 * n)
    i = min(max(i, 0), n - 1)
    j = min(max(j, 0), n - 1)
    return (f * n + i) * n + j


def cube_cell_ref(d, n):
    """NumPy twin of :func:`cube_cell` over (N, 3) directions: (N,) i8 cells."""
    d = np.asarray(d, np.float64)
    ad = np.abs(d)
    x, y, z = d[:, 0], d[:, 1], d[:, 2]
    ax, ay, az = ad[:, 0], ad[:, 1], ad[:, 2]
    fx = (ax >= ay) & (ax >= az)
    fy = ~fx & (ay >= az)
    f = np.where(fx, np.where(x > 0, 0, 1),
                 np.where(fy, np.where(y > 0, 2, 3), np.where(z > 0, 4, 5)))
    m = np.where(fx, ax, np.where(fy, ay, az))
    a = np.where(fx, y, x)
    b = np.where(fx | fy, z, y)
    i = np.clip(((a / m + 1.0) * 0.5 * n).astype(np.int64), 0, n - 1)
    j = np.clip(((b / m + 1.0) * 0.5 * n).astype(np.int64), 0, n - 1)
    return (f * n + i) * n + j


def cube_cells(n):
    """Centers (6 n^2, 3) f8 (unit) and radii (6 n^2,) f8 (rad, with ANGLE_MARGIN) of the cube-map
    cells, in :func:`cube_cell` order."""
    t = -1.0 + 2.0 * np.arange(n + 1) / n  # cell edges in gnomonic coordinates
    mid = 0.5 * (t[:-1] + t[1:])
    A, Bc = np.meshgrid(mid, mid, indexing="ij")
    corners = [np.meshgrid(t[di:n + di], t[dj:n + dj], indexing="ij")
               for di in (0, 1) for dj in (0, 1)]

    def face_dirs(f, a, b):
        one = np.full_like(a, 1.0 if f % 2 == 0 else -1.0)
        ax = f // 2
        comps = [None, None, None]
        comps[ax] = one
        others = [i for i in range(3) if i != ax]
        comps[others[0]], comps[others[1]] = a, b
        d = np.stack(comps, axis=-1).reshape(-1, 3)
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    centers, radii = [], []
    for f in range(6):
        c = face_dirs(f, A, Bc)
        rad = np.zeros(len(c))
        for ca, cb in corners:
            q = face_dirs(f, ca, cb)
            rad = np.maximum(rad, _angle_ref(c, q))
        centers.append(c)
        radii.append(rad)
    return np.concatenate(centers), np.concatenate(radii) + ANGLE_MARGIN


def _unit_angles(A, B):
    """(len(A), len(B)) angles between the unit rows of A and B (float64; by a matrix product,
    within about 3e-8 rad of exact near 0 and pi, where atan2 of the clamped cosine's sine
    loses digits, and far closer elsewhere: less than the ANGLE_MARGIN the tables allow)."""
    dot = np.clip(A @ B.T, -1.0, 1.0)
    return np.arctan2(np.sqrt(np.maximum(0.0, 1.0 - dot * dot)), dot)


def _f32_floor(x):
    """float32 values <= the float64 x (x rounded down)."""
    x = np.asarray(x, np.float64)
    y = x.astype(np.float32)
    return np.where(y.astype(np.float64) > x, np.nextafter(y, np.float32(-np.inf)), y)


def camera_table(C, o, n, n_prefix):
    """The camera lists of the direction index.

    C (3, V) f8 camera centers (the kernels' layout), o (3,) f8 the object's center, n cells per
    face side, n_prefix entries per cell (<= V). Returns cams (6 n^2, n_prefix) i4 the cameras of
    each cell by increasing lower bound, lb (6 n^2, n_prefix) f4 the bounds (rad, rounded down),
    r_min the smallest |C_c - o| (rounded down), computed from the float32 centers the keys use.
    """
    o = np.asarray(o, np.float64)
    C32 = np.asarray(C, np.float64).astype(np.float32).astype(np.float64)
    d = C32.T - o[None, :]
    R = np.linalg.norm(d, axis=1)
    centers, radii = cube_cells(n)
    a = _unit_angles(centers, d / np.maximum(R, 1e-300)[:, None])  # (G, V)
    lb = np.maximum(a - radii[:, None] - ANGLE_MARGIN, 0.0)
    order = np.argsort(lb, axis=1)[:, :n_prefix]  # any order of ties: the walk ranks by key
    lbs = np.take_along_axis(lb, order, axis=1)
    return (np.ascontiguousarray(order, np.int32), np.ascontiguousarray(_f32_floor(lbs)),
            float(R.min()) * (1.0 - 1e-12))


def light_table(Dset, n, k):
    """The light candidates of the direction index for one light set.

    Dset (3, L) f8 light directions (unit to rounding), n cells per face side, k lights per
    query. Returns
    cand (6 n^2, Kc) i4 the lights that can be among the k + 1 best for some direction of each
    cell, in index order, -1 padding, and count (6 n^2,) i4.
    """
    D = np.asarray(Dset, np.float64).T  # (L, 3)
    L = D.shape[0]
    centers, radii = cube_cells(n)
    norm = np.linalg.norm(D, axis=1)
    a = _unit_angles(centers, D / norm[:, None])  # (G, L)
    if L > k + 1:
        rho = radii[:, None] + LIGHT_MARGIN
        lo = -norm[None, :] * np.cos(np.maximum(a - rho, 0.0))
        hi = -norm[None, :] * np.cos(np.minimum(a + rho, np.pi))
        H = np.partition(hi, k, axis=1)[:, k]
        keep = lo <= H[:, None] + LIGHT_KEY_MARGIN
    else:
        keep = np.ones(a.shape, bool)
    count = keep.sum(axis=1).astype(np.int32)
    Kc = int(count.max())
    order = np.argsort(~keep, axis=1, kind="stable")[:, :Kc]  # kept lights first, index order
    cand = np.where(np.arange(Kc)[None, :] < count[:, None], order, -1)
    return np.ascontiguousarray(cand, np.int32), count


# Abramowitz & Stegun 4.4.46 in float64 (the decimal coefficients, |error| <= 2e-8 on [0, 1])
_ACOS64 = np.array([1.5707963050, -0.2145988016, 0.0889789874, -0.0501743046, 0.0308918810,
                    -0.0170881256, 0.0066700901, -0.0012624911])
# margin (rad) that makes the polynomial an upper bound of acos (2e-8 and float64 rounding)
ACOS_UPPER_MARGIN = 1e-7


@numba.njit(cache=True, error_model="numpy")
def acos_upper(x):
    """An upper bound of acos(x), x in [-1, 1], within 1.2e-7 of it: the A&S polynomial (a few
    multiplications and one sqrt; libm's acos costs several times more) plus its error."""
    a = _ACOS64
    ax = min(abs(x), 1.0)
    r = ((((((a[7] * ax + a[6]) * ax + a[5]) * ax + a[4]) * ax + a[3]) * ax + a[2]) * ax
         + a[1]) * ax + a[0]
    r = math.sqrt(1.0 - ax) * r
    r = r if x >= 0.0 else math.pi - r
    return r + ACOS_UPPER_MARGIN


def acos_upper_ref(x):
    """NumPy twin of :func:`acos_upper`."""
    a = _ACOS64
    x = np.asarray(x, np.float64)
    ax = np.minimum(np.abs(x), 1.0)
    r = ((((((a[7] * ax + a[6]) * ax + a[5]) * ax + a[4]) * ax + a[3]) * ax + a[2]) * ax
         + a[1]) * ax + a[0]
    r = np.sqrt(1.0 - ax) * r
    return np.where(x >= 0.0, r, np.pi - r) + ACOS_UPPER_MARGIN


@numba.njit(cache=True, error_model="numpy")
def camera_stop_angle(worst, vv, use_res):
    """Angle (rad) beyond which a camera's float32 key provably exceeds ``worst``.

    Angle only: the key is -|v|^2 cos|cos| of the exact angle up to KEY_EPS_REL |v|^2, so a
    camera at an angle above g^-1(-worst / |v|^2 - KEY_EPS_REL) (g = cos|cos|, decreasing) has a
    larger key. With the resolution term the key is at least the angle minus KEY_EPS_ANGLE.
    """
    if use_res:
        return np.float64(worst) + KEY_EPS_ANGLE + ANGLE_MARGIN
    y = -np.float64(worst) / vv - KEY_EPS_REL
    y = min(max(y, -1.0), 1.0)
    return acos_upper(math.copysign(math.sqrt(abs(y)), y)) + ANGLE_MARGIN


def camera_stop_angle_ref(worst, vv, use_res):
    """NumPy twin of :func:`camera_stop_angle` (arrays)."""
    worst = np.asarray(worst, np.float64)
    if use_res:
        return worst + KEY_EPS_ANGLE + ANGLE_MARGIN
    y = np.clip(-worst / vv - KEY_EPS_REL, -1.0, 1.0)
    return acos_upper_ref(np.copysign(np.sqrt(np.abs(y)), y)) + ANGLE_MARGIN


@numba.njit(cache=True, error_model="numpy")
def _walk_cell(C32, px, py, pz, vx, vy, vz, vv, rw, e, use_res, visrow, use_vis, cams, lbs,
               delta, isbad, sk, sc):
    """One query's walk over its cell's camera list (cams, lbs): the (up to len(sk)) cameras of
    smallest (key, index) among the visible entries (use_vis) not marked in isbad (known to fail
    the image test), from the entries before the stop, with the brute force's float32
    keys (px.. and vx.. float32; v normalized first where use_res). Returns (count, stopped):
    stopped when a bound proved that no later entry can enter (else the list ran out)."""
    kk = sk.shape[0]
    m = np.int64(0)  # not the literal 0, and c int64 as in _top_keys: one _rank_insert_by_id
    worst = np.float32(np.inf)
    wid = C32.shape[1]
    stop = np.inf
    for j in range(cams.shape[0]):
        if lbs[j] > stop:
            return m, True
        c = np.int64(cams[j])
        if use_vis and (visrow[c >> 3] >> (c & 7)) & 1 == 0:
            continue
        dx = C32[0, c] - px
        dy = C32[1, c] - py
        dz = C32[2, c] - pz
        if use_res:  # the same float32 operations as _camera_keys
            dist = math.sqrt(dx * dx + dy * dy + dz * dz)
            ang = _acos32((vx * dx + vy * dy + vz * dz) / dist, _ACOS)
            kc = ang + rw * max(np.float32(0.0), dist - e)
        else:
            dot = vx * dx + vy * dy + vz * dz
            kc = -(dot * abs(dot)) / (dx * dx + dy * dy + dz * dz)
        if not (kc < worst or (kc == worst and c < wid)):
            continue
        if isbad[c]:
            continue
        m = _rank_insert_by_id(sk, sc, m, kk, kc, c)
        if m == kk:
            worst = sk[kk - 1]
            wid = sc[kk - 1]
            stop = camera_stop_angle(worst, vv, use_res) + delta
    return m, False


@numba.njit(cache=True, error_model="numpy")
def _fast_query(C32, P, p, vx, vy, vz, vv, rw, e, use_res, visrow, use_vis, cams, lbs, delta,
                full, width, height, margin, isbad, bad, nbad, sk, sc, sx, sy):
    """The walk of :func:`_walk_cell`, then the image test of the selected cameras; a camera
    that fails it is marked in isbad (and listed in bad[nbad:], to be cleared by the caller) and
    the walk is redone. Returns (count, decided, nbad): decided when the walk stopped on its
    bound or covered the complete list (full); otherwise the caller uses the brute force."""
    px = np.float32(p[0])
    py = np.float32(p[1])
    pz = np.float32(p[2])
    while True:
        m, stopped = _walk_cell(C32, px, py, pz, vx, vy, vz, vv, rw, e, use_res, visrow,
                                use_vis, cams, lbs, delta, isbad, sk, sc)
        if not (stopped or full):
            return m, False, nbad
        fail = False
        for i in range(m):
            ok, x, y = _project(P, sc[i], p[0], p[1], p[2], width, height, margin)
            if ok:
                sx[i] = x
                sy[i] = y
            else:
                isbad[sc[i]] = True
                bad[nbad] = sc[i]
                nbad += 1
                fail = True
        if not fail:
            return m, True, nbad


@numba.njit(cache=True, error_model="numpy")
def asin_upper(x):
    """An upper bound of asin(x) for 0 <= x < 1 without libm: x + x^3 / 6 + (3 / 40) x^5 /
    (1 - x^2) (the series of asin has coefficients <= 3/40 from x^5 on); within 1e-5 of it for
    x <= 0.3, 1.3e-2 at x = 0.75."""
    x2 = x * x
    return x + x * x2 * (1.0 / 6.0 + 0.075 * x2 / (1.0 - x2))


def asin_upper_ref(x):
    """NumPy twin of :func:`asin_upper`."""
    x = np.asarray(x, np.float64)
    x2 = x * x
    return x + x * x2 * (1.0 / 6.0 + 0.075 * x2 / (1.0 - x2))


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _camera_select_fast_blocks(b0, b1, p, v, C, C32, P, width, height, margin, vis, k, eye, res_w, n_face,
                               cell_cams, cell_lb, o, r_min, cam, w, xy, fb, path):
    """Blocks b0 <= b < b1 of _BLOCK queries of :func:`camera_select_fast` into its outputs."""
    N = p.shape[0]
    V = C.shape[1]
    B = vis.shape[1]
    kk = k + 1
    full = cell_cams.shape[1] >= V  # complete lists: running out is a complete search
    use_res = res_w > 0.0
    rw = np.float32(res_w)
    # the arrays and scratch buffers borrowed (srf._kernels.pool.borrow)
    p, v, C, C32, P, vis, eye = borrow(p), borrow(v), borrow(C), borrow(C32), borrow(P), borrow(vis), borrow(eye)
    cell_cams, cell_lb, o = borrow(cell_cams), borrow(cell_lb), borrow(o)
    cam, w, xy, fb, path = borrow(cam), borrow(w), borrow(xy), borrow(fb), borrow(path)
    for b in range(b0, b1):
        own = (np.full(8 * B, np.inf, np.float32), np.zeros(8 * B, np.uint8), np.empty(B, np.float32),
               np.empty(kk, np.float32), np.empty(kk, np.float32), np.empty(kk, np.int64), np.empty(kk),
               np.empty(kk), np.empty(kk), np.empty(k), np.zeros(V, np.bool_), np.empty(V, np.int64))
        key, mask, cm, kbuf = borrow(own[0]), borrow(own[1]), borrow(own[2]), borrow(own[3])
        sk, sc, sx, sy = borrow(own[4]), borrow(own[5]), borrow(own[6]), borrow(own[7])
        pen, wb, isbad, bad = borrow(own[8]), borrow(own[9]), borrow(own[10]), borrow(own[11])
        for n in range(b * _BLOCK, min(N, (b + 1) * _BLOCK)):
            # the query as the brute force's keys see it (float32 p and v)
            qx = np.float64(np.float32(p[n, 0])) - o[0]
            qy = np.float64(np.float32(p[n, 1])) - o[1]
            qz = np.float64(np.float32(p[n, 2])) - o[2]
            r = math.sqrt(qx * qx + qy * qy + qz * qz)
            if use_res:
                inv = 1.0 / math.sqrt(v[n, 0] * v[n, 0] + v[n, 1] * v[n, 1] + v[n, 2] * v[n, 2])
                vx = np.float32(v[n, 0] * inv)
                vy = np.float32(v[n, 1] * inv)
                vz = np.float32(v[n, 2] * inv)
            else:
                vx = np.float32(v[n, 0])
                vy = np.float32(v[n, 1])
                vz = np.float32(v[n, 2])
            vx64, vy64, vz64 = np.float64(vx), np.float64(vy), np.float64(vz)
            vv = vx64 * vx64 + vy64 * vy64 + vz64 * vz64
            e = np.float32(eye[n])
            done = False
            if r < R_FAR * r_min and vv > VV_MIN and vv < VV_MAX:
                delta = asin_upper(r / r_min) + ANGLE_MARGIN
                g = cube_cell(vx64, vy64, vz64, n_face)
                # runtime flag and count, not literals: one compiled _fast_query / _walk_cell
                vis_on = N >= 0
                m, done, nbad = _fast_query(C32, P, p[n], vx, vy, vz, vv, rw, e, use_res, vis[n],
                                            vis_on, cell_cams[g], cell_lb[g], delta, full, width,
                                            height, margin, isbad, bad, n - n, sk, sc, sx, sy)
                if done and m == 0:  # a complete search found no visible camera
                    fb[n] = True
                    m, done, nbad = _fast_query(C32, P, p[n], vx, vy, vz, vv, rw, e, use_res,
                                                vis[n], not vis_on, cell_cams[g], cell_lb[g], delta,
                                                full, width, height, margin, isbad, bad, nbad,
                                                sk, sc, sx, sy)
                for i in range(nbad):
                    isbad[bad[i]] = False
                if not done:
                    fb[n] = False
                    path[n] = PATH_EXHAUSTED
            else:
                path[n] = PATH_FAR
            if not done:
                m, fbn = _brute_query(C32, P, p[n], v[n], eye[n], res_w, vis[n], width, height,
                                      margin, mask, key, cm, kbuf, sk, sc, sx, sy)
                fb[n] = fbn
            _finish_query(C, p[n], v[n], eye[n], res_w, m, sc, sx, sy, pen, wb, k, n, cam, w, xy)
        keep(own)


def camera_select_fast(p, v, C, P, width, height, margin, vis, k, eye, res_w, n_face, cell_cams,
                       cell_lb, o, r_min):
    """:func:`camera_select` with candidates from the direction index (same arguments, then
    n_face cells per cube face side, cell_cams (6 n^2, n_prefix) i4 and cell_lb (6 n^2,
    n_prefix) f4 of :func:`camera_table`, o (3,) f8 the center it was built for, r_min its
    smallest camera distance). Same results bit for bit; also path (N,) u1: PATH_FAST,
    PATH_EXHAUSTED (the cell's list ran out before its bound decided: brute force) or PATH_FAR
    (outside the index's domain: brute force).
    """
    N = p.shape[0]
    cam = np.full((N, k), -1, np.int32)
    w = np.zeros((N, k), np.float32)
    xy = np.zeros((N, k, 2), np.float32)
    fb = np.zeros(N, np.bool_)
    path = np.zeros(N, np.uint8)
    run_ranges(_camera_select_fast_blocks, 0, _n_blocks(N), p, v, C, np.ascontiguousarray(C, np.float32), P, width,
               height, margin, vis, k, eye, res_w, n_face, cell_cams, cell_lb, o, r_min, cam, w, xy, fb,
               path)
    return cam, w, xy, fb, path


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _light_select_fast_blocks(b0, b1, l, D, sets, k, n_face, set_of, cand, count, light, w):
    """Blocks b0 <= b < b1 of _BLOCK queries of :func:`light_select_fast` into its outputs."""
    N, kc = sets.shape
    L = D.shape[2]
    kk = k + 1
    # the arrays and scratch buffers borrowed (srf._kernels.pool.borrow)
    l, D, sets, set_of = borrow(l), borrow(D), borrow(sets), borrow(set_of)
    cand, count, light, w = borrow(cand), borrow(count), borrow(light), borrow(w)
    own_ids = np.arange(L).astype(cand.dtype)
    all_ids = borrow(own_ids)
    for b in range(b0, b1):
        own = (np.empty(L), np.empty(kk), np.empty(kk, np.int64), np.empty(kk), np.empty(k))
        kb, sk, sc, pen, wb = borrow(own[0]), borrow(own[1]), borrow(own[2]), borrow(own[3]), borrow(own[4])
        for n in range(b * _BLOCK, min(N, (b + 1) * _BLOCK)):
            lx, ly, lz = l[n, 0], l[n, 1], l[n, 2]
            ll = lx * lx + ly * ly + lz * lz
            inside = ll > LL_MIN and ll < LL_MAX
            g = cube_cell(lx, ly, lz, n_face) if inside else 0
            for i in range(kc):
                s = sets[n, i]
                if s < 0:
                    continue
                if inside:  # the cell's candidates, their directions gathered from D[s]
                    ids = cand[set_of[s], g]
                    nc = count[set_of[s], g]
                else:
                    ids = all_ids
                    nc = L
                Ds = D[s]
                m = _rank_lights(lx, ly, lz, Ds, ids, nc, inside, kk, kb, sk, sc)
                _weigh_lights(lx, ly, lz, Ds, sc, m, k, pen, wb)
                _store_lights(m, k, sc, wb, light, w, n, i)
        keep(own)
    keep(own_ids)


def light_select_fast(l, D, sets, k, n_face, set_of, cand, count):
    """:func:`light_select` with candidates from the direction index (same arguments, then
    n_face cells per cube face side, set_of (S,) i4 the table of each light set of D, cand
    (T, 6 n^2, Kc) i4 and count (T, 6 n^2) i4 the tables of :func:`light_table` for k). Same
    results bit for bit. Queries with an extreme |l| use all lights."""
    N, kc = sets.shape
    light = np.full((N, kc, k), -1, np.int32)
    w = np.zeros((N, kc, k), np.float32)
    run_ranges(_light_select_fast_blocks, 0, _n_blocks(N), l, D, sets, k, n_face, set_of, cand, count, light, w)
    return light, w


def _query_f32_ref(p, v, res_w):
    """The float64 values of the float32 query point and view direction the keys see (v
    normalized first where res_w > 0), and |v32|^2."""
    p32 = p.astype(np.float32).astype(np.float64)
    if res_w > 0:
        inv = 1.0 / np.sqrt(v[:, 0] * v[:, 0] + v[:, 1] * v[:, 1] + v[:, 2] * v[:, 2])
        v = v * inv[:, None]
    v32 = v.astype(np.float32).astype(np.float64)
    vv = v32[:, 0] * v32[:, 0] + v32[:, 1] * v32[:, 1] + v32[:, 2] * v32[:, 2]
    return p32, v32, vv


def camera_select_fast_ref(p, v, C, P, width, height, margin, vis, k, eye, res_w, n_face,
                           cell_cams, cell_lb, o, r_min):
    """NumPy twin of :func:`camera_select_fast` (same arguments and results), dense: the keys of
    every entry of the query's cell list; the (k+1)-th smallest valid one; the list is decisive
    when some entry's bound lies beyond its stop angle (then the k + 1 are the best valid
    entries of the list), else (list ran out, or outside the domain) all cameras are ranked."""
    p = np.asarray(p, np.float64)
    v = np.asarray(v, np.float64)
    N, V = p.shape[0], C.shape[1]
    kk = k + 1
    key, x, y, inimg, bits = _camera_dense_ref(p, v, C, P, width, height, margin, vis, eye, res_w)
    valid = bits & inimg
    p32, v32, vv = _query_f32_ref(p, v, res_w)
    r = np.linalg.norm(p32 - np.asarray(o)[None, :], axis=1)
    domain = (r < R_FAR * r_min) & (vv > VV_MIN) & (vv < VV_MAX)
    delta = asin_upper_ref(np.minimum(r / r_min, R_FAR)) + ANGLE_MARGIN
    g = cube_cell_ref(np.where(domain[:, None], v32, 1.0), n_face)
    cams = cell_cams[g]  # (N, n_prefix)
    lbs = cell_lb[g].astype(np.float64)
    rows = np.arange(N)[:, None]
    ventry = valid[rows, cams]
    kentry = np.where(ventry, key[rows, cams], np.inf)
    nvalid = ventry.sum(axis=1)
    full = cams.shape[1] >= V
    if cams.shape[1] >= kk:
        worst = np.sort(kentry, axis=1)[:, kk - 1].astype(np.float64)
    else:
        worst = np.full(N, np.inf)
    with np.errstate(invalid="ignore"):
        stop = camera_stop_angle_ref(np.where(nvalid >= kk, worst, 0.0), vv, res_w > 0) + delta
    decisive = domain & (nvalid >= kk) & np.any(lbs > stop[:, None], axis=1)
    allowed = np.ones((N, V), bool)
    allowed[decisive] = False
    dr = np.nonzero(decisive)[0]
    allowed[dr[:, None], cams[dr]] = True
    fb = ~valid.any(axis=1)
    valid[fb] = inimg[fb]
    cam, w, xy = _camera_rank_ref(p, v, C, key, x, y, valid & allowed, k, eye, res_w)
    path = np.where(~domain, PATH_FAR,
                    np.where(decisive | full, PATH_FAST, PATH_EXHAUSTED)).astype(np.uint8)
    return cam, w, xy, fb, path


def light_select_fast_ref(l, D, sets, k, n_face, set_of, cand, count):
    """NumPy twin of :func:`light_select_fast` (same arguments and results): the ranking of
    :func:`light_select_ref` restricted to the candidates of each query's cell."""
    l = np.asarray(l, np.float64)
    N, kc = sets.shape
    L = D.shape[2]
    kk = k + 1
    ok = sets >= 0
    sv = np.where(ok, sets, 0)
    Ds = np.swapaxes(D, 1, 2)[sv]  # (N, kc, L, 3)
    lb = l[:, None, None, :]
    key = -(lb[..., 0] * Ds[..., 0] + lb[..., 1] * Ds[..., 1] + lb[..., 2] * Ds[..., 2])
    ll = np.einsum("ij,ij->i", l, l)
    inside = (ll > LL_MIN) & (ll < LL_MAX)
    g = cube_cell_ref(np.where(inside[:, None], l, 1.0), n_face)
    t = np.asarray(set_of)[sv]  # (N, kc)
    c = cand[t, g[:, None]]  # (N, kc, Kc)
    allowed = np.zeros((N, kc, L + 1), bool)
    nn, ii = np.nonzero(np.ones((N, kc), bool))
    allowed[nn[:, None], ii[:, None], np.where(c >= 0, c, L).reshape(N * kc, -1)] = True
    allowed = allowed[..., :L] | ~inside[:, None, None]
    key = np.where(allowed, key, np.inf).reshape(N * kc, L)
    order = np.argsort(key, axis=1, kind="stable")[:, :kk]
    if order.shape[1] < kk:
        order = np.concatenate([order, np.zeros((N * kc, kk - order.shape[1]), order.dtype)], 1)
    m = np.minimum(allowed.reshape(N * kc, L).sum(axis=1), kk)
    dsel = Ds.reshape(N * kc, L, 3)[np.arange(N * kc)[:, None], order]
    pen = _angle_ref(np.repeat(l, kc, axis=0)[:, None, :], dsel)
    wgt = blend_weights_ref(pen, m, k)
    live = (np.arange(k)[None, :] < np.minimum(m, k)[:, None]) & ok.reshape(-1, 1)
    light = np.where(live, order[:, :k], -1).astype(np.int32).reshape(N, kc, k)
    wgt = np.where(live, wgt, 0.0).astype(np.float32).reshape(N, kc, k)
    return light, wgt
