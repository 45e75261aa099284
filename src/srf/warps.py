"""Warps Psi(x, t) -> x* of object space (DESIGN section 8).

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

Command line syntax (shell-safe, nothing to quote)::

    rigid:axis=0/0/1,angle=30,center=0/0/0.1       vectors: components joined by '/'
    twist:rate=0@0,90@1                            keyframes: value@time, joined by ','
    rigid:translate=0/0/0@0,0.2/0/0@1              keyframed vector
    stretch:axis=y,factor=2                        axes also as x, y, z, -x, -y, -z

Angles are in degrees throughout.
"""

from __future__ import annotations

import functools
import json
import math
import tomllib
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from srf._kernels import warps as _kw
from srf.errors import InputError

__all__ = [
    "Warp", "Identity", "Compose", "FunctionWarp", "Keyframes", "Param", "WARPS",
    "Rigid", "Scale", "Stretch", "Shear", "Twist", "Bend", "Taper", "Sinusoid", "FFD", "RBF", "Skin",
    "central_jacobian", "build_warp", "parse_warp", "parse_warps", "load_warps", "warps_from_dict",
    "describe",
    "warp_help", "Deformed", "deform_surfels", "check_degenerate", "rotation_matrix",
    "DET_SINGULAR",
]

#: det(J) at or below this counts as singular (:func:`check_degenerate`).
DET_SINGULAR = 1e-6
# Default central-difference step (object units; objects are about 2 units across).
_EPS = 1e-4
# Rows per block where a warp needs (N, k) temporaries (bend's quadrature).
_CHUNK = 1 << 16

_AXES = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0),
         "-x": (-1.0, 0.0, 0.0), "-y": (0.0, -1.0, 0.0), "-z": (0.0, 0.0, -1.0)}
_COORD = {"x": 0, "y": 1, "z": 2}


# --------------------------------------------------------------------------------------------
# Keyframes
# --------------------------------------------------------------------------------------------


class Keyframes:
    """A parameter keyframed over time: keys (t_k, v_k) with strictly increasing t_k.

    ``values`` are floats or 3-vectors (interpolated per component). Two keys interpolate
    linearly, three or more with a monotone cubic (PCHIP: C1, no overshoot, so a value between
    two keys stays between them); one key is a constant. Before the first and after the last key
    the value is constant. Built by :meth:`make`, which checks the order.
    """

    __slots__ = ("times", "values", "_interp")

    def __init__(self, times: tuple[float, ...], values: tuple):
        self.times = tuple(float(t) for t in times)
        self.values = tuple(values)
        self._interp = None

    @classmethod
    def make(cls, where: str, key: str, pairs) -> "Keyframes":
        """Keyframes from (t, v) pairs; InputError naming ``where`` and ``key`` unless the
        times are finite and strictly increasing."""
        if len(pairs) == 0:
            raise InputError(f"{where}: key {key!r}: keyframes need at least one (time, value) pair")
        times = [float(t) for t, _ in pairs]
        if not all(math.isfinite(t) for t in times):
            raise InputError(f"{where}: key {key!r}: keyframe times must be finite")
        if any(b <= a for a, b in zip(times, times[1:])):
            raise InputError(f"{where}: key {key!r}: keyframes out of order (times must strictly "
                             f"increase, got {', '.join(f'{t:g}' for t in times)})")
        return cls(tuple(times), tuple(v for _, v in pairs))

    def __call__(self, t: float):
        """The value at time t: a float, or a (3,) float64 array for vector keys."""
        vals = np.asarray(self.values, np.float64)
        if len(self.times) == 1:
            return float(vals[0]) if vals.ndim == 1 else vals[0].copy()
        t = min(max(float(t), self.times[0]), self.times[-1])
        if len(self.times) == 2:
            w = (t - self.times[0]) / (self.times[1] - self.times[0])
            out = (1.0 - w) * vals[0] + w * vals[1]
        else:
            if self._interp is None:
                from scipy.interpolate import PchipInterpolator

                self._interp = PchipInterpolator(np.asarray(self.times), vals, axis=0)
            out = np.asarray(self._interp(t), np.float64)
        return float(out) if vals.ndim == 1 else out

    def sample_times(self, per_interval: int = 8) -> list[float]:
        """The key times and ``per_interval - 1`` times inside each interval (for checks)."""
        ts = list(self.times)
        for a, b in zip(self.times, self.times[1:]):
            ts += list(np.linspace(a, b, per_interval + 1)[1:-1])
        return ts

    def __eq__(self, other):
        return isinstance(other, Keyframes) and self.times == other.times and self.values == other.values

    __hash__ = None

    def __repr__(self) -> str:
        return "[" + ", ".join(f"{_fmt(v)}@{t:g}" for t, v in zip(self.times, self.values)) + "]"


def _fmt(v) -> str:
    if isinstance(v, (tuple, list, np.ndarray)):
        return "/".join(f"{float(c):g}" for c in v)
    if isinstance(v, float):
        return f"{v:g}"
    return str(v)


# --------------------------------------------------------------------------------------------
# Parameters
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Param:
    """One warp parameter: its kind, default, range and documentation.

    kinds: ``float`` (keyframable), ``vec3`` (3 numbers, keyframable), ``axis`` (a direction:
    x/y/z/-x/-y/-z or 3 numbers, normalized; keyframable), ``coord`` (x, y or z), ``int``,
    ``choice`` (one of ``choices``), ``str``, ``data`` (structured, file form only).
    Ranges apply to floats (and to every key of keyframed ones): ``lo`` / ``hi`` bounds, open
    when ``lo_open`` / ``hi_open``.
    """

    kind: str
    default: object = None
    doc: str = ""
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    choices: tuple = ()

    def range_text(self) -> str:
        parts = []
        if self.lo is not None:
            parts.append(f"{'>' if self.lo_open else '>='} {self.lo:g}")
        if self.hi is not None:
            parts.append(f"{'<' if self.hi_open else '<='} {self.hi:g}")
        return " and ".join(parts)


def _where(name: str) -> str:
    return f"warp {name!r}"


def _parse_number(where: str, key: str, s: str) -> float:
    try:
        v = float(s)
    except (TypeError, ValueError):
        raise InputError(f"{where}: key {key!r}: cannot parse {s!r} as a number") from None
    if not math.isfinite(v):
        raise InputError(f"{where}: key {key!r}: {s!r} is not a finite number")
    return v


def _number(where: str, key: str, v) -> float:
    if isinstance(v, str):
        return _parse_number(where, key, v.strip())
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise InputError(f"{where}: key {key!r}: expected a number, got {v!r}")
    v = float(v)
    if not math.isfinite(v):
        raise InputError(f"{where}: key {key!r}: {v!r} is not a finite number")
    return v


def _vector(where: str, key: str, v, axis: bool) -> tuple[float, float, float]:
    if isinstance(v, str):
        s = v.strip().lower()
        if axis and s in _AXES:
            return _AXES[s]
        comps = s.split("/")
        if len(comps) != 3:
            hint = "x/y/z, or one of x, y, z, -x, -y, -z" if axis else "x/y/z"
            raise InputError(f"{where}: key {key!r}: expected 3 numbers as {hint}, got {v!r}")
        return tuple(_parse_number(where, key, c) for c in comps)
    if isinstance(v, np.ndarray):
        v = v.tolist()
    if not isinstance(v, (list, tuple)) or len(v) != 3:
        raise InputError(f"{where}: key {key!r}: expected 3 numbers, got {v!r}")
    return tuple(_number(where, key, c) for c in v)


def _is_pairs(v) -> bool:
    """A list of [time, value] pairs (file-form keyframes)?"""
    return (isinstance(v, (list, tuple)) and len(v) > 0
            and all(isinstance(p, (list, tuple)) and len(p) == 2 and not isinstance(p[0], (list, tuple))
                    for p in v))


