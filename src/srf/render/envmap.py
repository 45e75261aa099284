"""Environment maps for relighting (design §11): the lat-long mapping, projection onto the
acquisition lights and sampling into directional lights.

An environment cell of solid angle ``dw`` and radiance ``L`` acts as a directional light of
intensity ``L * dw`` (see :mod:`srf.render.lights` for the radiometry).

Environment maps: the equirectangular (lat-long) mapping
--------------------------------------------------------
A map is ``data`` (H, W = 2H, 3) float32 radiance, row 0 at the top. Continuous pixel
coordinates follow the image convention of design §3: pixel (row i, col j) covers
``[i, i + 1) x [j, j + 1)`` and has its center at ``(i + 0.5, j + 0.5)``. The direction of the
continuous coordinates (row, col), in the +Z-up world, is

    theta = pi * row / H                      polar angle from +Z: row 0 = +Z (zenith),
                                              row H = -Z (nadir)
    phi   = 2 pi * col / W + radians(rotate)  azimuth about +Z, from +X toward +Y: the left
                                              edge of column 0 is at phi = rotate
    d     = (sin theta cos phi, sin theta sin phi, cos theta)

so with ``rotate_deg = 0`` the middle row's left edge (H/2, 0) is +X and (H/2, W/4) is +Y.
``rotate_deg`` turns the map about +Z, counter-clockwise seen from above (+90 moves what was at
+X to +Y). This is pbrt-v3's lat-long convention; note that a panorama seen from inside the
sphere then appears mirrored left-right (Blender's ``phi = pi - 2 pi u`` does not); maps
authored for the other convention need ``from_array(data[:, ::-1])``.

The map is piecewise constant per pixel for integration (pixel solid angle
``(2 pi / W) (cos theta_i - cos theta_{i+1})``, summing to 4 pi) and bilinear between pixel
centers for :meth:`EnvironmentMap.lookup` (wrapping in azimuth, clamped at the poles).

Two ways to light with a map (paper Fig. 2 and section IV-C):

- :meth:`EnvironmentMap.project_onto` integrates the map over each acquisition light's cell
  (weights ``w_j``, RGB), so ``sum_j w_j R_j`` is the environment-lit image of the undeformed
  object, without any per-surfel query.
- :meth:`EnvironmentMap.to_directional` samples the map once into M directional lights on
  near-equal-area cells, for deformed objects (light interpolation is the reconstruction
  filter).

Both integrate over sub-pixels (each pixel split ``s x s``, ``s = 2`` for maps up to 512 x 1024)
assigned to cells by nearest direction, so cell boundaries are finer than the map's pixels.
"""

from __future__ import annotations

import math
import os
from importlib import resources
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from srf import validate
from srf._kernels.ulr import blend_weights_ref
from srf.errors import InputError

__all__ = ["EnvironmentMap", "fibonacci_sphere", "ENV_MAPS", "PROJECTIONS"]

#: The vendored environment maps (``srf/data/<name>.exr``), see :meth:`EnvironmentMap.builtin`.
ENV_MAPS = ("studio", "sunset")
#: Cell assignments of :meth:`EnvironmentMap.project_onto`.
PROJECTIONS = ("voronoi", "ulr")

# Rec. 709 luminance: weights the radiance-weighted centroids of to_directional.
_LUMA = np.array([0.2126, 0.7152, 0.0722])
# Sub-pixels are generated and assigned this many at a time (bounds temporary memory).
_CHUNK = 1 << 18
_EXR_MAGIC = b"\x76\x2f\x31\x01"

# --------------------------------------------------------------------------------------------
# Sphere helpers
# --------------------------------------------------------------------------------------------


