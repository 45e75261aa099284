"""Validators for values entering at a public boundary (design §15): check once, then trust.

Each returns the value in the layout the code inside wants, or raises
:class:`srf.errors.InputError` with a one-line message that starts with ``what`` (the name the
user knows the value by). Two shapes of 3-vectors are distinct here: :func:`vec3` is one
vector (3,), :func:`points` an array of N rows (N, 3).
"""

from __future__ import annotations

import numpy as np

from srf.errors import InputError

__all__ = ["vec3", "rgb", "points", "unit_rows", "nonzero_rows", "rgb_rows", "positive_int",
           "frozen"]

# squared length below which a direction counts as zero
_ZERO2 = 1e-24


def vec3(value, what: str) -> np.ndarray:
    """One finite 3-vector (3,) f8; a scalar is repeated three times."""
    try:
        a = np.asarray(value, np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{what} must be 3 numbers, got {value!r}") from None
    if a.shape == ():
        a = np.full(3, float(a))
    if a.shape != (3,):
        raise InputError(f"{what} must be 3 numbers, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{what} must be finite, got {a.tolist()}")
    return a


def rgb(value, what: str) -> np.ndarray:
    """One non-negative finite RGB triple (3,) f8 (a scalar is grey)."""
    a = vec3(value, what)
    if np.any(a < 0):
        raise InputError(f"{what} must be non-negative, got {a.tolist()}")
    return a


def points(value, what: str, n: int | None = None, dtype=np.float64, one: bool = False,
           finite: bool = True) -> np.ndarray:
    """An (N, 3) array of ``dtype``, C-contiguous; ``n`` fixes N; ``one`` also takes a single
    (3,) row as (1, 3); ``finite`` refuses NaN and inf."""
    try:
        a = np.asarray(value, dtype)
    except (TypeError, ValueError):
        raise InputError(f"{what} must be a numeric (N, 3) array") from None
    if one and a.shape == (3,):
        a = a[None]
    if a.ndim != 2 or a.shape[1] != 3:
        want = f"({n}, 3)" if n is not None else "(N, 3)"
        raise InputError(f"{what} must have shape {want}, got {a.shape}")
    if n is not None and a.shape[0] != n:
        raise InputError(f"{what} must have shape ({n}, 3), got {a.shape[0]} rows")
    if finite and not np.all(np.isfinite(a)):
        raise InputError(f"{what} contains non-finite values")
    return np.ascontiguousarray(a)


def nonzero_rows(a: np.ndarray, what: str) -> None:
    """Refuse zero-length rows of an (N, 3) array (naming the first)."""
    n2 = np.einsum("ij,ij->i", a, a)
    if np.any(n2 < _ZERO2):
        raise InputError(f"{what} contains zero-length directions (row {int(np.argmax(n2 < _ZERO2))})")


def unit_rows(value, what: str) -> np.ndarray:
    """Directions (N, 3) f8 with N >= 1 (a single (3,) is one row), finite and nonzero,
    normalized to unit length."""
    d = points(value, what, one=True, finite=False)
    if len(d) < 1:
        raise InputError(f"{what} must have shape (N, 3) with N >= 1, got {d.shape}")
    n = np.linalg.norm(d, axis=1)
    if not np.all(np.isfinite(d)) or np.any(n < 1e-12):
        raise InputError(f"{what} must be finite nonzero vectors")
    return d / n[:, None]


def rgb_rows(value, n: int, what: str) -> np.ndarray:
    """Per-row intensities (n, 3) f8 from (n, 3) or one (3,) triple, finite and non-negative."""
    a = np.asarray(value, np.float64)
    if a.shape == (3,):
        a = np.broadcast_to(a, (n, 3)).copy()
    if a.shape != (n, 3):
        raise InputError(f"{what} must have shape ({n}, 3) or (3,), got {a.shape}")
    if not np.all(np.isfinite(a)) or np.any(a < 0):
        raise InputError(f"{what} must be finite and non-negative")
    return a


def positive_int(k, what: str) -> int:
    """A positive integer (bools refused)."""
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise InputError(f"{what} must be a positive integer, got {k!r}")
    return int(k)


def frozen(a) -> np.ndarray:
    """A read-only float64 copy (the fields of frozen light records)."""
    a = np.array(a, np.float64)
    a.flags.writeable = False
    return a
