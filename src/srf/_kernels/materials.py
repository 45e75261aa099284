"""Kernels of the virtual light stage's materials: analytic BRDFs and procedural albedo textures.

Each Numba kernel has a plain-NumPy twin (suffix ``_ref``) that the tests compare it against.
Both compute in float64 internally and the callers cast the results to float32.

Material parameters come packed as rows of a ``(M, N_PARAMS) float32`` table (layout below,
filled by :class:`srf.capture.materials.MaterialTable`), the BRDF kind as ``(M,) int32``.

Shading frame: ``n`` the unit shading normal, ``t`` the tangent Gram-Schmidt'ed against ``n``,
``b = n x t``. Directions ``wi`` (toward the light) and ``wo`` (toward the viewer) are unit
vectors pointing away from the surface.

BRDFs (``f_r``, per RGB channel):

- Lambert: ``albedo / pi``.
- GGX metal (isotropic, or anisotropic with ``alpha_u`` along ``t`` and ``alpha_v`` along ``b``):
  ``F(wi.h) D(h) G(wi, wo) / (4 cos_i cos_o)`` with Schlick's Fresnel on an RGB ``F0`` and the
  height-correlated Smith masking-shadowing ``G = 1 / (1 + Lambda(wi) + Lambda(wo))``, which is
  symmetric in ``wi`` and ``wo`` (so the BRDF is reciprocal).
- Glossy plastic: the same GGX lobe with a dielectric ``F0`` plus the Ashikhmin-Shirley coupled
  diffuse term ``28 / (23 pi) albedo (1 - F0) (1 - (1 - cos_i / 2)^5) (1 - (1 - cos_o / 2)^5)``,
  which takes away from the diffuse part the energy the Fresnel-weighted coat reflects, is
  symmetric in ``wi`` and ``wo`` and keeps the sum's directional albedo at most 1.
- glTF metallic-roughness (``PBR``, user meshes): the mix ``(1 - m) plastic + m metal`` with the
  plastic's ``F0 = 0.04`` and the metal's ``F0 = albedo`` (the base colour), i.e. one GGX lobe
  on ``F0 = mix(0.04, albedo, m)`` plus ``(1 - m)`` of the coupled diffuse term. Its metallic
  ``m`` and alphas ``(alpha_t, alpha_b)`` vary per sample (textures): they come in a per-sample
  array ``pbr (N, 3)``; ``alpha_t != alpha_b`` is anisotropic about the sample's tangent.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from srf._kernels.pool import borrow, run_ranges

LAMBERT, PLASTIC, METAL, ANISO_METAL, PBR = 0, 1, 2, 3, 4
TEX_NONE, TEX_WOOD, TEX_FABRIC = 0, 1, 2

# Column layout of the parameter table.
P_ALPHA = 0  # GGX alpha of the isotropic kinds
P_ALPHA_U = 1  # anisotropic alpha along the tangent
P_ALPHA_V = 2  # anisotropic alpha along the bitangent
P_F0 = 3  # 3 columns: Schlick F0 (RGB)
P_TEX = 6  # texture id
P_TEX_SCALE = 7  # texture feature size, scene units
P_ALBEDO = 8  # 3 columns: diffuse albedo / texture color 1
P_ALBEDO2 = 11  # 3 columns: texture color 2
P_AXIS = 14  # 3 columns: texture axis (wood ring axis, fabric warp direction), unit
P_AXIS2 = 17  # 3 columns: unit vector perpendicular to the axis (fabric weft direction)
P_AXIS3 = 20  # 3 columns: axis x axis2
P_SEED = 23  # texture seed (integer stored as float)
N_PARAMS = 24

_INV_PI = 1.0 / math.pi
_AS_NORM = 28.0 / (23.0 * math.pi)  # Ashikhmin-Shirley diffuse normalization
_F0_DIELECTRIC = 0.04  # the glTF metallic-roughness model's dielectric F0
_MASK32 = 0xFFFFFFFF


# --------------------------------------------------------------------------------------------
# BRDF, Numba


@numba.njit(cache=True, fastmath=False, inline="always")
def _lambda_ggx(wx, wy, wz, au, av):
    # Smith Lambda of the anisotropic GGX distribution; wz > 0.
    s = (au * au * wx * wx + av * av * wy * wy) / (wz * wz)
    return 0.5 * (math.sqrt(1.0 + s) - 1.0)


@numba.njit(cache=True, fastmath=False)
def _brdf_one(k, prm, alb, n, tg, wi, wo, out, with_cos, metal, au, av):
    """f_r (times cos_i when with_cos) of one sample into out[0:3]; ``metal``, ``au``, ``av``:
    the PBR kind's per-sample metallic and alphas (the other kinds read theirs from prm)."""
    nx, ny, nz = float(n[0]), float(n[1]), float(n[2])
    # Re-normalize: float32 "unit" normals are off by ~1e-7, which the anisotropic frame would
    # amplify by 1 / alpha^2.
    nl = math.sqrt(nx * nx + ny * ny + nz * nz)
    nx /= nl
    ny /= nl
    nz /= nl
    ix, iy, iz = float(wi[0]), float(wi[1]), float(wi[2])
    ox, oy, oz = float(wo[0]), float(wo[1]), float(wo[2])
    ci = nx * ix + ny * iy + nz * iz
    co = nx * ox + ny * oy + nz * oz
    if ci <= 0.0 or co <= 0.0:
        out[0] = 0.0
        out[1] = 0.0
        out[2] = 0.0
        return
    cosf = ci if with_cos else 1.0
    if k == LAMBERT:
        for c in range(3):
            out[c] = alb[c] * _INV_PI * cosf
        return
    # Half vector (wi + wo has a positive n component here, so it is never zero).
    hx, hy, hz = ix + ox, iy + oy, iz + oz
    hl = math.sqrt(hx * hx + hy * hy + hz * hz)
    hx /= hl
    hy /= hl
    hz /= hl
    hn = hx * nx + hy * ny + hz * nz
    if k == ANISO_METAL:
        au = float(prm[P_ALPHA_U])
        av = float(prm[P_ALPHA_V])
    elif k != PBR:
        au = float(prm[P_ALPHA])
        av = au
    if au != av:
        # Tangent frame: Gram-Schmidt, with a fallback where the tangent is (nearly) parallel
        # to n.
        tx, ty, tz = float(tg[0]), float(tg[1]), float(tg[2])
        d = tx * nx + ty * ny + tz * nz
        tx -= d * nx
        ty -= d * ny
        tz -= d * nz
        tl = math.sqrt(tx * tx + ty * ty + tz * tz)
        if not tl > 1e-6:
            if abs(nx) < 0.9:
                tx, ty, tz = 1.0 - nx * nx, -nx * ny, -nx * nz
            else:
                tx, ty, tz = -ny * nx, 1.0 - ny * ny, -ny * nz
            tl = math.sqrt(tx * tx + ty * ty + tz * tz)
        tx /= tl
        ty /= tl
        tz /= tl
        bx = ny * tz - nz * ty
        by = nz * tx - nx * tz
        bz = nx * ty - ny * tx
        ht = hx * tx + hy * ty + hz * tz
        hb = hx * bx + hy * by + hz * bz
        e = (ht / au) ** 2 + (hb / av) ** 2 + hn * hn
        lam_i = _lambda_ggx(ix * tx + iy * ty + iz * tz, ix * bx + iy * by + iz * bz, ci, au, av)
        lam_o = _lambda_ggx(ox * tx + oy * ty + oz * tz, ox * bx + oy * by + oz * bz, co, au, av)
    else:
        # Isotropic: only the polar angles matter, so no tangent frame is needed.
        a2 = au * au
        e = max(1.0 - hn * hn, 0.0) / a2 + hn * hn
        si = max(ix * ix + iy * iy + iz * iz - ci * ci, 0.0)
        so = max(ox * ox + oy * oy + oz * oz - co * co, 0.0)
        lam_i = 0.5 * (math.sqrt(1.0 + a2 * si / (ci * ci)) - 1.0)
        lam_o = 0.5 * (math.sqrt(1.0 + a2 * so / (co * co)) - 1.0)
    dist = 1.0 / (math.pi * au * av * e * e)
    g = 1.0 / (1.0 + lam_i + lam_o)
    vh = ix * hx + iy * hy + iz * hz
    fw = (1.0 - vh) ** 5
    spec = dist * g / (4.0 * ci * co) * cosf
    if k == PLASTIC:
        dcoup = _AS_NORM * (1.0 - (1.0 - 0.5 * ci) ** 5) * (1.0 - (1.0 - 0.5 * co) ** 5) * cosf
        for c in range(3):
            f0 = float(prm[P_F0 + c])
            out[c] = (f0 + (1.0 - f0) * fw) * spec + alb[c] * (1.0 - f0) * dcoup
    elif k == PBR:
        dcoup = _AS_NORM * (1.0 - (1.0 - 0.5 * ci) ** 5) * (1.0 - (1.0 - 0.5 * co) ** 5) * cosf
        for c in range(3):
            f0 = _F0_DIELECTRIC + (alb[c] - _F0_DIELECTRIC) * metal
            out[c] = ((f0 + (1.0 - f0) * fw) * spec
                      + (1.0 - metal) * alb[c] * (1.0 - _F0_DIELECTRIC) * dcoup)
    else:
        for c in range(3):
            f0 = float(prm[P_F0 + c])
            out[c] = (f0 + (1.0 - f0) * fw) * spec


