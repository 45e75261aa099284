"""What a capture reader delivers (docs/import.md).

A reader parses a capture's calibration into a :class:`srf.rig.Rig` in the **capture's own frame
and units** (srf's conventions otherwise: OpenCV cameras, light directions from the object toward
the light in world coordinates, the capture's image size), and reads one view at a time as linear
reflectance images: the radiance under each light divided by that light's RGB intensity, so the
rig's ``light_rgb`` records the lamps and the images are per unit intensity (docs/rig.md).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from srf.errors import InputError
from srf.rig import Rig


@dataclass
class View:
    """One view of a capture, at the capture's image size H x W.

    images (L, H, W, 3) f4 linear reflectance (radiance / light intensity, per channel);
    mask (H, W) f4 coverage in [0, 1], or None where the capture has none (the importer then
    derives one, docs/import.md); saturated (L, H, W) bool, pixels clipped in every exposure.
    """

    images: np.ndarray
    mask: np.ndarray | None
    saturated: np.ndarray | None = None


@dataclass
class Capture(ABC):
    """A capture opened by a reader: its rig (capture frame) and its views, read on demand."""

    root: Path
    rig: Rig
    units: str = "unknown"
    #: where the masks come from: "given", "background plates", "threshold" (the importer's),
    #: or several joined by " and "
    mask_source: str = "threshold"
    warnings: list[str] = field(default_factory=list)
    details: dict[str, Any] = field(default_factory=dict)
    #: the box (lo, hi) the object lies in, capture frame, where the capture gives it
    bounds: tuple[np.ndarray, np.ndarray] | None = None
    #: build settings the capture suggests (hull_resolution, surfel_spacing_px)
    settings: dict[str, Any] = field(default_factory=dict)
    #: the builtin scene the capture shows, where it records one (srf's own exports of stage
    #: stores): the evaluation suites then score the import against the stage's truth
    scene: str | None = None
    #: the codec target the capture asks for (srf's exports: the exported store's), dB
    codec_psnr_db: float | None = None

    format: ClassVar[str] = ""

    @abstractmethod
    def read_view(self, v: int, lights: np.ndarray) -> View:
        """View ``v`` under the lights with indices ``lights`` (a subset of the rig's, in order)."""

    def read_mask(self, v: int) -> np.ndarray | None:
        """View ``v``'s given mask (H, W) f4, read alone (cheap), or None where the mask comes
        from the images (a background plate, or the importer's threshold)."""
        return None

    @classmethod
    @abstractmethod
    def detect(cls, root: Path) -> bool:
        """True when ``root`` looks like this reader's layout (auto-detection)."""

    def describe(self) -> dict[str, Any]:
        """Provenance recorded in the store (``attrs["import"]``)."""
        return {"format": self.format, "source": str(self.root), "units": self.units, **self.details}


def per_unit_intensity(radiance: np.ndarray, rgb: np.ndarray, what: str) -> np.ndarray:
    """Radiance (L, H, W, 3) under lights of intensity rgb (L, 3) -> reflectance per unit
    intensity; a light with a zero or non-finite channel is refused (it would divide by zero)."""
    rgb = np.asarray(rgb, np.float64)
    bad = np.flatnonzero(~np.all(np.isfinite(rgb) & (rgb > 0), axis=1))
    if bad.size:
        raise InputError(f"{what}: light {bad[0]} has intensity {rgb[bad[0]].tolist()} (each channel must be > 0)")
    return (radiance / rgb[:, None, None, :].astype(np.float32)).astype(np.float32)


def orthonormalize(R: np.ndarray, what: str, warn_above: float, refuse_above: float,
                   warnings: list[str]) -> np.ndarray:
    """The rotation nearest ``R`` (3, 3) (SVD polar factor). Calibrated rotations are not
    exactly orthonormal: a deviation ``|R R^T - I|`` above ``warn_above`` adds a warning, above
    ``refuse_above`` is an InputError (the calibration is not a rotation at all)."""
    R = np.asarray(R, np.float64)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise InputError(f"{what}: rotation must be a finite 3x3 matrix")
    dev = float(np.abs(R @ R.T - np.eye(3)).max())
    if dev > refuse_above:
        raise InputError(f"{what}: rotation is not orthonormal (|R R^T - I| = {dev:.3g} > {refuse_above:g})")
    if dev > warn_above:
        warnings.append(f"{what}: rotation re-orthonormalized (|R R^T - I| = {dev:.3g})")
    U, _, Vt = np.linalg.svd(R)
    Q = U @ Vt
    if np.linalg.det(Q) < 0:
        raise InputError(f"{what}: rotation has determinant {np.linalg.det(R):.3g} (a reflection)")
    return Q


def opengl_to_opencv(c2w: np.ndarray, what: str) -> tuple[np.ndarray, np.ndarray]:
    """A camera-to-world 4x4 in OpenGL/Blender camera axes (x right, y up, looking down -z) ->
    OpenCV world-to-camera ``(R, t)``: flip the camera's y and z axes, then invert."""
    c2w = np.asarray(c2w, np.float64)
    if c2w.shape not in ((4, 4), (3, 4)) or not np.all(np.isfinite(c2w)):
        raise InputError(f"{what}: camera_to_world must be a finite 4x4 (or 3x4) matrix")
    Rc = c2w[:3, :3] @ np.diag([1.0, -1.0, -1.0])
    C = c2w[:3, 3]
    R = Rc.T
    return R, -R @ C


def soft_threshold(level: np.ndarray, ref: float, tau: float) -> np.ndarray:
    """Coverage (H, W) f4 from a per-pixel level: 0 below ``tau/2 * ref``, 1 above
    ``3 tau/2 * ref``, linear between (a soft edge, as the anti-aliased masks of the stage)."""
    t = tau * ref if ref > 0 else np.inf
    return np.clip((level - 0.5 * t) / t, 0.0, 1.0).astype(np.float32)


def mask_from_images(images: np.ndarray, tau: float) -> np.ndarray:
    """Masks by threshold, for captures without masks on a dark background: images (L, H, W, 3)
    linear -> (H, W) f4; the level is the brightest channel under any light, the reference the
    view's 99.5th percentile of it."""
    level = images.max(axis=(0, 3))
    return soft_threshold(level, float(np.percentile(level, 99.5)), tau)