def _coerce(where: str, key: str, spec: Param, v):
    """Normalize a user value (a CLI string or a parsed JSON/TOML value) for ``spec``.

    Floats -> float or Keyframes of floats; vectors -> 3-tuple or Keyframes of 3-tuples (constant
    axes normalized); coord/choice -> str; int -> int; data -> passed to the warp's own check.
    """
    kind = spec.kind
    if kind in ("float", "vec3", "axis"):
        def one(x):
            return _number(where, key, x) if kind == "float" else _vector(where, key, x, kind == "axis")

        if isinstance(v, str) and "@" in v:
            pairs = []
            for item in v.split(","):
                val, sep, tm = item.rpartition("@")
                if not sep or not val.strip() or not tm.strip():
                    raise InputError(f"{where}: key {key!r}: keyframes are value@time joined by ',', "
                                     f"got {item!r}")
                pairs.append((_parse_number(where, key, tm), one(val)))
            out = Keyframes.make(where, key, pairs)
        elif isinstance(v, str) and "," in v:
            hint = "" if kind == "float" else "; vectors are x/y/z"
            raise InputError(f"{where}: key {key!r}: several values {v!r} (keyframes are "
                             f"value@time{hint})")
        elif _is_pairs(v):
            out = Keyframes.make(where, key, [(_number(where, key, tm), one(val)) for tm, val in v])
        else:
            out = one(v)
        if kind == "axis":
            vals = out.values if isinstance(out, Keyframes) else (out,)
            for x in vals:
                if np.linalg.norm(x) < 1e-12:
                    raise InputError(f"{where}: key {key!r}: an axis must be a non-zero vector")
            if not isinstance(out, Keyframes) and abs(np.linalg.norm(out) - 1.0) > 1e-12:
                # (leave unit vectors bitwise alone, so the file form round-trips)
                out = tuple((np.asarray(out) / np.linalg.norm(out)).tolist())
        if kind == "float":
            vals = out.values if isinstance(out, Keyframes) else (out,)
            for x in vals:
                _check_range(where, key, spec, x)
        return out
    if kind == "coord":
        s = str(v).strip().lower()
        if s not in _COORD:
            raise InputError(f"{where}: key {key!r}: expected x, y or z, got {v!r}")
        return s
    if kind == "int":
        if isinstance(v, str):
            try:
                n = int(v.strip())
            except ValueError:
                raise InputError(f"{where}: key {key!r}: cannot parse {v!r} as an integer") from None
        elif isinstance(v, (int, np.integer)) and not isinstance(v, bool):
            n = int(v)
        else:
            raise InputError(f"{where}: key {key!r}: expected an integer, got {v!r}")
        _check_range(where, key, spec, n)
        return n
    if kind == "choice":
        s = str(v).strip().lower()
        if s not in spec.choices:
            raise InputError(f"{where}: key {key!r}: expected one of {', '.join(spec.choices)}, got {v!r}")
        return s
    if kind == "str":
        if not isinstance(v, str) or not v.strip():
            raise InputError(f"{where}: key {key!r}: expected a non-empty string, got {v!r}")
        return v.strip()
    if kind == "data":
        if isinstance(v, str):
            raise InputError(f"{where}: key {key!r} can only be given in a warp file (JSON or TOML)")
        return v
    raise AssertionError(kind)


def _check_range(where: str, key: str, spec: Param, x: float) -> None:
    lo_bad = spec.lo is not None and (x <= spec.lo if spec.lo_open else x < spec.lo)
    hi_bad = spec.hi is not None and (x >= spec.hi if spec.hi_open else x > spec.hi)
    if lo_bad or hi_bad:
        raise InputError(f"{where}: key {key!r} must be {spec.range_text()}, got {x:g}")


def _evaluate(v, t: float):
    """Evaluate Keyframes anywhere inside v (dicts and lists of them) at time t."""
    if isinstance(v, Keyframes):
        return v(t)
    if isinstance(v, dict):
        return {k: _evaluate(x, t) for k, x in v.items()}
    if isinstance(v, list):
        return [_evaluate(x, t) for x in v]
    if isinstance(v, tuple) and len(v) == 3 and all(isinstance(c, float) for c in v):
        return np.asarray(v, np.float64)
    return v


def _keyframes_in(v) -> list[Keyframes]:
    if isinstance(v, Keyframes):
        return [v]
    if isinstance(v, dict):
        return [k for x in v.values() for k in _keyframes_in(x)]
    if isinstance(v, list):
        return [k for x in v for k in _keyframes_in(x)]
    return []


def _jsonable(v):
    """A parameter value in file form (Keyframes -> [[t, v], ...], tuples -> lists)."""
    if isinstance(v, Keyframes):
        return [[t, list(x) if isinstance(x, tuple) else x] for t, x in zip(v.times, v.values)]
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return v.tolist()
    return v


def _same(a, b) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.array_equal(np.asarray(a), np.asarray(b))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return a == b


# --------------------------------------------------------------------------------------------
# Base classes
# --------------------------------------------------------------------------------------------


def _points(x) -> np.ndarray:
    x = np.asarray(x, np.float64)
    if x.ndim != 2 or x.shape[1] != 3:
        raise InputError(f"warp points must have shape (N, 3), got {x.shape}")
    return x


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
        where = _where(self.name)
        out = {}
        for key, v in params.items():
            if key not in self.PARAMS:
                known = ", ".join(self.PARAMS) or "none"
                raise InputError(f"{where}: unknown key {key!r} (keys: {known})")
            out[key] = _coerce(where, key, self.PARAMS[key], v)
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
        keys = _keyframes_in(self.params)
        times = sorted({tt for k in keys for tt in k.sample_times()}) or [0.0]
        for t in times:
            p = self.at(t)
            self._check_heavy(p, t)

    def at(self, t: float = 0.0) -> dict:
        """Parameters evaluated at time t: floats, (3,) arrays (axes unit length), strings."""
        p = {k: _evaluate(v, t) for k, v in self.params.items()}
        for k, spec in self.PARAMS.items():
            if spec.kind == "axis" and k in p and isinstance(p[k], np.ndarray):
                n = np.linalg.norm(p[k])
                if n < 1e-9:
                    raise InputError(f"{_where(self.name)}: key {k!r}: the keyframed axis passes "
                                     f"through zero at t={t:g}")
                p[k] = p[k] / n
        self._validate(p, t)
        return p

    def _tag(self, t: float) -> str:
        """' (at t=...)' when the warp is keyframed, for error messages."""
        return f" (at t={t:g})" if _keyframes_in(self.params) else ""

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
        return {"name": self.name, **{k: _jsonable(v) for k, v in self.params.items()}}

    def __eq__(self, other):
        return type(self) is type(other) and _same(self.params, other.params)

    __hash__ = None

    def __repr__(self) -> str:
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
        y = _points(x)
        J = np.broadcast_to(np.eye(3), (len(y), 3, 3)).copy()
        for w in self.warps:
            if hasattr(w, "map_and_jacobian"):
                y, Jw = w.map_and_jacobian(y, t)
            else:
                y, Jw = np.asarray(w(y, t), np.float64), np.asarray(w.jacobian(y, t), np.float64)
            J = np.einsum("nij,njk->nik", Jw, J)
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


def _rotations(a: np.ndarray, th: np.ndarray) -> np.ndarray:
    """Rotations (N, 3, 3) by angles th (N,) radians about the unit axis a (3,)."""
    K = _skew(a)
    c, s = np.cos(th)[:, None, None], np.sin(th)[:, None, None]
    return np.eye(3) + s * K + (1.0 - c) * (K @ K)


def _smoother(u: np.ndarray):
    """Smootherstep 6u^5 - 15u^4 + 10u^3 clamped to [0, 1] (C2) and its derivative in u."""
    u = np.clip(u, 0.0, 1.0)
    return u * u * u * (u * (6.0 * u - 15.0) + 10.0), 30.0 * u * u * (1.0 - u) ** 2


def _eye(n: int) -> np.ndarray:
    return np.broadcast_to(np.eye(3), (n, 3, 3)).copy()


# --------------------------------------------------------------------------------------------
# Linear warps
# --------------------------------------------------------------------------------------------


_CENTER = Param("vec3", (0.0, 0.0, 0.0), "fixed point (object units)")


class Rigid(Warp):
    """Rotation by ``angle`` about ``axis`` through ``center``, then ``translate``:
    x* = R (x - c) + c + translate. J = R (det 1)."""

    name = "rigid"
    summary = "rotation about an axis through a center, then a translation"
    analytic_jacobian = True
    PARAMS = {
        "axis": Param("axis", (0.0, 0.0, 1.0), "rotation axis (normalized)"),
        "angle": Param("float", 0.0, "rotation angle, degrees (right hand about axis)"),
        "center": _CENTER,
        "translate": Param("vec3", (0.0, 0.0, 0.0), "translation (object units), applied after the rotation"),
    }

    def _eval(self, x, p, t, jac):
        R = rotation_matrix(p["axis"], p["angle"])
        c = p["center"]
        y = (x - c) @ R.T + c + p["translate"]
        return y, (np.broadcast_to(R, (len(x), 3, 3)).copy() if jac else None)


