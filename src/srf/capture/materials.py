"""Materials of the virtual light stage: analytic BRDFs and procedural albedo textures.

BRDF kinds (see :mod:`srf._kernels.materials` for the formulas):

- ``LAMBERT``: ideal diffuse, ``albedo / pi``.
- ``PLASTIC``: glossy plastic, a dielectric GGX coat (Schlick Fresnel, ``F0`` = 0.04 by default)
  over the Ashikhmin-Shirley coupled diffuse base; reciprocal, directional albedo <= 1.
- ``METAL``: isotropic GGX with Schlick Fresnel on an RGB ``F0`` (the metal's color).
- ``ANISO_METAL``: anisotropic GGX, ``roughness_u`` along the tangent, ``roughness_v`` along the
  bitangent ``n x t``, with the anisotropic height-correlated Smith masking.
- ``PBR``: glTF 2.0 metallic-roughness (user meshes, :mod:`srf.capture.mesh`): ``albedo`` is the
  base colour, ``metallic`` mixes the glossy plastic (``F0`` 0.04) into a metal of the base
  colour, ``roughness`` is the GGX alpha (the square of glTF's perceptual roughness), and
  ``anisotropy`` / ``anisotropy_rotation`` are KHR_materials_anisotropy's strength and angle:
  ``alpha_t = mix(alpha, 1, strength^2)`` along the tangent rotated by the angle, ``alpha_b =
  alpha``. Texture maps scale these per sample (:mod:`srf.capture.maps`).

Textures are solid (3D) procedural patterns evaluated at rest-space positions, so they stay
attached to the object under deformation: ``TEX_WOOD`` (rings about ``texture_axis`` through
the origin, perturbed by smooth noise, with fine streaks along the axis) and ``TEX_FABRIC``
(a plaid of two colors in plain weave, warp along ``texture_axis``; a third, darker tone where
stripes cross). Feature sizes scale with ``texture_scale`` and stay >= ~0.03 scene units for
the builtin materials, so 128 x 128 renders with 2 x 2 supersampling do not alias badly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from srf import validate
from srf._kernels import materials as _k
from srf.errors import InputError

MATERIAL_CLASSES = ("wood", "fabric", "specular", "anisotropic", "plastic")
#: Classes of materials only the Mitsuba backend renders as they are (the mug's glass, beer and
#: foam): their ``mitsuba`` BSDF replaces the translation of their kind.
EXTRA_CLASSES = ("glass", "liquid", "foam")
LAMBERT, PLASTIC, METAL, ANISO_METAL, PBR = _k.LAMBERT, _k.PLASTIC, _k.METAL, _k.ANISO_METAL, _k.PBR
TEX_NONE, TEX_WOOD, TEX_FABRIC = _k.TEX_NONE, _k.TEX_WOOD, _k.TEX_FABRIC

_KIND_NAMES = {LAMBERT: "lambert", PLASTIC: "plastic", METAL: "metal", ANISO_METAL: "aniso_metal", PBR: "pbr"}
_TEX_NAMES = {TEX_NONE: "none", TEX_WOOD: "wood", TEX_FABRIC: "fabric"}
# GGX alphas below this make pin-point, aliasing highlights and ill-conditioned D values.
_MIN_ALPHA = 1e-3


@dataclass(frozen=True)
class Material:
    """One analytic material.

    ``albedo`` is the diffuse albedo (texture color 1); metals ignore it (their color is ``f0``).
    ``roughness*`` are GGX alphas (not squared "perceptual" roughness). ``texture_axis`` is the
    wood ring axis / fabric warp direction in rest space (need not be unit).
    """

    name: str
    material_class: str
    kind: int
    albedo: tuple[float, float, float]
    albedo2: tuple[float, float, float] = (0.0, 0.0, 0.0)
    texture: int = TEX_NONE
    texture_scale: float = 1.0
    roughness: float = 0.3
    roughness_u: float = 0.1
    roughness_v: float = 0.4
    f0: tuple[float, float, float] = (0.04, 0.04, 0.04)
    texture_axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    texture_seed: int = 0
    metallic: float = 0.0
    anisotropy: float = 0.0
    anisotropy_rotation: float = 0.0
    #: a Mitsuba 3 BSDF dictionary used instead of the translation of ``kind`` (glass, liquids),
    #: with an optional ``"medium"`` entry: the homogeneous medium inside the part
    #: (:mod:`srf.capture.mitsuba`); the builtin stage renders ``kind`` as a stand-in
    mitsuba: dict | None = field(default=None, compare=False, hash=False)

    def __post_init__(self):
        def bad(msg):
            raise InputError(f"material {self.name!r}: {msg}")

        if self.material_class not in MATERIAL_CLASSES + EXTRA_CLASSES:
            bad(f"unknown material class {self.material_class!r} "
                f"(expected one of {MATERIAL_CLASSES + EXTRA_CLASSES})")
        if self.mitsuba is not None and not (isinstance(self.mitsuba, dict) and isinstance(self.mitsuba.get("type"), str)):
            bad(f"mitsuba must be a Mitsuba BSDF dictionary with a 'type', got {self.mitsuba!r}")
        if self.kind not in _KIND_NAMES:
            bad(f"unknown BRDF kind {self.kind!r} (expected 0..4)")
        if self.texture not in _TEX_NAMES:
            bad(f"unknown texture {self.texture!r} (expected 0..2)")
        for nm in ("albedo", "albedo2", "f0"):
            v = np.asarray(getattr(self, nm), dtype=np.float64)
            if v.shape != (3,) or not np.all(np.isfinite(v)) or v.min() < 0.0 or v.max() > 1.0:
                bad(f"{nm} must be 3 values in [0, 1], got {getattr(self, nm)!r}")
        for nm in ("roughness", "roughness_u", "roughness_v"):
            v = getattr(self, nm)
            if not (math.isfinite(v) and _MIN_ALPHA <= v <= 1.0):
                bad(f"{nm} must be a GGX alpha in [{_MIN_ALPHA}, 1], got {v!r}")
        if not (math.isfinite(self.texture_scale) and self.texture_scale > 0.0):
            bad(f"texture_scale must be > 0, got {self.texture_scale!r}")
        ax = np.asarray(self.texture_axis, dtype=np.float64)
        if ax.shape != (3,) or not np.all(np.isfinite(ax)) or np.linalg.norm(ax) < 1e-9:
            bad(f"texture_axis must be a nonzero 3-vector, got {self.texture_axis!r}")
        for nm in ("metallic", "anisotropy"):
            v = getattr(self, nm)
            if not (math.isfinite(v) and 0.0 <= v <= 1.0):
                bad(f"{nm} must be in [0, 1], got {v!r}")
        if not math.isfinite(self.anisotropy_rotation):
            bad(f"anisotropy_rotation must be finite, got {self.anisotropy_rotation!r}")
        if not (0 <= int(self.texture_seed) < 2**31):
            bad(f"texture_seed must be in [0, 2**31), got {self.texture_seed!r}")


def _texture_frame(axis) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit axis a and two unit vectors completing a right-handed frame (a2, a3 = a x a2)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    # Weft direction: a fixed diagonal helper so the weft is not axis-aligned with the world,
    # which keeps the plaid visible on faces both perpendicular to x and to y.
    helper = np.array([1.0, 1.0, 0.0]) / math.sqrt(2.0)
    if abs(a @ helper) > 0.9:
        helper = np.array([0.0, 0.0, 1.0])
    a2 = helper - (helper @ a) * a
    a2 /= np.linalg.norm(a2)
    return a, a2, np.cross(a, a2)


class MaterialTable:
    """A list of Materials packed into arrays for the kernels.

    kind (M,) int32; params (M, N_PARAMS) float32 (layout: ``srf._kernels.materials.P_*``);
    materials the list, index = material id.
    """

    def __init__(self, kind: np.ndarray, params: np.ndarray, materials: list[Material]):
        self.kind = np.ascontiguousarray(kind, dtype=np.int32)
        self.params = np.ascontiguousarray(params, dtype=np.float32)
        self.materials = list(materials)
        #: (M, 3) f4 each material's (metallic, alpha_t, alpha_b) without texture maps: the
        #: per-sample ``pbr`` values of PBR samples when none are given
        self.pbr = np.array([pbr_factors(m) for m in self.materials], np.float32).reshape(-1, 3)
        self.has_pbr = bool(np.any(self.kind == PBR))

    @classmethod
    def from_materials(cls, materials: list[Material]) -> "MaterialTable":
        materials = list(materials)
        if not materials:
            raise InputError("a material table needs at least one material")
        for m in materials:
            if not isinstance(m, Material):
                raise InputError(f"expected Material objects, got {type(m).__name__}")
        P = np.zeros((len(materials), _k.N_PARAMS), dtype=np.float64)
        kind = np.zeros(len(materials), dtype=np.int32)
        for i, m in enumerate(materials):
            kind[i] = m.kind
            P[i, _k.P_ALPHA] = m.roughness
            P[i, _k.P_ALPHA_U] = m.roughness_u
            P[i, _k.P_ALPHA_V] = m.roughness_v
            P[i, _k.P_F0 : _k.P_F0 + 3] = m.f0
            P[i, _k.P_TEX] = m.texture
            P[i, _k.P_TEX_SCALE] = m.texture_scale
            P[i, _k.P_ALBEDO : _k.P_ALBEDO + 3] = m.albedo
            P[i, _k.P_ALBEDO2 : _k.P_ALBEDO2 + 3] = m.albedo2
            a, a2, a3 = _texture_frame(m.texture_axis)
            P[i, _k.P_AXIS : _k.P_AXIS + 3] = a
            P[i, _k.P_AXIS2 : _k.P_AXIS2 + 3] = a2
            P[i, _k.P_AXIS3 : _k.P_AXIS3 + 3] = a3
            P[i, _k.P_SEED] = int(m.texture_seed)
        return cls(kind, P, materials)

    def __len__(self) -> int:
        return len(self.materials)

    @property
    def names(self) -> list[str]:
        return [m.name for m in self.materials]

    def index(self, name: str) -> int:
        """Material id of the material called ``name``."""
        for i, m in enumerate(self.materials):
            if m.name == name:
                return i
        raise InputError(f"no material named {name!r} (have {', '.join(self.names)})")


def pbr_alphas(alpha, strength):
    """KHR_materials_anisotropy's alphas from the GGX alpha and the strength (arrays or floats):
    ``(alpha_t, alpha_b) = (mix(alpha, 1, strength^2), alpha)``, each at least the smallest
    alpha."""
    a = np.maximum(np.asarray(alpha, np.float64), _MIN_ALPHA)
    s2 = np.asarray(strength, np.float64) ** 2
    return a + (1.0 - a) * s2, a


def pbr_factors(m: Material) -> tuple[float, float, float]:
    """(metallic, alpha_t, alpha_b) of a material without texture maps."""
    at, ab = pbr_alphas(m.roughness, m.anisotropy)
    return float(m.metallic), float(at), float(ab)


# ------------------------------------------------------------------------------------------------
# Input checks


def _check_ids(table: MaterialTable, mat_id) -> np.ndarray:
    mid = np.asarray(mat_id)
    if mid.ndim != 1 or not np.issubdtype(mid.dtype, np.integer):
        raise InputError(
            f"mat_id must be a 1-D integer array, got {mid.dtype} with shape {mid.shape}"
        )
    if mid.size and (mid.min() < 0 or mid.max() >= len(table)):
        raise InputError(f"mat_id out of range [0, {len(table)}): min {mid.min()}, max {mid.max()}")
    return np.ascontiguousarray(mid, dtype=np.int32)


def _check_brdf_args(table, mat_id, albedo, n, tangent, wi, wo, pbr):
    if not isinstance(table, MaterialTable):
        raise InputError(f"expected a MaterialTable, got {type(table).__name__}")
    mid = _check_ids(table, mat_id)
    N = mid.shape[0]
    args = (mid,) + tuple(
        validate.points(a, nm, N, dtype=np.float32, finite=False)
        for nm, a in (("albedo", albedo), ("n", n), ("tangent", tangent), ("wi", wi), ("wo", wo))
    )
    if pbr is not None:
        pbr = validate.points(pbr, "pbr", N, dtype=np.float32, finite=False)
    elif table.has_pbr:
        pbr = table.pbr[mid]
    else:
        pbr = np.zeros((0, 3), np.float32)
    return args + (pbr,)


def _kernel_args(args, with_cos):
    # the kernel's argument order: ..., wo, with_cos, pbr
    return args[:6] + (with_cos, args[6])


# ------------------------------------------------------------------------------------------------
# Public evaluation


def albedo_at(table: MaterialTable, mat_id, p_rest) -> np.ndarray:
    """Diffuse albedo of each sample: mat_id (N,) int, p_rest (N, 3) rest-space positions
    (scene units) -> (N, 3) float32 in [0, 1]. Textures are evaluated at REST positions so they
    stay attached under deformation. Numba parallel kernel (twin: :func:`albedo_at_ref`)."""
    if not isinstance(table, MaterialTable):
        raise InputError(f"expected a MaterialTable, got {type(table).__name__}")
    mid = _check_ids(table, mat_id)
    p = validate.points(p_rest, "p_rest", mid.shape[0], dtype=np.float32, finite=False)
    out = np.empty((mid.shape[0], 3), dtype=np.float32)
    if mid.shape[0]:
        _k.albedo_kernel(table.params, mid, p, out)
    return out


def albedo_at_ref(table: MaterialTable, mat_id, p_rest) -> np.ndarray:
    """Plain-NumPy twin of :func:`albedo_at`."""
    mid = _check_ids(table, mat_id)
    p = validate.points(p_rest, "p_rest", mid.shape[0], dtype=np.float32, finite=False)
    return _k.albedo_ref(table.params, mid, p).astype(np.float32)


def brdf_cos(table, mat_id, albedo, n, tangent, wi, wo, pbr=None) -> np.ndarray:
    """f_r(wi, wo) * max(0, n.wi) per sample, (N, 3) float32.

    mat_id (N,) int; albedo (N, 3) diffuse albedo (e.g. from :func:`albedo_at`; the base colour
    of PBR materials); n (N, 3) unit shading normal; tangent (N, 3) any vector not parallel to
    n (Gram-Schmidt'ed against n here; it gives the direction of ``roughness_u`` / ``alpha_t``);
    wi (N, 3) unit toward the light; wo (N, 3) unit toward the viewer; all in one common frame;
    pbr (N, 3) optional per-sample (metallic, alpha_t, alpha_b) of PBR samples (default: their
    materials' factors, :func:`pbr_factors`). Zero where n.wi <= 0 or n.wo <= 0.
    Numba parallel kernel (twin: :func:`brdf_cos_ref`).
    """
    args = _check_brdf_args(table, mat_id, albedo, n, tangent, wi, wo, pbr)
    out = np.empty((args[0].shape[0], 3), dtype=np.float32)
    if out.shape[0]:
        _k.brdf_kernel(table.kind, table.params, *_kernel_args(args, True), out)
    return out


def brdf_cos_ref(table, mat_id, albedo, n, tangent, wi, wo, pbr=None) -> np.ndarray:
    """Plain-NumPy twin of :func:`brdf_cos` (same arguments and result)."""
    args = _check_brdf_args(table, mat_id, albedo, n, tangent, wi, wo, pbr)
    return _k.brdf_ref(table.kind, table.params, *_kernel_args(args, True)).astype(np.float32)


def brdf(table, mat_id, albedo, n, tangent, wi, wo, pbr=None) -> np.ndarray:
    """f_r(wi, wo) without the cosine, (N, 3) float32; arguments as :func:`brdf_cos`."""
    args = _check_brdf_args(table, mat_id, albedo, n, tangent, wi, wo, pbr)
    out = np.empty((args[0].shape[0], 3), dtype=np.float32)
    if out.shape[0]:
        _k.brdf_kernel(table.kind, table.params, *_kernel_args(args, False), out)
    return out


def brdf_ref(table, mat_id, albedo, n, tangent, wi, wo, pbr=None) -> np.ndarray:
    """Plain-NumPy twin of :func:`brdf`."""
    args = _check_brdf_args(table, mat_id, albedo, n, tangent, wi, wo, pbr)
    return _k.brdf_ref(table.kind, table.params, *_kernel_args(args, False)).astype(np.float32)


# ------------------------------------------------------------------------------------------------
# Builtin materials


def builtin_materials() -> dict[str, Material]:
    """The named materials of the builtin scenes (fresh dict; Materials are immutable).

    wood (Lambert, wood grain, rings about x: planks on top faces, rings on end faces),
    fabric (Lambert, red/navy plaid), gold / copper / chrome (GGX metals, class "specular"),
    brushed (anisotropic steel, alphas 0.08 / 0.4, class "anisotropic"), skin / plastic
    (glossy plastic, class "plastic").
    """
    mats = [
        Material("wood", "wood", LAMBERT, albedo=(0.66, 0.45, 0.24), albedo2=(0.36, 0.20, 0.09),
                 texture=TEX_WOOD, texture_scale=0.08, texture_axis=(1.0, 0.0, 0.0),
                 texture_seed=7),
        Material("fabric", "fabric", LAMBERT, albedo=(0.70, 0.13, 0.10),
                 albedo2=(0.10, 0.14, 0.42), texture=TEX_FABRIC, texture_scale=0.3,
                 texture_axis=(0.0, 0.0, 1.0)),
        Material("gold", "specular", METAL, albedo=(1.0, 0.71, 0.29), roughness=0.2,
                 f0=(1.0, 0.71, 0.29)),
        Material("copper", "specular", METAL, albedo=(0.95, 0.64, 0.54), roughness=0.25,
                 f0=(0.95, 0.64, 0.54)),
        Material("chrome", "specular", METAL, albedo=(0.55, 0.56, 0.55), roughness=0.12,
                 f0=(0.55, 0.56, 0.55)),
        Material("brushed", "anisotropic", ANISO_METAL, albedo=(0.91, 0.92, 0.92),
                 roughness=0.2, roughness_u=0.08, roughness_v=0.4, f0=(0.91, 0.92, 0.92)),
        Material("skin", "plastic", PLASTIC, albedo=(0.80, 0.56, 0.46), roughness=0.35),
        Material("plastic", "plastic", PLASTIC, albedo=(0.12, 0.30, 0.75), roughness=0.25),
    ]
    return {m.name: m for m in mats}
