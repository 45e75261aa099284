"""Numba kernels of the fitted-brdf baseline (``srf.brdf_fit``), each with a NumPy twin
(``*_ref``).

- ``fit_pass``: one weighted fit of every surfel's lobe over the (alpha, f0) grid, with 2-fold
  cross-validation over cameras and box-constrained least squares per channel;
- ``residuals``: the model's squared residuals per surfel and the shadow weights per sample.

Samples are sorted by surfel (surfel s owns ``starts[s]:starts[s + 1]``); the model and its
notation are in ``srf.brdf_fit``. :func:`lobe` is the model's specular lobe in NumPy (shared by
the twins and the model's evaluation).
"""

from __future__ import annotations

import math

import numba
import numpy as np

_N_BASE = 8  # per-surfel sums independent of alpha: w, aa, ay (3), yy (3); see fit_pass
_N_ALPHA = 11  # per (surfel, alpha): a b0, a b1, b0 b0, b0 b1, b1 b1, b0 y (3), b1 y (3)


def lobe(alpha, nl, nv, nh, lh):
    """``b0 = n.l D G / (4 n.l n.v) = D G / (4 n.v)`` and the Schlick weight ``(1 - l.h)^5``.

    All arguments broadcast; cosines must be positive where the result is used. float64 out.
    """
    alpha = np.asarray(alpha, np.float64)
    nl = np.asarray(nl, np.float64)
    nv = np.asarray(nv, np.float64)
    nh = np.asarray(nh, np.float64)
    a2 = alpha * alpha
    d = nh * nh * (a2 - 1.0) + 1.0
    D = a2 / (np.pi * d * d)
    lam_l = 0.5 * (np.sqrt(1.0 + a2 * np.maximum(1.0 - nl * nl, 0.0) / (nl * nl)) - 1.0)
    lam_v = 0.5 * (np.sqrt(1.0 + a2 * np.maximum(1.0 - nv * nv, 0.0) / (nv * nv)) - 1.0)
    G = 1.0 / (1.0 + lam_l + lam_v)
    fw = np.clip(1.0 - np.asarray(lh, np.float64), 0.0, 1.0) ** 5
    return D * G / (4.0 * nv), fw


@numba.njit(cache=True, inline="always")
def _box_lsq2_one(A11, A12, A22, r1, r2, yy, ub1, ub2):
    """Scalar :func:`box_lsq2_ref` (same candidates, same order, same ridge)."""
    eps = 1e-12 * (A11 + A22) + 1e-300
    A11 = A11 + eps
    A22 = A22 + eps
    det = A11 * A22 - A12 * A12
    b1 = 0.0
    b2 = 0.0
    bJ = np.inf
    if det > 0.0:
        i1 = (A22 * r1 - A12 * r2) / det
        i2 = (A11 * r2 - A12 * r1) / det
        if 0.0 <= i1 <= ub1 and 0.0 <= i2 <= ub2:
            b1, b2 = i1, i2
            bJ = yy - 2.0 * (r1 * i1 + r2 * i2) + A11 * i1 * i1 + 2.0 * A12 * i1 * i2 + A22 * i2 * i2
    for e in range(4):
        if e < 2:  # x2 on a bound (0, ub2), x1 free
            x2 = 0.0 if e == 0 else ub2
            x1 = min(max((r1 - A12 * x2) / A11, 0.0), ub1)
        else:  # x1 on a bound (0, ub1), x2 free
            x1 = 0.0 if e == 2 else ub1
            x2 = min(max((r2 - A12 * x1) / A22, 0.0), ub2)
        j = yy - 2.0 * (r1 * x1 + r2 * x2) + A11 * x1 * x1 + 2.0 * A12 * x1 * x2 + A22 * x2 * x2
        if j < bJ:
            b1, b2, bJ = x1, x2, j
    return b1, b2, bJ


