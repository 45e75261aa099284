"""Deferred per-pixel look-ups: appearance sampled at each output pixel, not at each surfel.

The paper looks the reflectance field up once per surfel, at the projection of the surfel's
centre p0, and splats the result: the frame then samples the captures at the surfel spacing, so
accuracy needs surfels denser than the output's pixels (design §12). Here the splatting pass
runs first, as a G-buffer: per pixel the front surface's splat of largest weight (its
*dominant* surfel, :attr:`srf.render.splat.SplatImage.id`). The pixel's ray meets that splat's
plane at splat coordinates (a, b), which the splat's local affine frame carries back to the
acquisition space:

    P0 = p0 + a u0 + b v0        (p0, u0, v0 the rest surfel; a, b from p + a u + b v on the ray)

exactly the point the pixel sees where the deformation is affine over the splat (any rigid or
stretched pose; to second order otherwise). Each pixel then repeats its dominant surfel's
shading operations (cameras, their ULR weights and the light entries, which vary slowly over
the surface) at the projection of its own P0 into each camera. The operations share the
surfel's light entries (``MergedOps.ent_of``), so nothing but positions is copied per pixel, and
they run through the same cache-ordered execution.

In an acquisition camera's own view the pixel's P0 projects onto that very pixel, so the frame
reproduces the captured image to the codec's accuracy whatever the surfel spacing.
"""

from __future__ import annotations

import numpy as np

from srf._kernels import gbuffer as _k
from srf.render.ops import MergedOps
from srf.render.splat import DEFAULT_CUTOFF
from srf.render.ulr import projection_matrices
from srf.rig import Camera, Rig

__all__ = ["PixelPoints", "pixel_points", "pixel_ops", "fill_unsampled"]


class PixelPoints:
    """The G-buffer's covered pixels: pix (Q,) i8 flat indices (row-major) into the frame, dom
    (Q,) i8 each pixel's dominant surfel (an index into the surfel arrays splatted), P0 (Q, 3)
    f8 the acquisition-space point the pixel sees."""

    def __init__(self, pix, dom, P0):
        self.pix, self.dom, self.P0 = pix, dom, P0

    def __len__(self) -> int:
        return len(self.pix)


def pixel_points(camera: Camera, ids: np.ndarray, p, u, v, p0, u0, v0, impl: str = "numba") -> PixelPoints:
    """Where each covered pixel's ray meets its dominant splat, in acquisition space.

    ids (H, W) i4 the G-buffer (-1: empty); p, u, v (n, 3) the splatted surfels (world frame:
    centre and tangent axes), p0, u0, v0 (n, 3) the same surfels at rest (acquisition space).
    The splat coordinates are clamped to the kernel's support (``DEFAULT_CUTOFF`` radii), so a
    grazing ray never carries P0 beyond the splat (:func:`srf._kernels.gbuffer.pixel_points`;
    impl="ref" its NumPy twin)."""
    H, W = ids.shape
    flat = ids.ravel()
    pix = np.flatnonzero(flat >= 0)
    dom = flat[pix].astype(np.int64)
    Minv = np.ascontiguousarray(camera.R.T @ np.linalg.inv(camera.K), np.float64)
    arrs = [np.ascontiguousarray(x, np.float32) for x in (p, u, v, p0, u0, v0)]
    P0 = np.empty((len(pix), 3), np.float64)
    k = _k.pixel_points_ref if impl == "ref" else _k.pixel_points
    k(pix, dom, int(W), np.ascontiguousarray(camera.center, np.float64), Minv, *arrs,
      float(DEFAULT_CUTOFF), P0)
    return PixelPoints(pix=pix, dom=dom, P0=P0)


def pixel_ops(m: MergedOps, pts: PixelPoints, rig: Rig, nearest: bool, impl: str = "numba") -> MergedOps:
    """The operations of the G-buffer's pixels: pixel q repeats the operations of its dominant
    surfel ``pts.dom[q]`` (``m.surfel`` indexes the same surfels) at the projection of its
    ``pts.P0[q]`` into each operation's camera (snapped to the pixel centre when ``nearest``).
    The result's ``surfel`` is the pixel's position in ``pts``; its entry groups are ``m``'s
    (shared, ``ent_of``), its weights ``op_w`` its surfel's operations'.
    :func:`srf._kernels.gbuffer.pixel_ops` (impl="ref": its twin)."""
    n_surf = max(int(pts.dom.max()) + 1 if len(pts) else 0, int(m.surfel.max()) + 1 if m.n_ops else 0)
    order = np.argsort(m.surfel, kind="stable").astype(np.int64)
    first = np.zeros(n_surf + 1, np.int64)
    np.cumsum(np.bincount(m.surfel, minlength=n_surf), out=first[1:])
    k = _k.pixel_ops_ref if impl == "ref" else _k.pixel_ops
    op_w = np.ones(m.n_ops, np.float32) if m.op_w is None else np.ascontiguousarray(m.op_w, np.float32)
    q, cam, x, y, ent_of, w = k(np.ascontiguousarray(pts.dom, np.int64), np.ascontiguousarray(pts.P0, np.float64),
                                first, order, np.ascontiguousarray(m.cam, np.int32),
                                np.ascontiguousarray(m.op_ent, np.int64), op_w, projection_matrices(rig), bool(nearest))
    return MergedOps(surfel=q, cam=cam, x=x, y=y, ent_start=m.ent_start, ent_light=m.ent_light,
                     ent_w=m.ent_w, ent_of=ent_of, op_w=None if m.op_w is None else w)


def fill_unsampled(rgb: np.ndarray, holes: np.ndarray, covered: np.ndarray, W: int,
                   rounds: int = 4) -> None:
    """Give the covered pixels whose look-ups all fell outside the captures' masks (``holes``
    (k,) i8 flat indices; they would be black) the mean of their sampled 8-neighbours, in place,
    growing inward for up to ``rounds`` passes (the surfel path leaves such surfels out of the
    splat instead, so that their neighbours cover them). rgb (H * W, 3) f4; covered (Q,) i8 the
    G-buffer's pixels; W the frame's width. Holes with no sampled pixel that near keep 0."""
    n = rgb.shape[0]
    ok = np.zeros(n, bool)
    ok[covered] = True
    ok[holes] = False
    todo = np.asarray(holes, np.int64)
    for _ in range(rounds):
        if not len(todo):
            return
        y, x = np.divmod(todo, W)
        acc = np.zeros((len(todo), 3))
        cnt = np.zeros(len(todo))
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                if dx == 0 and dy == 0:
                    continue
                yy, xx = y + dy, x + dx
                inside = (yy >= 0) & (xx >= 0) & (xx < W) & (yy * W + xx < n)
                j = np.where(inside, yy * W + xx, 0)
                use = inside & ok[j]
                acc[use] += rgb[j[use]]
                cnt[use] += 1
        got = cnt > 0
        rgb[todo[got]] = (acc[got] / cnt[got, None]).astype(rgb.dtype)
        ok[todo[got]] = True
        todo = todo[~got]