@numba.njit(cache=True, nogil=True, fastmath=False)
def _brdf_kernel_range(lo_, hi_, kind, params, mat_id, albedo, n, tangent, wi, wo, with_cos, pbr, out):
    """Iterations lo_ <= i < hi_ of :func:`brdf_kernel` (the arrays borrowed: srf._kernels.pool.borrow)."""
    kind, params, mat_id, albedo, n = borrow(kind), borrow(params), borrow(mat_id), borrow(albedo), borrow(n)
    tangent, wi, wo, pbr, out = borrow(tangent), borrow(wi), borrow(wo), borrow(pbr), borrow(out)
    for i in range(lo_, hi_):
        m = mat_id[i]
        k = kind[m]
        if k == PBR:
            metal, au, av = float(pbr[i, 0]), float(pbr[i, 1]), float(pbr[i, 2])
        else:
            metal, au, av = 0.0, 0.0, 0.0
        _brdf_one(k, params[m], albedo[i], n[i], tangent[i], wi[i], wo[i], out[i], with_cos, metal, au, av)


def brdf_kernel(kind, params, mat_id, albedo, n, tangent, wi, wo, with_cos, pbr, out):
    """Fill out (N, 3) float32 with f_r(wi, wo) [* max(0, n.wi) when with_cos]. ``pbr`` (N, 3)
    per-sample (metallic, alpha_t, alpha_b), read only for samples of the PBR kind (a (0, 3)
    array when there are none)."""
    run_ranges(_brdf_kernel_range, 0, mat_id.shape[0], kind, params, mat_id, albedo, n, tangent, wi, wo, with_cos,
               pbr, out)

