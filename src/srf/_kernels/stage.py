"""Kernels of the virtual light stage: shadow-ray generation and per-light accumulation.

Each Numba kernel has a plain-NumPy twin (suffix ``_ref``) that the tests compare it against.

Shadow rays are emitted light-major: all (sample, light) pairs of light 0, then of light 1, ...
in sample order within a light, so the pairs of one light are contiguous and the accumulation
can run one light per thread without races.

A pair (sample i, light l) is emitted only where it can receive light: the light's intensity is
nonzero, the geometric normal faces the light (``ng . wi > 0``: smooth shading normals past the
terminator are unlit rather than lit through the surface) and the shading normal faces it too
(``n . wi > 0``; the BRDF is zero otherwise). The ray starts at ``p + eps ng`` (no acne).
"""

from __future__ import annotations

import numba
import numpy as np

from srf._kernels.pool import run_ranges

# Far distance of rays toward directional lights (Embree works in float32).
T_INF = np.float32(1e30)


# --------------------------------------------------------------------------------------------
# Shadow rays, Numba


@numba.njit(cache=True, fastmath=False, inline="always")
def _light_vec(p, i, light, l, is_point):
    """Unit direction from sample i toward light l and its distance (inf for directional)."""
    if is_point:
        dx = light[l, 0] - p[i, 0]
        dy = light[l, 1] - p[i, 1]
        dz = light[l, 2] - p[i, 2]
        d = np.sqrt(dx * dx + dy * dy + dz * dz)
        if d <= 0.0:
            return 0.0, 0.0, 0.0, 0.0
        return dx / d, dy / d, dz / d, d
    return light[l, 0], light[l, 1], light[l, 2], np.inf


@numba.njit(cache=True, fastmath=False, inline="always")
def _receives(p, ng, n, i, light, l, is_point):
    wx, wy, wz, d = _light_vec(p, i, light, l, is_point)
    if d <= 0.0:
        return False
    cg = ng[i, 0] * wx + ng[i, 1] * wy + ng[i, 2] * wz
    cn = n[i, 0] * wx + n[i, 1] * wy + n[i, 2] * wz
    return cg > 0.0 and cn > 0.0


@numba.njit(cache=True, nogil=True, fastmath=False)
def _count_pairs_range(lo_, hi_, p, ng, n, light, live, is_point, counts):
    """Iterations lo_ <= l < hi_ of :func:`count_pairs`."""
    N = p.shape[0]
    for l in range(lo_, hi_):
        c = 0
        if live[l]:
            for i in range(N):
                if _receives(p, ng, n, i, light, l, is_point):
                    c += 1
        counts[l] = c


def count_pairs(p, ng, n, light, live, is_point, counts):
    """counts[l] = number of samples that can receive light l. p, ng, n (N, 3) f8;
    light (L, 3) f8 directions or positions; live (L,) bool (nonzero intensity)."""
    run_ranges(_count_pairs_range, 0, light.shape[0], p, ng, n, light, live, is_point, counts)

@numba.njit(cache=True, nogil=True, fastmath=False)
def _fill_pairs_range(lo_, hi_, p, ng, n, light, live, is_point, atten, eps, start,
                      pair_sample, pair_light, org, dirs, tfar, att):
    """Iterations lo_ <= l < hi_ of :func:`fill_pairs`."""
    N = p.shape[0]
    for l in range(lo_, hi_):
        if not live[l]:
            continue
        k = start[l]
        for i in range(N):
            wx, wy, wz, d = _light_vec(p, i, light, l, is_point)
            if d <= 0.0:
                continue
            cg = ng[i, 0] * wx + ng[i, 1] * wy + ng[i, 2] * wz
            cn = n[i, 0] * wx + n[i, 1] * wy + n[i, 2] * wz
            if not (cg > 0.0 and cn > 0.0):
                continue
            pair_sample[k] = i
            pair_light[k] = l
            org[k, 0] = p[i, 0] + eps * ng[i, 0]
            org[k, 1] = p[i, 1] + eps * ng[i, 1]
            org[k, 2] = p[i, 2] + eps * ng[i, 2]
            dirs[k, 0] = wx
            dirs[k, 1] = wy
            dirs[k, 2] = wz
            if is_point:
                tfar[k] = max(d - 2.0 * eps, 0.0)
                att[k] = 1.0 / (atten[0] + atten[1] * d + atten[2] * d * d)
            else:
                tfar[k] = T_INF
                att[k] = 1.0
            k += 1


def fill_pairs(p, ng, n, light, live, is_point, atten, eps, start,
               pair_sample, pair_light, org, dirs, tfar, att):
    """Write the pairs counted by :func:`count_pairs`; light l's pairs start at start[l].

    atten (3,) f8 (constant, linear, quadratic) for point lights; eps f8 origin offset.
    Outputs: pair_sample, pair_light (P,) i4; org, dirs (P, 3) f4; tfar, att (P,) f4.
    """
    run_ranges(_fill_pairs_range, 0, light.shape[0], p, ng, n, light, live, is_point, atten, eps, start,
               pair_sample, pair_light, org, dirs, tfar, att)

