"""Numba kernels of the reflectance codec (``srf.codec``), each with a plain-NumPy twin ``*_ref``.

Code layout of one view (``srf.codec`` explains it): tile side T, K slots, L lights,
nty = ceil(H / T), ntx = ceil(W / T)::

    coef  (H, W, 3, K)       int8     coefficient slots of pixel (i, j), color component c'
    basis (nty, ntx, K, L)   int8     the tile's basis rows over lights
    scale (nty, ntx, 3, K)   float32  scale of (color component c', basis row k)
    color (nty, ntx, 3, 3)   float32  color[c', c]: RGB channel c of color component c' (float16
                                      in a ViewCode; Numba has no float16, see ViewCode.kernel_args)
    rank  (nty, ntx, 3)      uint8    basis rows used by color component c' (r)
    wide  (nty, ntx, 3)      uint8    how many of them have 8-bit coefficients (w <= r)

Coefficient of row k of color component c' at a pixel: slot k (int8) for k < w; for
w <= k < r, 4-bit pairs: slot w + (k - w) // 2 holds row k in its low nibble when k - w is even
and in its high nibble when odd (signed nibbles). Pixel (i, j) of tile (ti, tj), RGB channel c,
light weights ``w (L, C)``::

    p[k, c]      = sum_l basis[ti, tj, k, l] * w[l, c]                      per tile, O(K L)
    value(i,j,c) = sum_c' color[c', c] sum_{k < r[c']} scale[c', k] q[i, j, c', k] p[k, c]
                                                                             per pixel, O(K)

Weights have C = 1 (the same weights for R, G and B) or C = 3 (RGB weights).

``pack_slots``, ``unpack_slots`` and ``light_operator`` are plain NumPy helpers (not kernels)
shared by the encoder, the decoders of ``srf.codec`` and the reference twins.
"""

from __future__ import annotations

import numba
import numpy as np

from srf._kernels.pool import run_ranges


# --------------------------------------------------------------------------------------------
# coefficient slots <-> per-row integer coefficients
# --------------------------------------------------------------------------------------------