# --------------------------------------------------------------------------------------------
# BRDF, NumPy twin


def _dot(a, b):
    return np.einsum("ij,ij->i", a, b)


def brdf_ref(kind, params, mat_id, albedo, n, tangent, wi, wo, with_cos, pbr):
    """NumPy twin of :func:`brdf_kernel`; returns (N, 3) float64. It evaluates every specular
    kind in the tangent frame (the kernel skips the frame for the isotropic kinds)."""
    n = n.astype(np.float64)
    n = n / np.linalg.norm(n, axis=1, keepdims=True)
    wi = wi.astype(np.float64)
    wo = wo.astype(np.float64)
    tg = tangent.astype(np.float64)
    alb = albedo.astype(np.float64)
    prm = params.astype(np.float64)[mat_id]
    k = kind[mat_id]
    ci = _dot(n, wi)
    co = _dot(n, wo)
    valid = (ci > 0.0) & (co > 0.0)
    ci_s = np.where(valid, ci, 1.0)
    co_s = np.where(valid, co, 1.0)
    cosf = ci_s if with_cos else np.ones_like(ci_s)

    t = tg - _dot(tg, n)[:, None] * n
    tl = np.linalg.norm(t, axis=1)
    bad = ~(tl > 1e-6)
    if np.any(bad):
        nb = n[bad]
        use_x = np.abs(nb[:, 0]) < 0.9
        a = np.where(use_x[:, None], np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))
        t[bad] = a - _dot(a, nb)[:, None] * nb
        tl[bad] = np.linalg.norm(t[bad], axis=1)
    t = t / tl[:, None]
    b = np.cross(n, t)
    h = wi + wo
    hl = np.linalg.norm(h, axis=1)
    h = h / np.where(hl > 0, hl, 1.0)[:, None]

    aniso = k == ANISO_METAL
    is_pbr = k == PBR
    sp = np.zeros((len(k), 3))
    if np.any(is_pbr):
        sp[is_pbr] = pbr[is_pbr].astype(np.float64)
    metal = sp[:, 0:1]
    au = np.where(aniso, prm[:, P_ALPHA_U], np.where(is_pbr, sp[:, 1], prm[:, P_ALPHA]))
    av = np.where(aniso, prm[:, P_ALPHA_V], np.where(is_pbr, sp[:, 2], prm[:, P_ALPHA]))
    e = (_dot(h, t) / au) ** 2 + (_dot(h, b) / av) ** 2 + _dot(h, n) ** 2
    dist = 1.0 / (np.pi * au * av * e * e)

    def lam(w, cw):
        s = (au**2 * _dot(w, t) ** 2 + av**2 * _dot(w, b) ** 2) / cw**2
        return 0.5 * (np.sqrt(1.0 + s) - 1.0)

    g = 1.0 / (1.0 + lam(wi, ci_s) + lam(wo, co_s))
    f0 = np.where(is_pbr[:, None], _F0_DIELECTRIC + (alb - _F0_DIELECTRIC) * metal, prm[:, P_F0 : P_F0 + 3])
    fres = f0 + (1.0 - f0) * ((1.0 - _dot(wi, h)) ** 5)[:, None]
    spec = fres * (dist * g / (4.0 * ci_s * co_s) * cosf)[:, None]
    dcoup = _AS_NORM * (1.0 - (1.0 - 0.5 * ci_s) ** 5) * (1.0 - (1.0 - 0.5 * co_s) ** 5) * cosf
    plastic = spec + alb * (1.0 - f0) * dcoup[:, None]
    lamb = alb * (_INV_PI * cosf)[:, None]
    gltf = spec + (1.0 - metal) * alb * (1.0 - _F0_DIELECTRIC) * dcoup[:, None]
    out = np.where((k == LAMBERT)[:, None], lamb, np.where((k == PLASTIC)[:, None], plastic,
                                                           np.where(is_pbr[:, None], gltf, spec)))
    return np.where(valid[:, None], out, 0.0)


