"""Texture maps of user meshes: UVs, vertex colours and glTF's image maps, sampled at hit points.

A :class:`SurfaceMaps` rides on a :class:`srf.capture.scenes.Scene` loaded from a user's model
(:mod:`srf.capture.mesh`). The light stage asks it, per hit sample, for the base colour, the
per-sample (metallic, alpha_t, alpha_b) of the ``PBR`` BRDF kind, the normal-mapped shading
normal and the anisotropy tangent (:func:`shade_inputs`).

Conventions:

- ``uv`` (Nv, 2) f8 in the image convention: u to the right, v DOWN the image (row
  ``v * H``), the origin at the top-left texel corner (glTF's convention; OBJ's bottom-left v
  is flipped on load). Wrapping repeats (glTF's default sampler). Bilinear between texel
  centres.
- Image maps are kept as the file's 8-bit texels, rows top to bottom: ``base_color`` (H, W, 3)
  sRGB-encoded (decoded to linear before filtering); ``metal_rough`` (H, W, 3) linear, G =
  roughness, B = metallic (glTF); ``normal`` (H, W, 3) tangent-space ``(x, y, z) = 2 c - 1``;
  ``anisotropy`` (H, W, 3) linear, RG = direction in the tangent frame ``2 c - 1``, B = strength
  (KHR_materials_anisotropy).
- The tangent frame of a vertex: the scene's ``vertex_tangents`` (``dP/du`` of the UV mapping,
  carried by the warp's Jacobian under deformation) and ``tangent_sign`` (Nv,): the bitangent is
  ``sign * (n x t)`` (glTF's ``tangent.w``).
- ``color`` (Nv, 3) f4 linear vertex colours, multiplying the base colour.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from srf.capture.materials import PBR, MaterialTable, pbr_alphas
from srf.errors import SceneError

MAP_KINDS = ("base_color", "metal_rough", "normal", "anisotropy")


def srgb_to_linear(c):
    """The sRGB transfer curve inverted, on values in [0, 1] (array in, float64 out)."""
    c = np.asarray(c, np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


_SRGB_LUT = srgb_to_linear(np.arange(256) / 255.0)
_LINEAR_LUT = np.arange(256) / 255.0


@dataclass
class MaterialMaps:
    """The image maps of one material (each (H, W, 3) u1 or None) and the normal map's scale."""

    base_color: np.ndarray | None = None
    metal_rough: np.ndarray | None = None
    normal: np.ndarray | None = None
    anisotropy: np.ndarray | None = None
    normal_scale: float = 1.0

    def items(self):
        """(kind, image) of the maps present."""
        return [(k, getattr(self, k)) for k in MAP_KINDS if getattr(self, k) is not None]


@dataclass
class SurfaceMaps:
    """Per-vertex UVs, colours and tangent signs, and per-material image maps (material id ->
    :class:`MaterialMaps`); see the module docstring for the conventions."""

    uv: np.ndarray | None
    color: np.ndarray | None
    tangent_sign: np.ndarray
    materials: dict[int, MaterialMaps] = field(default_factory=dict)

    def validate(self, n_vertices: int, n_materials: int, name: str) -> None:
        """SceneError naming the first inconsistency."""
        def bad(msg):
            raise SceneError(f"scene {name!r}: {msg}")

        for nm, a, w in (("uv", self.uv, 2), ("color", self.color, 3)):
            if a is None:
                continue
            if a.shape != (n_vertices, w):
                bad(f"{nm} has shape {a.shape}, expected {(n_vertices, w)}")
            if not np.all(np.isfinite(a)):
                bad(f"{nm} contains non-finite values")
        if self.tangent_sign.shape != (n_vertices,) or not np.all(np.abs(self.tangent_sign) == 1.0):
            bad("tangent_sign must be (Nv,) values of +1 or -1")
        for mid, mm in self.materials.items():
            if not 0 <= mid < n_materials:
                bad(f"maps for material {mid}, which does not exist")
            for kind, img in mm.items():
                if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3 or min(img.shape[:2]) < 1:
                    bad(f"material {mid}'s {kind} map must be (H, W, 3) uint8, got {img.dtype} {img.shape}")
                if self.uv is None:
                    bad(f"material {mid} has a {kind} map but the mesh has no UVs")
            if not np.isfinite(mm.normal_scale):
                bad(f"material {mid}'s normal scale is not finite")

    def copy(self) -> "SurfaceMaps":
        # images are never written after loading: shared between copies
        return SurfaceMaps(None if self.uv is None else self.uv.copy(),
                           None if self.color is None else self.color.copy(),
                           self.tangent_sign.copy(), dict(self.materials))


def sample(image: np.ndarray, uv: np.ndarray, srgb: bool) -> np.ndarray:
    """Bilinear, repeating look-up of an (H, W, 3) u1 image at uv (N, 2) (image convention);
    (N, 3) f8 linear values (sRGB texels decoded before filtering when ``srgb``)."""
    H, W = image.shape[:2]
    lut = _SRGB_LUT if srgb else _LINEAR_LUT
    x = uv[:, 0] * W - 0.5
    y = uv[:, 1] * H - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    i0 = np.mod(y0.astype(np.int64), H)
    j0 = np.mod(x0.astype(np.int64), W)
    i1, j1 = (i0 + 1) % H, (j0 + 1) % W

    def tex(i, j):  # gather 8-bit texels, then decode: never the whole image in floats
        return lut[image[i, j]]

    return ((1 - fy) * ((1 - fx) * tex(i0, j0) + fx * tex(i0, j1))
            + fy * ((1 - fx) * tex(i1, j0) + fx * tex(i1, j1)))


