"""Numba kernel of deformation (``srf.warps``), with its reference twin ``*_ref``.

A warp gives, per surfel n, the Jacobian J_n (3, 3) at its rest position; the surfel's tangent
axes are carried by it (design §8) and det J_n flags degeneracy (``warps.check_degenerate``).
``sinusoid``: the sinusoid warp's map and closed-form Jacobian (``srf.warps.library.Sinusoid``).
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