# --------------------------------------------------------------------------------------------
# Procedural textures, Numba
#
# Value noise on the integer lattice: a 32-bit integer hash of the lattice point, interpolated
# with the quintic fade, so it is C2 and band-limited to about one lattice spacing. All integer
# arithmetic stays below 2**63, so NumPy's int64 and Numba's give identical bits.


@numba.njit(cache=True, fastmath=False, inline="always")
def _hash3(ix, iy, iz, seed):
    h = ((ix * 73856093) ^ (iy * 19349663) ^ (iz * 83492791) ^ (seed * 2654435761)) & _MASK32
    h = (((h >> 16) ^ h) * 0x45D9F3B) & _MASK32
    h = (((h >> 16) ^ h) * 0x45D9F3B) & _MASK32
    h = (h >> 16) ^ h
    return h * (1.0 / 4294967296.0)


@numba.njit(cache=True, fastmath=False, inline="always")
def _fade(x):
    return x * x * x * (x * (x * 6.0 - 15.0) + 10.0)


@numba.njit(cache=True, fastmath=False)
def _noise(x, y, z, seed):
    """Smooth value noise in [0, 1] at (x, y, z) lattice units."""
    fx, fy, fz = math.floor(x), math.floor(y), math.floor(z)
    ix, iy, iz = np.int64(fx), np.int64(fy), np.int64(fz)
    ux, uy, uz = _fade(x - fx), _fade(y - fy), _fade(z - fz)
    acc = 0.0
    for dz in range(2):
        wz = uz if dz else 1.0 - uz
        for dy in range(2):
            wy = uy if dy else 1.0 - uy
            for dx in range(2):
                wx = ux if dx else 1.0 - ux
                acc += wx * wy * wz * _hash3(ix + dx, iy + dy, iz + dz, seed)
    return acc