class _Linear(Warp):
    """x* = c + M (x - c) for a matrix M(p) (subclasses: ``_matrix``)."""

    analytic_jacobian = True

    def _matrix(self, p) -> np.ndarray:
        raise NotImplementedError

    def _eval(self, x, p, t, jac):
        M = self._matrix(p)
        c = p["center"]
        return c + (x - c) @ M.T, (np.broadcast_to(M, (len(x), 3, 3)).copy() if jac else None)


_POS = dict(lo=0.0, lo_open=True)


class Scale(_Linear):
    """Scaling about ``center`` by s * (sx, sy, sz): x* = c + diag(s sx, s sy, s sz)(x - c)."""

    name = "scale"
    summary = "uniform (s) or per-axis (sx, sy, sz) scaling about a center"
    PARAMS = {
        "s": Param("float", 1.0, "uniform factor (multiplies sx, sy, sz)", **_POS),
        "sx": Param("float", 1.0, "factor along x", **_POS),
        "sy": Param("float", 1.0, "factor along y", **_POS),
        "sz": Param("float", 1.0, "factor along z", **_POS),
        "center": _CENTER,
    }

    def _matrix(self, p):
        return np.diag(p["s"] * np.array([p["sx"], p["sy"], p["sz"]]))


class Stretch(_Linear):
    """Stretch by ``factor`` along ``axis`` about ``center`` (factor 2 = a 2:1 stretch):
    x* = x + (factor - 1) ((x - c) . a) a. J = I + (factor - 1) a a^T, det = factor."""

    name = "stretch"
    summary = "anisotropic stretch by a factor along an axis"
    PARAMS = {
        "factor": Param("float", 1.0, "stretch factor along the axis", **_POS),
        "axis": Param("axis", (0.0, 0.0, 1.0), "stretch direction"),
        "center": _CENTER,
    }

    def _matrix(self, p):
        a = p["axis"]
        return np.eye(3) + (p["factor"] - 1.0) * np.outer(a, a)


class Shear(_Linear):
    """Shear: coordinate ``along`` moves by k times coordinate ``by`` (relative to ``center``):
    e.g. x* = x + k (z - c_z). J = I + k e_along e_by^T, det = 1."""

    name = "shear"
    summary = "x += k * z style shear"
    PARAMS = {
        "k": Param("float", 0.0, "shear factor (displacement per unit of 'by')"),
        "along": Param("coord", "x", "coordinate displaced (x, y or z)"),
        "by": Param("coord", "z", "coordinate the displacement is proportional to"),
        "center": _CENTER,
    }

    def _setup(self):
        if self.params["along"] == self.params["by"]:
            raise InputError(f"{_where(self.name)}: key 'by' must differ from 'along' "
                             f"(both {self.params['by']!r})")

    def _matrix(self, p):
        M = np.eye(3)
        M[_COORD[p["along"]], _COORD[p["by"]]] += p["k"]
        return M


# --------------------------------------------------------------------------------------------
# Twist, bend, taper, sinusoid
# --------------------------------------------------------------------------------------------


class Twist(Warp):
    """Rotation about ``axis`` through ``center`` by an angle proportional to the coordinate
    along the axis: theta(x) = rate * ((x - c) . a), ``rate`` in degrees per unit length.

    ``angle`` is the alternative: the total twist between the planes s = -1 and s = +1 (the
    extent of the unit sphere, which holds every object), i.e. rate = angle / 2. Give one.
    J = R(theta) + rate (a x (x* - c)) a^T, det = 1 (volume preserving).
    """

    name = "twist"
    summary = "rotation about an axis by an angle growing along the axis"
    analytic_jacobian = True
    PARAMS = {
        "rate": Param("float", None, "twist per unit length along the axis, degrees (default 0)"),
        "angle": Param("float", None, "total twist between s = -1 and s = +1, degrees (rate = angle / 2)"),
        "axis": Param("axis", (0.0, 0.0, 1.0), "twist axis"),
        "center": _CENTER,
    }

    def _setup(self):
        if "rate" in self.params and "angle" in self.params:
            raise InputError(f"{_where(self.name)}: key 'angle': give rate or angle, not both")

    def _rate(self, p) -> float:
        """Radians per unit length."""
        if "angle" in p:
            return math.radians(p["angle"]) / 2.0
        return math.radians(p.get("rate", 0.0))

    def _eval(self, x, p, t, jac):
        a, c, k = p["axis"], p["center"], self._rate(p)
        r = x - c
        R = _rotations(a, k * (r @ a))
        yc = np.einsum("nij,nj->ni", R, r)
        if not jac:
            return yc + c, None
        J = R + k * np.cross(a, yc)[:, :, None] * a[None, None, :]
        return yc + c, J


# 16-point Gauss-Legendre on [0, 1] for the bend's centerline (the integrand is entire).
_GL_X, _GL_W = np.polynomial.legendre.leggauss(16)
_GL_X, _GL_W = 0.5 * (_GL_X + 1.0), 0.5 * _GL_W
# Intervals of the bend's centerline table (cubic Hermite: error ~ h^4 / 384 ~ 1e-16 here).
_BEND_TABLE = 2048