def pack_slots(q, rank, wide, K):
    """Per-row integer coefficients -> slots.

    q (..., 3, Kr) integer, |q| <= 127 for rows k < wide and <= 7 for wide <= k < rank;
    rank, wide (..., 3). Returns slots (..., 3, K) int8 (zero beyond the used slots).
    """
    q = np.asarray(q, np.int16)
    Kr = q.shape[-1]
    out = np.zeros(q.shape[:-1] + (K,), np.int16)
    k = np.arange(Kr)
    r = np.broadcast_to(np.asarray(rank), q.shape[:-1])[..., None].astype(np.int64)
    w = np.broadcast_to(np.asarray(wide), q.shape[:-1])[..., None].astype(np.int64)
    wide_row = k < w
    narrow = (k >= w) & (k < r)
    odd = ((k - w) % 2 == 1) & narrow
    slot = np.where(wide_row, k, w + (k - w) // 2)
    val = np.where(wide_row, q, np.where(odd, q * 16, q & 15))  # low nibble unsigned, high signed
    val = np.where(wide_row | narrow, val, 0)
    slot = np.where(wide_row | narrow, slot, 0)
    lead = np.indices(slot.shape)[:-1]
    np.add.at(out, tuple(lead) + (slot,), val)
    return out.astype(np.int8)


def unpack_slots(slots, rank, wide):
    """Slots (..., 3, K) int8 -> per-row integer coefficients (..., 3, K) int32 (0 beyond rank)."""
    s = np.asarray(slots).astype(np.int32)
    K = s.shape[-1]
    k = np.arange(K)
    r = np.asarray(rank)[..., None].astype(np.int64)
    w = np.asarray(wide)[..., None].astype(np.int64)
    idx = np.where(k < w, k, np.minimum(w + (k - w) // 2, K - 1))
    b = np.take_along_axis(s, np.broadcast_to(idx, s.shape[:-1] + (K,)), axis=-1)
    lo = ((b & 15) ^ 8) - 8
    hi = b >> 4
    v = np.where(k < w, b, np.where((k - w) % 2 == 0, lo, hi))
    return np.where(k < r, v, 0).astype(np.int32)


# --------------------------------------------------------------------------------------------
# relight: one weight vector for the whole view -> (H, W, 3)
# --------------------------------------------------------------------------------------------


@numba.njit(cache=True, nogil=True)
def _relight_range(lo_, hi_, coef, basis, scale, color, rank, wide, tile, w, out):
    """Iterations lo_ <= t < hi_ of :func:`relight` into out."""
    H, W = coef.shape[0], coef.shape[1]
    nty, ntx, K, L = basis.shape
    C = w.shape[1]
    for t in range(lo_, hi_):
        ty = t // ntx
        tx = t - ty * ntx
        R = max(rank[ty, tx, 0], rank[ty, tx, 1], rank[ty, tx, 2])
        if R == 0:
            continue
        # the tile's code-space operator: P[c', k, c] = color[c', c] scale[c', k] (basis[k] . w_c)
        P = np.zeros((3, K, 3), np.float32)
        for k in range(R):
            p0 = np.float32(0.0)
            p1 = np.float32(0.0)
            p2 = np.float32(0.0)
            if C == 3:
                for l in range(L):
                    b = np.float32(basis[ty, tx, k, l])
                    p0 += b * w[l, 0]
                    p1 += b * w[l, 1]
                    p2 += b * w[l, 2]
            else:
                for l in range(L):
                    p0 += np.float32(basis[ty, tx, k, l]) * w[l, 0]
                p1 = p0
                p2 = p0
            for cc in range(3):
                if k < rank[ty, tx, cc]:
                    sk = scale[ty, tx, cc, k]
                    P[cc, k, 0] = np.float32(color[ty, tx, cc, 0]) * sk * p0
                    P[cc, k, 1] = np.float32(color[ty, tx, cc, 1]) * sk * p1
                    P[cc, k, 2] = np.float32(color[ty, tx, cc, 2]) * sk * p2
        i1 = min(H, (ty + 1) * tile)
        j1 = min(W, (tx + 1) * tile)
        for i in range(ty * tile, i1):
            for j in range(tx * tile, j1):
                a0 = np.float32(0.0)
                a1 = np.float32(0.0)
                a2 = np.float32(0.0)
                for cc in range(3):
                    r = rank[ty, tx, cc]
                    wd = wide[ty, tx, cc]
                    for k in range(wd):
                        q = np.float32(coef[i, j, cc, k])
                        a0 += q * P[cc, k, 0]
                        a1 += q * P[cc, k, 1]
                        a2 += q * P[cc, k, 2]
                    k = wd
                    s = wd
                    while k < r:
                        byte = np.int32(coef[i, j, cc, s])
                        q = np.float32(((byte & 15) ^ 8) - 8)  # low nibble, signed
                        a0 += q * P[cc, k, 0]
                        a1 += q * P[cc, k, 1]
                        a2 += q * P[cc, k, 2]
                        if k + 1 < r:
                            q = np.float32(byte >> 4)  # high nibble: the shift keeps the sign
                            a0 += q * P[cc, k + 1, 0]
                            a1 += q * P[cc, k + 1, 1]
                            a2 += q * P[cc, k + 1, 2]
                        k += 2
                        s += 1
                out[i, j, 0] = a0
                out[i, j, 1] = a1
                out[i, j, 2] = a2


def relight(coef, basis, scale, color, rank, wide, tile, w):
    """Light sum of a whole view in code space, then one decode per pixel.

    Arrays as in the module docstring; w (L, C) float32, C in {1, 3}. Returns (H, W, 3) float32.
    """
    nty, ntx = basis.shape[0], basis.shape[1]
    out = np.zeros((coef.shape[0], coef.shape[1], 3), np.float32)
    run_ranges(_relight_range, 0, nty * ntx, coef, basis, scale, color, rank, wide, tile, w, out)
    return out

def light_operator(basis, scale, color, rank, w):
    """Code-space operator of a light sum: (..., K, L), (..., 3, K), (..., 3, 3), (..., 3),
    w (..., L, 3) -> P (..., 3, K, 3) float32 with value(c) = sum_{c', k} q[c', k] P[c', k, c]."""
    K = basis.shape[-2]
    p = np.einsum("...kl,...lc->...kc", basis.astype(np.float32), w)  # (..., K, 3)
    live = np.arange(K) < np.asarray(rank)[..., None]  # (..., 3, K)
    s = np.where(live, scale, 0.0).astype(np.float32)
    return np.einsum("...dc,...dk,...kc->...dkc", color.astype(np.float32), s, p).astype(np.float32)


def relight_ref(coef, basis, scale, color, rank, wide, tile, w):
    """NumPy twin of :func:`relight` (same arguments, same result)."""
    H, W = coef.shape[:2]
    w = np.asarray(w, np.float32)
    if w.shape[1] == 1:
        w = np.repeat(w, 3, axis=1)
    P = light_operator(basis, scale, color, rank, w[None, None])  # (nty, ntx, 3, K, 3)
    P = np.repeat(np.repeat(P, tile, axis=0), tile, axis=1)[:H, :W]

    def per_pixel(a):
        return np.repeat(np.repeat(a, tile, axis=0), tile, axis=1)[:H, :W]

    q = unpack_slots(coef, per_pixel(rank), per_pixel(wide)).astype(np.float32)
    return np.einsum("ijdk,ijdkc->ijc", q, P).astype(np.float32)


# --------------------------------------------------------------------------------------------
# decode_pixels: N queries, each with its own light weights -> (N, 3)
# --------------------------------------------------------------------------------------------


@numba.njit(cache=True)
def _row_coefs(coef, i, j, cc, r, wd, out):
    """Unpack the r row coefficients of color component cc at pixel (i, j) into out[:r]."""
    for k in range(wd):
        out[k] = np.float32(coef[i, j, cc, k])
    k = wd
    s = wd
    while k < r:
        b = np.int32(coef[i, j, cc, s])
        out[k] = np.float32(((b & 15) ^ 8) - 8)
        if k + 1 < r:
            out[k + 1] = np.float32(b >> 4)
        k += 2
        s += 1


@numba.njit(cache=True, nogil=True)
def _decode_pixels_range(lo_, hi_, coef, basis, scale, color, rank, wide, tile, rows, cols, w, out):
    """Iterations lo_ <= n < hi_ of :func:`decode_pixels` into out."""
    K = basis.shape[2]
    L = basis.shape[3]
    C = w.shape[2]
    for n in range(lo_, hi_):
        i = rows[n]
        j = cols[n]
        ty = i // tile
        tx = j // tile
        r0 = rank[ty, tx, 0]
        r1 = rank[ty, tx, 1]
        r2 = rank[ty, tx, 2]
        R = max(r0, r1, r2)
        q = np.zeros((3, K), np.float32)
        _row_coefs(coef, i, j, 0, r0, wide[ty, tx, 0], q[0])
        _row_coefs(coef, i, j, 1, r1, wide[ty, tx, 1], q[1])
        _row_coefs(coef, i, j, 2, r2, wide[ty, tx, 2], q[2])
        a0 = np.float32(0.0)
        a1 = np.float32(0.0)
        a2 = np.float32(0.0)
        for k in range(R):
            # y[c'] = scale[c', k] q[c', k] for the color components that use row k
            y0 = scale[ty, tx, 0, k] * q[0, k] if k < r0 else np.float32(0.0)
            y1 = scale[ty, tx, 1, k] * q[1, k] if k < r1 else np.float32(0.0)
            y2 = scale[ty, tx, 2, k] * q[2, k] if k < r2 else np.float32(0.0)
            p0 = np.float32(0.0)
            p1 = np.float32(0.0)
            p2 = np.float32(0.0)
            if C == 3:
                for l in range(L):
                    b = np.float32(basis[ty, tx, k, l])
                    p0 += b * w[n, l, 0]
                    p1 += b * w[n, l, 1]
                    p2 += b * w[n, l, 2]
            else:
                for l in range(L):
                    p0 += np.float32(basis[ty, tx, k, l]) * w[n, l, 0]
                p1 = p0
                p2 = p0
            a0 += p0 * (y0 * np.float32(color[ty, tx, 0, 0]) + y1 * np.float32(color[ty, tx, 1, 0])
                        + y2 * np.float32(color[ty, tx, 2, 0]))
            a1 += p1 * (y0 * np.float32(color[ty, tx, 0, 1]) + y1 * np.float32(color[ty, tx, 1, 1])
                        + y2 * np.float32(color[ty, tx, 2, 1]))
            a2 += p2 * (y0 * np.float32(color[ty, tx, 0, 2]) + y1 * np.float32(color[ty, tx, 1, 2])
                        + y2 * np.float32(color[ty, tx, 2, 2]))
        out[n, 0] = a0
        out[n, 1] = a1
        out[n, 2] = a2


def decode_pixels(coef, basis, scale, color, rank, wide, tile, rows, cols, w):
    """Per-query light sums. rows, cols (N,) int64 pixel indices; w (N, L, C) float32, C in {1, 3}.

    A query costs O(K L) for the projections of the basis and O(K) per channel for the decode.
    Returns (N, 3) float32.
    """
    N = rows.shape[0]
    out = np.zeros((N, 3), np.float32)
    run_ranges(_decode_pixels_range, 0, N, coef, basis, scale, color, rank, wide, tile, rows, cols, w, out)
    return out

def decode_pixels_ref(coef, basis, scale, color, rank, wide, tile, rows, cols, w):
    """NumPy twin of :func:`decode_pixels`."""
    w = np.asarray(w, np.float32)
    if w.shape[2] == 1:
        w = np.repeat(w, 3, axis=2)
    ty, tx = rows // tile, cols // tile
    P = light_operator(basis[ty, tx], scale[ty, tx], color[ty, tx], rank[ty, tx], w)  # (N, 3, K, 3)
    q = unpack_slots(coef[rows, cols], rank[ty, tx], wide[ty, tx]).astype(np.float32)
    return np.einsum("ndk,ndkc->nc", q, P).astype(np.float32)


# --------------------------------------------------------------------------------------------
# quantize: symmetric uniform quantization per (block, column) with exact error
# --------------------------------------------------------------------------------------------


@numba.njit(cache=True, nogil=True)
def _quantize_range(lo_, hi_, C, qmax, q, s, err):
    """Iterations lo_ <= b < hi_ of :func:`quantize` into q, s, err."""
    n, K = C.shape[1], C.shape[2]
    for b in range(lo_, hi_):
        for k in range(K):
            m = 0.0
            for i in range(n):
                a = abs(np.float64(C[b, i, k]))
                if a > m:
                    m = a
            if m == 0.0:
                continue
            sk = m / qmax
            inv = 1.0 / sk
            e = 0.0
            for i in range(n):
                x = np.float64(C[b, i, k])
                qi = min(qmax, max(-qmax, np.rint(x * inv)))
                q[b, i, k] = np.int32(qi)
                d = x - qi * sk
                e += d * d
            s[b, k] = sk
            err[b, k] = e


def quantize(C, qmax):
    """Quantize each column of each block with its own scale.

    C (nb, n, K) float32. The scale of (block b, column k) is s = max_rows |C[b, :, k]| / qmax
    and q = round(C / s) (so |q| <= qmax). Returns q (nb, n, K) int32, s (nb, K) float64 and
    err (nb, K) float64 = sum_rows (C - s q)^2.
    """
    nb, n, K = C.shape
    q = np.zeros((nb, n, K), np.int32)
    s = np.zeros((nb, K), np.float64)
    err = np.zeros((nb, K), np.float64)
    run_ranges(_quantize_range, 0, nb, C, qmax, q, s, err)
    return q, s, err

def quantize_ref(C, qmax):
    """NumPy twin of :func:`quantize`."""
    C = np.asarray(C, np.float64)
    s = np.abs(C).max(axis=1) / qmax  # (nb, K)
    safe = np.where(s > 0, s, 1.0)
    q = np.clip(np.rint(C * (1.0 / safe)[:, None, :]), -qmax, qmax)
    q = np.where(s[:, None, :] > 0, q, 0.0)
    err = ((C - q * s[:, None, :]) ** 2).sum(axis=1)
    return q.astype(np.int32), s, err


# --------------------------------------------------------------------------------------------
# rate allocation: one price of the encoder's Lagrangian search (srf.codec._allocate)
# --------------------------------------------------------------------------------------------


@numba.njit(cache=True)
def allocate_at(lam, total, c8, c4, npx, row_cost, tile_cost, scale_bytes, fl, has_floor):
    """The best (R, r, w) of every tile at price ``lam`` per byte, and its error.

    total (n, 3) f8; c8, c4 (n, 3, K + 1) f8 cumulative error removed by the first k rows at 8 /
    4 bits; npx, row_cost, tile_cost (n,) f8; scale_bytes: bytes of a row's scale; fl (n, 3) f8
    the free error (used when has_floor). Returns R (n,) i8, r, w (n, 3) i8 and err (n, 3) f8
    (the counted error of each color component, not clamped). The arithmetic is that of the
    NumPy twin :func:`allocate_at_ref`, operation for operation, so both give the same bits.
    """
    n = total.shape[0]
    K1 = c8.shape[2]
    R = np.zeros(n, np.int64)
    r = np.zeros((n, 3), np.int64)
    w = np.zeros((n, 3), np.int64)
    err = np.zeros((n, 3), np.float64)
    f = np.empty((3, K1))
    fmin = np.empty((3, K1))
    J = np.empty((3, K1))
    Jb = np.empty((3, K1))
    for b in range(n):
        a = lam * 0.5 * npx[b]
        for c in range(3):
            ws = 0
            for k in range(K1):
                f[c, k] = c4[b, c, k] - c8[b, c, k] + a * k
                if k == 0:
                    fmin[c, k] = f[c, k]
                elif f[c, k] < fmin[c, k - 1]:
                    fmin[c, k] = f[c, k]
                    ws = k
                else:
                    fmin[c, k] = fmin[c, k - 1]
                if has_floor:
                    e_r = total[b, c] - c4[b, c, k] + fmin[c, k] - a * ws
                    J[c, k] = max(e_r - fl[b, c], 0.0) + lam * ((0.5 * npx[b] + scale_bytes) * k + 0.5 * npx[b] * ws)
                else:
                    J[c, k] = total[b, c] - c4[b, c, k] + lam * (0.5 * npx[b] + scale_bytes) * k + fmin[c, k]
                Jb[c, k] = J[c, k] if k == 0 else min(Jb[c, k - 1], J[c, k])
        best = np.inf
        Rb = 0
        for k in range(K1):
            v = Jb[0, k] + Jb[1, k] + Jb[2, k] + lam * (row_cost[b] * k + tile_cost[b] * (1.0 if k > 0 else 0.0))
            if v < best:
                best = v
                Rb = k
        R[b] = Rb
        for c in range(3):
            rc = 0
            for k in range(1, Rb + 1):
                if J[c, k] < J[c, rc]:
                    rc = k
            wc = 0
            for k in range(rc + 1):
                if f[c, k] <= fmin[c, rc]:
                    wc = k
                    break
            r[b, c] = rc
            w[b, c] = wc
            e = total[b, c] - c8[b, c, wc] - (c4[b, c, rc] - c4[b, c, wc])
            if has_floor:
                e = e - fl[b, c]
            err[b, c] = e
    return R, r, w, err


def allocate_at_ref(lam, total, c8, c4, npx, row_cost, tile_cost, scale_bytes, fl, has_floor):
    """NumPy twin of :func:`allocate_at` (the encoder's search before the kernel)."""
    K1 = c8.shape[2]
    k = np.arange(K1)
    npx = npx[:, None, None]
    f = c4 - c8 + lam * 0.5 * npx * k  # the part that depends on w alone
    fmin = np.minimum.accumulate(f, axis=2)
    if not has_floor:
        J = total[:, :, None] - c4 + lam * (0.5 * npx + scale_bytes) * k + fmin  # best w <= r
    else:  # the counted error is the part above the floor (w chosen as without it)
        new = np.concatenate([np.ones(f.shape[:2] + (1,), bool), fmin[:, :, 1:] < fmin[:, :, :-1]], axis=2)
        ws = np.maximum.accumulate(np.where(new, k[None, None, :], 0), axis=2)  # where the minimum last dropped
        e_r = total[:, :, None] - c4 + fmin - lam * 0.5 * npx * ws
        J = np.maximum(e_r - fl[:, :, None], 0.0) + lam * ((0.5 * npx + scale_bytes) * k + 0.5 * npx * ws)
    Jb = np.minimum.accumulate(J, axis=2)  # best r <= R per color component
    tot = Jb[:, 0] + Jb[:, 1] + Jb[:, 2]
    R = np.argmin(tot + lam * (row_cost[:, None] * k + tile_cost[:, None] * (k > 0)), axis=1)
    r = np.argmin(np.where(k[None, None, :] <= R[:, None, None], J, np.inf), axis=2)
    fm_r = np.take_along_axis(fmin, r[:, :, None], axis=2)
    w = np.argmax((f <= fm_r) & (k[None, None, :] <= r[:, :, None]), axis=2)  # first minimizer over w <= r
    tk = lambda c, i: np.take_along_axis(c, i[:, :, None], axis=2)[:, :, 0]  # noqa: E731
    err = total - tk(c8, w) - (tk(c4, r) - tk(c4, w))
    if has_floor:
        err = err - fl
    return R.astype(np.int64), r.astype(np.int64), w.astype(np.int64), err
