"""Numba kernel of the visibility bits' photo-consistency test (srf.impostor.consistency), with
its plain-NumPy twin ``pair_scores_ref``; the tests compare them.

Per surfel (a CSR segment of its visible (surfel, camera) pairs): the reference colour is the
per-channel weighted median over the tested pairs; each tested pair gets the score
``max(darker / log_dark, chroma / chroma_tol, 0)`` with ``darker = log(ref_lum + floor) -
log(lum + floor)`` (lum the mean of the channels) and ``chroma`` the distance of ``rgb + floor/3``
from the cone of non-negative combinations of the reference colour and white (the surfel's own
colour, brighter or darker, plus a highlight), over its length. A pair with a score
above 1 disagrees; the surfel's ``min_cams`` lowest scores (all, with fewer pairs) are capped at 1
so that they are kept. Untested pairs score 0.

``moved_apart`` (twin ``moved_apart_ref``): which surfels a deformation moves apart from their
surroundings (srf.render.Renderer: those blend over the photo-consistent bits). For surfel s
with deformed position p_s, Jacobian J_s and rest neighbours n: ``max_n |(p_n - p_s) - J_s (p0_n -
p0_s)| / max(|p0_n - p0_s|, h)`` above ``thr``: what the first-order motion of the surfel does
not explain (an arm lifted away from the belt beside it; a smooth twist or bend leaves about
|p0_n - p0_s| |grad J|, a few hundredths).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from srf._kernels.pool import run_ranges


@numba.njit(cache=True, inline="always")
def _wmedian(x, w, n, order):
    """Weighted median of x[:n] with weights w[:n] (all > 0): the smallest value whose
    cumulative weight (ascending) reaches half the total. order (>= n,) i8 scratch."""
    o = np.argsort(x[:n], kind="mergesort")
    tot = 0.0
    for i in range(n):
        tot += w[i]
    acc = 0.0
    for i in range(n):
        acc += w[o[i]]
        if acc >= 0.5 * tot:
            return x[o[i]]
    return x[o[n - 1]]


@numba.njit(cache=True, inline="always")
def _cone_residual(c0, c1, c2, e0, e1, e2, s3):
    """Distance of c from the cone {a e + b w : a, b >= 0} (e the unit reference colour, w
    the unit white (s3, s3, s3)) over |c|: a non-negative least-squares fit in two unknowns."""
    cc = c0 * c0 + c1 * c1 + c2 * c2
    ce = c0 * e0 + c1 * e1 + c2 * e2
    cw = (c0 + c1 + c2) * s3
    g = (e0 + e1 + e2) * s3
    det = 1.0 - g * g
    best = cc - max(ce, 0.0) ** 2  # on e alone
    best = min(best, cc - max(cw, 0.0) ** 2)  # on white alone
    if det > 1e-12:
        a = (ce - g * cw) / det
        b = (cw - g * ce) / det
        if a >= 0.0 and b >= 0.0:
            d0, d1, d2 = c0 - a * e0 - b * s3, c1 - a * e1 - b * s3, c2 - a * e2 - b * s3
            best = min(best, d0 * d0 + d1 * d1 + d2 * d2)
    return math.sqrt(max(best, 0.0)) / max(math.sqrt(cc), 1e-30)


@numba.njit(cache=True, nogil=True)
def _pair_scores_range(s0, s1, start, rgb, weight, ok, floor, log_dark, chroma_tol, min_cams, score):
    """Surfels s0 <= s < s1 of :func:`pair_scores` into score."""
    s3 = 1.0 / math.sqrt(3.0)
    for s in range(s0, s1):
        a, b = start[s], start[s + 1]
        n = b - a
        if n == 0:
            continue
        xs = np.empty((3, n), np.float64)
        ws = np.empty(n, np.float64)
        order = np.empty(n, np.int64)
        m = 0
        wsum = 0.0
        for i in range(a, b):
            if ok[i]:
                for k in range(3):
                    xs[k, m] = rgb[i, k]
                ws[m] = weight[i]
                wsum += weight[i]
                m += 1
        if m > 0:
            if wsum <= 0.0:  # every tested camera grazes: equal weights
                for i in range(m):
                    ws[i] = 1.0
            r0 = _wmedian(xs[0], ws, m, order)
            r1 = _wmedian(xs[1], ws, m, order)
            r2 = _wmedian(xs[2], ws, m, order)
            ref_lum = (r0 + r1 + r2) / 3.0
            f3 = floor / 3.0
            q0, q1, q2 = r0 + f3, r1 + f3, r2 + f3
            qn = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2)
            e0, e1, e2 = q0 / qn, q1 / qn, q2 / qn
            for i in range(a, b):
                if not ok[i]:
                    continue
                c0, c1, c2 = rgb[i, 0] + f3, rgb[i, 1] + f3, rgb[i, 2] + f3
                lum = (rgb[i, 0] + rgb[i, 1] + rgb[i, 2]) / 3.0
                darker = math.log(max(ref_lum, 0.0) + floor) - math.log(max(lum, 0.0) + floor)
                chroma = _cone_residual(c0, c1, c2, e0, e1, e2, s3)
                score[i] = max(darker / log_dark, chroma / chroma_tol, 0.0)
        # keep the min_cams most consistent pairs
        keep = min(min_cams, n)
        below = 0
        for i in range(a, b):
            if score[i] <= 1.0:
                below += 1
        if below < keep:
            o = np.argsort(score[a:b], kind="mergesort")
            for i in range(keep):
                j = a + o[i]
                if score[j] > 1.0:
                    score[j] = 1.0


def pair_scores(start, rgb, weight, ok, floor, log_dark, chroma_tol, min_cams):
    """Scores (P,) f4 of the pairs (module docstring). start (N + 1,) i8 CSR offsets; rgb
    (P, 3) f4 colours; weight (P,) f4 >= 0; ok (P,) bool tested; floor, log_dark, chroma_tol
    > 0; min_cams >= 0."""
    score = np.zeros(rgb.shape[0], np.float32)
    run_ranges(_pair_scores_range, 0, start.shape[0] - 1, start, rgb, weight, ok, floor, log_dark, chroma_tol,
               min_cams, score)
    return score


def _cone_residual_ref(c, e, w):
    """NumPy twin of :func:`_cone_residual` (scipy's NNLS on the 3 x 2 system)."""
    from scipy.optimize import nnls

    _, r = nnls(np.stack([e, w], axis=1), c)
    return r / max(np.linalg.norm(c), 1e-30)


def pair_scores_ref(start, rgb, weight, ok, floor, log_dark, chroma_tol, min_cams):
    """NumPy twin of :func:`pair_scores` (a loop over surfels, each vectorized)."""
    P = len(rgb)
    score = np.zeros(P, np.float32)
    white = np.ones(3) / np.sqrt(3.0)
    for s in range(len(start) - 1):
        a, b = int(start[s]), int(start[s + 1])
        if b == a:
            continue
        sl = slice(a, b)
        t = np.flatnonzero(ok[sl]) + a
        if len(t):
            x = rgb[t].astype(np.float64)
            w = weight[t].astype(np.float64)
            if w.sum() <= 0:
                w = np.ones_like(w)
            ref = np.empty(3)
            for k in range(3):
                o = np.argsort(x[:, k], kind="mergesort")
                cw = np.cumsum(w[o])
                ref[k] = x[o[np.searchsorted(cw, 0.5 * cw[-1])], k]
            q = ref + floor / 3.0
            e = q / np.linalg.norm(q)
            c = x + floor / 3.0
            chroma = np.array([_cone_residual_ref(ci, e, white) for ci in c])
            darker = np.log(max(ref.mean(), 0.0) + floor) - np.log(np.maximum(x.mean(axis=1), 0.0) + floor)
            score[t] = np.maximum(np.maximum(darker / log_dark, chroma / chroma_tol), 0.0)
        keep = min(min_cams, b - a)
        if np.count_nonzero(score[sl] <= 1.0) < keep:
            o = np.argsort(score[sl], kind="mergesort")[:keep] + a
            score[o] = np.minimum(score[o], 1.0)
    return score


@numba.njit(cache=True, nogil=True)
def _moved_apart_range(i0, i1, p, p0, J, nbr, a, h, thr, out):
    """Surfels i0 <= i < i1 of :func:`moved_apart` into out."""
    K = nbr.shape[1]
    for i in range(i0, i1):
        s = a[i]
        worst = 0.0
        for k in range(K):
            m = nbr[s, k]
            if m < 0 or m == s:
                continue
            d0 = p0[m, 0] - p0[s, 0]
            d1 = p0[m, 1] - p0[s, 1]
            d2 = p0[m, 2] - p0[s, 2]
            e0 = (p[m, 0] - p[s, 0]) - (J[s, 0, 0] * d0 + J[s, 0, 1] * d1 + J[s, 0, 2] * d2)
            e1 = (p[m, 1] - p[s, 1]) - (J[s, 1, 0] * d0 + J[s, 1, 1] * d1 + J[s, 1, 2] * d2)
            e2 = (p[m, 2] - p[s, 2]) - (J[s, 2, 0] * d0 + J[s, 2, 1] * d1 + J[s, 2, 2] * d2)
            r = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2) / max(math.sqrt(d0 * d0 + d1 * d1 + d2 * d2), h)
            if r > worst:
                worst = r
        out[i] = worst > thr


