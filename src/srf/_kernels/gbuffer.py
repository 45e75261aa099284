"""Kernels of deferred per-pixel look-ups (``srf.render.gbuffer``), each with a NumPy twin ``*_ref``.

``pixel_points``  per covered pixel of the G-buffer: where its ray meets its dominant splat's
                  plane, as splat coordinates (a, b) clamped to the kernel's support, carried to
                  the acquisition space by the rest frame: ``P0 = p0 + a u0 + b v0``.
``pixel_ops``     per pixel, its dominant surfel's operations repeated at the projection of its
                  P0 into each operation's camera.

Pixel (i, j) has its centre at (j + 0.5, i + 0.5). Arithmetic is float64 in both.
"""

from __future__ import annotations

import numba
import numpy as np

from srf._kernels.pool import run_ranges


@numba.njit(cache=True, nogil=True)
def _pixel_points_range(q0, q1, pix, dom, W, C, Minv, p, u, v, p0, u0, v0, clamp, out):
    """Pixels q0 <= q < q1 of :func:`pixel_points`."""
    for q in range(q0, q1):
        i = pix[q] // W
        j = pix[q] - i * W
        x = j + 0.5
        y = i + 0.5
        d0 = Minv[0, 0] * x + Minv[0, 1] * y + Minv[0, 2]
        d1 = Minv[1, 0] * x + Minv[1, 1] * y + Minv[1, 2]
        d2 = Minv[2, 0] * x + Minv[2, 1] * y + Minv[2, 2]
        s = dom[q]
        us0, us1, us2 = np.float64(u[s, 0]), np.float64(u[s, 1]), np.float64(u[s, 2])
        vs0, vs1, vs2 = np.float64(v[s, 0]), np.float64(v[s, 1]), np.float64(v[s, 2])
        n0 = us1 * vs2 - us2 * vs1
        n1 = us2 * vs0 - us0 * vs2
        n2 = us0 * vs1 - us1 * vs0
        den = n0 * d0 + n1 * d1 + n2 * d2
        if abs(den) <= 1e-30:
            den = 1e-30
        e0 = p[s, 0] - C[0]
        e1 = p[s, 1] - C[1]
        e2 = p[s, 2] - C[2]
        lam = (n0 * e0 + n1 * e1 + n2 * e2) / den
        r0 = lam * d0 - e0
        r1 = lam * d1 - e1
        r2 = lam * d2 - e2
        uu = us0 * us0 + us1 * us1 + us2 * us2
        uv = us0 * vs0 + us1 * vs1 + us2 * vs2
        vv = vs0 * vs0 + vs1 * vs1 + vs2 * vs2
        ur = us0 * r0 + us1 * r1 + us2 * r2
        vr = vs0 * r0 + vs1 * r1 + vs2 * r2
        det = uu * vv - uv * uv
        if not det > 0.0:
            det = 1.0
        a = (vv * ur - uv * vr) / det
        b = (uu * vr - uv * ur) / det
        rad = np.sqrt(a * a + b * b)
        if rad > clamp:
            a *= clamp / rad
            b *= clamp / rad
        for c in range(3):
            out[q, c] = p0[s, c] + a * u0[s, c] + b * v0[s, c]


def pixel_points(pix, dom, W, C, Minv, p, u, v, p0, u0, v0, clamp, out):
    """pix (Q,) i8 flat pixel indices, dom (Q,) i8 their dominant splats; W the frame's width;
    C (3,) f8 the camera centre, Minv (3, 3) f8 ``R^T K^-1`` (pixel -> world ray direction);
    p, u, v (n, 3) f4 the splats (world), p0, u0, v0 (n, 3) f4 the same at rest; clamp the
    largest |(a, b)|. Writes out (Q, 3) f8 the acquisition-space points."""
    run_ranges(_pixel_points_range, 0, pix.shape[0], pix, dom, W, C, Minv, p, u, v, p0, u0, v0, clamp, out)


def pixel_points_ref(pix, dom, W, C, Minv, p, u, v, p0, u0, v0, clamp, out):
    """NumPy twin of :func:`pixel_points`."""
    i, j = np.divmod(pix, W)
    xy1 = np.stack([j + 0.5, i + 0.5, np.ones(len(pix))], 1)
    d = xy1 @ Minv.T
    us, vs = u[dom].astype(np.float64), v[dom].astype(np.float64)
    nrm = np.cross(us, vs)
    den = np.einsum("ij,ij->i", nrm, d)
    den = np.where(np.abs(den) <= 1e-30, 1e-30, den)
    e = p[dom].astype(np.float64) - C
    lam = np.einsum("ij,ij->i", nrm, e) / den
    r = lam[:, None] * d - e
    uu, uv, vv = (np.einsum("ij,ij->i", a, b) for a, b in ((us, us), (us, vs), (vs, vs)))
    ur, vr = np.einsum("ij,ij->i", us, r), np.einsum("ij,ij->i", vs, r)
    det = uu * vv - uv * uv
    det = np.where(det > 0, det, 1.0)
    a = (vv * ur - uv * vr) / det
    b = (uu * vr - uv * ur) / det
    rad = np.sqrt(a * a + b * b)
    sh = np.where(rad > clamp, clamp / np.where(rad > 0, rad, 1.0), 1.0)
    a, b = a * sh, b * sh
    out[:] = p0[dom] + a[:, None] * u0[dom].astype(np.float64) + b[:, None] * v0[dom].astype(np.float64)


