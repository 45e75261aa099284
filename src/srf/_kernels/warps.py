"""Numba kernel of deformation (``srf.warps``), with its reference twin ``*_ref``.

A warp gives, per surfel n, the Jacobian J_n (3, 3) at its rest position; the surfel's tangent
axes are carried by it (design §8) and det J_n flags degeneracy (``warps.check_degenerate``).
``sinusoid``: the sinusoid warp's map and closed-form Jacobian (``srf.warps.library.Sinusoid``).
``twist``: the twist warp's map and Jacobian (``srf.warps.library.Twist``).
``skin``: linear blend skinning's map and Jacobian (``srf.warps.skinning.Skin``).
``matmul33``: batched 3 x 3 products, the chain rule of a warp stack (``srf.warps.base.Compose``).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from srf._kernels.pool import run_ranges


@numba.njit(cache=True, nogil=True)
def _carry_axes_range(s0, s1, J, u0, v0, u, v, det):
    """Surfels s0 <= s < s1 of :func:`carry_axes` into u, v, det."""
    for s in range(s0, s1):
        for r in range(3):
            u[s, r] = J[s, r, 0] * u0[s, 0] + J[s, r, 1] * u0[s, 1] + J[s, r, 2] * u0[s, 2]
            v[s, r] = J[s, r, 0] * v0[s, 0] + J[s, r, 1] * v0[s, 1] + J[s, r, 2] * v0[s, 2]
        det[s] = (J[s, 0, 0] * (J[s, 1, 1] * J[s, 2, 2] - J[s, 1, 2] * J[s, 2, 1])
                  - J[s, 0, 1] * (J[s, 1, 0] * J[s, 2, 2] - J[s, 1, 2] * J[s, 2, 0])
                  + J[s, 0, 2] * (J[s, 1, 0] * J[s, 2, 1] - J[s, 1, 1] * J[s, 2, 0]))


def carry_axes(J, u0, v0):
    """u = J u0, v = J v0 as float32 (N, 3) and det J (N,) f8, in one pass.

    J (N, 3, 3) f8; u0, v0 (N, 3) f8 (object frame). Non-finite J gives non-finite outputs."""
    n = J.shape[0]
    u = np.empty((n, 3), np.float32)
    v = np.empty((n, 3), np.float32)
    det = np.empty(n, np.float64)
    run_ranges(_carry_axes_range, 0, n, J, u0, v0, u, v, det)
    return u, v, det


def carry_axes_ref(J, u0, v0):
    """NumPy twin of :func:`carry_axes` (batched LU for the determinant)."""
    J = np.asarray(J, np.float64)
    u = np.einsum("nij,nj->ni", J, u0).astype(np.float32)
    v = np.einsum("nij,nj->ni", J, v0).astype(np.float32)
    with np.errstate(invalid="ignore", over="ignore"):
        det = np.linalg.det(J) if len(J) else np.zeros(0)
    return u, v, det


@numba.njit(cache=True, nogil=True)
def _sinusoid_range(s0, s1, x, d, a, w, off, amp, jac, y, J):
    """Points s0 <= s < s1 of :func:`sinusoid` into y (and J)."""
    for s in range(s0, s1):
        arg = w * (x[s, 0] * a[0] + x[s, 1] * a[1] + x[s, 2] * a[2]) + off
        h = amp * math.sin(arg)
        for r in range(3):
            y[s, r] = x[s, r] + h * d[r]
        if jac:
            g = amp * w * math.cos(arg)
            for r in range(3):
                for c in range(3):
                    J[s, r, c] = (1.0 if r == c else 0.0) + g * d[r] * a[c]


def sinusoid(x, d, a, w, off, amp, jac):
    """The sinusoid warp (:class:`srf.warps.library.Sinusoid`) at points x (N, 3) f8:
    y = x + amp sin(w (x . a) + off) d and, with jac, J = I + amp w cos(...) d a^T (N, 3, 3) f8
    (else None). d, a (3,) f8 unit directions; w = 2 pi / wavelength; off the phase at x . a = 0."""
    n = x.shape[0]
    y = np.empty((n, 3), np.float64)
    J = np.empty((n, 3, 3), np.float64) if jac else np.empty((0, 3, 3), np.float64)
    run_ranges(_sinusoid_range, 0, n, x, np.ascontiguousarray(d, np.float64), np.ascontiguousarray(a, np.float64),
               float(w), float(off), float(amp), bool(jac), y, J)
    return y, (J if jac else None)


def sinusoid_ref(x, d, a, w, off, amp, jac):
    """NumPy twin of :func:`sinusoid`."""
    arg = w * (x @ a) + off
    y = x + amp * np.sin(arg)[:, None] * d
    if not jac:
        return y, None
    return y, np.eye(3) + (amp * w * np.cos(arg))[:, None, None] * np.outer(d, a)[None]


@numba.njit(cache=True, nogil=True)
def _matmul33_range(s0, s1, A, B, out):
    """Rows s0 <= s < s1 of :func:`matmul33` into out."""
    for s in range(s0, s1):
        for r in range(3):
            for c in range(3):
                out[s, r, c] = A[s, r, 0] * B[s, 0, c] + A[s, r, 1] * B[s, 1, c] + A[s, r, 2] * B[s, 2, c]


def matmul33(A, B):
    """Batched 3 x 3 products A[n] @ B[n] (N, 3, 3) f8: the chain rule of a warp stack
    (``srf.warps.base.Compose``); NumPy's batched matmul of 3 x 3 blocks is several times slower."""
    A = np.ascontiguousarray(A, np.float64)
    B = np.ascontiguousarray(B, np.float64)
    out = np.empty((A.shape[0], 3, 3), np.float64)
    run_ranges(_matmul33_range, 0, A.shape[0], A, B, out)
    return out