class Bend(Warp):
    """A C1 bend of the z axis in the plane of azimuth ``direction`` (Barr's bend, smoothed).

    In the rotated frame x' = Rz(-direction) x, the axis x' = y' = 0 becomes a planar curve whose
    tangent turns from +z toward +x' by theta(z) = angle * smoothstep((z - z0) / (z1 - z0)) over
    [z0, z1]; below z0 nothing moves, above z1 the object continues rigidly along the final
    tangent. A point maps to C(z) + x' N(z) + y' e_y (N = the turned +x'), so cross-sections
    stay rigid and perpendicular to the curve. The smoothstep makes the curvature
    kappa(z) = dtheta/dz vanish at z0 and z1, so the map is C1 (Barr's constant-curvature bend
    has a Jacobian jump there).

    det J = 1 - x' kappa(z), with kappa at most 1.5 * angle / (z1 - z0) (radians): orientation
    is preserved where x' < (z1 - z0) / (1.5 * angle) on the bending side, e.g. x' < 0.51 at
    120 degrees over the default range (the doll reaches x' = 0.4). The centerline C(z) has no
    closed form: it is tabulated on 2048 intervals (16-point Gauss-Legendre each) and
    interpolated by cubic Hermite with the exact tangent, to about 1e-15.
    """

    name = "bend"
    summary = "C1 bend of the z axis toward an azimuth"
    analytic_jacobian = True
    PARAMS = {
        "angle": Param("float", 0.0, "total bend over [z0, z1], degrees (positive bends toward the azimuth)",
                       lo=-180.0, hi=180.0),
        "z0": Param("float", -0.8, "start of the bending range (z, object units); fixed below"),
        "z1": Param("float", 0.8, "end of the bending range; rigid above"),
        "direction": Param("float", 0.0, "azimuth of the bending plane, degrees (0 bends toward +x, 90 toward +y)"),
    }

    def _validate(self, p, t):
        if not p["z1"] > p["z0"]:
            raise InputError(f"{_where(self.name)}: key 'z1' must be > z0 ({p['z0']:g}), got "
                             f"{p['z1']:g}{self._tag(t)}")

    def _table_cache(self, p):
        key = (p["angle"], p["z0"], p["z1"])
        if getattr(self, "_tab_key", None) != key:
            self._tab_key, self._tab = key, self._table(p)
        return self._tab

    def _eval(self, x, p, t, jac):
        y = np.empty_like(x)
        J = np.empty((len(x), 3, 3)) if jac else None
        for s in range(0, len(x), _CHUNK):
            sl = slice(s, s + _CHUNK)
            yy, JJ = self._block(x[sl], p, jac)
            y[sl] = yy
            if jac:
                J[sl] = JJ
        return y, J

    @staticmethod
    def _table(p):
        """Centerline nodes z_i (K+1,), C_i (K+1, 2) as (x, z), tangent angles theta_i."""
        z0, z1 = p["z0"], p["z1"]
        Th = math.radians(p["angle"])
        zi = np.linspace(z0, z1, _BEND_TABLE + 1)
        h = zi[1] - zi[0]
        us = ((zi[:-1, None] + h * _GL_X[None, :]) - z0) / (z1 - z0)
        ths = Th * us * us * (3.0 - 2.0 * us)
        seg = h * np.stack([np.sin(ths) @ _GL_W, np.cos(ths) @ _GL_W], 1)
        C = np.concatenate([[[0.0, z0]], np.cumsum(seg, axis=0)])
        C[1:, 1] += z0
        ui = (zi - z0) / (z1 - z0)
        return zi, C, Th * ui * ui * (3.0 - 2.0 * ui)

    def _block(self, x, p, jac):
        phi = math.radians(p["direction"])
        cp, sp = math.cos(phi), math.sin(phi)
        Rz = np.array([[cp, -sp, 0.0], [sp, cp, 0.0], [0.0, 0.0, 1.0]])
        xl = x @ Rz  # rows of Rz^T x: the bending-plane frame
        X, Y, Z = xl[:, 0], xl[:, 1], xl[:, 2]
        z0, z1 = p["z0"], p["z1"]
        L = z1 - z0
        Th = math.radians(p["angle"])
        zc = np.clip(Z, z0, z1)
        u = (zc - z0) / L
        th = Th * u * u * (3.0 - 2.0 * u)
        kappa = (Th / L) * 6.0 * u * (1.0 - u)
        # centerline C(zc) = (0, 0, z0) + int_z0^zc (sin theta, 0, cos theta) dz: cubic
        # Hermite on the table, with the exact tangent as the nodes' derivatives
        zi, Ci, thi = self._table_cache(p)
        h = zi[1] - zi[0]
        i = np.minimum(((zc - z0) / h).astype(np.int64), _BEND_TABLE - 1)
        s = (zc - zi[i]) / h
        h00, h10 = (1.0 + 2.0 * s) * (1.0 - s) ** 2, s * (1.0 - s) ** 2
        h01, h11 = s * s * (3.0 - 2.0 * s), s * s * (s - 1.0)
        t0 = np.stack([np.sin(thi[i]), np.cos(thi[i])], 1)
        t1 = np.stack([np.sin(thi[i + 1]), np.cos(thi[i + 1])], 1)
        Cc = (h00[:, None] * Ci[i] + (h * h10)[:, None] * t0 + h01[:, None] * Ci[i + 1]
              + (h * h11)[:, None] * t1)
        Cx, Cz = Cc[:, 0], Cc[:, 1]
        st, ct = np.sin(th), np.cos(th)
        dz = Z - zc  # beyond the range: continue along the tangent
        out = np.stack([Cx + X * ct + dz * st, Y, Cz - X * st + dz * ct], axis=1)
        y = out @ Rz.T
        if not jac:
            return y, None
        # local columns d/dx' = N, d/dy' = e_y, d/dz = (1 - x' kappa) T; in world axes
        # J = (Rz N) ex^T + ey ey^T + (1 - x' kappa) (Rz T) ez^T with ex, ey = Rz's columns
        f = 1.0 - X * kappa
        ex, ey = Rz[:, 0], Rz[:, 1]
        RN = np.stack([ct * cp, ct * sp, -st], 1)
        RT = np.stack([st * cp, st * sp, ct], 1) * f[:, None]
        J = RN[:, :, None] * ex[None, None, :] + np.outer(ey, ey)[None]
        J[:, :, 2] += RT
        return y, J


class Taper(Warp):
    """Scale the coordinates perpendicular to ``axis`` by f(s) = 1 + k (s - z0), s = x . axis:
    x* = s a + f(s) (x - s a). J = a a^T + f (I - a a^T) + k (x - s a) a^T, det = f^2.

    k is limited so that f > 0 on s in [-1, 1] (the unit sphere's extent).
    """

    name = "taper"
    summary = "scale x, y by 1 + k (z - z0)"
    analytic_jacobian = True
    PARAMS = {
        "k": Param("float", 0.0, "taper rate (relative scale change per unit length)"),
        "z0": Param("float", 0.0, "coordinate along the axis where the scale is 1", lo=-1.0, hi=1.0),
        "axis": Param("axis", (0.0, 0.0, 1.0), "taper axis (through the origin)"),
    }

    def _validate(self, p, t):
        k, z0 = p["k"], p["z0"]
        if min(1.0 + k * (-1.0 - z0), 1.0 + k * (1.0 - z0)) <= 0.0:
            raise InputError(f"{_where(self.name)}: key 'k': the scale 1 + k (s - z0) must stay > 0 "
                             f"for s in [-1, 1] (k = {k:g}, z0 = {z0:g}){self._tag(t)}")

    def _eval(self, x, p, t, jac):
        a, k = p["axis"], p["k"]
        s = x @ a
        xp = x - s[:, None] * a
        f = 1.0 + k * (s - p["z0"])
        y = s[:, None] * a + f[:, None] * xp
        if not jac:
            return y, None
        aa = np.outer(a, a)
        J = aa + f[:, None, None] * (np.eye(3) - aa) + k * xp[:, :, None] * a[None, None, :]
        return y, J


class Sinusoid(Warp):
    """The paper's sinusoidal warp (its formula is not given; this is ours):
    x* = x + amplitude * d * sin(2 pi (s - s0) / wavelength + phase + 2 pi speed t), s = x . along.

    J = I + amplitude (2 pi / wavelength) cos(...) d along^T, det = 1 + (same) (d . along):
    orientation is preserved for any directions when 2 pi |amplitude| / wavelength < 1, which is
    required (for d perpendicular to along, the default, det = 1 and the bound limits the shear
    of the surfel axes).
    """

    name = "sinusoid"
    summary = "sinusoidal displacement wave"
    analytic_jacobian = True
    PARAMS = {
        "amplitude": Param("float", 0.08, "displacement amplitude (object units); 2 pi |a| / wavelength < 1"),
        "wavelength": Param("float", 1.2, "wavelength along 'along' (object units)", **_POS),
        "phase": Param("float", 0.0, "phase, degrees"),
        "speed": Param("float", 0.0, "wave speed, cycles per unit of t (the phase advances 360 * speed * t degrees)"),
        "s0": Param("float", 0.0, "coordinate along 'along' where the phase is 'phase'"),
        "direction": Param("axis", (1.0, 0.0, 0.0), "displacement direction d"),
        "along": Param("axis", (0.0, 0.0, 1.0), "direction the wave travels along"),
    }

    def _validate(self, p, t):
        g = 2.0 * math.pi * abs(p["amplitude"]) / p["wavelength"]
        if not g < 1.0:
            raise InputError(f"{_where(self.name)}: key 'amplitude': 2 pi |amplitude| / wavelength = "
                             f"{g:.4g} must be < 1 (orientation preserving){self._tag(t)}")

    def _eval(self, x, p, t, jac):
        d, a, lam = p["direction"], p["along"], p["wavelength"]
        w = 2.0 * math.pi / lam
        arg = w * (x @ a - p["s0"]) + math.radians(p["phase"]) + 2.0 * math.pi * p["speed"] * t
        y = x + p["amplitude"] * np.sin(arg)[:, None] * d
        if not jac:
            return y, None
        g = p["amplitude"] * w * np.cos(arg)
        return y, np.eye(3) + g[:, None, None] * np.outer(d, a)[None]


# --------------------------------------------------------------------------------------------
# Free-form deformation
# --------------------------------------------------------------------------------------------


def _bernstein(n: int, u: np.ndarray) -> np.ndarray:
    """Bernstein basis of degree n at u (N,) -> (N, n + 1)."""
    i = np.arange(n + 1)
    coef = np.array([math.comb(n, k) for k in i], np.float64)
    return coef * u[:, None] ** i * (1.0 - u[:, None]) ** (n - i)


def _bernstein_d(n: int, u: np.ndarray) -> np.ndarray:
    """d/du of the Bernstein basis of degree n -> (N, n + 1)."""
    if n == 0:
        return np.zeros((len(u), 1))
    b = _bernstein(n - 1, u)
    z = np.zeros((len(u), 1))
    return n * (np.concatenate([z, b], 1) - np.concatenate([b, z], 1))


