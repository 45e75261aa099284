"""Errors a user sees.

Every failure caused by user input (a bad path, a malformed file, an unknown name, a corrupted
store) raises a subclass of :class:`SrfError` with a one-line message. The CLI prints that line
and exits with status 2; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations


class SrfError(Exception):
    """Base class of all user-facing errors. ``str(err)`` is a single line."""


class StoreError(SrfError):
    """A path is not an SRF store, or the store is incomplete, corrupted or of another format."""


class RigError(SrfError):
    """A rig (cameras, lights) is malformed: bad shapes, non-orthonormal rotation, bad focal length."""


class SceneError(SrfError):
    """An unknown builtin scene or preset, or a scene that cannot be loaded."""


class InputError(SrfError):
    """Any other invalid argument (option values, files that are not what they claim to be)."""


def short_repr(v, n: int = 40) -> str:
    """repr of a value from a file for a message: at most n characters, and one a deeply nested
    value or a huge int cannot break (no RecursionError, no ValueError)."""
    try:
        r = repr(v)
    except (RecursionError, ValueError):
        r = f"<{type(v).__name__} nested too deeply>"
    return r if len(r) <= n else r[:n - 3] + "..."


def summary(err: BaseException, n: int = 160) -> str:
    """``TypeName: message`` of a foreign library's exception as one line of at most n
    characters of message (zarr's and OpenEXR's span several lines)."""
    return f"{type(err).__name__}: {' '.join(str(err).split())[:n]}"