def matmul33_ref(A, B):
    """NumPy twin of :func:`matmul33`."""
    return np.matmul(np.asarray(A, np.float64), np.asarray(B, np.float64))


@numba.njit(cache=True, nogil=True)
def _twist_range(s0, s1, x, a, c, k, jac, y, J):
    """Points s0 <= s < s1 of :func:`twist` into y (and J)."""
    # the axis' cross-product matrix K and K K (Rodrigues: R = I + sin K + (1 - cos) K K)
    Km = np.empty((3, 3))
    Km[0, 0], Km[0, 1], Km[0, 2] = 0.0, -a[2], a[1]
    Km[1, 0], Km[1, 1], Km[1, 2] = a[2], 0.0, -a[0]
    Km[2, 0], Km[2, 1], Km[2, 2] = -a[1], a[0], 0.0
    K2 = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            K2[i, j] = Km[i, 0] * Km[0, j] + Km[i, 1] * Km[1, j] + Km[i, 2] * Km[2, j]
    R = np.empty((3, 3))
    for s in range(s0, s1):
        r0, r1, r2 = x[s, 0] - c[0], x[s, 1] - c[1], x[s, 2] - c[2]
        th = k * (r0 * a[0] + r1 * a[1] + r2 * a[2])
        sn, cs = math.sin(th), math.cos(th)
        for i in range(3):
            for j in range(3):
                R[i, j] = (1.0 if i == j else 0.0) + sn * Km[i, j] + (1.0 - cs) * K2[i, j]
        q0 = R[0, 0] * r0 + R[0, 1] * r1 + R[0, 2] * r2
        q1 = R[1, 0] * r0 + R[1, 1] * r1 + R[1, 2] * r2
        q2 = R[2, 0] * r0 + R[2, 1] * r1 + R[2, 2] * r2
        y[s, 0], y[s, 1], y[s, 2] = q0 + c[0], q1 + c[1], q2 + c[2]
        if jac:
            # d(R(theta) r)/dx = R + (a x R r) grad(theta)^T, grad(theta) = k a
            g0 = k * (a[1] * q2 - a[2] * q1)
            g1 = k * (a[2] * q0 - a[0] * q2)
            g2 = k * (a[0] * q1 - a[1] * q0)
            for j in range(3):
                J[s, 0, j] = R[0, j] + g0 * a[j]
                J[s, 1, j] = R[1, j] + g1 * a[j]
                J[s, 2, j] = R[2, j] + g2 * a[j]