# Note: Numba's float(x) keeps a float32 x in float32; the kernels cast with np.float64(x).
@numba.njit(cache=True, inline="always")
def _quad(A11, A12, A22, r1, r2, yy, x1, x2):
    """The squared error ``yy - 2 (r1 x1 + r2 x2) + x^T A x`` of a solution x on some sums."""
    return yy - 2.0 * (r1 * x1 + r2 * x2) + A11 * x1 * x1 + 2.0 * A12 * x1 * x2 + A22 * x2 * x2


@numba.njit(cache=True, parallel=True, fastmath=False, error_model="numpy")
def fit_pass(starts, nl, nv, nh, lh, y, w, fold, alphas, kf, ub2s, ub1, margin, peak_slack,
                     dia, dif, kd_out, ks_out, ia_out, if_out, J_out):
    n_seg = starts.shape[0] - 1
    nA = alphas.shape[0]
    nF = kf.shape[0]
    inv_pi = 1.0 / math.pi
    for s in numba.prange(n_seg):
        base = np.zeros((2, _N_BASE))
        acc = np.zeros((2, nA, _N_ALPHA))
        ymax = 0.0
        for i in range(starts[s], starts[s + 1]):
            y0, y1, y2 = np.float64(y[i, 0]), np.float64(y[i, 1]), np.float64(y[i, 2])
            ymax = max(ymax, y0, y1, y2)
            wi = np.float64(w[i])
            if wi == 0.0:
                continue
            fo = fold[i] & 1
            cl = np.float64(nl[i])
            cv = np.float64(nv[i])
            ch = np.float64(nh[i])
            a = cl * inv_pi
            base[fo, 0] += wi
            base[fo, 1] += wi * a * a
            base[fo, 2] += wi * a * y0
            base[fo, 3] += wi * a * y1
            base[fo, 4] += wi * a * y2
            base[fo, 5] += wi * y0 * y0
            base[fo, 6] += wi * y1 * y1
            base[fo, 7] += wi * y2 * y2
            tl = max(1.0 - cl * cl, 0.0) / (cl * cl)
            tv = max(1.0 - cv * cv, 0.0) / (cv * cv)
            fw = min(max(1.0 - np.float64(lh[i]), 0.0), 1.0)
            fw = fw * fw * fw * fw * fw
            for k in range(nA):
                a2 = alphas[k] * alphas[k]
                d = ch * ch * (a2 - 1.0) + 1.0
                D = a2 / (math.pi * d * d)
                g = 1.0 / (1.0 + 0.5 * (math.sqrt(1.0 + a2 * tl) - 1.0)
                           + 0.5 * (math.sqrt(1.0 + a2 * tv) - 1.0))
                b0 = D * g / (4.0 * cv)
                b1 = b0 * fw
                wb0 = wi * b0
                wb1 = wi * b1
                pa = acc[fo, k]
                pa[0] += wb0 * a
                pa[1] += wb1 * a
                pa[2] += wb0 * b0
                pa[3] += wb0 * b1
                pa[4] += wb1 * b1
                pa[5] += wb0 * y0
                pa[6] += wb0 * y1
                pa[7] += wb0 * y2
                pa[8] += wb1 * y0
                pa[9] += wb1 * y1
                pa[10] += wb1 * y2
        # two folds with data: choose the model by 2-fold cross-validation, else in-sample
        cross = base[0, 0] > 0.0 and base[1, 0] > 0.0
        tot = base[0] + base[1]
        # the diffuse-only model (ks = 0), the reference a lobe must beat by `margin`
        Jd = 0.0
        for c in range(3):
            if cross:
                for f_ in range(2):
                    o = 1 - f_
                    x1 = min(max(base[f_, 2 + c] / (base[f_, 1] + 1e-300), 0.0), ub1)
                    Jd += base[o, 5 + c] - 2.0 * base[o, 2 + c] * x1 + base[o, 1] * x1 * x1
            else:
                x1 = min(max(tot[2 + c] / (tot[1] + 1e-300), 0.0), ub1)
                Jd += tot[5 + c] - 2.0 * tot[2 + c] * x1 + tot[1] * x1 * x1
        bestJ = np.inf
        bia = dia
        bif = dif
        for k in range(nA):
            # the lobe's peak, ks / (4 pi alpha^2) (normal light and view), stays within
            # peak_slack times the brightest sample
            ubp = ymax * 4.0 * math.pi * alphas[k] * alphas[k]
            ubp = peak_slack * ubp if ubp > 0.0 else 0.0  # (inf * 0 would be nan)
            for f in range(nF):
                q = kf[f]
                ub2 = min(ub2s[f], ubp)
                Jt = 0.0
                for c in range(3):
                    if cross:
                        for f_ in range(2):
                            o = 1 - f_
                            A12 = acc[f_, k, 0] + q * acc[f_, k, 1]
                            A22 = acc[f_, k, 2] + 2.0 * q * acc[f_, k, 3] + q * q * acc[f_, k, 4]
                            r2 = acc[f_, k, 5 + c] + q * acc[f_, k, 8 + c]
                            x1, x2, _ = _box_lsq2_one(base[f_, 1], A12, A22, base[f_, 2 + c], r2,
                                                      base[f_, 5 + c], ub1, ub2)
                            oA12 = acc[o, k, 0] + q * acc[o, k, 1]
                            oA22 = acc[o, k, 2] + 2.0 * q * acc[o, k, 3] + q * q * acc[o, k, 4]
                            or2 = acc[o, k, 5 + c] + q * acc[o, k, 8 + c]
                            Jt += _quad(base[o, 1], oA12, oA22, base[o, 2 + c], or2, base[o, 5 + c], x1, x2)
                    else:
                        A12 = acc[0, k, 0] + acc[1, k, 0] + q * (acc[0, k, 1] + acc[1, k, 1])
                        A22 = (acc[0, k, 2] + acc[1, k, 2] + 2.0 * q * (acc[0, k, 3] + acc[1, k, 3])
                               + q * q * (acc[0, k, 4] + acc[1, k, 4]))
                        r2 = acc[0, k, 5 + c] + acc[1, k, 5 + c] + q * (acc[0, k, 8 + c] + acc[1, k, 8 + c])
                        _, _, j = _box_lsq2_one(tot[1], A12, A22, tot[2 + c], r2, tot[5 + c], ub1, ub2)
                        Jt += j
                if Jt < bestJ:
                    bestJ = Jt
                    bia = k
                    bif = f
        spec = bestJ < (1.0 - margin) * Jd
        if not spec:
            bia = dia
            bif = dif
            bestJ = Jd
        # the chosen model refitted on all samples
        k = bia
        q = kf[bif]
        ubp = ymax * 4.0 * math.pi * alphas[k] * alphas[k]
        ub2 = min(ub2s[bif], peak_slack * ubp if ubp > 0.0 else 0.0)
        A12 = acc[0, k, 0] + acc[1, k, 0] + q * (acc[0, k, 1] + acc[1, k, 1])
        A22 = (acc[0, k, 2] + acc[1, k, 2] + 2.0 * q * (acc[0, k, 3] + acc[1, k, 3])
               + q * q * (acc[0, k, 4] + acc[1, k, 4]))
        for c in range(3):
            if spec:
                r2 = acc[0, k, 5 + c] + acc[1, k, 5 + c] + q * (acc[0, k, 8 + c] + acc[1, k, 8 + c])
                x1, x2, _ = _box_lsq2_one(tot[1], A12, A22, tot[2 + c], r2, tot[5 + c], ub1, ub2)
            else:
                x1 = min(max(tot[2 + c] / (tot[1] + 1e-300), 0.0), ub1)
                x2 = 0.0
            kd_out[s, c] = x1
            ks_out[s, c] = x2
        ia_out[s] = bia
        if_out[s] = bif
        J_out[s] = bestJ if starts[s + 1] > starts[s] else 0.0