def moved_apart(p, p0, J, nbr, a, h, thr):
    """(n,) bool for the active surfels a (n,) i8 (module docstring): p (N, 3) f4 deformed
    positions, p0 (N, 3) f4 rest positions, J (N, 3, 3) f8 Jacobians, nbr (N, K) i4 rest
    neighbours (-1 padding), h > 0 the surfel spacing, thr > 0."""
    out = np.zeros(a.shape[0], np.bool_)
    run_ranges(_moved_apart_range, 0, a.shape[0], p, p0, J, nbr, a, h, thr, out)
    return out


def moved_apart_ref(p, p0, J, nbr, a, h, thr):
    """NumPy twin of :func:`moved_apart`."""
    p, p0, J = np.asarray(p, np.float64), np.asarray(p0, np.float64), np.asarray(J, np.float64)
    nb = nbr[a]  # (n, K)
    valid = (nb >= 0) & (nb != a[:, None])
    m = np.where(valid, nb, a[:, None])
    d0 = p0[m] - p0[a][:, None]
    e = (p[m] - p[a][:, None]) - np.einsum("nij,nkj->nki", J[a], d0)
    r = np.linalg.norm(e, axis=2) / np.maximum(np.linalg.norm(d0, axis=2), h)
    r = np.where(valid, r, 0.0)
    return r.max(axis=1, initial=0.0) > thr


__all__ = ["moved_apart", "moved_apart_ref", "pair_scores", "pair_scores_ref"]
