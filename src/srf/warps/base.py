"""The warp protocol (design §8): :class:`Warp`, composition, user functions, central
differences (paper eq. 6), and the rotation helpers the library shares.

A warp maps points ``x`` (N, 3) float64 of object space at a time ``t`` to deformed points
(N, 3) float64; ``jacobian(x, t)`` gives (N, 3, 3) float64 with ``J[n, i, j] = d out_i / d x_j``.
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np

from srf import validate
from srf.errors import InputError
from srf.warps.params import Param, coerce, jsonable, keyframes_in, same_params, value_at, where_of

#: det(J) at or below this counts as singular (srf.warps.deform.check_degenerate).
DET_SINGULAR = 1e-6
# Default central-difference step (object units; objects are about 2 units across).
_EPS = 1e-4


# --------------------------------------------------------------------------------------------
# Base classes
# --------------------------------------------------------------------------------------------


def _points(x) -> np.ndarray:
    return validate.points(x, "warp points", finite=False)


def central_jacobian(warp, x: np.ndarray, t: float = 0.0, eps: float = _EPS) -> np.ndarray:
    """Jacobians (N, 3, 3) of ``warp`` at points x (N, 3) by central differences with step eps
    (object units) along each coordinate axis: ``J[:, :, j] = (Psi(x + eps e_j) - Psi(x - eps
    e_j)) / (2 eps)``. Error O(eps^2)."""
    x = _points(x)
    J = np.empty((len(x), 3, 3))
    for j in range(3):
        d = np.zeros(3)
        d[j] = eps
        J[:, :, j] = (np.asarray(warp(x + d, t)) - np.asarray(warp(x - d, t))) / (2.0 * eps)
    return J


class Warp:
    """Base class: ``warp(x (N, 3), t=0.0) -> (N, 3) f8`` and ``warp.jacobian(x, t) -> (N, 3, 3)``.

    ``name`` is the registry name and ``params`` the normalized parameters (constants or
    :class:`Keyframes`); ``at(t)`` evaluates them. Subclasses declare :attr:`PARAMS` and
    implement ``_eval(x, p, t, jac) -> (y, J or None)`` with ``p = self.at(t)``; returning no J
    falls back to :func:`central_jacobian` (``analytic_jacobian`` says which).
    """

    name = "warp"
    PARAMS: dict[str, Param] = {}
    analytic_jacobian = False
    #: a one-line summary for :func:`warp_help`
    summary = ""

    def __init__(self, **params):
        self.params = self._normalize(params)
        self._setup()
        self._check_times()

    # -- parameters ------------------------------------------------------------------------
    def _normalize(self, params: dict) -> dict:
        where = where_of(self.name)
        out = {}
        for key, v in params.items():
            if key not in self.PARAMS:
                known = ", ".join(self.PARAMS) or "none"
                raise InputError(f"{where}: unknown key {key!r} (keys: {known})")
            out[key] = coerce(where, key, self.PARAMS[key], v)
        for key, spec in self.PARAMS.items():
            if key not in out and spec.default is not None:
                out[key] = spec.default
        return out

    def _setup(self) -> None:
        """Precomputation from ``self.params`` (subclasses)."""

    def _validate(self, p: dict, t: float) -> None:
        """Cheap checks across evaluated parameters at time t (subclasses); InputError."""

    def _check_heavy(self, p: dict, t: float) -> None:
        """Costlier checks (sampled fold tests), run once per sample time at construction."""

    def _check_times(self) -> None:
        keys = keyframes_in(self.params)
        times = sorted({tt for k in keys for tt in k.sample_times()}) or [0.0]
        for t in times:
            p = self.at(t)
            self._check_heavy(p, t)

    def at(self, t: float = 0.0) -> dict:
        """Parameters evaluated at time t: floats, (3,) arrays (axes unit length), strings."""
        p = {k: value_at(v, t) for k, v in self.params.items()}
        for k, spec in self.PARAMS.items():
            if spec.kind == "axis" and k in p and isinstance(p[k], np.ndarray):
                n = np.linalg.norm(p[k])
                if n < 1e-9:
                    raise InputError(f"{where_of(self.name)}: key {k!r}: the keyframed axis passes "
                                     f"through zero at t={t:g}")
                p[k] = p[k] / n
        self._validate(p, t)
        return p

    def _tag(self, t: float) -> str:
        """' (at t=...)' when the warp is keyframed, for error messages."""
        return f" (at t={t:g})" if keyframes_in(self.params) else ""

    # -- evaluation ------------------------------------------------------------------------
    def _eval(self, x: np.ndarray, p: dict, t: float, jac: bool):
        raise NotImplementedError

    def __call__(self, x, t: float = 0.0) -> np.ndarray:
        """Deformed points (N, 3) float64 of points x (N, 3) at time t."""
        x = _points(x)
        return self._eval(x, self.at(t), float(t), False)[0]

    def jacobian(self, x, t: float = 0.0) -> np.ndarray:
        """Jacobians (N, 3, 3) float64 at points x (N, 3): J[n, i, j] = d out_i / d x_j."""
        return self.map_and_jacobian(x, t)[1]

    def map_and_jacobian(self, x, t: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """(points (N, 3), Jacobians (N, 3, 3)) in one pass."""
        x = _points(x)
        y, J = self._eval(x, self.at(t), float(t), True)
        if J is None:
            J = central_jacobian(self, x, t)
        return y, J

    # -- description -----------------------------------------------------------------------
    def to_spec(self) -> dict:
        """The file form: ``{"name": ..., key: value, ...}`` (JSON-serializable)."""
        return {"name": self.name, **{k: jsonable(v) for k, v in self.params.items()}}

    def __eq__(self, other):
        return type(self) is type(other) and same_params(self.params, other.params)

    __hash__ = None

    def __repr__(self) -> str:
        from srf.warps.spec import describe

        return describe(self)


class Identity(Warp):
    """The identity warp: x* = x, J = I."""

    name = "identity"
    analytic_jacobian = True
    summary = "x* = x"

    def _eval(self, x, p, t, jac):
        return x.copy(), (np.broadcast_to(np.eye(3), (len(x), 3, 3)).copy() if jac else None)


class Compose(Warp):
    """Warps applied in order: ``Compose([a, b])(x) = b(a(x))``; J = J_b(a(x)) J_a(x)."""

    name = "compose"

    def __init__(self, warps):
        warps = list(warps)
        for w in warps:
            if not callable(w) or not hasattr(w, "jacobian"):
                raise InputError(f"Compose needs warps, got {type(w).__name__}")
        self.warps = warps
        self.params = {"warps": warps}

    @property
    def analytic_jacobian(self) -> bool:
        """True when every warp of the stack has a closed-form Jacobian."""
        return all(getattr(w, "analytic_jacobian", False) for w in self.warps)

    def at(self, t: float = 0.0) -> dict:
        return {"warps": [w.at(t) for w in self.warps]}

    def __call__(self, x, t: float = 0.0) -> np.ndarray:
        y = _points(x)
        for w in self.warps:
            y = np.asarray(w(y, t), np.float64)
        return y if self.warps else y.copy()

    def map_and_jacobian(self, x, t: float = 0.0):
        from srf._kernels.warps import matmul33

        y = _points(x)
        J = None
        for w in self.warps:
            if hasattr(w, "map_and_jacobian"):
                y, Jw = w.map_and_jacobian(y, t)
            else:
                y, Jw = np.asarray(w(y, t), np.float64), np.asarray(w.jacobian(y, t), np.float64)
            J = np.array(Jw, np.float64) if J is None else matmul33(Jw, J)
        if J is None:
            J = np.broadcast_to(np.eye(3), (len(y), 3, 3)).copy()
        return (y if self.warps else y.copy()), J

    def to_spec(self) -> dict:
        return {"warp": [w.to_spec() for w in self.warps]}

    def __eq__(self, other):
        return isinstance(other, Compose) and len(self.warps) == len(other.warps) and all(
            a == b for a, b in zip(self.warps, other.warps))


class FunctionWarp(Warp):
    """A warp from a function ``fn(x (N, 3), t) -> (N, 3)`` and optionally its Jacobian
    ``jac(x, t) -> (N, 3, 3)`` (else central differences, eps = 1e-4)."""

    analytic_jacobian = False

    def __init__(self, fn: Callable, jac: Callable | None = None, name: str = "custom"):
        self.fn, self.jac, self.name = fn, jac, name
        self.params = {}
        self.analytic_jacobian = jac is not None

    def _eval(self, x, p, t, jac):
        y = np.asarray(self.fn(x, t), np.float64)
        if y.shape != x.shape:
            raise InputError(f"warp {self.name!r} returned shape {y.shape}, expected {x.shape}")
        J = np.asarray(self.jac(x, t), np.float64) if (jac and self.jac is not None) else None
        return y, J

    def __eq__(self, other):
        return self is other


# --------------------------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------------------------


def _skew(a: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


def rotation_matrix(axis, angle_deg: float) -> np.ndarray:
    """The (3, 3) rotation by ``angle_deg`` degrees about the unit ``axis`` (right hand)."""
    a = np.asarray(axis, np.float64)
    a = a / np.linalg.norm(a)
    th = math.radians(angle_deg)
    K = _skew(a)
    return np.eye(3) + math.sin(th) * K + (1.0 - math.cos(th)) * (K @ K)


def _smoother(u: np.ndarray):
    """Smootherstep 6u^5 - 15u^4 + 10u^3 clamped to [0, 1] (C2) and its derivative in u."""
    u = np.clip(u, 0.0, 1.0)
    return u * u * u * (u * (6.0 * u - 15.0) + 10.0), 30.0 * u * u * (1.0 - u) ** 2


def _eye(n: int) -> np.ndarray:
    return np.broadcast_to(np.eye(3), (n, 3, 3)).copy()


# --------------------------------------------------------------------------------------------