@numba.njit(cache=True, parallel=True, fastmath=False, error_model="numpy")
def residuals(starts, nl, nv, nh, lh, y, kd, ks, alpha, f0, noise, lo, hi, w_out, res2_out):
    inv_pi = 1.0 / math.pi
    for s in numba.prange(starts.shape[0] - 1):
        a2 = alpha[s] * alpha[s]
        kq = 1.0 / f0[s] - 1.0
        r2 = 0.0
        for i in range(starts[s], starts[s + 1]):
            cl = np.float64(nl[i])
            cv = np.float64(nv[i])
            ch = np.float64(nh[i])
            d = ch * ch * (a2 - 1.0) + 1.0
            D = a2 / (math.pi * d * d)
            tl = max(1.0 - cl * cl, 0.0) / (cl * cl)
            tv = max(1.0 - cv * cv, 0.0) / (cv * cv)
            g = 1.0 / (1.0 + 0.5 * (math.sqrt(1.0 + a2 * tl) - 1.0) + 0.5 * (math.sqrt(1.0 + a2 * tv) - 1.0))
            fw = min(max(1.0 - np.float64(lh[i]), 0.0), 1.0)
            fw = fw * fw * fw * fw * fw
            spec = D * g / (4.0 * cv) * (1.0 + kq * fw)
            m = 0.0
            o = 0.0
            for c in range(3):
                mc = kd[s, c] * cl * inv_pi + ks[s, c] * spec
                yc = np.float64(y[i, c])
                r2 += (mc - yc) * (mc - yc)
                m += mc
                o += yc
            m /= 3.0
            o /= 3.0
            t = min(max(((m - o) / (m + noise) - lo) / (hi - lo), 0.0), 1.0)
            w_out[i] = 1.0 - t * t * (3.0 - 2.0 * t)
        res2_out[s] = r2