def shadow_rays(p, ng, n, light, live, is_point, atten, eps):
    """All shadow rays of N samples toward L lights (light-major, see the module doc).

    p, ng, n (N, 3) f8 (positions, geometric and shading normals, unit); light (L, 3) f8 unit
    directions toward directional lights or point-light positions; live (L,) bool;
    is_point bool; atten (3,) f8; eps f8.
    Returns pair_sample (P,) i4, pair_light (P,) i4, origins (P, 3) f4, directions (P, 3) f4,
    tfar (P,) f4, attenuation (P,) f4, start (L + 1,) i8 (light l's pairs are start[l]:start[l+1]).
    """
    L = light.shape[0]
    counts = np.zeros(L, np.int64)
    count_pairs(p, ng, n, light, live, is_point, counts)
    start = np.zeros(L + 1, np.int64)
    np.cumsum(counts, out=start[1:])
    P = int(start[-1])
    out = (np.empty(P, np.int32), np.empty(P, np.int32), np.empty((P, 3), np.float32),
           np.empty((P, 3), np.float32), np.empty(P, np.float32), np.empty(P, np.float32))
    fill_pairs(p, ng, n, light, live, is_point, np.asarray(atten, np.float64), float(eps), start, *out)
    return out + (start,)


def shadow_rays_ref(p, ng, n, light, live, is_point, atten, eps):
    """Plain-NumPy twin of :func:`shadow_rays` (same arguments and results)."""
    L, N = light.shape[0], p.shape[0]
    if is_point:
        vec = light[:, None, :] - p[None, :, :]  # (L, N, 3)
        d = np.linalg.norm(vec, axis=-1)
        with np.errstate(invalid="ignore", divide="ignore"):
            w = vec / d[..., None]
    else:
        w = np.broadcast_to(light[:, None, :], (L, N, 3))
        d = np.full((L, N), np.inf)
    ok = (d > 0) & (np.einsum("nk,lnk->ln", ng, w) > 0) & (np.einsum("nk,lnk->ln", n, w) > 0)
    ok &= np.asarray(live, bool)[:, None]
    li, si = np.nonzero(ok)  # row-major: light-major, then sample order
    counts = ok.sum(axis=1)
    start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    wi = w[li, si]
    org = p[si] + eps * ng[si]
    if is_point:
        dd = d[li, si]
        tfar = np.maximum(dd - 2.0 * eps, 0.0)
        att = 1.0 / (atten[0] + atten[1] * dd + atten[2] * dd * dd)
    else:
        tfar = np.full(len(si), T_INF)
        att = np.ones(len(si))
    return (si.astype(np.int32), li.astype(np.int32), org.astype(np.float32), wi.astype(np.float32),
            tfar.astype(np.float32), att.astype(np.float32), start)


# --------------------------------------------------------------------------------------------
# Accumulation


@numba.njit(cache=True, nogil=True, fastmath=False)
def _accumulate_range(lo_, hi_, value, att, pair_sample, start, sample_pixel, rgb, scale, out):
    """Iterations lo_ <= l < hi_ of :func:`accumulate`."""
    for l in range(lo_, hi_):
        r, g, b = rgb[l, 0] * scale, rgb[l, 1] * scale, rgb[l, 2] * scale
        for k in range(start[l], start[l + 1]):
            px = sample_pixel[pair_sample[k]]
            a = att[k]
            out[l, px, 0] += value[k, 0] * a * r
            out[l, px, 1] += value[k, 1] * a * g
            out[l, px, 2] += value[k, 2] * a * b


def accumulate(value, att, pair_sample, start, sample_pixel, rgb, scale, out):
    """out[l, sample_pixel[s]] += value * att * rgb[l] * scale for every pair (s, l).

    value (P, 3) f4 BRDF times cosine of the pairs; att (P,) f4; pair_sample (P,) i4; start
    (L + 1,) i8 light segments of the (light-major) pairs; sample_pixel (N,) i8 flat pixel of
    each sample; rgb (L, 3) f8; scale f8 (1 / samples per pixel); out (L, H*W, 3) f4, added to.
    Parallel over lights: each light owns its image plane.
    """
    run_ranges(_accumulate_range, 0, start.shape[0] - 1, value, att, pair_sample, start, sample_pixel, rgb,
               scale, out)

def accumulate_ref(value, att, pair_sample, start, sample_pixel, rgb, scale, out):
    """Plain-NumPy twin of :func:`accumulate`."""
    L = start.shape[0] - 1
    light = np.repeat(np.arange(L), np.diff(start))
    contrib = value.astype(np.float64) * att[:, None] * rgb[light] * scale
    flat = out.reshape(-1, 3)
    idx = light * out.shape[1] + sample_pixel[pair_sample]
    acc = np.zeros_like(flat, dtype=np.float64)
    np.add.at(acc, idx, contrib)
    flat += acc.astype(out.dtype)
