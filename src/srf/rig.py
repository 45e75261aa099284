"""Calibrated acquisition rig: pinhole cameras and directional lights (design §3).

Conventions
-----------
World = acquisition frame, right-handed, +Z up (the turntable axis), object at the origin.
Cameras follow OpenCV: camera x right, y down, z forward; ``x_cam = R X + t``;
``K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``; pixel (row i, col j) has its center at continuous
image coordinates ``(x, y) = (j + 0.5, i + 0.5)``.
Acquisition lights are unit vectors pointing from the object toward the light, stored per view
``(V, L, 3)`` (a shared set is the same rows repeated), with an RGB intensity ``(V, L, 3)``.

The rig JSON format (``Rig.to_json`` / ``Rig.from_json``) is documented in ``docs/rig.md``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from dataclasses import fields as dataclass_fields
from pathlib import Path
from typing import Any

import numpy as np

from srf.errors import RigError, short_repr

RIG_FORMAT = 1

#: Limits of a rig (docs/rig.md): beyond them a rig is refused when it is read, before its arrays
#: are built (a million cameras would take gigabytes first). The largest real light stages have
#: hundreds of cameras and lights.
MAX_VIEWS = 20_000
MAX_LIGHTS = 4_096
MAX_IMAGE_SIDE = 16_384


# --------------------------------------------------------------------------------------------
# Camera
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Camera:
    """One OpenCV pinhole camera.

    K (3, 3) f8 intrinsics; R (3, 3) f8 world-to-camera rotation; t (3,) f8 translation;
    width, height in pixels.
    """

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    width: int
    height: int

    @property
    def center(self) -> np.ndarray:
        """Camera center in world coordinates, (3,) f8: ``C = -R^T t``."""
        return -self.R.T @ self.t

    @property
    def forward(self) -> np.ndarray:
        """Optical axis (camera +z) in world coordinates, (3,) f8."""
        return self.R[2].copy()

    def world_to_camera(self, X: np.ndarray) -> np.ndarray:
        """(N, 3) world points -> (N, 3) camera-frame points."""
        return np.asarray(X, np.float64) @ self.R.T + self.t

    def project(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project world points.

        Returns ``xy`` (N, 2) f8 continuous image coordinates (x = column + 0.5 at a pixel
        center) and ``z`` (N,) f8 depth along the optical axis (<= 0 means behind the camera).
        """
        Xc = self.world_to_camera(X)
        z = Xc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            x = self.K[0, 0] * Xc[:, 0] / z + self.K[0, 1] * Xc[:, 1] / z + self.K[0, 2]
            y = self.K[1, 1] * Xc[:, 1] / z + self.K[1, 2]
        return np.stack([x, y], axis=1), z

    def pixel_rays(self, spp: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """World-space rays through an ``spp x spp`` stratified grid inside every pixel.

        Returns ``origins`` (H, W, S, 3) f8 (all the camera center) and unit ``directions``
        (H, W, S, 3) f8 with S = spp * spp; sample s = a * spp + b sits at
        ``(j + (b + 0.5) / spp, i + (a + 0.5) / spp)``. With spp = 1 that is the pixel center.
        """
        off = (np.arange(spp) + 0.5) / spp
        oy, ox = np.meshgrid(off, off, indexing="ij")
        ox, oy = ox.ravel(), oy.ravel()
        jj, ii = np.meshgrid(np.arange(self.width), np.arange(self.height), indexing="xy")
        x = jj[:, :, None] + ox[None, None, :]
        y = ii[:, :, None] + oy[None, None, :]
        return self.rays_through(x, y)

    def rays_through(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rays through continuous image coordinates ``x, y`` (any equal shapes S).

        Returns origins (S..., 3) and unit directions (S..., 3), world frame, f8.
        """
        Kinv = np.linalg.inv(self.K)
        pix = np.stack([x, y, np.ones_like(x, dtype=np.float64)], axis=-1)
        d_cam = pix @ Kinv.T
        d = d_cam @ self.R  # R^T d_cam, row-wise
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        o = np.broadcast_to(self.center, d.shape).copy()
        return o, d

    @staticmethod
    def look_at(
        eye,
        target=(0.0, 0.0, 0.0),
        up=(0.0, 0.0, 1.0),
        fov_deg: float = 32.0,
        width: int = 128,
        height: int = 128,
    ) -> "Camera":
        """A camera at ``eye`` looking at ``target`` with horizontal field of view ``fov_deg``.

        ``up`` only disambiguates the roll; it must not be parallel to the viewing direction.
        """
        eye = np.asarray(eye, np.float64)
        target = np.asarray(target, np.float64)
        up = np.asarray(up, np.float64)
        f = target - eye
        dist = np.linalg.norm(f)
        if not np.isfinite(dist) or dist <= 0:
            raise RigError("camera eye and target coincide")
        f /= dist
        r = np.cross(f, up)
        if np.linalg.norm(r) < 1e-9:
            # looking straight along the up axis: choose any perpendicular right vector
            r = np.cross(f, np.array([0.0, 1.0, 0.0]) if abs(f[1]) < 0.9 else np.array([1.0, 0, 0]))
        r /= np.linalg.norm(r)
        d = np.cross(f, r)  # camera y (down)
        R = np.stack([r, d, f])
        t = -R @ eye
        if not (0.0 < fov_deg < 179.0):
            raise RigError(f"field of view must be in (0, 179) degrees, got {fov_deg}")
        fx = 0.5 * width / math.tan(math.radians(fov_deg) / 2)
        K = np.array([[fx, 0.0, width / 2], [0.0, fx, height / 2], [0.0, 0.0, 1.0]])
        return Camera(K=K, R=R, t=t, width=int(width), height=int(height))

    @staticmethod
    def orbit(
        azimuth_deg: float,
        elevation_deg: float,
        distance: float,
        fov_deg: float = 32.0,
        width: int = 128,
        height: int = 128,
        target=(0.0, 0.0, 0.0),
    ) -> "Camera":
        """Camera on a sphere around ``target``: azimuth about +Z from +X, elevation above XY."""
        eye = np.asarray(target, np.float64) + distance * direction_from_angles(
            azimuth_deg, elevation_deg
        )
        return Camera.look_at(eye, target, fov_deg=fov_deg, width=width, height=height)


def directions_of(positions) -> np.ndarray:
    """Unit directions (..., 3) f8 from the origin toward ``positions`` (..., 3) (near lights'
    ``light_dir``); a position at the origin raises RigError."""
    q = np.asarray(positions, np.float64)
    if q.ndim < 1 or q.shape[-1] != 3 or not np.all(np.isfinite(q)):
        raise RigError(f"light positions must be finite (..., 3) arrays, got shape {q.shape}")
    r = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(r < 1e-9):
        raise RigError("a light sits at the object's centre (a point light needs a distance)")
    return q / r


def direction_from_angles(azimuth_deg, elevation_deg) -> np.ndarray:
    """Unit vector(s) for azimuth (about +Z, from +X toward +Y) and elevation (above XY), degrees.

    Scalars give (3,); arrays of shape S give (S..., 3). f8.
    """
    az = np.radians(np.asarray(azimuth_deg, np.float64))
    el = np.radians(np.asarray(elevation_deg, np.float64))
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1)


# --------------------------------------------------------------------------------------------
# Rig
# --------------------------------------------------------------------------------------------


@dataclass
class Rig:
    """All acquisition cameras and lights.

    K (V, 3, 3) f8, R (V, 3, 3) f8, t (V, 3) f8, size (V, 2) i4 as (width, height),
    light_dir (V, L, 3) f8 unit vectors toward the lights (world frame), light_rgb (V, L, 3) f8.
    ``meta`` carries free-form provenance (the turntable description of a preset, say).
    ``light_pos`` (V, L, 3) f8, or None: the positions of near point lights (an LED dome, a
    NeRF-style OLAT set), world frame; the images are then the radiance per unit intensity of a
    light with ``1 / d^2`` falloff, and ``light_dir`` is the direction of each light from the
    origin (the object's centre), ``light_pos / |light_pos|`` (:func:`directions_of`).
    """

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    size: np.ndarray
    light_dir: np.ndarray
    light_rgb: np.ndarray
    name: str = "custom"
    meta: dict[str, Any] = field(default_factory=dict)
    light_pos: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.K = np.asarray(self.K, np.float64)
        self.R = np.asarray(self.R, np.float64)
        self.t = np.asarray(self.t, np.float64)
        self.size = _image_sizes(self.size)
        self.light_dir = np.asarray(self.light_dir, np.float64)
        self.light_rgb = np.asarray(self.light_rgb, np.float64)
        if self.light_pos is not None:
            self.light_pos = np.asarray(self.light_pos, np.float64)
        self.validate()

    # -- shape ------------------------------------------------------------------------------
    @property
    def n_views(self) -> int:
        return int(self.K.shape[0])

    @property
    def n_lights(self) -> int:
        return int(self.light_dir.shape[1])

    @property
    def width(self) -> int:
        """Common image width (all presets use one size; validate() requires it)."""
        return int(self.size[0, 0])

    @property
    def height(self) -> int:
        return int(self.size[0, 1])

    @property
    def centers(self) -> np.ndarray:
        """Camera centers (V, 3) f8."""
        return -np.einsum("vji,vj->vi", self.R, self.t)

    @property
    def near(self) -> bool:
        """True when the acquisition lights are near point lights (``light_pos``)."""
        return self.light_pos is not None

    @property
    def shared_lights(self) -> bool:
        """True when every view has the same light directions (positions) and colors."""
        same = [np.array_equal(a, np.broadcast_to(a[:1], a.shape))
                for a in (self.light_dir, self.light_rgb, self.light_pos) if a is not None]
        return bool(all(same))

    def same_as(self, other: "Rig", tol: float = 0.0) -> bool:
        """True when both rigs have the same cameras, image sizes and lights (positions too),
        every value within ``tol`` (absolute and relative; 0: exactly). Resuming an acquisition
        or an import compares the rig it started with."""
        for name in ("K", "R", "t", "size", "light_dir", "light_rgb", "light_pos"):
            a, b = getattr(self, name), getattr(other, name)
            if (a is None) != (b is None):
                return False
            if a is not None and (a.shape != b.shape or not np.allclose(a, b, rtol=tol, atol=tol)):
                return False
        return True

    def camera(self, v: int) -> Camera:
        if not 0 <= v < self.n_views:
            raise RigError(f"camera index {v} out of range 0..{self.n_views - 1}")
        w, h = (int(s) for s in self.size[v])
        return Camera(K=self.K[v].copy(), R=self.R[v].copy(), t=self.t[v].copy(), width=w, height=h)

    def cameras(self) -> list[Camera]:
        return [self.camera(v) for v in range(self.n_views)]

    # -- validation -------------------------------------------------------------------------
    def validate(self) -> None:
        """Raise :class:`RigError` naming the first problem found."""
        V = self.K.shape[0] if self.K.ndim == 3 else -1
        if V < 1 or self.K.shape != (V, 3, 3):
            raise RigError(f"rig K must have shape (V, 3, 3), got {self.K.shape}")
        for name, arr, shape in (
            ("R", self.R, (V, 3, 3)),
            ("t", self.t, (V, 3)),
            ("size", self.size, (V, 2)),
        ):
            if arr.shape != shape:
                raise RigError(f"rig {name} must have shape {shape}, got {arr.shape}")
        if self.light_dir.ndim != 3 or self.light_dir.shape[0] != V or self.light_dir.shape[2] != 3:
            raise RigError(f"rig light_dir must have shape ({V}, L, 3), got {self.light_dir.shape}")
        if self.light_dir.shape[1] < 1:
            raise RigError("rig has no lights")
        if V > MAX_VIEWS:
            raise RigError(f"rig has {V} cameras, more than srf takes ({MAX_VIEWS})")
        if self.light_dir.shape[1] > MAX_LIGHTS:
            raise RigError(f"rig has {self.light_dir.shape[1]} lights per view, more than srf takes ({MAX_LIGHTS})")
        if self.light_rgb.shape != self.light_dir.shape:
            raise RigError(
                f"rig light_rgb must have shape {self.light_dir.shape}, got {self.light_rgb.shape}"
            )
        for name, arr in (("K", self.K), ("R", self.R), ("t", self.t), ("light_dir", self.light_dir),
                          ("light_rgb", self.light_rgb)):
            if not np.all(np.isfinite(arr)):
                raise RigError(f"rig {name} contains non-finite values")
        # intrinsics
        fx, fy = self.K[:, 0, 0], self.K[:, 1, 1]
        bad = np.flatnonzero((fx <= 0) | (fy <= 0))
        if bad.size:
            raise RigError(
                f"camera {bad[0]}: focal length must be positive, got fx={fx[bad[0]]:g}, fy={fy[bad[0]]:g}"
            )
        if np.any(np.abs(self.K[:, 1, 0]) > 0) or np.any(self.K[:, 2] != np.array([0.0, 0.0, 1.0])):
            raise RigError("camera K must be upper triangular with last row [0, 0, 1]")
        if np.any(self.size <= 0):
            raise RigError("camera image sizes must be positive")
        if not np.all(self.size == self.size[0]):
            raise RigError("all cameras must share one image size")
        # extrinsics: orthonormal rotations, det +1
        err = np.abs(np.einsum("vij,vkj->vik", self.R, self.R) - np.eye(3)).max(axis=(1, 2))
        bad = np.flatnonzero(err > 1e-6)
        if bad.size:
            raise RigError(
                f"camera {bad[0]}: rotation R is not orthonormal (|R R^T - I| = {err[bad[0]]:.3g})"
            )
        det = np.linalg.det(self.R)
        bad = np.flatnonzero(det < 0)
        if bad.size:
            raise RigError(f"camera {bad[0]}: rotation R has determinant {det[bad[0]]:.3g} (a reflection)")
        nrm = np.linalg.norm(self.light_dir, axis=-1)
        if np.any(np.abs(nrm - 1) > 1e-6):
            raise RigError("light directions must be unit vectors")
        if np.any(self.light_rgb < 0):
            raise RigError("light intensities must be non-negative")
        if self.light_pos is not None:
            q = self.light_pos
            if q.shape != self.light_dir.shape:
                raise RigError(f"rig light_pos must have shape {self.light_dir.shape}, got {q.shape}")
            if not np.all(np.isfinite(q)):
                raise RigError("rig light_pos contains non-finite values")
            r = np.linalg.norm(q, axis=-1)
            if np.any(r < 1e-9):
                v, j = np.argwhere(r < 1e-9)[0]
                raise RigError(f"view {v}: light {j} sits at the object's centre (a point light needs a distance)")
            if np.any(np.abs(q / r[..., None] - self.light_dir) > 1e-6):
                raise RigError("rig light_dir must be the directions of light_pos from the origin")
        self._validate_meta()

    def _validate_meta(self) -> None:
        """``meta`` is free-form, but its ``turntable`` entry (read by the sheet, the static
        suite and orbit cameras) must describe this rig."""
        if not isinstance(self.meta, dict):
            raise RigError(f"rig meta must be an object, got {type(self.meta).__name__}")
        if not isinstance(self.name, str):
            raise RigError(f"rig name must be a string, got {self.name!r}")
        if "turntable" not in self.meta:
            return
        spec = TurntableSpec.from_dict(self.meta["turntable"], what="rig meta 'turntable'")
        V, L = self.n_views, self.n_lights
        if len(spec.camera_elevations_deg) * spec.steps != V:
            raise RigError(f"rig meta 'turntable' describes {len(spec.camera_elevations_deg) * spec.steps} "
                           f"cameras, the rig has {V}")
        if len(spec.light_elevations_deg) * spec.light_rotations != L:
            raise RigError(f"rig meta 'turntable' describes {len(spec.light_elevations_deg) * spec.light_rotations} "
                           f"lights, the rig has {L}")

    def check_sees(self, center, radius: float) -> None:
        """RigError naming the first camera that cannot see the sphere (center (3,), radius):
        the sphere lies behind the camera or entirely outside its image. Such a camera would
        carve nothing and see nothing (a box-shaped hull, black images)."""
        center = np.asarray(center, np.float64)
        Xc = np.einsum("vij,j->vi", self.R, center) + self.t  # (V, 3) camera frame
        z = Xc[:, 2]
        dist = np.linalg.norm(Xc, axis=1)
        for v in np.flatnonzero(dist <= radius)[:1]:
            raise RigError(f"camera {v} lies inside the object's bounding sphere (distance {dist[v]:.3g} "
                           f"from its centre, radius {radius:.3g})")
        for v in np.flatnonzero(z <= 0)[:1]:
            raise RigError(f"camera {v} does not see the object: it lies behind the camera "
                           f"(depth {z[v]:.3g}, object radius {radius:.3g})")
        zz = z
        fx, fy, cx, cy = self.K[:, 0, 0], self.K[:, 1, 1], self.K[:, 0, 2], self.K[:, 1, 2]
        x = fx * Xc[:, 0] / zz + self.K[:, 0, 1] * Xc[:, 1] / zz + cx
        y = fy * Xc[:, 1] / zz + cy
        # the sphere's image is within (its projected radius, grown for the tilt) of the centre's
        # the sphere's image lies within its projected radius (grown for the tilt) of the centre's
        r_img = np.max(np.abs(self.K[:, :2, :2]), axis=(1, 2)) * radius / np.sqrt(np.maximum(zz * zz - radius * radius, 1e-12))
        W, H = self.size[:, 0], self.size[:, 1]
        out = (z <= radius) | (x + r_img < 0) | (x - r_img > W) | (y + r_img < 0) | (y - r_img > H)
        out &= ~((z > radius) & (x >= 0) & (x <= W) & (y >= 0) & (y <= H))  # the centre is in view
        for v in np.flatnonzero(out)[:1]:
            raise RigError(f"camera {v} does not see the object: it lies outside the camera's "
                           f"{W[v]}x{H[v]} image")

    # -- turntable presets ------------------------------------------------------------------
    @staticmethod
    def turntable(spec: "TurntableSpec") -> "Rig":
        """A rig of a turntable scanner: an arc of cameras at ``camera_elevations_deg`` times
        ``steps`` turntable positions (cameras turn about +Z around the object), and one light
        set shared by all views: an arc of lights at ``light_elevations_deg`` times
        ``light_rotations`` rotations of that arc.
        """
        spec.check()
        Ks, Rs, ts = [], [], []
        for s in range(spec.steps):
            az = spec.azimuth0_deg + 360.0 * s / spec.steps
            for el in spec.camera_elevations_deg:
                cam = Camera.orbit(az, el, spec.distance, spec.fov_deg, spec.width, spec.height)
                Ks.append(cam.K)
                Rs.append(cam.R)
                ts.append(cam.t)
        V = len(Ks)
        dirs = []
        for r in range(spec.light_rotations):
            az = spec.light_azimuth0_deg + 360.0 * r / spec.light_rotations
            for el in spec.light_elevations_deg:
                dirs.append(direction_from_angles(az, el))
        dirs = np.asarray(dirs)
        L = len(dirs)
        return Rig(
            K=np.asarray(Ks),
            R=np.asarray(Rs),
            t=np.asarray(ts),
            size=np.tile([spec.width, spec.height], (V, 1)),
            light_dir=np.broadcast_to(dirs, (V, L, 3)).copy(),
            light_rgb=np.ones((V, L, 3)),
            name=spec.name,
            meta={"turntable": spec.to_dict()},
        )

    # -- JSON -------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"srf_rig": RIG_FORMAT, "name": self.name}
        d["cameras"] = [
            {
                "K": self.K[v].tolist(),
                "R": self.R[v].tolist(),
                "t": self.t[v].tolist(),
                "width": int(self.size[v, 0]),
                "height": int(self.size[v, 1]),
            }
            for v in range(self.n_views)
        ]
        def light_set(v: int) -> dict[str, Any]:
            where = ({"positions": self.light_pos[v].tolist()} if self.near
                     else {"directions": self.light_dir[v].tolist()})
            return {**where, "rgb": self.light_rgb[v].tolist()}

        if self.shared_lights:
            d["lights"] = light_set(0)
        else:
            d["lights"] = {"per_view": [light_set(v) for v in range(self.n_views)]}
        if self.meta:
            d["meta"] = self.meta
        return d

    def to_json(self, path: str | Path) -> None:
        """Write the rig as JSON (atomically; missing folders are made)."""
        from srf.files import write_text

        write_text(path, json.dumps(self.to_dict(), indent=1))

    @staticmethod
    def from_dict(d: dict[str, Any]) -> "Rig":
        if not isinstance(d, dict):
            raise RigError("rig JSON must be an object")
        fmt = d.get("srf_rig")
        if type(fmt) is not int or fmt != RIG_FORMAT:  # true == 1, but is no version
            raise RigError(f"rig JSON: unsupported or missing 'srf_rig' format {short_repr(fmt)} (expected {RIG_FORMAT})")
        if "turntable" in d:
            return Rig.turntable(TurntableSpec.from_dict(d["turntable"], what="rig JSON 'turntable'"))
        cams = d.get("cameras")
        if not isinstance(cams, list) or not cams:
            raise RigError("rig JSON: 'cameras' must be a non-empty list of cameras")
        if len(cams) > MAX_VIEWS:
            raise RigError(f"rig JSON: {len(cams)} cameras, more than srf takes ({MAX_VIEWS})")
        lights = d.get("lights")
        if not isinstance(lights, dict):
            raise RigError("rig JSON: missing key 'lights' (an object)")
        sets = lights.get("per_view") if "per_view" in lights else [lights]
        if not isinstance(sets, list) or any(not isinstance(ls, dict) for ls in sets):
            raise RigError("rig JSON: 'lights.per_view' must be a list of light sets")
        key = "positions" if any("positions" in ls for ls in sets) else "directions"
        for ls in sets:
            if isinstance(ls.get(key), list) and len(ls[key]) > MAX_LIGHTS:
                raise RigError(f"rig JSON: {len(ls[key])} lights, more than srf takes ({MAX_LIGHTS})")
        meta = d.get("meta", {})
        if not isinstance(meta, dict):
            raise RigError("rig JSON: 'meta' must be an object")
        name = d.get("name", "custom")
        if not isinstance(name, str):
            raise RigError(f"rig JSON: 'name' must be a string, got {short_repr(name)}")
        try:
            K = np.array([c["K"] for c in cams], np.float64)
            R = np.array([c["R"] for c in cams], np.float64)
            t = np.array([c["t"] for c in cams], np.float64)
            size = [[c["width"], c["height"]] for c in cams]
            if "per_view" in lights:
                ld = np.array([pv[key] for pv in lights["per_view"]], np.float64)
                lr = np.array([pv.get("rgb", np.ones_like(pv[key])) for pv in lights["per_view"]], np.float64)
            else:
                dirs = np.array(lights[key], np.float64)
                rgb = np.array(lights.get("rgb", np.ones_like(dirs)), np.float64)
                ld = np.broadcast_to(dirs, (len(cams),) + dirs.shape).copy()
                lr = np.broadcast_to(rgb, (len(cams),) + rgb.shape).copy()
        except KeyError as e:
            raise RigError(f"rig JSON: missing key {e}") from None
        except (TypeError, ValueError, OverflowError, RecursionError) as e:
            raise RigError(f"rig JSON: malformed arrays ({type(e).__name__}: {str(e)[:80]})") from None
        if K.ndim != 3:
            raise RigError("rig JSON: 'cameras' must be a non-empty list of cameras")
        if key == "positions":
            return Rig(K=K, R=R, t=t, size=size, light_dir=directions_of(ld), light_rgb=lr, name=name,
                       meta=meta, light_pos=ld)
        return Rig(K=K, R=R, t=t, size=size, light_dir=ld, light_rgb=lr, name=name, meta=meta)

    @staticmethod
    def from_json(path: str | Path) -> "Rig":
        return Rig.from_dict(read_json(path, "rig file"))


# --------------------------------------------------------------------------------------------
# Presets
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TurntableSpec:
    """Parametric turntable scanner (all angles in degrees)."""

    name: str = "custom"
    camera_elevations_deg: tuple[float, ...] = (0.0, 30.0, 60.0)
    steps: int = 8
    distance: float = 4.0
    fov_deg: float = 32.0
    width: int = 64
    height: int = 64
    azimuth0_deg: float = 0.0
    light_elevations_deg: tuple[float, ...] = (-10.0, 30.0, 65.0)
    light_rotations: int = 4
    light_azimuth0_deg: float = 15.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "camera_elevations_deg", tuple(float(e) for e in self.camera_elevations_deg))
        object.__setattr__(self, "light_elevations_deg", tuple(float(e) for e in self.light_elevations_deg))

    @staticmethod
    def from_dict(d: Any, what: str = "turntable") -> "TurntableSpec":
        """A spec from a JSON object: known keys only, numbers of the right kinds, checked."""
        if not isinstance(d, dict):
            raise RigError(f"{what} must be an object")
        known = {f.name: f for f in dataclass_fields(TurntableSpec)}
        unknown = sorted(set(d) - set(known))
        if unknown:
            raise RigError(f"{what}: unknown key {unknown[0]!r} (known: {', '.join(known)})")
        for k, v in d.items():
            default = known[k].default
            if isinstance(default, str):
                ok = isinstance(v, str)
            elif isinstance(default, tuple):
                ok = (isinstance(v, (list, tuple)) and len(v) <= MAX_VIEWS
                      and all(_is_number(e) for e in v))
            elif isinstance(default, int):
                ok = isinstance(v, int) and not isinstance(v, bool)
            else:
                ok = _is_number(v)
            if not ok:
                raise RigError(f"{what}: {k} has the wrong type or value ({short_repr(v)})")
        spec = TurntableSpec(**d)
        spec.check()
        return spec

    def check(self) -> None:
        if self.steps < 1 or self.light_rotations < 1:
            raise RigError("turntable steps and light rotations must be at least 1")
        if not self.camera_elevations_deg or not self.light_elevations_deg:
            raise RigError("turntable needs at least one camera and one light elevation")
        if any(abs(e) >= 90 for e in self.camera_elevations_deg):
            raise RigError("camera elevations must lie strictly between -90 and 90 degrees")
        if any(abs(e) > 90 for e in self.light_elevations_deg):
            raise RigError("light elevations must lie in [-90, 90] degrees")
        if self.distance <= 1.0:
            raise RigError("camera distance must exceed 1 (the scene's bounding sphere)")
        if self.width < 8 or self.height < 8:
            raise RigError("image size must be at least 8 x 8")
        if max(self.width, self.height) > MAX_IMAGE_SIDE:
            raise RigError(f"image size {self.width}x{self.height} exceeds {MAX_IMAGE_SIDE} pixels a side")
        if not 0 < self.fov_deg < 180:
            raise RigError(f"turntable fov_deg must lie in (0, 180), got {self.fov_deg:g}")
        if self.steps * len(self.camera_elevations_deg) > MAX_VIEWS:
            raise RigError(f"turntable has {self.steps * len(self.camera_elevations_deg)} cameras, "
                           f"more than srf takes ({MAX_VIEWS})")
        if self.light_rotations * len(self.light_elevations_deg) > MAX_LIGHTS:
            raise RigError(f"turntable has {self.light_rotations * len(self.light_elevations_deg)} lights, "
                           f"more than srf takes ({MAX_LIGHTS})")
        vals = (self.distance, self.fov_deg, self.azimuth0_deg, self.light_azimuth0_deg,
                *self.camera_elevations_deg, *self.light_elevations_deg)
        if not all(math.isfinite(x) for x in vals):
            raise RigError("turntable angles and distance must be finite")

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "camera_elevations_deg": list(self.camera_elevations_deg),
            "steps": self.steps,
            "distance": self.distance,
            "fov_deg": self.fov_deg,
            "width": self.width,
            "height": self.height,
            "azimuth0_deg": self.azimuth0_deg,
            "light_elevations_deg": list(self.light_elevations_deg),
            "light_rotations": self.light_rotations,
            "light_azimuth0_deg": self.light_azimuth0_deg,
        }


@dataclass(frozen=True)
class Preset:
    """An acquisition preset: the rig and the settings of acquisition and build.

    spp: stratified samples per pixel side (spp x spp rays; anti-aliased masks and images).
    hull_resolution: voxels along the longest side of the carving grid.
    surfel_spacing_px: surfel spacing h in acquisition pixels at the object's distance.
    tile: pixel tile side of store chunks and of the codec's blocks.
    codec_psnr_db: the codec's PSNR target in dB; None takes :data:`srf.codec.TARGET_PSNR_DB`.
    """

    name: str
    turntable: TurntableSpec
    spp: int
    hull_resolution: int
    surfel_spacing_px: float
    tile: int
    codec_psnr_db: float | None = None

    def rig(self) -> Rig:
        return Rig.turntable(self.turntable)


PRESETS: dict[str, Preset] = {
    "tiny": Preset(
        "tiny",
        TurntableSpec(
            name="tiny", camera_elevations_deg=(-5.0, 25.0, 55.0), steps=8, width=64, height=64,
            light_elevations_deg=(-15.0, 25.0, 65.0), light_rotations=4,
        ),
        spp=2, hull_resolution=64, surfel_spacing_px=1.5, tile=16,
    ),
    "demo": Preset(
        "demo",
        TurntableSpec(
            name="demo", camera_elevations_deg=(-10.0, 10.0, 30.0, 50.0, 70.0), steps=30,
            width=256, height=256,
            light_elevations_deg=(-15.0, 20.0, 55.0), light_rotations=10,
        ),
        # 51 dB: `captured` at 36 dB needs it (about 11 : 1 on the payload, 30 MB of store); 256 px
        # so that the 512 px clip magnifies the captures 2x, not 4x; 0.6 px surfels: as many as
        # 0.3 px at 128 (look-ups at pixels sample the captures at each pixel's own point)
        spp=2, hull_resolution=128, surfel_spacing_px=0.6, tile=16, codec_psnr_db=51.0,
    ),
    "doll": Preset(
        "doll",
        TurntableSpec(
            name="doll", camera_elevations_deg=(-15.0, 0.0, 15.0, 35.0, 55.0, 75.0), steps=72,
            width=512, height=512,
            light_elevations_deg=(-20.0, 10.0, 40.0, 70.0), light_rotations=15,
        ),
        # 51 dB: `captured` at 36 dB, about 21 : 1 (the paper's floor is 10 : 1)
        spp=2, hull_resolution=256, surfel_spacing_px=1.0, tile=32, codec_psnr_db=51.0,
    ),
    # the paper's mug set (216 views over 180 degrees, 44 lights) scaled down so a Mitsuba
    # capture takes minutes on two cores: 36 views all around, 18 lights
    "mug": Preset(
        "mug",
        TurntableSpec(
            name="mug", camera_elevations_deg=(5.0, 30.0), steps=18, width=128, height=128,
            light_elevations_deg=(-15.0, 20.0, 55.0), light_rotations=6,
        ),
        spp=2, hull_resolution=128, surfel_spacing_px=0.3, tile=16,
    ),
}


def get_preset(name: str) -> Preset:
    try:
        return PRESETS[name]
    except KeyError:
        raise RigError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}") from None


# --------------------------------------------------------------------------------------------
# Render cameras from the command line
# --------------------------------------------------------------------------------------------


def _scaled(cam: Camera, size: tuple[int, int] | None) -> Camera:
    """The same camera at another image size (intrinsics scaled with the image)."""
    if size is None or (size[0] == cam.width and size[1] == cam.height):
        return cam
    sx, sy = size[0] / cam.width, size[1] / cam.height
    K = cam.K.copy()
    K[0] *= sx
    K[1] *= sy
    return Camera(K=K, R=cam.R.copy(), t=cam.t.copy(), width=int(size[0]), height=int(size[1]))


def camera_from_spec(spec: str | None, rig: Rig, size: tuple[int, int] | None = None) -> Camera:
    """A render camera from a command-line spec.

    - ``orbit:az=DEG,el=DEG,dist=D,fov=DEG`` (any subset; defaults az=20, el=15, the rig's
      distance and field of view): a camera on a sphere around the origin looking at it;
    - ``view:N``: acquisition camera N of the rig;
    - a path to a camera JSON ``{"K": 3x3, "R": 3x3, "t": 3, "width": W, "height": H}``.
    ``size`` (width, height) overrides the image size (intrinsics scale with it).
    """
    tt = rig.meta.get("turntable", {})
    C = rig.centers
    dist0 = float(tt.get("distance", np.median(np.linalg.norm(C, axis=1))))
    fov0 = float(tt.get("fov_deg", np.degrees(2 * np.arctan(0.5 * rig.width / rig.K[0, 0, 0]))))
    W, H = size if size is not None else (rig.width, rig.height)
    if spec is None or spec.startswith("orbit"):
        params = {"az": 20.0, "el": 15.0, "dist": dist0, "fov": fov0}
        body = "" if spec is None else spec[len("orbit"):].lstrip(":")
        if body:
            for item in body.split(","):
                key, sep, val = item.partition("=")
                key = key.strip()
                if not sep or key not in params:
                    raise RigError(f"bad camera spec {spec!r}: expected orbit:az=..,el=..,dist=..,fov=..")
                try:
                    params[key] = float(val)
                except ValueError:
                    raise RigError(f"bad camera spec {spec!r}: {key} must be a number") from None
        if not all(np.isfinite(list(params.values()))):
            raise RigError(f"bad camera spec {spec!r}: values must be finite")
        if abs(params["el"]) >= 90:
            raise RigError("orbit elevation must lie strictly between -90 and 90 degrees")
        if not 0 < params["dist"] <= 1e6:
            raise RigError(f"orbit distance must be in (0, 1e6], got {params['dist']:g}")
        return Camera.orbit(params["az"], params["el"], params["dist"], params["fov"], W, H)
    if spec.startswith("view:"):
        try:
            v = int(spec[5:])
        except ValueError:
            raise RigError(f"bad camera spec {spec!r}: expected view:N") from None
        return _scaled(rig.camera(v), size)
    p = Path(spec)
    if not p.is_file():
        raise RigError(f"bad camera spec {spec!r}: not orbit:..., view:N or an existing camera JSON")
    d = read_json(p, "camera file")
    if not isinstance(d, dict):
        raise RigError(f"camera file {p}: expected an object with K, R, t, width, height")
    try:
        w, h = (int(x) for x in _image_sizes([[d["width"], d["height"]]])[0])
        cam = Camera(K=np.array(d["K"], np.float64), R=np.array(d["R"], np.float64),
                     t=np.array(d["t"], np.float64), width=w, height=h)
    except KeyError as e:
        raise RigError(f"camera file {p}: missing key {e}") from None
    except (TypeError, ValueError, OverflowError, RecursionError) as e:
        raise RigError(f"camera file {p}: {type(e).__name__}: {str(e)[:80]}") from None
    Rig(K=cam.K[None], R=cam.R[None], t=cam.t[None], size=[[cam.width, cam.height]],
        light_dir=[[[0.0, 0.0, 1.0]]], light_rgb=[[[1.0, 1.0, 1.0]]])  # validates K and R
    return _scaled(cam, size)


def _is_number(x) -> bool:
    """A finite int or float (not a bool; an int too large for a float is not a number here)."""
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        return False
    return abs(x) < 1e300 if isinstance(x, int) else math.isfinite(x)



def _image_sizes(size) -> np.ndarray:
    """(V, 2) int32 image sizes from any array-like of whole numbers in 1..MAX_IMAGE_SIDE;
    RigError otherwise (a cast alone would wrap 2**32 + 64 to 64, and truncate 64.5)."""
    try:
        a = np.asarray(size)
        if a.dtype == object or a.dtype.kind not in "iuf":
            raise ValueError
        a = a.astype(np.float64)
    except (TypeError, ValueError, OverflowError):
        raise RigError("camera image sizes must be whole numbers") from None
    if not np.all(np.isfinite(a)) or np.any(a != np.round(a)):
        raise RigError("camera image sizes must be whole numbers")
    if a.size and (a.min() < 1 or a.max() > MAX_IMAGE_SIDE):
        raise RigError(f"camera image sizes must lie in 1..{MAX_IMAGE_SIDE} pixels, got "
                       f"{int(a.min()) if a.min() < 1 else int(a.max())}")
    return a.astype(np.int32)


def read_json(path: str | Path, what: str) -> Any:
    """A JSON document from a file; a one-line error when it cannot be read (see
    :func:`srf.files.read_text`), is not JSON or nests too deeply."""
    from srf.files import read_text

    p = Path(path)
    text = read_text(p, what)
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise RigError(f"{what} {p} is not valid JSON (line {e.lineno}: {e.msg})") from None
    except RecursionError:
        raise RigError(f"{what} {p} nests too deeply") from None