# NumPy twins


def segment_sum(x: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """Sums of x (S, ...) over segments starts[s]:starts[s+1] (empty segments give 0), f8."""
    N = len(starts) - 1
    out = np.zeros((N,) + x.shape[1:], np.float64)
    ne = np.flatnonzero(starts[1:] > starts[:-1])
    if len(ne):
        out[ne] = np.add.reduceat(x.astype(np.float64), starts[ne], axis=0)
    return out


def box_lsq2_ref(A11, A12, A22, r1, r2, yy, ub1, ub2):
    """Minimize ``J = yy - 2 (r1 x1 + r2 x2) + A11 x1^2 + 2 A12 x1 x2 + A22 x2^2`` over
    ``0 <= x1 <= ub1, 0 <= x2 <= ub2`` exactly, elementwise (arrays and bounds broadcast).

    J is convex: its box minimum is the interior stationary point when that is feasible, else
    it lies on an edge, where it is the clamped 1-D minimum; so the best of those candidates is
    the exact minimum. A tiny ridge keeps degenerate systems (no specular signal) at ks = 0.
    Returns x1, x2, J (float64).
    """
    eps = 1e-12 * (A11 + A22) + 1e-300
    A11 = A11 + eps
    A22 = A22 + eps
    ub1 = np.broadcast_to(ub1, np.broadcast(A11, A12, A22, r1, r2, yy).shape)
    ub2 = np.broadcast_to(ub2, ub1.shape)
    det = A11 * A22 - A12 * A12
    with np.errstate(divide="ignore", invalid="ignore"):
        i1 = (A22 * r1 - A12 * r2) / det
        i2 = (A11 * r2 - A12 * r1) / det
    feas = (det > 0) & (i1 >= 0) & (i1 <= ub1) & (i2 >= 0) & (i2 <= ub2)
    best1 = np.where(feas, i1, 0.0)
    best2 = np.where(feas, i2, 0.0)
    bestJ = np.where(feas, _quad_ref(A11, A12, A22, r1, r2, yy, best1, best2), np.inf)
    for e in range(4):
        if e < 2:
            x2 = np.zeros(ub1.shape) if e == 0 else ub2
            x1 = np.clip((r1 - A12 * x2) / A11, 0.0, ub1)
        else:
            x1 = np.zeros(ub1.shape) if e == 2 else ub1
            x2 = np.clip((r2 - A12 * x1) / A22, 0.0, ub2)
        j = _quad_ref(A11, A12, A22, r1, r2, yy, x1, x2)
        better = j < bestJ
        best1 = np.where(better, x1, best1)
        best2 = np.where(better, x2, best2)
        bestJ = np.where(better, j, bestJ)
    return best1, best2, bestJ


def _quad_ref(A11, A12, A22, r1, r2, yy, x1, x2):
    return yy - 2.0 * (r1 * x1 + r2 * x2) + A11 * x1 * x1 + 2.0 * A12 * x1 * x2 + A22 * x2 * x2


def fit_pass_ref(starts, nl, nv, nh, lh, y, w, fold, alphas, kf, ub2s, ub1, margin, peak_slack,
                 dia, dif):
    """NumPy twin of :func:`fit_pass` (same inputs; returns kd, ks (N, 3) f8, the alpha and f0
    indices (N,) i8 and the score J (N,) f8 instead of writing them)."""
    N = len(starts) - 1
    F = len(kf)
    kf3 = kf[None, :, None]   # (1, F, 1): broadcast over (surfel, f0, channel)
    ub2 = ub2s[None, :, None]
    w = w.astype(np.float64)
    yd = y.astype(np.float64)
    a = nl.astype(np.float64) / np.pi
    fo = (fold & 1).astype(bool)
    wf = [w * ~fo, w * fo]  # the weights of each fold's samples
    base = [segment_sum(np.concatenate([x[:, None], (x * a * a)[:, None], (x * a)[:, None] * yd,
                                         x[:, None] * yd * yd], axis=1), starts) for x in wf]
    cross = (base[0][:, 0] > 0) & (base[1][:, 0] > 0)
    tot = base[0] + base[1]

    def lin(bs):  # (A11, r1, yy) of sums bs (N, 8), shaped to broadcast over (f0, channel)
        return bs[:, 1][:, None, None], bs[:, None, 2:5], bs[:, None, 5:8]

    def diffuse_J(fit_on, score_on):
        A11, r1, _ = lin(fit_on)
        x1 = np.clip(r1 / (A11 + 1e-300), 0.0, ub1)
        B11, s1, syy = lin(score_on)
        return (syy - 2.0 * s1 * x1 + B11 * x1 * x1)[:, 0, :].sum(axis=1), x1[:, 0, :]

    Jd_cross = diffuse_J(base[0], base[1])[0] + diffuse_J(base[1], base[0])[0]
    Jd_in, kd_diff = diffuse_J(tot, tot)
    Jd = np.where(cross, Jd_cross, Jd_in)

    def spec_terms(s):  # (A12, A22, r2) of per-alpha sums s (N, 11), over (f0, channel)
        col = lambda q: s[:, q][:, None, None]  # noqa: E731
        return (col(0) + kf3 * col(1), col(2) + 2.0 * kf3 * col(3) + kf3 * kf3 * col(4),
                s[:, None, 5:8] + kf3 * s[:, None, 8:11])

    ymax = np.zeros(N)
    ne = np.flatnonzero(starts[1:] > starts[:-1])
    if len(ne):
        ymax[ne] = np.maximum.reduceat(y.max(axis=1).astype(np.float64), starts[ne])

    def ub2_at(alpha):  # (N, F, 1): the Fresnel bound and the peak bound
        ubp = ymax * 4.0 * np.pi * alpha * alpha
        ubp = np.where(ubp > 0, peak_slack * np.where(ubp > 0, ubp, 1.0), 0.0)  # no inf * 0
        return np.minimum(ub2, ubp[:, None, None])

    rows = np.arange(N)
    bestJ = np.full(N, np.inf)
    bia = np.full(N, dia)
    bif = np.full(N, dif)
    per_alpha = []
    for alpha in alphas:
        ub2a = ub2_at(alpha)
        b0, fw = lobe(alpha, nl, nv, nh, lh)
        b1 = b0 * fw
        sums = []
        for x in wf:
            wb0, wb1 = x * b0, x * b1
            sums.append(segment_sum(np.concatenate(
                [np.stack([wb0 * a, wb1 * a, wb0 * b0, wb0 * b1, wb1 * b1], 1),
                 wb0[:, None] * yd, wb1[:, None] * yd], axis=1), starts))
        per_alpha.append(sums[0] + sums[1])
        Jc = np.zeros((N, F))
        for f_ in range(2):
            o = 1 - f_
            A11, r1, yy = lin(base[f_])
            A12, A22, r2 = spec_terms(sums[f_])
            x1, x2, _ = box_lsq2_ref(A11, A12, A22, r1, r2, yy, ub1, ub2a)
            B11, s1, syy = lin(base[o])
            B12, B22, s2 = spec_terms(sums[o])
            Jc += _quad_ref(B11, B12, B22, s1, s2, syy, x1, x2).sum(axis=2)
        A11, r1, yy = lin(tot)
        A12, A22, r2 = spec_terms(per_alpha[-1])
        Ji = box_lsq2_ref(A11, A12, A22, r1, r2, yy, ub1, ub2a)[2].sum(axis=2)
        Jt = np.where(cross[:, None], Jc, Ji)
        f = np.argmin(Jt, axis=1)
        better = Jt[rows, f] < bestJ
        bestJ = np.where(better, Jt[rows, f], bestJ)
        bia = np.where(better, len(per_alpha) - 1, bia)
        bif = np.where(better, f, bif)
    spec = bestJ < (1.0 - margin) * Jd
    bia = np.where(spec, bia, dia)
    bif = np.where(spec, bif, dif)
    J = np.where(spec, bestJ, Jd)
    # refit the chosen model on all samples
    S_all = np.stack(per_alpha, axis=1)[rows, bia]  # (N, 11)
    A11, r1, yy = lin(tot)
    A12, A22, r2 = spec_terms(S_all)
    x1, x2, _ = box_lsq2_ref(A11, A12, A22, r1, r2, yy, ub1, ub2_at(alphas[bia]))
    kd = np.where(spec[:, None], x1[rows, bif], kd_diff)
    ks = np.where(spec[:, None], x2[rows, bif], 0.0)
    J[starts[1:] == starts[:-1]] = 0.0
    return kd, ks, bia.astype(np.int64), bif.astype(np.int64), J


def residuals_ref(starts, nl, nv, nh, lh, y, kd, ks, alpha, f0, noise, lo, hi):
    """NumPy twin of :func:`residuals` (returns the weights w (S,) f4 and the squared residuals
    (N,) f8 instead of writing them)."""
    seg = np.repeat(np.arange(len(starts) - 1), np.diff(starts))
    b0, fw = lobe(np.asarray(alpha, np.float64)[seg], nl, nv, nh, lh)
    spec = b0 * (1.0 + (1.0 / np.asarray(f0, np.float64)[seg] - 1.0) * fw)
    model = (np.asarray(kd, np.float64)[seg] * (nl.astype(np.float64) / np.pi)[:, None]
             + np.asarray(ks, np.float64)[seg] * spec[:, None])
    m, o = model.mean(axis=1), y.astype(np.float64).mean(axis=1)
    t = np.clip(((m - o) / (m + noise) - lo) / (hi - lo), 0.0, 1.0)
    w = (1.0 - t * t * (3.0 - 2.0 * t)).astype(np.float32)
    return w, segment_sum(((model - y) ** 2).sum(axis=1), starts)
