"""Deforming surfels (design §8): positions by the warp, tangent axes by its Jacobian
(``u = J u0``, ``v = J v0``, with det J carried in one pass), and the report of degenerate
Jacobians (singular or orientation-flipping).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from srf._kernels import warps as _kw
from srf.errors import InputError
from srf.warps.base import DET_SINGULAR, central_jacobian

# Deforming surfels, degeneracy
# --------------------------------------------------------------------------------------------


def _describe(warp) -> str:
    from srf.warps.spec import describe

    return describe(warp)


@dataclass
class Deformed:
    """Deformed surfels: p (N, 3) f4 positions, u, v (N, 3) f4 tangent axes (u = J u0, v = J v0),
    J (N, 3, 3) f8 Jacobians at the rest positions, det (N,) f8 = det J. ``keep`` (N,) bool is
    set by the renderer from :func:`check_degenerate` (None: keep all)."""

    p: np.ndarray
    u: np.ndarray
    v: np.ndarray
    J: np.ndarray
    det: np.ndarray
    keep: np.ndarray | None = None


def deform_surfels(warp, p0, u0, v0, t: float = 0.0) -> Deformed:
    """Surfels (p0, u0, v0: (N, 3) rest positions and tangent axes) deformed by ``warp`` at t.

    Tangent axes are carried by the Jacobian, u = J u0 and v = J v0 (design §8). J is the warp's
    own (closed form for every builtin warp); for a warp without one it comes from
    :func:`central_jacobian` with eps = 1e-4 object units (about 1/70 of a demo surfel's radius, 1/200 at the doll preset),
    i.e. paper eq. 6 applied along the coordinate axes instead of along u0 and v0 (the same to
    O(eps^2), and J is needed anyway for the degeneracy check).
    """
    p0 = np.asarray(p0, np.float64)
    u0 = np.asarray(u0, np.float64)
    v0 = np.asarray(v0, np.float64)
    if p0.ndim != 2 or p0.shape[1] != 3 or u0.shape != p0.shape or v0.shape != p0.shape:
        raise InputError(f"surfels must be (N, 3) arrays of one shape, got {p0.shape}, {u0.shape}, {v0.shape}")
    if hasattr(warp, "map_and_jacobian"):
        p, J = warp.map_and_jacobian(p0, t)
    else:
        p = warp(p0, t)
        jac = getattr(warp, "jacobian", None)
        J = jac(p0, t) if callable(jac) else central_jacobian(warp, p0, t)
    p = np.asarray(p, np.float64)
    J = np.asarray(J, np.float64)
    if p.shape != p0.shape or J.shape != (len(p0), 3, 3):
        raise InputError(f"warp {_describe(warp)!r} returned shapes {p.shape} and {J.shape}")
    # the axes J u0, J v0 and det J in one parallel pass (a quarter of the NumPy time)
    u, v, det = _kw.carry_axes(np.ascontiguousarray(J), np.ascontiguousarray(u0), np.ascontiguousarray(v0))
    with np.errstate(over="ignore"):  # beyond float32: inf, refused by check_degenerate
        return Deformed(p=p.astype(np.float32), u=u, v=v, J=J, det=det)


def check_degenerate(deformed: Deformed, warp_name: str, allow: bool = False, warn=None) -> np.ndarray:
    """The surfels fit to render, (N,) bool, after checking the warp's degeneracies.

    Bad surfels: non-finite deformed points; non-finite J; det J <= 1e-6 (singular or flipping
    orientation). Unless ``allow``, any bad surfel is an InputError naming the warp and the
    fraction affected (non-finite points first); with ``allow`` a warning through ``warn``
    (default :func:`warnings.warn`) and the mask drops them.
    """
    p = np.asarray(deformed.p)
    det = np.asarray(deformed.det, np.float64)
    n = len(p)
    bad_p = ~np.isfinite(p).all(axis=1)
    with np.errstate(invalid="ignore"):
        # det is J's cofactor expansion (carry_axes): NaN or inf wherever an entry of J is, so
        # a finite det stands for a finite J (reading J, 9 float64 a surfel, took 3 ms a frame
        # at the doll preset)
        bad_j = ~(np.isfinite(det) & (det > DET_SINGULAR))
    ok = ~(bad_p | bad_j)
    warn = warn if warn is not None else (lambda m: warnings.warn(m, RuntimeWarning, stacklevel=3))
    for bad, what in ((bad_p, "non-finite deformed points"),
                      (bad_j & ~bad_p, "Jacobian singular or orientation-flipping")):
        count = int(np.count_nonzero(bad))
        if count == 0:
            continue
        frac = count / max(n, 1)
        msg = f"warp {warp_name!r}: {what} at {100 * frac:.2f}% of surfels ({count})"
        if not allow:
            raise InputError(msg + "; use --allow-degenerate to render anyway")
        warn(msg + "; not rendering those surfels")
    return ok
