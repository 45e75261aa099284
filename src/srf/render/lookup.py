"""The look-up function L (paper eqs. 7-10, design §9).

A deformed surfel with warped tangent axes u, v gets an orthonormal frame M built symmetrically
from u and v; L maps object-space (deformed) directions to acquisition space:

    n = u x v / |u x v|,   b = u/|u| + v/|v|,   b_hat = b / |b|
    u_bar = (b_hat + b_hat x n) / sqrt(2),   v_bar = (b_hat + n x b_hat) / sqrt(2)
    M = [u_bar, v_bar, n]   (columns)
    L(x) = R0 M^T x

R0 = [u0/|u0|, v0/|v0|, n0] is the surfel's rest frame. For the identity warp M = R0 and L is
the identity; for a rigid motion with rotation Q, M = Q R0 and L = Q^T.

The baselines of the evaluation (:data:`srf.render.options.LOOKUPS`) replace L: "none" uses
object-space directions as they are, "inverse-jacobian" maps them by J^-1 (normalized), and
"fitted-brdf" needs no map (a parametric BRDF shaded with the deformed normal, srf.brdf_fit).
"""

from __future__ import annotations

import numpy as np

from srf.errors import InputError


def frame_from_axes(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The symmetric orthonormal frame M of tangent axes u, v (N, 3) -> (N, 3, 3) float64.

    Columns are u_bar, v_bar, n. Rotating u and v together rotates M the same way; for
    orthogonal axes of equal length, M = [u/|u|, v/|v|, n] exactly.
    """
    u = np.asarray(u, np.float64)
    v = np.asarray(v, np.float64)
    n = np.cross(u, v)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    b = u / np.linalg.norm(u, axis=-1, keepdims=True) + v / np.linalg.norm(v, axis=-1, keepdims=True)
    b /= np.linalg.norm(b, axis=-1, keepdims=True)
    s = 1.0 / np.sqrt(2.0)
    bxn = np.cross(b, n)
    u_bar = (b + bxn) * s
    v_bar = (b - bxn) * s  # n x b = -(b x n)
    return np.stack([u_bar, v_bar, n], axis=-1)


def lookup_rotation(u0: np.ndarray, v0: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """L as matrices (N, 3, 3) float64: ``L = R0 M^T`` with R0 from the rest axes (u0, v0) and M
    from the deformed axes (u, v), all (N, 3). Apply with :func:`apply`."""
    R0 = frame_from_axes(u0, v0)
    M = frame_from_axes(u, v)
    return np.einsum("nij,nkj->nik", R0, M)


def apply(L: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Map directions x (N, 3) (or (N, m, 3)) through per-surfel L (N, 3, 3)."""
    x = np.asarray(x, np.float64)
    if x.ndim == 2:
        return np.einsum("nij,nj->ni", L, x)
    return np.einsum("nij,nmj->nmi", L, x)


def map_directions(L: np.ndarray | None, x: np.ndarray) -> np.ndarray:
    """Directions x (n, 3) through per-surfel maps L (n, 3, 3), renormalized to unit length (the
    inverse Jacobian does not keep lengths; the rotation does); x itself when L is None."""
    if L is None:
        return x
    y = apply(L, x)
    return y / np.maximum(np.linalg.norm(y, axis=-1, keepdims=True), 1e-30)


def direction_maps(method: str, u0, v0, u, v, J) -> np.ndarray | None:
    """Per-surfel direction maps (n, 3, 3) f8 object -> acquisition space of look-up ``method``
    for deformed surfels with rest axes u0, v0 and deformed axes u, v (n, 3) and Jacobians J
    (n, 3, 3) or None; None where directions are used as they are ("none", "fitted-brdf")."""
    if method in ("none", "fitted-brdf"):
        return None
    if method == "rotation":
        return lookup_rotation(u0, v0, u, v)
    if method != "inverse-jacobian":
        raise InputError(f"unknown look-up method {method!r}")
    if J is None:
        raise InputError("lookup 'inverse-jacobian' needs the warp's Jacobians (render a Deformed)")
    return np.linalg.inv(J)
