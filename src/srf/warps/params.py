"""Warp parameters (design §8): keyframed values and the typed parameter specs of the library.

:class:`Keyframes` interpolates a number or a 3-vector over time t (linear between two keys,
monotone cubic through more, constant outside the keys). :class:`Param` declares one parameter
of a warp (kind, default, range, doc); :func:`coerce` turns a command-line string or a JSON /
TOML value into a validated constant or Keyframes, naming the warp and the key on error.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from srf.errors import InputError

_AXES = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0),
         "-x": (-1.0, 0.0, 0.0), "-y": (0.0, -1.0, 0.0), "-z": (0.0, 0.0, -1.0)}
_COORD = {"x": 0, "y": 1, "z": 2}


# --------------------------------------------------------------------------------------------
# Keyframes
# --------------------------------------------------------------------------------------------


#: Keyframes one parameter may have.
MAX_KEYFRAMES = 100_000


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
        if len(pairs) > MAX_KEYFRAMES:
            raise InputError(f"{where}: key {key!r}: {len(pairs)} keyframes, more than srf takes ({MAX_KEYFRAMES})")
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
        return "[" + ", ".join(f"{fmt(v)}@{t:g}" for t, v in zip(self.times, self.values)) + "]"


def fmt(v) -> str:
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


def where_of(name: str) -> str:
    return f"warp {name!r}"


def _parse_number(where: str, key: str, s: str) -> float:
    try:
        v = float(s)
    except (TypeError, ValueError):
        raise InputError(f"{where}: key {key!r}: cannot parse {s!r} as a number") from None
    if not math.isfinite(v):
        raise InputError(f"{where}: key {key!r}: {s!r} is not a finite number")
    return v


def number(where: str, key: str, v) -> float:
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
    return tuple(number(where, key, c) for c in v)


def _is_pairs(v) -> bool:
    """A list of [time, value] pairs (file-form keyframes)?"""
    return (isinstance(v, (list, tuple)) and len(v) > 0
            and all(isinstance(p, (list, tuple)) and len(p) == 2 and not isinstance(p[0], (list, tuple))
                    for p in v))


def coerce(where: str, key: str, spec: Param, v):
    """Normalize a user value (a CLI string or a parsed JSON/TOML value) for ``spec``.

    Floats -> float or Keyframes of floats; vectors -> 3-tuple or Keyframes of 3-tuples (constant
    axes normalized); coord/choice -> str; int -> int; data -> passed to the warp's own check.
    """
    kind = spec.kind
    if kind in ("float", "vec3", "axis"):
        def one(x):
            return number(where, key, x) if kind == "float" else _vector(where, key, x, kind == "axis")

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
            out = Keyframes.make(where, key, [(number(where, key, tm), one(val)) for tm, val in v])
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


def value_at(v, t: float):
    """Evaluate Keyframes anywhere inside v (dicts and lists of them) at time t."""
    if isinstance(v, Keyframes):
        return v(t)
    if isinstance(v, dict):
        return {k: value_at(x, t) for k, x in v.items()}
    if isinstance(v, list):
        return [value_at(x, t) for x in v]
    if isinstance(v, tuple) and len(v) == 3 and all(isinstance(c, float) for c in v):
        return np.asarray(v, np.float64)
    return v


def keyframes_in(v) -> list[Keyframes]:
    if isinstance(v, Keyframes):
        return [v]
    if isinstance(v, dict):
        return [k for x in v.values() for k in keyframes_in(x)]
    if isinstance(v, list):
        return [k for x in v for k in keyframes_in(x)]
    return []


def jsonable(v):
    """A parameter value in file form (Keyframes -> [[t, v], ...], tuples -> lists)."""
    if isinstance(v, Keyframes):
        return [[t, list(x) if isinstance(x, tuple) else x] for t, x in zip(v.times, v.values)]
    if isinstance(v, dict):
        return {k: jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return v.tolist()
    return v


def same_params(a, b) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.array_equal(np.asarray(a), np.asarray(b))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(same_params(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(same_params(x, y) for x, y in zip(a, b))
    return a == b