class FFD(Warp):
    """Free-form deformation (Sederberg & Parry): a Bernstein lattice of nx x ny x nz control
    points spanning the box [lo, hi], displaced by D_ijk (object units):
    x* = x + weight * sum_ijk B_i(u) B_j(v) B_k(w) D_ijk, (u, v, w) = (x - lo) / (hi - lo).

    Displacements come from ``displacements`` (file form: nested lists of shape (nx, ny, nz, 3),
    index i along x) or, without it, at random: ``amplitude * U(-1, 1)`` per component from
    ``numpy.random.default_rng(seed)``. Points outside the box move by the displacement at the
    nearest box point (the clamped lattice coordinates), so the warp is continuous everywhere
    and C-infinity inside, but its Jacobian jumps across the box faces where the displacement
    changes across them. Construction fails when the lattice folds (det J <= 0) on a 9^3 grid of
    the box.
    """

    name = "ffd"
    summary = "Bernstein lattice free-form deformation"
    analytic_jacobian = True
    PARAMS = {
        "res": Param("int", None, "control points per axis (default 3)", lo=2, hi=8),
        "nx": Param("int", None, "control points along x (default res)", lo=2, hi=8),
        "ny": Param("int", None, "control points along y (default res)", lo=2, hi=8),
        "nz": Param("int", None, "control points along z (default res)", lo=2, hi=8),
        "lo": Param("vec3", (-1.0, -1.0, -1.0), "lattice box minimum corner"),
        "hi": Param("vec3", (1.0, 1.0, 1.0), "lattice box maximum corner"),
        "amplitude": Param("float", None, "random form: largest displacement component (default 0.1)", lo=0.0, hi=1.0),
        "seed": Param("int", None, "random form: seed of numpy's default_rng (default 0)", lo=0),
        "displacements": Param("data", None, "file form: control point displacements, shape (nx, ny, nz, 3)"),
        "weight": Param("float", 1.0, "multiplies all displacements (keyframe it to animate)"),
    }

    def _setup(self):
        where, p = _where(self.name), self.params
        if isinstance(p["lo"], Keyframes) or isinstance(p["hi"], Keyframes):
            raise InputError(f"{where}: key 'lo': the lattice box cannot be keyframed")
        self._lo, self._hi = np.asarray(p["lo"]), np.asarray(p["hi"])
        if not np.all(self._hi > self._lo):
            raise InputError(f"{where}: key 'hi' must exceed 'lo' in every coordinate")
        res = p.get("res", 3)
        self._n = tuple(p.get(k, res) for k in ("nx", "ny", "nz"))
        if "displacements" in p:
            if "amplitude" in p or "seed" in p:
                raise InputError(f"{where}: key 'displacements': give displacements or amplitude/seed, not both")
            try:
                D = np.asarray(p["displacements"], np.float64)
            except (TypeError, ValueError):
                raise InputError(f"{where}: key 'displacements': not a regular array of numbers") from None
            if D.ndim != 4 or D.shape[3] != 3 or not 2 <= min(D.shape[:3]) <= max(D.shape[:3]) <= 8:
                raise InputError(f"{where}: key 'displacements' must have shape (nx, ny, nz, 3) with "
                                 f"2..8 points per axis, got {D.shape}")
            if any(k in p for k in ("res", "nx", "ny", "nz")) and D.shape[:3] != self._n:
                raise InputError(f"{where}: key 'displacements': shape {D.shape[:3]} does not match "
                                 f"the lattice size {self._n}")
            if not np.all(np.isfinite(D)):
                raise InputError(f"{where}: key 'displacements': non-finite values")
            self._n = D.shape[:3]
        else:
            if isinstance(p.get("amplitude"), Keyframes):
                raise InputError(f"{where}: key 'amplitude' cannot be keyframed (keyframe 'weight' instead)")
            amp = p.get("amplitude", 0.1)
            rng = np.random.default_rng(p.get("seed", 0))
            D = amp * rng.uniform(-1.0, 1.0, (*self._n, 3))
        self._D = D

    def _eval(self, x, p, t, jac):
        ext = self._hi - self._lo
        u = (x - self._lo) / ext
        uc = np.clip(u, 0.0, 1.0)
        B = [_bernstein(n - 1, uc[:, k]) for k, n in enumerate(self._n)]
        wgt = p["weight"]
        y = x + wgt * np.einsum("ni,nj,nk,ijkc->nc", B[0], B[1], B[2], self._D, optimize=True)
        if not jac:
            return y, None
        inside = (u > 0.0) & (u < 1.0)  # clamped coordinates do not vary
        dB = [_bernstein_d(n - 1, uc[:, k]) * (inside[:, k] / ext[k])[:, None] for k, n in enumerate(self._n)]
        J = _eye(len(x))
        J[:, :, 0] += wgt * np.einsum("ni,nj,nk,ijkc->nc", dB[0], B[1], B[2], self._D, optimize=True)
        J[:, :, 1] += wgt * np.einsum("ni,nj,nk,ijkc->nc", B[0], dB[1], B[2], self._D, optimize=True)
        J[:, :, 2] += wgt * np.einsum("ni,nj,nk,ijkc->nc", B[0], B[1], dB[2], self._D, optimize=True)
        return y, J

    def _check_heavy(self, p, t):
        g = [np.linspace(self._lo[k], self._hi[k], 9) for k in range(3)]
        pts = np.stack(np.meshgrid(*g, indexing="ij"), -1).reshape(-1, 3)
        det = np.linalg.det(self._eval(pts, p, t, True)[1])
        if not det.min() > DET_SINGULAR:
            key = "displacements" if "displacements" in self.params else "amplitude"
            raise InputError(f"{_where(self.name)}: key {key!r}: the lattice folds space (min det J = "
                             f"{det.min():.3g} in the box{self._tag(t)}); use smaller displacements")


# --------------------------------------------------------------------------------------------
# Handle-driven RBF warp
# --------------------------------------------------------------------------------------------


def _wendland(r: np.ndarray, R: float):
    """Wendland's C2 kernel phi(r) = (1 - q)^4_+ (4 q + 1), q = r / R, and phi'(r) / r (finite
    at r = 0: -20 (1 - q)^3_+ / R^2)."""
    q = np.clip(r / R, 0.0, 1.0)
    om = 1.0 - q
    return om ** 4 * (4.0 * q + 1.0), -20.0 * om ** 3 / (R * R)


# a single handle keeps det J > 0 for |d| < this * radius (max |grad phi| = 2.109 / R)
_RBF_SAFE = 1.0 / (20.0 * 0.25 * 0.75 ** 3)