def uv_tangents(vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray, normals: np.ndarray):
    """Per-vertex UV tangent frame: tangents (Nv, 3) unit ``dP/du`` orthogonal to the normals
    and signs (Nv,) of the bitangent ``dP/dv`` against ``n x t`` (+1 where undefined).

    uv in the image convention (v down). A normal map's +y points up the image (glTF), so the
    bitangent is ``-dP/dv``; the sign returned is that bitangent's against ``n x t``, glTF's
    ``tangent.w``. Tangents accumulate over faces weighted by their UV-space area.
    """
    from srf.capture.scenes import orthogonal_tangents

    tri = vertices[faces]
    tuv = uv[faces]
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    d1, d2 = tuv[:, 1] - tuv[:, 0], tuv[:, 2] - tuv[:, 0]
    det = d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1]
    ok = np.abs(det) > 1e-20
    r = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)[:, None]
    # area weighting comes with the unnormalized edges
    dpdu = (e1 * d2[:, 1:2] - e2 * d1[:, 1:2]) * r * np.abs(det)[:, None]
    dpdv = (e2 * d1[:, 0:1] - e1 * d2[:, 0:1]) * r * np.abs(det)[:, None]
    T = np.zeros_like(vertices)
    Bv = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(T, faces[:, k], dpdu)
        np.add.at(Bv, faces[:, k], dpdv)
    T = orthogonal_tangents(T, normals)
    # glTF's bitangent points to -v of the image convention (up the texture)
    sign = np.where(np.sum(np.cross(normals, T) * -Bv, axis=1) < 0.0, -1.0, 1.0)
    return T, sign


def shade_inputs(maps: SurfaceMaps | None, table: MaterialTable, mat, face, bary, faces, n, tangent, albedo):
    """The BRDF inputs of N hit samples after the texture maps.

    mat (N,) i4 material ids; face (N,) hit faces; bary (N, 3) barycentrics; faces (F, 3) the
    scene's faces; n (N, 3) f8 unit shading normals (already facing the viewer); tangent (N, 3)
    f8 unit, orthogonal to n (the vertex tangents interpolated); albedo (N, 3) f4 the
    materials' albedo (their factor for PBR materials). Returns (albedo (N, 3) f4, pbr (N, 3) f4
    or None, n (N, 3) f8 unit, tangent (N, 3) f8 unit) where pbr holds (metallic, alpha_t,
    alpha_b) of PBR samples (None when the scene has no PBR material).
    """
    if not table.has_pbr:
        return albedo, None, n, tangent
    f = faces[face]

    def interp(a):
        return bary[:, 0:1] * a[f[:, 0]] + bary[:, 1:2] * a[f[:, 1]] + bary[:, 2:3] * a[f[:, 2]]

    albedo = albedo.astype(np.float64)
    pbr = table.pbr[mat].astype(np.float64)
    n = n.copy()
    tangent = tangent.copy()
    if maps is not None and maps.color is not None:
        albedo *= interp(maps.color.astype(np.float64))
    uv = interp(maps.uv) if maps is not None and maps.uv is not None else None
    sign = np.sign(interp(maps.tangent_sign[:, None])[:, 0]) if maps is not None else np.ones(len(n))
    sign[sign == 0] = 1.0
    bit = sign[:, None] * np.cross(n, tangent)
    for mid in np.unique(mat):
        m = table.materials[int(mid)]
        if table.kind[mid] != PBR:
            continue
        sel = np.flatnonzero(mat == mid)
        mm = maps.materials.get(int(mid)) if maps is not None else None
        metal = np.full(len(sel), m.metallic)
        alpha = np.full(len(sel), m.roughness)
        strength = np.full(len(sel), m.anisotropy)
        direction = np.tile([1.0, 0.0], (len(sel), 1))
        if mm is not None and uv is not None:
            s_uv = uv[sel]
            if mm.base_color is not None:
                albedo[sel] *= sample(mm.base_color, s_uv, srgb=True)
            if mm.metal_rough is not None:
                mr = sample(mm.metal_rough, s_uv, srgb=False)
                alpha = alpha * mr[:, 1] ** 2  # alpha = (factor * texel)^2
                metal = metal * mr[:, 2]
            if mm.normal is not None:
                tn = 2.0 * sample(mm.normal, s_uv, srgb=False) - 1.0
                tn[:, :2] *= mm.normal_scale
                nn = tn[:, 0:1] * tangent[sel] + tn[:, 1:2] * bit[sel] + tn[:, 2:3] * n[sel]
                ln = np.linalg.norm(nn, axis=1, keepdims=True)
                good = (ln[:, 0] > 1e-9) & (tn[:, 2] > 0.0)
                n[sel[good]] = nn[good] / ln[good]
            if mm.anisotropy is not None:
                an = sample(mm.anisotropy, s_uv, srgb=False)
                direction = 2.0 * an[:, :2] - 1.0
                strength = strength * an[:, 2]
        c, s = np.cos(m.anisotropy_rotation), np.sin(m.anisotropy_rotation)
        dx = c * direction[:, 0] - s * direction[:, 1]
        dy = s * direction[:, 0] + c * direction[:, 1]
        ta = dx[:, None] * tangent[sel] + dy[:, None] * bit[sel]
        tl = np.linalg.norm(ta, axis=1)
        ok = tl > 1e-9
        tangent[sel[ok]] = ta[ok] / tl[ok, None]
        at, ab = pbr_alphas(alpha, strength)
        pbr[sel] = np.stack([metal, at, ab], axis=1)
    # a normal map moved n: the tangents follow it (the BRDF's frame is orthonormal)
    from srf.capture.scenes import orthogonal_tangents

    tangent = orthogonal_tangents(tangent, n)
    return np.clip(albedo, 0.0, 1.0).astype(np.float32), pbr.astype(np.float32), n, tangent