def fibonacci_sphere(m: int, seed: int | None = 0) -> np.ndarray:
    """``m`` near-uniform unit directions (m, 3) f8: a Fibonacci lattice (equal-area bands in z,
    golden-angle azimuths), turned by a random rotation drawn from ``seed`` (None: unrotated)."""
    k = np.arange(m, dtype=np.float64)
    z = 1.0 - (2.0 * k + 1.0) / m
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = k * math.pi * (3.0 - math.sqrt(5.0))
    pts = np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)
    if seed is not None:
        pts = pts @ _random_rotation(np.random.default_rng(seed)).T
    return pts


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random rotation (3, 3) f8 (QR of a Gaussian matrix, signs fixed)."""
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))[None, :]
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1.0
    return q


def _ulr_weights(dist: np.ndarray, k: int) -> np.ndarray:
    """ULR light weights (design §10) from sorted chord distances (N, Q) to the Q nearest
    lights: their angle penalties weighted by :func:`srf._kernels.ulr.blend_weights_ref`
    (threshold the (k+1)-th penalty, or with Q <= k the largest times its ``THR_MARGIN``),
    without the ``1 / pen`` factor: ``w ~ 1 - pen / thr``. Returns (N, min(k, Q)) f8, rows
    summing to 1."""
    pen = 2.0 * np.arcsin(np.clip(dist * 0.5, 0.0, 1.0))
    Q = pen.shape[1]
    # without the renderer's 1 / pen factor (epipole=False): the static suite's recorded env
    # figures use this form; with the factor the two environment paths agree far better
    # (docs/measurements.md, "Environment projection"), a change of the figures on its own
    w = blend_weights_ref(pen, np.full(len(pen), Q), k, epipole=False)
    return w[:, :min(k, Q)]


# --------------------------------------------------------------------------------------------
# Environment maps
# --------------------------------------------------------------------------------------------


def _check_radiance(a: np.ndarray, where: str) -> None:
    if a.ndim != 3 or a.shape[2] != 3:
        raise InputError(f"{where}: radiance must have shape (H, 2H, 3), got {a.shape}")
    H, W = a.shape[:2]
    if H < 1 or W != 2 * H:
        raise InputError(f"{where}: a lat-long map must be 2:1 (width = 2 x height), got {W} x {H}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{where}: radiance contains non-finite values (NaN or inf)")


def _check_angle_scale(rotate_deg, scale, where: str) -> tuple[float, float]:
    try:
        rot, sc = float(rotate_deg), float(scale)
    except (TypeError, ValueError):
        raise InputError(f"{where}: rotate_deg and scale must be numbers") from None
    if not math.isfinite(rot):
        raise InputError(f"{where}: rotate_deg must be finite, got {rotate_deg!r}")
    if not math.isfinite(sc) or sc < 0:
        raise InputError(f"{where}: scale must be finite and non-negative, got {scale!r}")
    return rot, sc


def _sniff(head: bytes) -> str | None:
    """Name of a known non-EXR image format from a file's first bytes, else None."""
    if head.startswith(b"\x89PNG"):
        return "a PNG image (8/16-bit integer)"
    if head.startswith(b"\xff\xd8\xff"):
        return "a JPEG image (8-bit)"
    if head.startswith(b"#?RADIANCE") or head.startswith(b"#?RGBE"):
        return "a Radiance .hdr image (convert it to OpenEXR)"
    if head[:2] in (b"II", b"MM"):
        return "a TIFF image"
    if head.startswith(b"BM"):
        return "a BMP image"
    return None