@numba.njit(cache=True, fastmath=False, inline="always")
def _smoothstep(e0, e1, x):
    t = min(max((x - e0) / (e1 - e0), 0.0), 1.0)
    return t * t * (3.0 - 2.0 * t)


@numba.njit(cache=True, fastmath=False)
def _wood_mix(pa, p2, p3, s, seed):
    """Weight of wood color 2 (late wood, streaks) at axis coordinates (pa, p2, p3)."""
    r = math.sqrt(p2 * p2 + p3 * p3)
    # Low-frequency distortion of the rings (lattice of 6 ring spacings), two octaves.
    q = 1.0 / (6.0 * s)
    d = 0.65 * _noise(pa * q, p2 * q, p3 * q, seed) + 0.35 * _noise(
        2.03 * pa * q + 17.1, 2.03 * p2 * q + 5.3, 2.03 * p3 * q + 9.7, seed
    )
    phase = (r + 2.0 * s * (2.0 * d - 1.0)) / s
    ring = (0.5 + 0.5 * math.cos(2.0 * math.pi * phase)) ** 3
    # Fine streaks: noise stretched along the axis (grain fibres).
    qs = 1.0 / (0.4 * s)
    st = _noise(p2 * qs + 31.7, p3 * qs + 11.3, pa / (4.0 * s), seed + 1)
    return min(max(0.8 * ring + 0.5 * (st - 0.5) + 0.1, 0.0), 1.0)


@numba.njit(cache=True, fastmath=False)
def _fabric_mix(a, b, s):
    """(m_a, m_b, weave, shade) of the plaid weave at warp/weft coordinates (a, b)."""
    tau = 2.0 * math.pi
    # Plaid: a wide stripe and a thin one per period s, in both thread directions.
    ma = max(
        _smoothstep(0.55, 0.8, 0.5 + 0.5 * math.cos(tau * a / s)),
        _smoothstep(0.88, 0.97, 0.5 + 0.5 * math.cos(tau * (a / s + 0.5))),
    )
    mb = max(
        _smoothstep(0.55, 0.8, 0.5 + 0.5 * math.cos(tau * b / s)),
        _smoothstep(0.88, 0.97, 0.5 + 0.5 * math.cos(tau * (b / s + 0.5))),
    )
    # Plain weave, period w: which thread lies on top, and a soft shading across each thread.
    w = s / 5.0
    wv = 0.5 + 0.5 * math.sin(tau * a / w) * math.sin(tau * b / w)
    sh_a = 0.5 + 0.5 * math.cos(tau * b / w)  # across a warp thread (it runs along a)
    sh_b = 0.5 + 0.5 * math.cos(tau * a / w)
    shade = 0.85 + 0.15 * (wv * sh_a + (1.0 - wv) * sh_b)
    return ma, mb, wv, shade