class RBF(Warp):
    """Handle-driven smooth warp: handles with rest centers c_i move by displacements d_i.

    x* = x + sum_j phi(|x - c_j|) w_j with Wendland's compactly supported C2 kernel phi of
    ``radius`` (zero beyond it), the weights w solved from phi(|c_i - c_j|) w = d so that
    each handle moves exactly by d_i. J = I + sum_j w_j grad phi_j^T.

    Command line form: one handle, ``rbf:x=..,y=..,z=..,dx=..,dy=..,dz=..,radius=0.4``
    (displacements keyframable); file form: ``handles = [{center = [x, y, z], displacement =
    [dx, dy, dz] or keyframes}, ...]``. For one handle det J > 0 exactly when
    |d| < 0.474 radius; construction checks det J > 0 at a sample of points in every handle's
    support (a 7^3 grid of its ball and the handles) at every key time and between keys, and
    refuses a warp that folds.
    """

    name = "rbf"
    summary = "handles moved by displacements, smooth compact-support interpolation"
    analytic_jacobian = True
    PARAMS = {
        "radius": Param("float", 0.4, "kernel support radius (object units)", lo=0.0, hi=10.0, lo_open=True),
        "x": Param("float", None, "command line handle: rest center x (default 0)"),
        "y": Param("float", None, "rest center y"),
        "z": Param("float", None, "rest center z"),
        "dx": Param("float", None, "command line handle: displacement x (default 0)"),
        "dy": Param("float", None, "displacement y"),
        "dz": Param("float", None, "displacement z"),
        "handles": Param("data", None, "file form: list of {center = [x, y, z], displacement = [dx, dy, dz]}"),
    }
    _HANDLE = {"center": Param("vec3", None, "rest position"), "displacement": Param("vec3", (0.0, 0.0, 0.0), "")}

    def _setup(self):
        where, p = _where(self.name), self.params
        single = [k for k in ("x", "y", "z", "dx", "dy", "dz") if k in p]
        if isinstance(p["radius"], Keyframes):
            raise InputError(f"{where}: key 'radius' cannot be keyframed (the weights are solved once)")
        if "handles" in p:
            if single:
                raise InputError(f"{where}: key {single[0]!r}: give handles or x/y/z/dx/dy/dz, not both")
            hs = p["handles"]
            if not isinstance(hs, list) or not hs:
                raise InputError(f"{where}: key 'handles' must be a non-empty list of tables")
            norm = []
            for i, h in enumerate(hs):
                hw = f"{where}: handle {i}"
                if not isinstance(h, dict):
                    raise InputError(f"{hw}: expected a table with center and displacement")
                for k in h:
                    if k not in self._HANDLE:
                        raise InputError(f"{hw}: unknown key {k!r} (keys: center, displacement)")
                if "center" not in h:
                    raise InputError(f"{hw}: key 'center' is required")
                c = _coerce(hw, "center", self._HANDLE["center"], h["center"])
                if isinstance(c, Keyframes):
                    raise InputError(f"{hw}: key 'center' cannot be keyframed (it is a rest position)")
                d = _coerce(hw, "displacement", self._HANDLE["displacement"], h.get("displacement", (0.0, 0.0, 0.0)))
                norm.append({"center": c, "displacement": d})
            p["handles"] = norm
            centers = np.array([h["center"] for h in norm])
        else:
            for k in ("x", "y", "z"):
                if isinstance(p.get(k), Keyframes):
                    raise InputError(f"{where}: key {k!r} cannot be keyframed (it is a rest position)")
            centers = np.array([[p.get("x", 0.0), p.get("y", 0.0), p.get("z", 0.0)]])
        self._c = centers
        Rr = p["radius"]
        Phi = _wendland(np.linalg.norm(centers[:, None] - centers[None], axis=-1), Rr)[0]
        # Wendland's phi_{3,1} is positive definite in 3D; near-coincident handles make it singular
        if np.linalg.cond(Phi) > 1e10:
            raise InputError(f"{where}: key 'handles': two handles (nearly) coincide")
        self._Phi_inv = np.linalg.inv(Phi)

    def _displacements(self, p) -> np.ndarray:
        if "handles" in p:
            return np.array([h["displacement"] for h in p["handles"]], np.float64)
        return np.array([[p.get("dx", 0.0), p.get("dy", 0.0), p.get("dz", 0.0)]])

    def _eval(self, x, p, t, jac):
        W = self._Phi_inv @ self._displacements(p)  # (H, 3)
        diff = x[:, None, :] - self._c[None]        # (N, H, 3)
        phi, dphi_r = _wendland(np.linalg.norm(diff, axis=-1), p["radius"])
        y = x + phi @ W
        if not jac:
            return y, None
        grad = dphi_r[:, :, None] * diff            # (N, H, 3)
        return y, np.eye(3) + np.einsum("hi,nhk->nik", W, grad)

    def _check_heavy(self, p, t):
        R = p["radius"]
        g = np.linspace(-R, R, 7)
        cube = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
        ball = cube[np.linalg.norm(cube, axis=1) <= R]
        pts = (self._c[:, None, :] + ball[None]).reshape(-1, 3)
        det = np.linalg.det(self._eval(pts, p, t, True)[1])
        if not det.min() > DET_SINGULAR:
            i = int(np.argmin(det)) // len(ball)
            raise InputError(
                f"{_where(self.name)}: key 'radius': the warp folds space near handle {i} (det J = "
                f"{det.min():.3g}{self._tag(t)}); use a larger radius or smaller displacements "
                f"(one handle is safe for |d| < {_RBF_SAFE:.3f} radius)")


# --------------------------------------------------------------------------------------------
# Linear-blend skinning
# --------------------------------------------------------------------------------------------

# The builtin doll (srf.capture.scenes._build_doll, lifted by +0.05 in z): left arm capsule from
# the shoulder (0, 0.14, 0.30) (radius 0.052) to the hand (0.05, 0.255, -0.02) (radius 0.04);
# the body is a surface of revolution about +Z with this radius profile (monotone cubic).
_DOLL_SHOULDER = np.array([0.0, 0.14, 0.30])
_DOLL_HAND = np.array([0.05, 0.255, -0.02])
_DOLL_BODY_Z = np.array([-0.64, -0.55, -0.40, -0.22, -0.08, 0.0, 0.10, 0.19, 0.26, 0.31, 0.35, 0.44]) + 0.05
_DOLL_BODY_R = np.array([0.335, 0.318, 0.265, 0.195, 0.14, 0.125, 0.138, 0.148, 0.138, 0.10, 0.055, 0.05])
# The rig (tuned on the doll's surface, DESIGN 8 / docs/warps.md): the pivot sits at the top
# outer edge of the shoulder so that the shoulder top, which the raised arm compresses, is near
# it; the weight ramps in along the bone over s in [-0.05, 0.12] from the capsule's top center;
# full weight within 0.072 of the bone segment (the arm's radius 0.052 plus 0.02, as far as
# impostor surfels stray from the mesh), none beyond 0.122 (the head is 0.143 away); none inside
# the torso, full 0.015 outside it (the hanging arm clears the dress by >= 0.0166 beyond 0.15 of
# the shoulder, so it moves rigidly there).
_DOLL_PIVOT = _DOLL_SHOULDER + np.array([0.0, 0.045, -0.02])
_DOLL_RIG = {"radius": 0.072, "falloff": 0.05, "ramp": (-0.05, 0.12)}
_DOLL_TORSO_BAND = 0.015


@functools.lru_cache(maxsize=1)
def _doll_torso_profile():
    from scipy.interpolate import PchipInterpolator

    f = PchipInterpolator(_DOLL_BODY_Z, _DOLL_BODY_R)
    return f, f.derivative()


def _doll_torso_mask(x: np.ndarray):
    """0 inside the doll's torso, 1 beyond 0.015 outside it (C2 in the radial gap): (N,), (N, 3)."""
    r, dr = _doll_torso_profile()
    rho = np.hypot(x[:, 0], x[:, 1])
    z = np.clip(x[:, 2], _DOLL_BODY_Z[0], _DOLL_BODY_Z[-1])
    m, dm = _smoother((rho - r(z)) / _DOLL_TORSO_BAND)
    safe = np.maximum(rho, 1e-12)
    inrange = (x[:, 2] > _DOLL_BODY_Z[0]) & (x[:, 2] < _DOLL_BODY_Z[-1])
    g = np.stack([x[:, 0] / safe, x[:, 1] / safe, -dr(z) * inrange], 1)
    return m, (dm / _DOLL_TORSO_BAND)[:, None] * g


def _doll_bones(arm: str) -> list[dict]:
    bones = []
    for side in (("left", "right") if arm == "both" else (arm,)):
        m = np.array([1.0, 1.0 if side == "left" else -1.0, 1.0])  # the right arm mirrors y
        bones.append({
            "name": f"arm_{side}", "joint": tuple(_DOLL_PIVOT * m),
            # raising either arm outward: +X lifts the +Y arm, -X the -Y arm
            "axis": (1.0, 0.0, 0.0) if side == "left" else (-1.0, 0.0, 0.0),
            "head": tuple(_DOLL_SHOULDER * m), "tail": tuple(_DOLL_HAND * m),
            **_DOLL_RIG,
        })
    return bones


