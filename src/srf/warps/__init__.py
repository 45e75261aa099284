"""Warps Psi(x, t) -> x* of object space (design §8).

A warp maps points ``x`` (N, 3) float64 of object space (the acquisition frame: +Z up, object
inside the unit sphere, centered at the origin) at a time ``t`` (a float; seconds or normalized,
the warp does not care) to deformed points (N, 3) float64. ``warp.jacobian(x, t)`` gives the
Jacobians (N, 3, 3) float64 with ``J[n, i, j] = d out_i / d x_j``; every builtin warp has a closed
form, a warp without one falls back to central differences (:func:`central_jacobian`).
The deformed surfel axes are ``u = J u0``, ``v = J v0`` (:func:`deform_surfels`); a Jacobian
that is singular or flips orientation is reported (:func:`check_degenerate`).

Warps compose (:class:`Compose`, applied in order, Jacobians by the chain rule) and any numeric
parameter may be keyframed over t (:class:`Keyframes`: monotone cubic, C1, constant outside the
keys). The library (:data:`WARPS`): identity, rigid, scale, stretch, shear, twist, bend, taper,
sinusoid, ffd, rbf, skin. They are built from a name and parameters by :func:`build_warp`,
from the command line form ``name:key=value,...`` by :func:`parse_warp` and from JSON / TOML
files by :func:`load_warps`; docs/warps.md documents every parameter.

Modules: :mod:`~srf.warps.params` (parameters, keyframes), :mod:`~srf.warps.base` (the protocol,
composition), :mod:`~srf.warps.library` (the closed-form warps), :mod:`~srf.warps.skinning`
(linear-blend skinning), :mod:`~srf.warps.spec` (names, syntax, files),
:mod:`~srf.warps.deform` (surfels, degeneracy).

The command-line syntax is in :mod:`~srf.warps.spec`. Angles are in degrees throughout.
"""

from srf.warps.base import Compose, FunctionWarp, Identity, Warp, central_jacobian, rotation_matrix
from srf.warps.deform import DET_SINGULAR, Deformed, check_degenerate, deform_surfels
from srf.warps.library import FFD, RBF, Bend, Rigid, Scale, Shear, Sinusoid, Stretch, Taper, Twist
from srf.warps.params import Keyframes, Param
from srf.warps.skinning import Skin
from srf.warps.spec import WARPS, build_warp, describe, load_warps, parse_warp, parse_warps, warp_help, warps_from_dict

__all__ = [
    "Warp", "Identity", "Compose", "FunctionWarp", "Keyframes", "Param", "WARPS",
    "Rigid", "Scale", "Stretch", "Shear", "Twist", "Bend", "Taper", "Sinusoid", "FFD", "RBF", "Skin",
    "central_jacobian", "build_warp", "parse_warp", "parse_warps", "load_warps", "warps_from_dict",
    "describe", "warp_help", "Deformed", "deform_surfels", "check_degenerate", "rotation_matrix",
    "DET_SINGULAR",
]