@numba.njit(cache=True, nogil=True, fastmath=False)
def _albedo_kernel_range(lo_, hi_, params, mat_id, p, out):
    """Iterations lo_ <= i < hi_ of :func:`albedo_kernel` (the arrays borrowed)."""
    params, mat_id, p, out = borrow(params), borrow(mat_id), borrow(p), borrow(out)
    for i in range(lo_, hi_):
        prm = params[mat_id[i]]
        tex = int(prm[P_TEX])
        if tex == TEX_NONE:
            for c in range(3):
                out[i, c] = prm[P_ALBEDO + c]
            continue
        px, py, pz = float(p[i, 0]), float(p[i, 1]), float(p[i, 2])
        pa = px * prm[P_AXIS] + py * prm[P_AXIS + 1] + pz * prm[P_AXIS + 2]
        p2 = px * prm[P_AXIS2] + py * prm[P_AXIS2 + 1] + pz * prm[P_AXIS2 + 2]
        s = float(prm[P_TEX_SCALE])
        seed = np.int64(prm[P_SEED])
        if tex == TEX_WOOD:
            p3 = px * prm[P_AXIS3] + py * prm[P_AXIS3 + 1] + pz * prm[P_AXIS3 + 2]
            m = _wood_mix(float(pa), float(p2), float(p3), s, seed)
            for c in range(3):
                out[i, c] = (1.0 - m) * prm[P_ALBEDO + c] + m * prm[P_ALBEDO2 + c]
        else:
            ma, mb, wv, shade = _fabric_mix(float(pa), float(p2), s)
            dark = 1.0 - 0.3 * ma * mb  # where two color-2 stripes cross: a third, darker tone
            for c in range(3):
                c1 = prm[P_ALBEDO + c]
                c2 = prm[P_ALBEDO2 + c]
                warp = (1.0 - ma) * c1 + ma * c2
                weft = (1.0 - mb) * c1 + mb * c2
                out[i, c] = ((1.0 - wv) * warp + wv * weft) * shade * dark


def albedo_kernel(params, mat_id, p, out):
    """Fill out (N, 3) float32 with the albedo of material mat_id[i] at rest position p[i]."""
    run_ranges(_albedo_kernel_range, 0, mat_id.shape[0], params, mat_id, p, out)

# --------------------------------------------------------------------------------------------
# Procedural textures, NumPy twins


def _hash3_ref(ix, iy, iz, seed):
    h = ((ix * 73856093) ^ (iy * 19349663) ^ (iz * 83492791) ^ (seed * 2654435761)) & _MASK32
    h = (((h >> 16) ^ h) * 0x45D9F3B) & _MASK32
    h = (((h >> 16) ^ h) * 0x45D9F3B) & _MASK32
    h = (h >> 16) ^ h
    return h * (1.0 / 4294967296.0)


def _fade_ref(x):
    return x * x * x * (x * (x * 6.0 - 15.0) + 10.0)


def noise_ref(x, y, z, seed):
    """NumPy twin of the value noise: arrays (N,) float64 and (N,) int64 seeds -> (N,) in [0, 1]."""
    fx, fy, fz = np.floor(x), np.floor(y), np.floor(z)
    ix, iy, iz = fx.astype(np.int64), fy.astype(np.int64), fz.astype(np.int64)
    ux, uy, uz = _fade_ref(x - fx), _fade_ref(y - fy), _fade_ref(z - fz)
    seed = np.asarray(seed, dtype=np.int64)
    acc = np.zeros_like(x)
    for dz in range(2):
        wz = uz if dz else 1.0 - uz
        for dy in range(2):
            wy = uy if dy else 1.0 - uy
            for dx in range(2):
                wx = ux if dx else 1.0 - ux
                acc += wx * wy * wz * _hash3_ref(ix + dx, iy + dy, iz + dz, seed)
    return acc


