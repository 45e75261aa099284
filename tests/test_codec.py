"""Tests of srf.codec: tile-based adaptive-rank SVD compression of reflectance images."""

from __future__ import annotations

import numpy as np
import pytest

from srf import codec
from srf._kernels import codec as kern
from srf.errors import InputError
from srf.rig import Rig, TurntableSpec

# --------------------------------------------------------------------------------------------
# synthetic light-stage data: a textured glossy sphere over a textured plate
# --------------------------------------------------------------------------------------------

_SPHERE_C = np.array([0.0, 0.0, 0.05])
_SPHERE_R = 0.55
_PLATE_Z = -0.5
_PLATE_HALF = 0.8


def _rig(size: int = 64) -> Rig:
    """The demo preset's lights (30) and camera arc at a small image size."""
    return Rig.turntable(
        TurntableSpec(
            name="test", camera_elevations_deg=(-10.0, 10.0, 30.0, 50.0, 70.0), steps=6,
            width=size, height=size, light_elevations_deg=(-15.0, 20.0, 55.0), light_rotations=10,
        )
    )


def _sphere_hit(o, d):
    """Ray-sphere distance (inf where missed); o, d (N, 3)."""
    oc = o - _SPHERE_C
    b = np.einsum("ni,ni->n", oc, d)
    c = np.einsum("ni,ni->n", oc, oc) - _SPHERE_R**2
    disc = b * b - c
    t = -b - np.sqrt(np.maximum(disc, 0.0))
    return np.where((disc > 0) & (t > 1e-6), t, np.inf)


def _plate_hit(o, d):
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (_PLATE_Z - o[:, 2]) / d[:, 2]
    p = o + t[:, None] * d
    ok = (t > 1e-6) & (np.abs(p[:, 0]) < _PLATE_HALF) & (np.abs(p[:, 1]) < _PLATE_HALF)
    return np.where(ok, t, np.inf)


def synthetic_view(rig: Rig, v: int, spp: int = 2, seed: int = 0):
    """Reflectance images (L, H, W, 3) f32 and coverage mask (H, W) f32 of view v.

    Lambert (textured) plus a normalized Blinn-Phong lobe, n.l clamped (self-shadowing), the
    sphere's cast shadow on the plate, spp x spp supersampled (anti-aliased edges). Radiance is
    for unit light intensity, as the store's reflectance images are.
    """
    rng = np.random.default_rng(seed)
    cam = rig.camera(v)
    H, W = cam.height, cam.width
    o, d = cam.pixel_rays(spp)
    o, d = o.reshape(-1, 3), d.reshape(-1, 3)
    ts, tp = _sphere_hit(o, d), _plate_hit(o, d)
    on_s = np.isfinite(ts) & (ts <= tp)
    on_p = np.isfinite(tp) & ~on_s
    t = np.where(on_s, ts, np.where(on_p, tp, 0.0))
    p = o + t[:, None] * d
    n = np.where(on_s[:, None], (p - _SPHERE_C) / _SPHERE_R, 0.0)
    n[on_p] = [0.0, 0.0, 1.0]
    flip = np.einsum("ni,ni->n", n, d) > 0
    n[flip] *= -1.0  # the plate is two-sided
    # textures: colored stripes on the sphere, a noisy checkerboard on the plate
    phase = rng.uniform(0, 2 * np.pi, 3)
    lon = np.arctan2(p[:, 1] - _SPHERE_C[1], p[:, 0] - _SPHERE_C[0])
    alb_s = 0.45 + 0.3 * np.sin(5 * lon[:, None] + phase[None, :])
    chk = ((np.floor(p[:, 0] * 6) + np.floor(p[:, 1] * 6)) % 2)[:, None]
    noise = rng.uniform(0.85, 1.15, (len(p), 1))
    alb_p = noise * np.where(chk > 0, [0.7, 0.55, 0.3], [0.15, 0.25, 0.5])
    albedo = np.where(on_s[:, None], alb_s, alb_p)
    ks = np.where(on_s, 0.6, 0.15)[:, None]
    shin = np.where(on_s, 60.0, 12.0)
    hit = on_s | on_p
    vdir = -d
    L = rig.n_lights
    out = np.zeros((L, len(p), 3))
    for j in range(L):
        l = rig.light_dir[v, j]
        ndl = np.clip(n @ l, 0.0, None)
        h = vdir + l
        h /= np.linalg.norm(h, axis=1, keepdims=True)
        ndh = np.clip(np.einsum("ni,ni->n", n, h), 0.0, None)
        spec = (shin + 8) / (8 * np.pi) * ndh**shin
        # shadow of the sphere on the plate
        lit = ~(on_p & np.isfinite(_sphere_hit(p + 1e-4 * n, np.broadcast_to(l, p.shape))))
        f = albedo / np.pi + ks * spec[:, None]
        out[j] = np.where((hit & lit)[:, None], f * ndl[:, None] * rig.light_rgb[v, j], 0.0)
    S = spp * spp
    images = out.reshape(L, H, W, S, 3).mean(axis=3).astype(np.float32)
    mask = hit.reshape(H, W, S).mean(axis=2).astype(np.float32)
    return images, mask