class Skin(Warp):
    """Linear-blend skinning: x* = w_root x + sum_b w_b(x) T_b(t) x.

    Each bone b rotates by ``angle`` (degrees, keyframable) about ``axis`` through its ``joint``
    (after its ``parent``'s motion, if any): T_b = T_parent o Rot(axis, angle, joint). Its raw
    influence f_b(x) = A(s) * F(d) is C1 in rest space: d = distance to the bone segment
    [head, tail] (head defaults to the joint), F = 1 within ``radius``, falling to 0 at
    radius + ``falloff`` (smootherstep); s = (x - head) . (tail - head)/|tail - head|, A ramps 0 ->
    1 over s in ``ramp`` = [s0, s1] (default: no ramp). Weights w_b = f_b / D, w_root =
    prod(1 - f_b) / D with D = prod(1 - f_b) + sum f_b, so they sum to 1, are 1 on a bone where
    its f is 1 and no other bone reaches, and the rest stays put with the root.
    J = w_root I + sum w_b M_b + sum (T_b x - x) grad w_b^T (closed form).

    Builtin rig ``rig=doll``: ``arm`` = left (+Y), right or both, ``angle`` in [0, 150] degrees
    raises the arm(s) outward and up, rotating about +X (left; -X right) at a pivot at the top
    outer edge of the shoulder, (0, +-0.185, 0.28). The doll's weights also vanish inside its
    torso (a band 0.015 wide outside the dress surface), so the dress next to the hanging arm
    never moves and the arm moves rigidly beyond 0.15 of its shoulder. det J > 0 on the whole doll
    surface up to about 120 degrees; beyond, LBS's collapse at half weights folds a little of
    the shoulder (reported by :func:`check_degenerate`).
    """

    name = "skin"
    summary = "linear-blend skinning with bones (builtin: the doll's arm lift)"
    analytic_jacobian = True
    PARAMS = {
        "rig": Param("choice", None, "builtin bone set (doll)", choices=("doll",)),
        "arm": Param("choice", None, "doll rig: which arm (left = +Y, right, both; default left)",
                     choices=("left", "right", "both")),
        "angle": Param("float", None, "doll rig: arm lift, degrees (default 0)", lo=0.0, hi=150.0),
        "bones": Param("data", None, "file form: list of bones (joint, axis, angle, tail, ...)"),
    }
    _BONE = {
        "name": Param("str", None, "bone name (for parent references)"),
        "joint": Param("vec3", None, "rotation center (rest position)"),
        "axis": Param("axis", (1.0, 0.0, 0.0), "rotation axis"),
        "angle": Param("float", 0.0, "rotation angle, degrees"),
        "head": Param("vec3", None, "bone segment start (default: the joint)"),
        "tail": Param("vec3", None, "bone segment end (required)"),
        "radius": Param("float", 0.05, "full influence within this distance of the segment", lo=0.0),
        "falloff": Param("float", 0.05, "influence falls to 0 over this distance beyond radius", lo=0.0, lo_open=True),
        "ramp": Param("data", None, "[s0, s1]: influence ramps in along the bone from s0 to s1 (lengths from head)"),
        "parent": Param("str", None, "name of an earlier bone whose motion this bone follows"),
    }

    def _setup(self):
        where, p = _where(self.name), self.params
        doll_keys = [k for k in ("arm", "angle") if k in p]
        if "rig" in p:
            if "bones" in p:
                raise InputError(f"{where}: key 'bones': give rig or bones, not both")
            p.setdefault("arm", "left")
            p.setdefault("angle", 0.0)
            raw = _doll_bones(p["arm"])
            self._mask = _doll_torso_mask
        elif "bones" in p:
            if doll_keys:
                raise InputError(f"{where}: key {doll_keys[0]!r} belongs to rig=doll; give each bone its angle")
            raw = p["bones"]
            self._mask = None
        elif doll_keys:
            raise InputError(f"{where}: key {doll_keys[0]!r} needs rig=doll")
        else:
            raise InputError(f"{where}: key 'rig': give rig=doll or bones (file form)")
        if not isinstance(raw, list) or not raw:
            raise InputError(f"{where}: key 'bones' must be a non-empty list of tables")
        self._bones = [self._bone(i, b, raw) for i, b in enumerate(raw)]
        if "bones" in p:
            p["bones"] = [{k: v for k, v in b.items() if not k.startswith("_")} for b in self._bones]

    def _bone(self, i: int, b, raw) -> dict:
        bw = f"{_where(self.name)}: bone {i}"
        if not isinstance(b, dict):
            raise InputError(f"{bw}: expected a table")
        out = {}
        for k, v in b.items():
            if k not in self._BONE:
                raise InputError(f"{bw}: unknown key {k!r} (keys: {', '.join(self._BONE)})")
            out[k] = _coerce(bw, k, self._BONE[k], v)
        for k in ("joint", "tail"):
            if k not in out:
                raise InputError(f"{bw}: key {k!r} is required")
        for k in ("joint", "head", "tail"):
            if isinstance(out.get(k), Keyframes):
                raise InputError(f"{bw}: key {k!r} cannot be keyframed (it is a rest position)")
        for k, spec in self._BONE.items():
            if k not in out and spec.default is not None:
                out[k] = spec.default
        out.setdefault("head", out["joint"])
        for k in ("radius", "falloff"):
            if isinstance(out[k], Keyframes):
                raise InputError(f"{bw}: key {k!r} cannot be keyframed (weights live in rest space)")
        head, tail = np.asarray(out["head"]), np.asarray(out["tail"])
        L = float(np.linalg.norm(tail - head))
        if L < 1e-9:
            raise InputError(f"{bw}: key 'tail' must differ from the head")
        ramp = out.get("ramp")
        if ramp is not None:
            try:
                r0, r1 = (_number(bw, "ramp", v) for v in ramp)
            except (TypeError, ValueError):
                raise InputError(f"{bw}: key 'ramp' must be two numbers [s0, s1]") from None
            if not r1 > r0:
                raise InputError(f"{bw}: key 'ramp': s1 must exceed s0, got [{r0:g}, {r1:g}]")
            out["ramp"] = (r0, r1)
        if "name" in out:
            out["name"] = str(out["name"])
        parent = None
        if "parent" in out:
            names = [str(bb.get("name")) for bb in raw[:i] if isinstance(bb, dict)]
            if str(out["parent"]) not in names:
                raise InputError(f"{bw}: key 'parent': no earlier bone named {out['parent']!r}")
            parent = names.index(str(out["parent"]))
            out["parent"] = str(out["parent"])
        out["_parent"] = parent
        out["_L"] = L
        out["_a"] = (tail - head) / L
        return out

    def _transforms(self, t: float, p: dict):
        """Per bone (M (3, 3), c (3,)) with T_b x = M x + c at time t."""
        out = []
        for b in self._bones:
            angle = p["angle"] if "rig" in p else _evaluate(b["angle"], t)
            axis = _evaluate(b["axis"], t)
            axis = np.asarray(axis) / np.linalg.norm(axis)
            R = rotation_matrix(axis, angle)
            j = np.asarray(b["joint"])
            M, c = R, j - R @ j
            if b["_parent"] is not None:
                Mp, cp = out[b["_parent"]]
                M, c = Mp @ M, Mp @ c + cp
            out.append((M, c))
        return out

    def weights(self, x) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Blend weights at rest points x (N, 3): (w_bones (N, B), grad (N, B, 3), w_root (N,))."""
        x = _points(x)
        n, B = len(x), len(self._bones)
        f = np.empty((n, B))
        gf = np.empty((n, B, 3))
        mask = self._mask(x) if self._mask is not None else None
        for k, b in enumerate(self._bones):
            head, a, L = np.asarray(b["head"]), b["_a"], b["_L"]
            r = x - head
            s = r @ a
            near = head + np.clip(s, 0.0, L)[:, None] * a
            dv = x - near
            d = np.linalg.norm(dv, axis=1)
            F, dF = _smoother((d - b["radius"]) / b["falloff"])
            F, gF = 1.0 - F, -(dF / b["falloff"] / np.maximum(d, 1e-300))[:, None] * dv
            if b.get("ramp") is not None:
                r0, r1 = b["ramp"]
                A, dA = _smoother((s - r0) / (r1 - r0))
                gA = (dA / (r1 - r0))[:, None] * a
            else:
                A, gA = np.ones(n), np.zeros((n, 3))
            fk, gk = A * F, F[:, None] * gA + A[:, None] * gF
            if mask is not None:
                fk, gk = fk * mask[0], gk * mask[0][:, None] + fk[:, None] * mask[1]
            f[:, k], gf[:, k] = fk, gk
        # normalize with the root: D = prod(1 - f) + sum f (>= 1 - max f + max f > 0)
        one_m = 1.0 - f
        prod = np.prod(one_m, axis=1)
        gprod = np.zeros((n, 3))
        for k in range(B):
            others = np.prod(np.delete(one_m, k, axis=1), axis=1) if B > 1 else np.ones(n)
            gprod -= others[:, None] * gf[:, k]
        D = prod + f.sum(axis=1)
        gD = gprod + gf.sum(axis=1)
        w = f / D[:, None]
        gw = gf / D[:, None, None] - (f / D[:, None] ** 2)[:, :, None] * gD[:, None, :]
        return w, gw, prod / D

    def _eval(self, x, p, t, jac):
        w, gw, w_root = self.weights(x)
        y = w_root[:, None] * x
        J = w_root[:, None, None] * _eye(len(x)) if jac else None
        for k, (M, c) in enumerate(self._transforms(t, p)):
            Tx = x @ M.T + c
            y += w[:, k, None] * Tx
            if jac:
                # sum_b grad w_b + grad w_root = 0, so the position terms reduce to (T_b x - x)
                J += w[:, k, None, None] * M + (Tx - x)[:, :, None] * gw[:, k, None, :]
        return y, J


# --------------------------------------------------------------------------------------------
# Registry, construction, parsing
# --------------------------------------------------------------------------------------------

#: The warp library: registry name -> class.
WARPS: dict[str, type] = {c.name: c for c in (Identity, Rigid, Scale, Stretch, Shear, Twist, Bend,
                                               Taper, Sinusoid, FFD, RBF, Skin)}


def build_warp(name: str, params: dict | None = None) -> Warp:
    """The warp ``name`` of :data:`WARPS` with ``params`` (CLI strings or JSON/TOML values);
    InputError naming the warp and key for unknown names, keys and bad values."""
    name = str(name).strip().lower()
    if name not in WARPS:
        raise InputError(f"unknown warp {name!r}; choose one of {', '.join(WARPS)}")
    params = dict(params or {})
    if "name" in params:
        raise InputError(f"{_where(name)}: key 'name' given twice")
    return WARPS[name](**params)


def parse_warp(spec: str) -> Warp:
    """A warp from its command line form ``name:key=value,key=value`` (module docstring).

    Vectors are ``x/y/z``; keyframes ``value@time`` items joined by ``,`` (an item without '='
    continues the previous key's value): ``rigid:angle=0@0,90@1,axis=0/0/1``.
    """
    spec = str(spec).strip()
    name, _, rest = spec.partition(":")
    name = name.strip().lower()
    if not name:
        raise InputError(f"a warp spec needs a name (name:key=value,...), got {spec!r}")
    if name not in WARPS:
        raise InputError(f"unknown warp {name!r}; choose one of {', '.join(WARPS)}")
    params: dict[str, str] = {}
    last = None
    if rest.strip():
        for tok in rest.split(","):
            if "=" in tok:
                key, _, val = tok.partition("=")
                key = key.strip().lower()
                if not key:
                    raise InputError(f"{_where(name)}: empty key in {spec!r}")
                if key in params:
                    raise InputError(f"{_where(name)}: key {key!r} given twice")
                params[key] = val.strip()
                last = key
            elif last is not None and tok.strip():
                params[last] += "," + tok.strip()
            else:
                raise InputError(f"{_where(name)}: expected key=value, got {tok!r} in {spec!r}")
    return build_warp(name, params)


def parse_warps(specs) -> Warp:
    """Warps of command line specs composed in order; :class:`Identity` for none, the warp
    itself for one."""
    ws = [parse_warp(s) for s in specs]
    if not ws:
        return Identity()
    return ws[0] if len(ws) == 1 else Compose(ws)


def warps_from_dict(doc, source: str = "warps") -> Warp:
    """Warps of a parsed file ``{"warp": [{"name": ..., key: value}, ...]}`` composed in order."""
    if isinstance(doc, list):
        doc = {"warp": doc}
    if not isinstance(doc, dict) or "warp" not in doc:
        raise InputError(f"{source}: expected a list of warps under 'warp' ([[warp]] in TOML)")
    extra = [k for k in doc if k not in ("warp", "srf_warps")]
    if extra:
        raise InputError(f"{source}: unknown top-level key {extra[0]!r} (expected 'warp')")
    if doc.get("srf_warps", 1) != 1:
        raise InputError(f"{source}: unsupported srf_warps version {doc['srf_warps']!r} (expected 1)")
    items = doc["warp"]
    if isinstance(items, dict):
        items = [items]
    if not isinstance(items, list):
        raise InputError(f"{source}: 'warp' must be a list of tables")
    ws = []
    for i, item in enumerate(items):
        if not isinstance(item, dict) or "name" not in item:
            raise InputError(f"{source}: warp #{i + 1} needs a 'name'")
        params = dict(item)
        name = params.pop("name")
        try:
            ws.append(build_warp(name, params))
        except InputError as e:
            raise InputError(f"{source}: warp #{i + 1}: {e}") from None
    if not ws:
        return Identity()
    return ws[0] if len(ws) == 1 else Compose(ws)


def load_warps(path) -> Warp:
    """Warps of a JSON or TOML file, composed in order (docs/warps.md)::

        [[warp]]                      {"warp": [{"name": "bend", "angle": 45},
        name = "bend"                           {"name": "rigid", "angle": [[0, 0], [1, 90]]}]}
        angle = 45

    Keyframes are ``[[t, v], ...]``. Errors name the file, the warp and the key.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"cannot read warp file {path}: {e.strerror if isinstance(e, OSError) else e}") from None
    suffix = path.suffix.lower()
    try:
        if suffix == ".toml" or (suffix != ".json" and not text.lstrip().startswith(("{", "["))):
            doc = tomllib.loads(text)
        else:
            doc = json.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as e:
        raise InputError(f"{path}: not valid {'TOML' if suffix == '.toml' else 'JSON/TOML'}: {e}") from None
    return warps_from_dict(doc, str(path))