def _smoothstep_ref(e0, e1, x):
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _wood_mix_ref(pa, p2, p3, s, seed):
    r = np.sqrt(p2 * p2 + p3 * p3)
    q = 1.0 / (6.0 * s)
    d = 0.65 * noise_ref(pa * q, p2 * q, p3 * q, seed) + 0.35 * noise_ref(
        2.03 * pa * q + 17.1, 2.03 * p2 * q + 5.3, 2.03 * p3 * q + 9.7, seed
    )
    phase = (r + 2.0 * s * (2.0 * d - 1.0)) / s
    ring = (0.5 + 0.5 * np.cos(2.0 * np.pi * phase)) ** 3
    qs = 1.0 / (0.4 * s)
    st = noise_ref(p2 * qs + 31.7, p3 * qs + 11.3, pa / (4.0 * s), seed + 1)
    return np.clip(0.8 * ring + 0.5 * (st - 0.5) + 0.1, 0.0, 1.0)


def _fabric_mix_ref(a, b, s):
    tau = 2.0 * np.pi
    ma = np.maximum(
        _smoothstep_ref(0.55, 0.8, 0.5 + 0.5 * np.cos(tau * a / s)),
        _smoothstep_ref(0.88, 0.97, 0.5 + 0.5 * np.cos(tau * (a / s + 0.5))),
    )
    mb = np.maximum(
        _smoothstep_ref(0.55, 0.8, 0.5 + 0.5 * np.cos(tau * b / s)),
        _smoothstep_ref(0.88, 0.97, 0.5 + 0.5 * np.cos(tau * (b / s + 0.5))),
    )
    w = s / 5.0
    wv = 0.5 + 0.5 * np.sin(tau * a / w) * np.sin(tau * b / w)
    sh_a = 0.5 + 0.5 * np.cos(tau * b / w)
    sh_b = 0.5 + 0.5 * np.cos(tau * a / w)
    shade = 0.85 + 0.15 * (wv * sh_a + (1.0 - wv) * sh_b)
    return ma, mb, wv, shade


def albedo_ref(params, mat_id, p):
    """NumPy twin of :func:`albedo_kernel`; returns (N, 3) float64."""
    prm = params.astype(np.float64)[mat_id]
    p = p.astype(np.float64)
    c1 = prm[:, P_ALBEDO : P_ALBEDO + 3]
    c2 = prm[:, P_ALBEDO2 : P_ALBEDO2 + 3]
    tex = prm[:, P_TEX].astype(np.int64)
    out = c1.copy()
    pa = _dot(p, prm[:, P_AXIS : P_AXIS + 3])
    p2 = _dot(p, prm[:, P_AXIS2 : P_AXIS2 + 3])
    p3 = _dot(p, prm[:, P_AXIS3 : P_AXIS3 + 3])
    s = prm[:, P_TEX_SCALE]
    seed = prm[:, P_SEED].astype(np.int64)
    w = tex == TEX_WOOD
    if np.any(w):
        m = _wood_mix_ref(pa[w], p2[w], p3[w], s[w], seed[w])[:, None]
        out[w] = (1.0 - m) * c1[w] + m * c2[w]
    f = tex == TEX_FABRIC
    if np.any(f):
        ma, mb, wv, shade = (x[:, None] for x in _fabric_mix_ref(pa[f], p2[f], s[f]))
        warp = (1.0 - ma) * c1[f] + ma * c2[f]
        weft = (1.0 - mb) * c1[f] + mb * c2[f]
        out[f] = ((1.0 - wv) * warp + wv * weft) * shade * (1.0 - 0.3 * ma * mb)
    return out