def _read_exr(path: Path) -> np.ndarray:
    """Read an OpenEXR file's R, G, B (or Y) float channels into (H, W, 3) f4."""
    where = f"environment map {path}"
    if not path.exists():
        raise InputError(f"{where}: no such file")
    if not path.is_file():
        raise InputError(f"{where}: not a file")
    try:
        with open(path, "rb") as fh:
            head = fh.read(16)
    except OSError as e:
        raise InputError(f"{where}: cannot read ({e.strerror})") from None
    if not head.startswith(_EXR_MAGIC):
        what = _sniff(head)
        raise InputError(
            f"{where}: is {what}, not an HDR OpenEXR file" if what
            else f"{where}: not an OpenEXR file (bad magic number)"
        )
    try:
        import OpenEXR
    except ImportError:  # pragma: no cover - a declared dependency
        raise InputError("reading EXR files needs the 'openexr' package (pip install openexr)") from None
    from srf.errors import SrfError
    from srf.files import check_exr_fits

    try:
        check_exr_fits(path)
        with OpenEXR.File(str(path), separate_channels=True) as f:
            chans = {name: np.asarray(c.pixels) for name, c in f.channels().items()}
    except SrfError:
        raise
    except Exception as e:  # OpenEXR raises RuntimeError and others on damaged files
        msg = str(e).strip().splitlines()
        raise InputError(f"{where}: cannot read EXR ({msg[0] if msg else type(e).__name__})") from None
    names = ["R", "G", "B"] if all(c in chans for c in "RGB") else ["Y"] if "Y" in chans else None
    if names is None:
        raise InputError(
            f"{where}: no R, G, B or Y channels (has {', '.join(sorted(chans)) or 'none'})"
        )
    planes = []
    for n in names:
        px = chans[n]
        if px.dtype not in (np.float16, np.float32):
            raise InputError(
                f"{where}: channel {n} holds {px.dtype} integers, not HDR floats (half or float)"
            )
        if px.ndim != 2:
            raise InputError(f"{where}: channel {n} has unexpected shape {px.shape}")
        planes.append(px.astype(np.float32))
    if len(planes) == 1:
        planes = planes * 3
    return np.stack(planes, axis=-1)