def twist(x, a, c, k, jac):
    """The twist warp (:class:`srf.warps.library.Twist`) at points x (N, 3) f8: a turn about the
    unit axis a (3,) through c (3,) by k (r . a) radians, r = x - c; returns y (N, 3) f8 and,
    with jac, J (N, 3, 3) f8 (else None)."""
    n = x.shape[0]
    y = np.empty((n, 3), np.float64)
    J = np.empty((n, 3, 3), np.float64) if jac else np.empty((0, 3, 3), np.float64)
    run_ranges(_twist_range, 0, n, x, np.ascontiguousarray(a, np.float64), np.ascontiguousarray(c, np.float64),
               float(k), bool(jac), y, J)
    return y, (J if jac else None)


def twist_ref(x, a, c, k, jac):
    """NumPy twin of :func:`twist`."""
    r = x - c
    th = k * (r @ a)
    K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    R = np.eye(3) + np.sin(th)[:, None, None] * K + (1.0 - np.cos(th))[:, None, None] * (K @ K)
    yc = np.einsum("nij,nj->ni", R, r)
    if not jac:
        return yc + c, None
    return yc + c, R + k * np.cross(a, yc)[:, :, None] * a[None, None, :]


@numba.njit(cache=True, nogil=True)
def _skin_range(s0, s1, x, w, gw, w_root, M, c, jac, y, J):
    """Points s0 <= s < s1 of :func:`skin` into y (and J)."""
    B = M.shape[0]
    for s in range(s0, s1):
        x0, x1, x2 = x[s, 0], x[s, 1], x[s, 2]
        wr = w_root[s]
        y0, y1, y2 = wr * x0, wr * x1, wr * x2
        if jac:
            for i in range(3):
                for j in range(3):
                    J[s, i, j] = wr if i == j else 0.0
        for b in range(B):
            t0 = M[b, 0, 0] * x0 + M[b, 0, 1] * x1 + M[b, 0, 2] * x2 + c[b, 0]
            t1 = M[b, 1, 0] * x0 + M[b, 1, 1] * x1 + M[b, 1, 2] * x2 + c[b, 1]
            t2 = M[b, 2, 0] * x0 + M[b, 2, 1] * x1 + M[b, 2, 2] * x2 + c[b, 2]
            wb = w[s, b]
            y0 += wb * t0
            y1 += wb * t1
            y2 += wb * t2
            if jac:
                # sum_b grad w_b + grad w_root = 0: the position terms reduce to (T_b x - x)
                d0, d1, d2 = t0 - x0, t1 - x1, t2 - x2
                for j in range(3):
                    g = gw[s, b, j]
                    J[s, 0, j] += wb * M[b, 0, j] + d0 * g
                    J[s, 1, j] += wb * M[b, 1, j] + d1 * g
                    J[s, 2, j] += wb * M[b, 2, j] + d2 * g
        y[s, 0], y[s, 1], y[s, 2] = y0, y1, y2


def skin(x, w, gw, w_root, M, c, jac):
    """Linear blend skinning (:class:`srf.warps.skinning.Skin`) at points x (N, 3) f8 with bone
    weights w (N, B), their gradients gw (N, B, 3), the root's weight w_root (N,) and the bones'
    affine maps T_b x = M[b] x + c[b] (M (B, 3, 3), c (B, 3)): y = w_root x + sum_b w_b T_b x and,
    with jac, J (N, 3, 3) = w_root I + sum_b (w_b M_b + (T_b x - x) grad w_b^T) (else None)."""
    n = x.shape[0]
    y = np.empty((n, 3), np.float64)
    J = np.empty((n, 3, 3), np.float64) if jac else np.empty((0, 3, 3), np.float64)
    f8 = np.float64
    run_ranges(_skin_range, 0, n, np.ascontiguousarray(x, f8), np.ascontiguousarray(w, f8),
               np.ascontiguousarray(gw, f8), np.ascontiguousarray(w_root, f8), np.ascontiguousarray(M, f8),
               np.ascontiguousarray(c, f8), bool(jac), y, J)
    return y, (J if jac else None)


def skin_ref(x, w, gw, w_root, M, c, jac):
    """NumPy twin of :func:`skin`."""
    y = w_root[:, None] * x
    J = w_root[:, None, None] * np.broadcast_to(np.eye(3), (len(x), 3, 3)) if jac else None
    for k in range(M.shape[0]):
        Tx = x @ M[k].T + c[k]
        y = y + w[:, k, None] * Tx
        if jac:
            J = J + w[:, k, None, None] * M[k] + (Tx - x)[:, :, None] * gw[:, k, None, :]
    return y, J