@numba.njit(cache=True)
def _pixel_op_offsets(dom, first):
    """off (Q + 1,) i8: pixel q's operations are off[q]:off[q + 1] (its surfel's count)."""
    Q = dom.shape[0]
    off = np.empty(Q + 1, np.int64)
    off[0] = 0
    for q in range(Q):
        off[q + 1] = off[q] + first[dom[q] + 1] - first[dom[q]]
    return off


@numba.njit(cache=True, nogil=True)
def _pixel_ops_range(q0, q1, dom, P0, first, order, op_cam, op_ent, op_w, Pm, nearest, off, o_q, o_cam, o_x,
                     o_y, o_ent, o_w):
    """Pixels q0 <= q < q1 of :func:`pixel_ops` into its outputs at off[q]."""
    for q in range(q0, q1):
        k = off[q]
        s = dom[q]
        X0, X1, X2 = P0[q, 0], P0[q, 1], P0[q, 2]
        for r in range(first[s], first[s + 1]):
            g = order[r]
            c = op_cam[g]
            hx = Pm[c, 0, 0] * X0 + Pm[c, 0, 1] * X1 + Pm[c, 0, 2] * X2 + Pm[c, 0, 3]
            hy = Pm[c, 1, 0] * X0 + Pm[c, 1, 1] * X1 + Pm[c, 1, 2] * X2 + Pm[c, 1, 3]
            hz = Pm[c, 2, 0] * X0 + Pm[c, 2, 1] * X1 + Pm[c, 2, 2] * X2 + Pm[c, 2, 3]
            if not hz > 1e-12:
                hz = 1e-12
            x = hx / hz
            y = hy / hz
            if nearest:
                x = np.floor(x) + 0.5
                y = np.floor(y) + 0.5
            o_q[k] = q
            o_cam[k] = c
            o_x[k] = x
            o_y[k] = y
            o_ent[k] = op_ent[g]
            o_w[k] = op_w[g]
            k += 1


def pixel_ops(dom, P0, first, order, op_cam, op_ent, op_w, Pm, nearest):
    """dom (Q,) i8 each pixel's surfel; P0 (Q, 3) f8 its point; the surfels' operations
    ``order[first[s]:first[s + 1]]`` (first (n + 1,) i8, order (G,) i8), op_cam (G,) i4,
    op_ent (G,) i8, op_w (G,) f4; Pm (V, 3, 4) f8 the cameras' projections; nearest snaps to
    pixel centres. Returns the pixel ops: surfel (pixel) (G',) i4, cam (G',) i4, x, y (G',) f4,
    ent_of (G',) i8, op_w (G',) f4."""
    off = _pixel_op_offsets(dom, first)
    total = int(off[-1])
    o_q = np.empty(total, np.int32)
    o_cam = np.empty(total, np.int32)
    o_x = np.empty(total, np.float32)
    o_y = np.empty(total, np.float32)
    o_ent = np.empty(total, np.int64)
    o_w = np.empty(total, np.float32)
    run_ranges(_pixel_ops_range, 0, dom.shape[0], dom, P0, first, order, op_cam, op_ent, op_w, Pm, bool(nearest),
               off, o_q, o_cam, o_x, o_y, o_ent, o_w)
    return o_q, o_cam, o_x, o_y, o_ent, o_w


def pixel_ops_ref(dom, P0, first, order, op_cam, op_ent, op_w, Pm, nearest):
    """NumPy twin of :func:`pixel_ops`."""
    k = first[dom + 1] - first[dom]
    q = np.repeat(np.arange(len(dom), dtype=np.int64), k)
    local = np.arange(len(q), dtype=np.int64) - np.repeat(np.cumsum(k) - k, k)
    g = order[first[dom][q] + local]
    cam = op_cam[g]
    h = np.einsum("gij,gj->gi", Pm[cam][:, :, :3], P0[q]) + Pm[cam][:, :, 3]
    hz = np.where(h[:, 2] > 1e-12, h[:, 2], 1e-12)
    x, y = h[:, 0] / hz, h[:, 1] / hz
    if nearest:
        x, y = np.floor(x) + 0.5, np.floor(y) + 0.5
    return (q.astype(np.int32), cam.astype(np.int32), x.astype(np.float32), y.astype(np.float32),
            np.asarray(op_ent, np.int64)[g], np.asarray(op_w, np.float32)[g])