class EnvironmentMap:
    """An HDR environment map in lat-long (equirectangular) layout, mapped to directions as the
    module docstring states.

    ``data`` (H, W = 2H, 3) f4 radiance (already multiplied by ``scale``), read-only;
    ``rotate_deg`` the turn about +Z (counter-clockwise seen from above) applied on look-up.
    Construct with :meth:`from_exr`, :meth:`from_array` or :meth:`builtin`.
    """

    def __init__(self, data: np.ndarray, rotate_deg: float = 0.0, scale: float = 1.0,
                 name: str = "array"):
        rot, sc = _check_angle_scale(rotate_deg, scale, f"environment map {name}")
        a = np.asarray(data)
        _check_radiance(a, f"environment map {name}")
        with np.errstate(over="ignore"):
            a = (a.astype(np.float64) * sc).astype(np.float32)
        if not np.all(np.isfinite(a)):
            raise InputError(f"environment map {name}: scale {sc:g} overflows float32 radiance")
        a.flags.writeable = False
        self.data = a
        self.rotate_deg = rot
        self.scale = sc
        self.name = name
        # to_directional's lights of the unturned, unscaled map per (m, seed), shared by the
        # maps posed from this one (an animation turns and fades one map: sampled once)
        self._unit = a if sc == 1.0 else np.asarray(data, np.float64).astype(np.float32)
        self._unit_scale = sc
        self._lights: dict = {}

    def posed(self, rotate_deg: float, scale: float) -> "EnvironmentMap":
        """This map turned to ``rotate_deg`` and scaled by ``scale`` (relative to its data), as a
        new map that shares its sampled lights (:meth:`to_directional`)."""
        m = EnvironmentMap(self.data, rotate_deg, scale, self.name)
        m._unit, m._unit_scale, m._lights = self._unit, self._unit_scale * m.scale, self._lights
        return m

    # -- construction -----------------------------------------------------------------------
    @classmethod
    def from_array(cls, radiance, rotate_deg: float = 0.0, scale: float = 1.0) -> "EnvironmentMap":
        """A map from radiance (H, 2H, 3), any real dtype (stored f4). Values must be finite and
        non-negative."""
        try:
            a = np.asarray(radiance, np.float64)
        except (TypeError, ValueError):
            raise InputError("environment map: radiance must be a numeric array") from None
        _check_radiance(a, "environment map")
        if np.any(a < 0):
            raise InputError("environment map: radiance must be non-negative")
        return cls(a, rotate_deg, scale)

    @classmethod
    def from_exr(cls, path, rotate_deg: float = 0.0, scale: float = 1.0) -> "EnvironmentMap":
        """Read a lat-long OpenEXR map (half or float R, G, B channels, or Y for grey).

        Negative values (ringing of lossy EXR codecs) are clamped to 0. Raises
        :class:`InputError` for a missing or unreadable file, a file that is not a float EXR
        (a renamed PNG, integer channels), a map that is not 2:1, or non-finite values.
        """
        p = Path(os.fspath(path))
        rot, sc = _check_angle_scale(rotate_deg, scale, f"environment map {p}")
        a = _read_exr(p)
        _check_radiance(a, f"environment map {p}")
        np.maximum(a, 0.0, out=a)
        return cls(a, rot, sc, name=str(p))

    @classmethod
    def builtin(cls, name: str, rotate_deg: float = 0.0, scale: float = 1.0) -> "EnvironmentMap":
        """One of the vendored maps, :data:`ENV_MAPS` (``srf/data/<name>.exr``)."""
        if name not in ENV_MAPS:
            raise InputError(f"unknown environment map {name!r}; choose one of {', '.join(ENV_MAPS)}")
        with resources.as_file(resources.files("srf") / "data" / f"{name}.exr") as p:
            m = cls.from_exr(p, rotate_deg, scale)
        m.name = name
        return m

    def __repr__(self) -> str:
        H, W = self.shape
        return f"EnvironmentMap({self.name!r}, {W}x{H}, rotate_deg={self.rotate_deg:g}, scale={self.scale:g})"

    # -- geometry ---------------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int]:
        """(H, W)."""
        return int(self.data.shape[0]), int(self.data.shape[1])

    def direction(self, row, col) -> np.ndarray:
        """Unit directions (..., 3) f8 of continuous pixel coordinates ``row, col`` (broadcast;
        pixel (i, j) spans [i, i+1) x [j, j+1), center (i + 0.5, j + 0.5))."""
        return self._direction(row, col, self.rotate_deg)

    def _direction(self, row, col, rotate_deg: float) -> np.ndarray:
        H, W = self.shape
        theta = math.pi * np.asarray(row, np.float64) / H
        phi = 2.0 * math.pi * np.asarray(col, np.float64) / W + math.radians(rotate_deg)
        st = np.sin(theta)
        return np.stack(np.broadcast_arrays(st * np.cos(phi), st * np.sin(phi), np.cos(theta)), axis=-1)

    def coords(self, dirs) -> tuple[np.ndarray, np.ndarray]:
        """Inverse of :meth:`direction`: continuous (row in [0, H], col in [0, W)) of unit
        directions (N, 3), each (N,) f8."""
        d = validate.unit_rows(dirs, "directions")
        H, W = self.shape
        theta = np.arccos(np.clip(d[:, 2], -1.0, 1.0))
        phi = np.arctan2(d[:, 1], d[:, 0]) - math.radians(self.rotate_deg)
        u = np.mod(phi / (2.0 * math.pi), 1.0)
        return theta / math.pi * H, np.minimum(u * W, np.nextafter(W, 0))

    def lookup(self, dirs) -> np.ndarray:
        """Radiance (N, 3) f4 in directions (N, 3) (normalized here), bilinear between pixel
        centers, wrapping in azimuth and clamped to the first / last row's centers in theta."""
        row, col = self.coords(dirs)
        H, W = self.shape
        fy = np.clip(row - 0.5, 0.0, H - 1.0)
        i0 = np.minimum(np.floor(fy).astype(np.int64), max(H - 2, 0))
        i1 = np.minimum(i0 + 1, H - 1)
        ty = (fy - i0)[:, None]
        fx = col - 0.5
        j0f = np.floor(fx)
        tx = (fx - j0f)[:, None]
        j0 = np.mod(j0f.astype(np.int64), W)
        j1 = np.mod(j0 + 1, W)
        a = self.data
        top = a[i0, j0] * (1 - tx) + a[i0, j1] * tx
        bot = a[i1, j0] * (1 - tx) + a[i1, j1] * tx
        return (top * (1 - ty) + bot * ty).astype(np.float32)

    def solid_angles(self) -> np.ndarray:
        """Per-pixel solid angle (H, W) f8, ``(2 pi / W)(cos theta_i - cos theta_{i+1})``;
        sums to 4 pi."""
        H, W = self.shape
        return np.broadcast_to(_band_solid_angles(H, W)[:, None], (H, W)).copy()

    def integral(self) -> np.ndarray:
        """``sum data * solid angle`` (3,) f8: the map's radiance integrated over the sphere,
        which the intensities of :meth:`to_directional` and :meth:`project_onto` sum to."""
        w = _band_solid_angles(*self.shape)
        return np.einsum("h,hwc->c", w, self.data.astype(np.float64))

    # -- lights from the map ----------------------------------------------------------------
    def _supersampling(self) -> int:
        H, W = self.shape
        return 2 if H * W <= 512 * 1024 else 1

    def _cell_sums(self, tree: cKDTree, n: int, centroids: bool, soft_k: int = 0, unit: bool = False):
        """Integrate the map over the cells of ``tree``'s points (sub-pixel nearest-point
        assignment, or ULR soft assignment over ``soft_k`` nearest when soft_k > 0); ``unit``:
        the unturned, unscaled map instead (:meth:`to_directional`).

        Returns rgb (n, 3) f8 = sum of L dw per cell, solid angle (n,) f8, and (centroids only)
        luminance-weighted and solid-angle-weighted direction sums, (n, 3) f8 each.
        """
        H, W = self.shape
        s = self._supersampling()
        Hs, Ws = H * s, W * s
        band = _band_solid_angles(Hs, Ws)  # per sub-pixel, by sub-row
        rgb = np.zeros((n, 3))
        omega = np.zeros(n)
        wdir = np.zeros((n, 3)) if centroids else None
        gdir = np.zeros((n, 3)) if centroids else None
        rows_per = max(1, _CHUNK // Ws)
        cols = np.arange(Ws)
        for r0 in range(0, Hs, rows_per):
            rs = np.arange(r0, min(Hs, r0 + rows_per))
            rr, cc = np.meshgrid(rs, cols, indexing="ij")
            d = self._direction((rr.ravel() + 0.5) / s, (cc.ravel() + 0.5) / s, 0.0 if unit else self.rotate_deg)
            dw = band[rr.ravel()]
            pix_r, pix_c = rr.ravel() // s, cc.ravel() // s
            Lpix = (self._unit if unit else self.data)[pix_r, pix_c].astype(np.float64)
            Ld = Lpix * dw[:, None]
            if soft_k > 0:
                dist, idx = tree.query(d, k=min(soft_k + 1, n))
                w = _ulr_weights(dist, soft_k)
                for q in range(w.shape[1]):
                    for c in range(3):
                        rgb[:, c] += np.bincount(idx[:, q], w[:, q] * Ld[:, c], minlength=n)
                    omega += np.bincount(idx[:, q], w[:, q] * dw, minlength=n)
                continue
            _, idx = tree.query(d)
            for c in range(3):
                rgb[:, c] += np.bincount(idx, Ld[:, c], minlength=n)
            omega += np.bincount(idx, dw, minlength=n)
            if centroids:
                lw = (Lpix @ _LUMA) * dw
                for c in range(3):
                    wdir[:, c] += np.bincount(idx, lw * d[:, c], minlength=n)
                    gdir[:, c] += np.bincount(idx, dw * d[:, c], minlength=n)
        return rgb, omega, wdir, gdir

    def to_directional(self, m: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """Sample the map into ``m`` directional lights (paper section IV-C).

        The cells are the spherical Voronoi cells of a Fibonacci lattice of m points (randomly
        turned by ``seed``), near-equal in solid angle (4 pi / m). Each light sits at its cell's
        luminance-weighted centroid (the cell's solid-angle centroid where the cell is black)
        and has intensity ``sum over the cell of L dw``, so the lights' intensities sum to
        :meth:`integral`. Returns ``dirs`` (m, 3) f8 unit vectors toward the lights and ``rgb``
        (m, 3) f8.
        """
        H, W = self.shape
        s = self._supersampling()
        if not isinstance(m, (int, np.integer)) or isinstance(m, bool) or not 1 <= m <= H * W * s * s:
            raise InputError(f"to_directional: m must be an integer in 1..{H * W * s * s}, got {m!r}")
        if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool):
            raise InputError(f"to_directional: seed must be an integer, got {seed!r}")
        key = (int(m), int(seed))
        if key not in self._lights:
            # the cells of the unscaled map in its own frame: the lattice turns with the map
            # (the lights do not swim over it as it turns) and the intensities scale with it
            pts = fibonacci_sphere(int(m), int(seed))
            rgb, _, wdir, gdir = self._cell_sums(cKDTree(pts), int(m), centroids=True, unit=True)
            dirs = pts.copy()
            for acc in (gdir, wdir):  # weighted centroid where defined, else geometric
                nrm = np.linalg.norm(acc, axis=1)
                ok = nrm > 1e-12 * max(1.0, float(nrm.max(initial=0.0)))
                dirs[ok] = acc[ok] / nrm[ok, None]
            self._lights[key] = (dirs, rgb)
        dirs0, rgb0 = self._lights[key]
        c, s = math.cos(math.radians(self.rotate_deg)), math.sin(math.radians(self.rotate_deg))
        dirs = np.stack([c * dirs0[:, 0] - s * dirs0[:, 1], s * dirs0[:, 0] + c * dirs0[:, 1], dirs0[:, 2]], axis=1)
        return dirs, rgb0 * self._unit_scale

    def cell_solid_angles(self, light_dirs) -> np.ndarray:
        """Solid angle (L,) f8 of each direction's nearest-direction (Voronoi) cell, as
        measured by the sub-pixel assignment of :meth:`project_onto`; sums to 4 pi."""
        d = validate.unit_rows(light_dirs, "light directions")
        _, omega, _, _ = self._cell_sums(cKDTree(d), len(d), centroids=False)
        return omega

    def project_onto(self, light_dirs, soft: str | bool = "voronoi", k: int = 3) -> np.ndarray:
        """Weights (L, 3) f8 of acquisition lights ``light_dirs`` (L, 3) (unit, toward the
        lights) such that ``sum_j w_j R_j`` is the image of the undeformed object lit by the
        map (paper Fig. 2); the weights sum to :meth:`integral`.

        ``soft="voronoi"`` (or False): each direction's radiance goes to its nearest light
        (the light's spherical Voronoi cell, solid-angle weighted). ``soft="ulr"`` (or True):
        it is shared among its ``k`` nearest lights with the ULR light weights of design
        §10, ``1 - angle / angle_(k+1)`` normalized (the renderer's weight function,
        :func:`srf._kernels.ulr.blend_weights_ref`, without its ``1 / angle`` factor: see
        ``_ulr_weights``), the interpolation a renderer applies to each of the M lights of
        :meth:`to_directional` but for that factor, so both environment paths then nearly
        agree inside the renderer too. Measured on the doll under the vendored maps: with the
        demo rig's 30 lights "ulr" is 1 to 2 dB closer to the M-light image and halves the
        mean bias; with hundreds of lights "voronoi" is closer (ULR's sharing then only blurs
        the map).
        """
        d = validate.unit_rows(light_dirs, "light directions")
        mode = ("ulr" if soft else "voronoi") if isinstance(soft, bool) else soft
        if mode not in PROJECTIONS:
            raise InputError(f"project_onto: soft must be one of {', '.join(PROJECTIONS)}, got {soft!r}")
        if not isinstance(k, (int, np.integer)) or isinstance(k, bool) or k < 1:
            raise InputError(f"project_onto: k must be a positive integer, got {k!r}")
        L = len(d)
        soft_k = int(k) if mode == "ulr" and L > 1 else 0
        rgb, _, _, _ = self._cell_sums(cKDTree(d), L, centroids=False, soft_k=soft_k)
        return rgb


def _band_solid_angles(H: int, W: int) -> np.ndarray:
    """Solid angle (H,) f8 of one pixel in each row of an H x W lat-long grid."""
    c = np.cos(np.pi * np.arange(H + 1) / H)
    return (2.0 * np.pi / W) * (c[:-1] - c[1:])