def describe(warp) -> str:
    """A one-line description for logs: ``bend(angle=60)`` or ``rigid(...) then twist(...)``."""
    if isinstance(warp, Compose):
        return " then ".join(describe(w) for w in warp.warps) if warp.warps else "identity"
    name = getattr(warp, "name", type(warp).__name__)
    params = getattr(warp, "params", None)
    if not params:
        return str(name)

    def show(v):
        if isinstance(v, list):
            return f"[{len(v)} items]"
        if isinstance(v, np.ndarray):
            return f"array{v.shape}"
        return _fmt(v) if not isinstance(v, Keyframes) else repr(v)

    return f"{name}(" + ", ".join(f"{k}={show(v)}" for k, v in params.items()) + ")"


def warp_help(name: str | None = None) -> str:
    """The library, or one warp's parameters, as text (for ``--help`` style listings)."""
    if name is None:
        return "\n".join(f"{n:9s} {c.summary}" for n, c in WARPS.items())
    if name not in WARPS:
        raise InputError(f"unknown warp {name!r}; choose one of {', '.join(WARPS)}")
    c = WARPS[name]
    lines = [f"{name}: {c.summary}"]
    for k, s in c.PARAMS.items():
        d = "" if s.default is None else f" (default {_fmt(s.default)})"
        r = f" [{s.range_text()}]" if s.range_text() else ""
        lines.append(f"  {k:12s} {s.kind:6s} {s.doc}{d}{r}")
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# Deforming surfels, degeneracy
# --------------------------------------------------------------------------------------------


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

    Tangent axes are carried by the Jacobian, u = J u0 and v = J v0 (DESIGN 8). J is the warp's
    own (closed form for every builtin warp); for a warp without one it comes from
    :func:`central_jacobian` with eps = 1e-4 object units (about 1/20 of a demo surfel's radius),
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
        raise InputError(f"warp {describe(warp)!r} returned shapes {p.shape} and {J.shape}")
    # the axes J u0, J v0 and det J in one parallel pass (a quarter of the NumPy time)
    u, v, det = _kw.carry_axes(np.ascontiguousarray(J), np.ascontiguousarray(u0), np.ascontiguousarray(v0))
    return Deformed(p=p.astype(np.float32), u=u, v=v, J=J, det=det)


def check_degenerate(deformed: Deformed, warp_name: str, allow: bool = False, warn=None) -> np.ndarray:
    """The surfels fit to render, (N,) bool, after checking the warp's degeneracies.

    Bad surfels: non-finite deformed points; non-finite J; det J <= 1e-6 (singular or flipping
    orientation). Unless ``allow``, any bad surfel is an InputError naming the warp and the
    fraction affected (non-finite points first); with ``allow`` a warning through ``warn``
    (default :func:`warnings.warn`) and the mask drops them.
    """
    p = np.asarray(deformed.p)
    J = np.asarray(deformed.J)
    det = np.asarray(deformed.det, np.float64)
    n = len(p)
    bad_p = ~np.isfinite(p).all(axis=1)
    with np.errstate(invalid="ignore"):
        bad_j = ~np.isfinite(J).all(axis=(1, 2)) | ~(det > DET_SINGULAR)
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
