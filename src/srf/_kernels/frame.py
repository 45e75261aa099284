"""Fused per-frame kernels of the renderer (``srf.render``), each with a NumPy twin (``_ref``).

One pass over the surfels per stage, instead of a chain of NumPy temporaries:

- ``cull_flags``: back-face and off-screen test of every surfel (``Renderer._active``);
  ``gather_rows``, ``gather_query``: the active surfels' rows, and the camera-weight queries.
- ``rotation_view``: the look-up rotation L of each active surfel (design §9, ``srf.render.lookup``),
  its view direction toward the eye and that direction mapped through L.
- ``view_dirs``: the view directions alone, mapped through given maps (inverse Jacobians) or
  not at all.
- ``light_dense``: the per-surfel weights over the shared acquisition lights of all new lights
  (point and directional, design §11) through their ULR light weights (design §10): light
  direction and intensity, map L, top-k selection, weights and the scatter, in one pass.
- ``extrapolation``: the view-extrapolation statistics of the camera blend;
  ``light_extrapolation``: the light-extrapolation statistics of the light blend.
- ``nearest_facing_away``: whether the surfel nearest to each point light faces away from it
  (``srf.render.lights.lights_inside``).

Frames: surfel positions p and tangent axes u, v are object space (the deformed object when a
warp is given); rest axes u0, v0 and everything the ULR weights see are acquisition space; L
maps object-space directions to acquisition space.

The kernels reproduce the NumPy formulations they replace operation for operation where that
decides a discrete outcome (culling, light selection); elsewhere they agree to float rounding.
The light selection is the one routine of :func:`srf._kernels.ulr.light_select` and
``light_select_fast`` (``srf._kernels.ulr._rank_lights``: the k + 1 smallest float64 keys
``-l . d_j`` by (key, index), ties keeping the lower index, here among the direction index's
candidates of the cell), and so is the finish (``_light_penalties``: exact angle penalties,
then :func:`srf._kernels.ulr.blend_weights`); the weights are rounded to float32 before the scatter,
as the old path stored them, so the dense weights come out the same bits.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from srf._kernels.pool import borrow, keep, run_ranges
from srf._kernels.ulr import (  # noqa: F401 (the prior's names are re-exported)
    LL_MAX,
    LL_MIN,
    PRIOR_MAX_GAIN,
    PRIOR_MIN_COS,
    _prior_gain,
    _angle_ref,
    _rank_lights,
    _take_ranked,
    _light_penalties,
    blend_weights,
    blend_weights_ref,
    cube_cell,
    cube_cells,
    light_select_ref,
    light_table,
    prior_gain_cams_ref,
)

# surfels per parallel task of the kernels that need scratch buffers (allocated once per task)
_BLOCK = 128
# light source kinds of light_dense
POINT, DIRECTIONAL = 0, 1
# a mapped light direction with |l|^2 below this is "zero-length" (srf.render.ulr's test)
ZERO_LL = 1e-24
_INV_SQRT2 = 1.0 / np.sqrt(2.0)
_DEG = 180.0 / np.pi


# --------------------------------------------------------------------------------------------
# Culling
# --------------------------------------------------------------------------------------------


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _cull_range(i0, i1, p, u, v, C, R, t, K, width, height, keep, out):
    """Surfels i0 <= i < i1 of :func:`cull_flags` into out."""
    k00, k01, k02, k11, k12 = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
    for i in range(i0, i1):
        if not keep[i]:
            continue
        # u x v in float32 (np.cross of the f4 axes), the dot in float64
        n0 = u[i, 1] * v[i, 2] - u[i, 2] * v[i, 1]
        n1 = u[i, 2] * v[i, 0] - u[i, 0] * v[i, 2]
        n2 = u[i, 0] * v[i, 1] - u[i, 1] * v[i, 0]
        X = np.float64(p[i, 0])
        Y = np.float64(p[i, 1])
        Z = np.float64(p[i, 2])
        front = (np.float64(n0) * (C[0] - X) + np.float64(n1) * (C[1] - Y)
                 + np.float64(n2) * (C[2] - Z))
        if not front > 0.0:
            continue
        xc = X * R[0, 0] + Y * R[0, 1] + Z * R[0, 2] + t[0]
        yc = X * R[1, 0] + Y * R[1, 1] + Z * R[1, 2] + t[1]
        z = X * R[2, 0] + Y * R[2, 1] + Z * R[2, 2] + t[2]
        if not z > 1e-6:
            continue
        x = k00 * xc / z + k01 * yc / z + k02
        y = k11 * yc / z + k12
        ru = math.sqrt(u[i, 0] * u[i, 0] + u[i, 1] * u[i, 1] + u[i, 2] * u[i, 2])
        rv = math.sqrt(v[i, 0] * v[i, 0] + v[i, 1] * v[i, 1] + v[i, 2] * v[i, 2])
        r = np.float64(max(np.float32(ru), np.float32(rv)))
        margin = 2.0 + k00 * r / max(z, 1e-9)
        out[i] = x > -margin and x < width + margin and y > -margin and y < height + margin


def cull_flags(p, u, v, C, R, t, K, width, height, keep):
    """Which surfels face the camera and project near its image.

    p, u, v (N, 3) f4 object-space positions and tangent axes; C (3,) f8 the camera center,
    R (3, 3), t (3,) f8 its pose (x_cam = R x + t), K (3, 3) f8 its intrinsics; width, height
    the image size (px); keep (N,) bool surfels that may be rendered at all (all True when the
    frame has no such mask). Returns (N,) bool: keep, ``(u x v) . (C - p) > 0`` (front
    facing), z > 1e-6 and the projection inside the image grown by the margin
    ``2 + K[0, 0] max(|u|, |v|) / z`` (px, the splat's radius), as ``Renderer._active``.
    """
    out = np.zeros(p.shape[0], np.bool_)
    run_ranges(_cull_range, 0, p.shape[0], p, u, v, C, R, t, K, width, height, keep, out)
    return out


def cull_flags_ref(p, u, v, C, R, t, K, width, height, keep):
    """NumPy twin of :func:`cull_flags` (the formulation of ``Renderer._active``)."""
    p = np.asarray(p, np.float32)
    u = np.asarray(u, np.float32)
    v = np.asarray(v, np.float32)
    n = np.cross(u, v)
    front = np.einsum("ij,ij->i", n.astype(np.float64), np.asarray(C)[None, :] - p.astype(np.float64)) > 0
    Xc = p.astype(np.float64) @ np.asarray(R).T + np.asarray(t)
    z = Xc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        x = K[0, 0] * Xc[:, 0] / z + K[0, 1] * Xc[:, 1] / z + K[0, 2]
        y = K[1, 1] * Xc[:, 1] / z + K[1, 2]
    r = np.maximum(np.linalg.norm(u, axis=1), np.linalg.norm(v, axis=1)).astype(np.float64)
    margin = 2.0 + K[0, 0] * r / np.maximum(z, 1e-9)
    inside = ((z > 1e-6) & (x > -margin) & (x < width + margin) & (y > -margin)
              & (y < height + margin))
    return np.asarray(keep, bool) & front & inside


@numba.njit(cache=True, nogil=True)
def _gather_rows_range(i0, i1, p, u, v, a, pa, ua, va):
    """Rows i0 <= i < i1 of :func:`gather_rows` into pa, ua, va."""
    for i in range(i0, i1):
        s = a[i]
        for c in range(3):
            pa[i, c] = p[s, c]
            ua[i, c] = u[s, c]
            va[i, c] = v[s, c]


def gather_rows(p, u, v, a):
    """(p[a], u[a], v[a]): rows a (n,) i8 of the (N, 3) arrays p, u, v, as new contiguous
    arrays (n, 3) of their dtype."""
    n = a.shape[0]
    pa = np.empty((n, 3), p.dtype)
    ua = np.empty((n, 3), u.dtype)
    va = np.empty((n, 3), v.dtype)
    run_ranges(_gather_rows_range, 0, n, p, u, v, a, pa, ua, va)
    return pa, ua, va


def gather_rows_ref(p, u, v, a):
    """NumPy twin of :func:`gather_rows`."""
    return p[a], u[a], v[a]


@numba.njit(cache=True, nogil=True)
def _gather_query_range(i0, i1, p0, vis, a, pa, va):
    """Rows i0 <= i < i1 of :func:`gather_query` into pa, va."""
    B = vis.shape[1]
    for i in range(i0, i1):
        s = a[i]
        for c in range(3):
            pa[i, c] = np.float64(p0[s, c])
        for c in range(B):
            va[i, c] = vis[s, c]


def gather_query(p0, vis, a):
    """The camera-weight queries of the active surfels a (n,) i8: their rest positions
    p0[a] (n, 3) as float64 (p0 (N, 3) f4, acquisition space) and packed visibility rows
    vis[a] (n, B) u1, new contiguous arrays."""
    n = a.shape[0]
    pa = np.empty((n, 3))
    va = np.empty((n, vis.shape[1]), np.uint8)
    run_ranges(_gather_query_range, 0, n, p0, vis, a, pa, va)
    return pa, va


def gather_query_ref(p0, vis, a):
    """NumPy twin of :func:`gather_query`."""
    return np.asarray(p0)[a].astype(np.float64), np.asarray(vis)[a]


# --------------------------------------------------------------------------------------------
# Look-up and view directions
# --------------------------------------------------------------------------------------------


@numba.njit(cache=True, inline="always")
def _frame(ux, uy, uz, vx, vy, vz, M):
    """The symmetric orthonormal frame of axes u, v (srf.render.lookup.frame_from_axes) into M (3, 3)
    (columns u_bar, v_bar, n), float64."""
    nx = uy * vz - uz * vy
    ny = uz * vx - ux * vz
    nz = ux * vy - uy * vx
    nn = math.sqrt(nx * nx + ny * ny + nz * nz)
    nx /= nn
    ny /= nn
    nz /= nn
    lu = math.sqrt(ux * ux + uy * uy + uz * uz)
    lv = math.sqrt(vx * vx + vy * vy + vz * vz)
    bx = ux / lu + vx / lv
    by = uy / lu + vy / lv
    bz = uz / lu + vz / lv
    lb = math.sqrt(bx * bx + by * by + bz * bz)
    bx /= lb
    by /= lb
    bz /= lb
    cx = by * nz - bz * ny  # b x n
    cy = bz * nx - bx * nz
    cz = bx * ny - by * nx
    s = _INV_SQRT2
    M[0, 0] = (bx + cx) * s
    M[1, 0] = (by + cy) * s
    M[2, 0] = (bz + cz) * s
    M[0, 1] = (bx - cx) * s
    M[1, 1] = (by - cy) * s
    M[2, 1] = (bz - cz) * s
    M[0, 2] = nx
    M[1, 2] = ny
    M[2, 2] = nz


@numba.njit(cache=True, inline="always")
def _view(C, p, i, vo):
    """Unit direction (3,) from surfel p[i] toward the eye C into vo (float64)."""
    dx = C[0] - np.float64(p[i, 0])
    dy = C[1] - np.float64(p[i, 1])
    dz = C[2] - np.float64(p[i, 2])
    d = math.sqrt(dx * dx + dy * dy + dz * dz)
    vo[0] = dx / d
    vo[1] = dy / d
    vo[2] = dz / d


@numba.njit(cache=True, inline="always")
def _map_unit(Li, x0, x1, x2):
    """L x, renormalized (srf.render.Renderer._map): L (3, 3) f8, x (3,) -> 3 floats."""
    y0 = Li[0, 0] * x0 + Li[0, 1] * x1 + Li[0, 2] * x2
    y1 = Li[1, 0] * x0 + Li[1, 1] * x1 + Li[1, 2] * x2
    y2 = Li[2, 0] * x0 + Li[2, 1] * x1 + Li[2, 2] * x2
    yn = max(math.sqrt(y0 * y0 + y1 * y1 + y2 * y2), 1e-30)
    return y0 / yn, y1 / yn, y2 / yn


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _rotation_view_blocks(b0, b1, u0, v0, a, u, v, p, C, L, v_obj, v_acq):
    """Blocks b0 <= b < b1 of _BLOCK surfels of :func:`rotation_view` into L, v_obj, v_acq (the
    arrays borrowed: srf._kernels.pool.borrow)."""
    n = a.shape[0]
    u0, v0, a, u, v, p, C = borrow(u0), borrow(v0), borrow(a), borrow(u), borrow(v), borrow(p), borrow(C)
    L, v_obj, v_acq = borrow(L), borrow(v_obj), borrow(v_acq)
    for b in range(b0, b1):
        own = (np.empty((3, 3)), np.empty((3, 3)))
        R0, M = borrow(own[0]), borrow(own[1])
        for i in range(b * _BLOCK, min(n, (b + 1) * _BLOCK)):
            s = a[i]
            _frame(np.float64(u0[s, 0]), np.float64(u0[s, 1]), np.float64(u0[s, 2]),
                   np.float64(v0[s, 0]), np.float64(v0[s, 1]), np.float64(v0[s, 2]), R0)
            _frame(np.float64(u[i, 0]), np.float64(u[i, 1]), np.float64(u[i, 2]),
                   np.float64(v[i, 0]), np.float64(v[i, 1]), np.float64(v[i, 2]), M)
            for r in range(3):
                for c in range(3):  # L_rc = sum_j R0_rj M_cj
                    L[i, r, c] = R0[r, 0] * M[c, 0] + R0[r, 1] * M[c, 1] + R0[r, 2] * M[c, 2]
            _view(C, p, i, v_obj[i])
            v_acq[i, 0], v_acq[i, 1], v_acq[i, 2] = _map_unit(L[i], v_obj[i, 0], v_obj[i, 1],
                                                              v_obj[i, 2])
        keep(own)


def rotation_view(u0, v0, a, u, v, p, C):
    """The rotation look-up and the view directions of the active surfels.

    u0, v0 (N, 3) f4 rest tangent axes (acquisition space) of all surfels; a (n,) i8 the active
    ones; u, v, p (n, 3) f4 their deformed axes and positions (object space); C (3,) f8 the
    eye. Returns L (n, 3, 3) f8 ``R0 M^T`` (srf.render.lookup.lookup_rotation: R0 the rest frame, M
    the deformed one), v_obj (n, 3) f8 unit directions toward the eye (object space) and
    v_acq (n, 3) f8 = L v_obj renormalized (acquisition space).
    """
    n = a.shape[0]
    L = np.empty((n, 3, 3))
    v_obj = np.empty((n, 3))
    v_acq = np.empty((n, 3))
    run_ranges(_rotation_view_blocks, 0, (n + _BLOCK - 1) // _BLOCK, u0, v0, a, u, v, p, C, L, v_obj, v_acq)
    return L, v_obj, v_acq


def _view_ref(C, p):
    v_obj = np.asarray(C, np.float64)[None, :] - np.asarray(p, np.float64)
    return v_obj / np.linalg.norm(v_obj, axis=1, keepdims=True)


def _map_unit_ref(L, x):
    y = np.einsum("nij,nj->ni", L, np.asarray(x, np.float64))
    return y / np.maximum(np.linalg.norm(y, axis=-1, keepdims=True), 1e-30)


def rotation_view_ref(u0, v0, a, u, v, p, C):
    """NumPy twin of :func:`rotation_view` (srf.render.lookup.lookup_rotation and srf.render.lookup.map_directions)."""
    from srf.render.lookup import lookup_rotation

    a = np.asarray(a)
    L = lookup_rotation(np.asarray(u0)[a], np.asarray(v0)[a], u, v)
    v_obj = _view_ref(C, p)
    return L, v_obj, _map_unit_ref(L, v_obj)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _view_dirs_range(i0, i1, p, C, L, has_L, v_obj, v_acq):
    """Surfels i0 <= i < i1 of :func:`view_dirs` into v_obj, v_acq."""
    for i in range(i0, i1):
        _view(C, p, i, v_obj[i])
        if has_L:
            v_acq[i, 0], v_acq[i, 1], v_acq[i, 2] = _map_unit(L[i], v_obj[i, 0], v_obj[i, 1],
                                                              v_obj[i, 2])


def view_dirs(p, C, L, has_L):
    """View directions of surfels p (n, 3) f4 toward the eye C (3,) f8: v_obj (n, 3) f8 unit,
    object space, and v_acq (n, 3) f8 = L v_obj renormalized with the maps L (n, 3, 3) f8 where
    has_L (else v_acq is v_obj; L is not read)."""
    n = p.shape[0]
    v_obj = np.empty((n, 3))
    v_acq = np.empty((n, 3)) if has_L else v_obj
    run_ranges(_view_dirs_range, 0, n, p, C, L, bool(has_L), v_obj, v_acq)
    return v_obj, v_acq


def view_dirs_ref(p, C, L, has_L):
    """NumPy twin of :func:`view_dirs`."""
    v_obj = _view_ref(C, p)
    return v_obj, (_map_unit_ref(L, v_obj) if has_L else v_obj)


# --------------------------------------------------------------------------------------------
# Light weights
# --------------------------------------------------------------------------------------------


def light_candidates(D, n_face, k):
    """The light candidates of the direction index for one light set (those of
    :func:`srf._kernels.ulr.light_table`), ordered for :func:`light_dense`.

    D (3, Lr) f8 light directions, n_face cells per cube face side, k lights per query.
    Returns cand (G, Kc) i4 the lights that can be among the k + 1 best for a direction in each
    cell (G = 6 n_face^2), -1 padding, count (G,) i4, and cand_dir (G, 3, Kc) f8 their
    directions as contiguous rows (0 at padding). Each cell lists its candidates by increasing
    angle from the cell's center (ties by index), not in index order: a query's keys then
    arrive nearly sorted, and the insertion of the k + 1 best rarely mispredicts. The
    selection does not depend on the order (it ranks by (key, index)).
    """
    D = np.asarray(D, np.float64)
    cand, count = light_table(D, n_face, k)
    centers, _ = cube_cells(n_face)
    Dp = np.concatenate([D, np.zeros((3, 1))], axis=1)  # padding (-1) -> 0
    cd = Dp[:, cand]  # (3, G, Kc)
    key = -np.einsum("gc,cgq->gq", centers, cd)
    key[cand < 0] = np.inf
    order = np.lexsort((np.where(cand < 0, np.iinfo(np.int32).max, cand), key), axis=1)
    cand = np.take_along_axis(cand, order, axis=1)
    cand_dir = np.ascontiguousarray(np.transpose(Dp[:, cand], (1, 0, 2)))
    return np.ascontiguousarray(cand, np.int32), np.ascontiguousarray(count, np.int32), cand_dir


@numba.njit(cache=True, inline="always")
def _source_at(kind, vec, rgb, att, q, px, py, pz):
    """New light q's direction toward it and its intensity at the point (px, py, pz), as
    ``PointLight.directions_at`` (float32 values) or a directional light's constants; a point
    at the light itself gets l = 0, e = 0."""
    if kind[q] == POINT:
        dx = vec[q, 0] - px
        dy = vec[q, 1] - py
        dz = vec[q, 2] - pz
        d = math.sqrt(dx * dx + dy * dy + dz * dz)
        if d > 0.0:
            # float32 like directions_at's outputs
            lx = np.float64(np.float32(dx / d))
            ly = np.float64(np.float32(dy / d))
            lz = np.float64(np.float32(dz / d))
            A = 1.0 / (att[q, 0] + att[q, 1] * d + att[q, 2] * d * d)
            return (lx, ly, lz, np.float64(np.float32(A * rgb[q, 0])), np.float64(np.float32(A * rgb[q, 1])),
                    np.float64(np.float32(A * rgb[q, 2])))
        return 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    return vec[q, 0], vec[q, 1], vec[q, 2], rgb[q, 0], rgb[q, 1], rgb[q, 2]


# what _mapped_source finds of a source at a surfel
SOURCE_OK, SOURCE_NONE, SOURCE_BAD = 0, 1, 2


@numba.njit(cache=True, inline="always")
def _mapped_source(kind, vec, rgb, att, q, px, py, pz, has_L, Ls):
    """Source q at the surfel (px, py, pz) (:func:`_source_at`), its direction mapped by Ls
    (3, 3) where has_L. Returns (use, lx, ly, lz, |l|^2, e0, e1, e2): use SOURCE_OK, SOURCE_NONE
    (a zero direction without intensity: the surfel at the light, skipped) or SOURCE_BAD (zero
    with an intensity, inf or nan: flagged)."""
    lx, ly, lz, e0, e1, e2 = _source_at(kind, vec, rgb, att, q, px, py, pz)
    if has_L:
        lx, ly, lz = _map_unit(Ls, lx, ly, lz)
    ll = lx * lx + ly * ly + lz * lz
    use = SOURCE_OK
    if not (ll >= ZERO_LL and ll <= 1e300):  # zero, inf or nan
        use = SOURCE_NONE if ll < ZERO_LL and e0 == 0.0 and e1 == 0.0 and e2 == 0.0 else SOURCE_BAD
    return use, lx, ly, lz, ll, e0, e1, e2


@numba.njit(cache=True, inline="always")
def _mapped_sources(kind, vec, rgb, att, p, s, has_L, L, src):
    """:func:`_mapped_source` of every source at surfel s (positions p (n, 3), maps L) into the
    rows of src (S, 8): (use, lx, ly, lz, |l|^2, e0, e1, e2)."""
    px = np.float64(p[s, 0])
    py = np.float64(p[s, 1])
    pz = np.float64(p[s, 2])
    Ls = L[s]
    for q in range(kind.shape[0]):
        use, lx, ly, lz, ll, e0, e1, e2 = _mapped_source(kind, vec, rgb, att, q, px, py, pz, has_L, Ls)
        src[q, 0] = use
        src[q, 1] = lx
        src[q, 2] = ly
        src[q, 3] = lz
        src[q, 4] = ll
        src[q, 5] = e0
        src[q, 6] = e1
        src[q, 7] = e2


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _light_dense_blocks(b0, b1, p, L, has_L, kind, vec, rgb, att, base, D, k, n_face, cand, count,
                        cand_dir, out, n0, prior, bad):
    """Blocks b0 <= b < b1 of _BLOCK surfels of :func:`light_dense` into out and bad (the
    arrays borrowed, the scratch buffers shared by the blocks: srf._kernels.pool.borrow).

    A surfel's sources go through each step together (directions, selections, penalties,
    weights): the steps of one source form a chain of square roots and divisions, those of
    different sources are independent, so the processor overlaps them."""
    n = p.shape[0]
    S = kind.shape[0]
    Lr = D.shape[1]
    kk = k + 1
    p, L, kind, vec, rgb, att, D = borrow(p), borrow(L), borrow(kind), borrow(vec), borrow(rgb), borrow(att), borrow(D)
    cand, count, cand_dir, n0, bad = borrow(cand), borrow(count), borrow(cand_dir), borrow(n0), borrow(bad)
    dense_f = borrow(out).reshape((n, Lr * 3))
    own = (np.arange(Lr).astype(cand.dtype), np.empty(Lr * 3), np.empty(Lr), np.empty(kk),
           np.empty((S, kk), np.int64), np.empty((S, kk)), np.empty(k), np.ascontiguousarray(base),
           np.empty((S, 8)), np.empty(S, np.int64))
    base_f = borrow(own[7]).reshape(Lr * 3)
    all_ids, acc, kb, sk = borrow(own[0]), borrow(own[1]), borrow(own[2]), borrow(own[3])
    scs, pens, wb, src, ms = borrow(own[4]), borrow(own[5]), borrow(own[6]), borrow(own[8]), borrow(own[9])
    for b in range(b0, b1):
        for s in range(b * _BLOCK, min(n, (b + 1) * _BLOCK)):
            for e in range(Lr * 3):
                acc[e] = base_f[e]
            # 1. each source's direction at the surfel (mapped) and its intensity there
            _mapped_sources(kind, vec, rgb, att, p, s, has_L, L, src)
            # 2. its k + 1 best lights (the routines of light_select); the candidates: the
            # index's list of the direction's cell, with their directions as contiguous rows,
            # or all lights (an extreme |l|, as light_select_fast)
            for q in range(S):
                ms[q] = 0
                use = int(src[q, 0])
                if use != SOURCE_OK:
                    if use == SOURCE_BAD:
                        bad[s] = True
                    continue
                lx, ly, lz, ll = src[q, 1], src[q, 2], src[q, 3], src[q, 4]
                if ll > LL_MIN and ll < LL_MAX:
                    g = cube_cell(lx, ly, lz, n_face)
                    nc = count[g]
                    Dg = cand_dir[g]
                    ig = cand[g]
                else:
                    nc = Lr
                    Dg = D
                    ig = all_ids
                ms[q] = _rank_lights(lx, ly, lz, Dg, ig, nc, False, kk, kb, sk, scs[q])
            # 3. their exact penalties, 4. their weights (with the prior's gain), accumulated
            for q in range(S):
                _light_penalties(src[q, 1], src[q, 2], src[q, 3], D, scs[q], ms[q], pens[q])
            for q in range(S):
                m = ms[q]
                if m == 0:
                    continue
                sc = scs[q]
                blend_weights(pens[q], m, k, wb)
                g = 1.0
                if prior:
                    g = _prior_gain(n0[s, 0], n0[s, 1], n0[s, 2], src[q, 1], src[q, 2], src[q, 3], D, sc, m, k, wb)
                e0, e1, e2 = src[q, 5], src[q, 6], src[q, 7]
                for r in range(min(m, k)):
                    j = sc[r]
                    w = np.float64(np.float32(wb[r])) * g  # the light weights are float32
                    acc[3 * j] += w * e0
                    acc[3 * j + 1] += w * e1
                    acc[3 * j + 2] += w * e2
            row = dense_f[s]
            for e in range(Lr * 3):
                row[e] = np.float32(acc[e])
    keep(own)


def light_dense(p, L, has_L, kind, vec, rgb, att, base, D, k, n_face, cand, count, cand_dir,
                out, n0, prior):
    """Per-surfel RGB weights over the shared acquisition lights of a set of new lights.

    p (n, 3) f4 surfel positions (object space); L (n, 3, 3) f8 per-surfel maps object ->
    acquisition space, applied (and the result renormalized) where has_L, else not read.
    New lights, in order, S of them: kind (S,) i4 POINT or DIRECTIONAL; vec (S, 3) f8 the point
    light's position (object space) or the directional light's unit direction toward the light
    (object space, as the caller rounds it); rgb (S, 3) f8 the point light's intensity, or the
    directional light's (float32 values: the old path's); att (S, 3) f8 a point light's
    attenuation (c, lin, q): A(d) = 1 / (c + lin d + q d^2). base (Lr, 3) f8 weights every
    surfel starts from (the lights with one acquisition-space direction for all surfels).
    D (3, Lr) f8 the acquisition light directions; k lights per query; n_face, cand (G, Kc) i4,
    count (G,) i4 and cand_dir (G, 3, Kc) f8 the light candidates of D for k of each cube-map
    cell of the direction index, and their directions (:func:`light_candidates`); out
    (n, Lr, 3) f4 C-contiguous receives the weights (every entry is written: it may be a
    reused buffer, which spares the page faults of a fresh 30 MB array every frame). n0 (n, 3)
    f8 the surfels' unit rest normals (acquisition space), read where ``prior``.

    Per surfel and light: l and the intensity e as ``PointLight.directions_at`` gives them
    (float32; a surfel at the light itself has l = 0, e = 0), l mapped through L, the k best
    acquisition lights and their ULR weights w (float32), and ``dense[j] += w_j e`` (float64
    sums, as the scatter of the old path). With ``prior`` (the cosine prior, design §10) every
    w_j of the light is multiplied by its gain g = max(0, n0.l) / sum_j w_j max(0, n0.d_j)
    (:func:`_prior_gain`): a Lambertian surfel's blend then equals its cosine at l, and at an
    acquisition light (w = 1 there) g = 1, so captured images are reproduced. A zero-length direction (|l|^2 < 1e-24) contributes
    nothing if its intensity is 0 and is flagged otherwise; so is a non-finite one.
    Returns bad (n,) bool (the flagged surfels).
    """
    n = p.shape[0]
    bad = np.zeros(n, np.bool_)
    run_ranges(_light_dense_blocks, 0, (n + _BLOCK - 1) // _BLOCK, p, L, has_L, kind, vec, rgb, att, base,
               D, k, n_face, cand, count, cand_dir, out, n0, prior, bad)
    return bad


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _light_dense_views_blocks(b0, b1, p, L, has_L, kind, vec, rgb, att, cams, set_of, D, k, n_face, cand, count,
                              out, n0, prior, bad):
    """Blocks b0 <= b < b1 of _BLOCK surfels of :func:`light_dense_views` into out and bad (the
    arrays borrowed, the scratch buffers shared by the blocks). As in :func:`light_dense`, a
    surfel's (source, camera) selections go through each step together, so that their chains of
    square roots and divisions overlap."""
    n = p.shape[0]
    S = kind.shape[0]
    kc = cams.shape[1]
    Lr = D.shape[2]
    kk = k + 1
    p, L, kind, vec, rgb, att = borrow(p), borrow(L), borrow(kind), borrow(vec), borrow(rgb), borrow(att)
    cams, set_of, D, cand, count = borrow(cams), borrow(set_of), borrow(D), borrow(cand), borrow(count)
    n0, bad = borrow(n0), borrow(bad)
    dense_f = borrow(out).reshape((n, kc * Lr * 3))
    Q = S * kc  # the (source, camera slot) selections of a surfel, source-major
    own = (np.arange(Lr).astype(cand.dtype), np.empty(kc * Lr * 3), np.empty(Lr), np.empty(kk),
           np.empty((Q, kk), np.int64), np.empty((Q, kk)), np.empty(k), np.empty((S, 8)), np.empty(Q, np.int64))
    all_ids, acc, kb, sk = borrow(own[0]), borrow(own[1]), borrow(own[2]), borrow(own[3])
    scs, pens, wb, src, ms = borrow(own[4]), borrow(own[5]), borrow(own[6]), borrow(own[7]), borrow(own[8])
    for b in range(b0, b1):
        for s in range(b * _BLOCK, min(n, (b + 1) * _BLOCK)):
            for e in range(kc * Lr * 3):
                acc[e] = 0.0
            # 1. each source's direction at the surfel (mapped) and its intensity there
            _mapped_sources(kind, vec, rgb, att, p, s, has_L, L, src)
            # 2. per source and selected camera the k + 1 best lights of the view's set; the
            # candidates: the set's list for the direction's cell, or all of its lights (an
            # extreme |l|, as light_select_fast)
            for q in range(S):
                use = int(src[q, 0])
                if use == SOURCE_BAD:
                    bad[s] = True
                lx, ly, lz, ll = src[q, 1], src[q, 2], src[q, 3], src[q, 4]
                indexed = ll > LL_MIN and ll < LL_MAX
                g = cube_cell(lx, ly, lz, n_face) if use == SOURCE_OK and indexed else 0
                for i in range(kc):
                    h = q * kc + i
                    ms[h] = 0
                    c = cams[s, i]
                    if use != SOURCE_OK or c < 0:
                        continue
                    t = set_of[c]
                    if indexed:
                        nc = count[t, g]
                        ig = cand[t, g]
                    else:
                        nc = Lr
                        ig = all_ids
                    ms[h] = _rank_lights(lx, ly, lz, D[t], ig, nc, True, kk, kb, sk, scs[h])
            # 3. their exact penalties, 4. their weights (with the prior's gain), accumulated
            for q in range(S):
                for i in range(kc):
                    h = q * kc + i
                    if ms[h] > 0:
                        _light_penalties(src[q, 1], src[q, 2], src[q, 3], D[set_of[cams[s, i]]], scs[h], ms[h],
                                         pens[h])
            for q in range(S):
                lx, ly, lz = src[q, 1], src[q, 2], src[q, 3]
                e0, e1, e2 = src[q, 5], src[q, 6], src[q, 7]
                for i in range(kc):
                    h = q * kc + i
                    m = ms[h]
                    if m == 0:
                        continue
                    Dt = D[set_of[cams[s, i]]]
                    sc = scs[h]
                    blend_weights(pens[h], m, k, wb)
                    gain = 1.0
                    if prior:
                        gain = _prior_gain(n0[s, 0], n0[s, 1], n0[s, 2], lx, ly, lz, Dt, sc, m, k, wb)
                    o = i * Lr * 3
                    for r in range(min(m, k)):
                        j = sc[r]
                        w = np.float64(np.float32(wb[r])) * gain  # the light weights are float32
                        acc[o + 3 * j] += w * e0
                        acc[o + 3 * j + 1] += w * e1
                        acc[o + 3 * j + 2] += w * e2
            row = dense_f[s]
            for e in range(kc * Lr * 3):
                row[e] = np.float32(acc[e])
    keep(own)


def light_dense_views(p, L, has_L, kind, vec, rgb, att, cams, set_of, D, k, n_face, cand, count, out, n0, prior):
    """Per (surfel, selected camera) RGB weights over that camera's own acquisition lights, of a
    set of new lights: :func:`light_dense` for light sets that differ per view.

    p, L, has_L, kind, vec, rgb, att as for :func:`light_dense`; cams (n, kc) i4 each surfel's
    selected cameras (-1: none); set_of (V,) i4 the distinct light set of each view; D (T, 3, Lr)
    f8 the distinct sets' light directions; k lights per query; n_face, cand (T, G, Kc) i4 and
    count (T, G) i4 each set's direction-index candidates (:func:`srf._kernels.ulr.light_table`,
    G = 6 n_face^2; gathered from D, so no copy of their directions per cell); out (n, kc, Lr, 3)
    f4 C-contiguous receives the weights (every entry written; zero in a slot of no camera); n0
    (n, 3) f8 the unit rest normals, read where ``prior``.

    Per surfel and new light: l and e as in :func:`light_dense`, then per selected camera the k
    best lights of its view's set and their ULR weights w (float32), each times the cosine
    prior's gain over that camera's blend with ``prior`` (:func:`_prior_gain`: a light outside
    a camera's set is scaled by the surfel's own cosine to it, so the blend of the set's nearest
    lights does not shade it from their side), and ``out[s, i, j] += w_j e`` (float64 sums).
    Returns bad (n,) bool as :func:`light_dense`."""
    n = p.shape[0]
    bad = np.zeros(n, np.bool_)
    run_ranges(_light_dense_views_blocks, 0, (n + _BLOCK - 1) // _BLOCK, p, L, has_L, kind, vec, rgb, att, cams,
               set_of, D, k, n_face, cand, count, out, n0, prior, bad)
    return bad


def light_dense_views_ref(p, L, has_L, kind, vec, rgb, att, cams, set_of, D, k, n0=None, prior=False):
    """NumPy twin of :func:`light_dense_views` (the index arguments are not needed; returns
    (out, bad)): the sources of :func:`light_dense_ref`, the selection of
    :func:`srf._kernels.ulr.light_select_ref` over each camera's view's set (dense over all its
    lights) and the gains of :func:`srf._kernels.ulr.prior_gain_cams_ref`."""
    n, kc = cams.shape
    Lr = D.shape[2]
    Dv = np.ascontiguousarray(np.asarray(D, np.float64)[set_of])  # (V, 3, Lr) per view
    acc = np.zeros((n, kc, Lr, 3))
    bad = np.zeros(n, bool)
    for l, e, ok, bad_q in _sources_ref(p, L, has_L, kind, vec, rgb, att):
        bad |= bad_q
        slots = np.where(ok[:, None], cams, -1)
        light, w = light_select_ref(l, Dv, slots, k)
        w = w.astype(np.float64)
        if prior:
            w = w * prior_gain_cams_ref(n0, l, Dv, slots, light, w.astype(np.float32))[..., None]
        nn, ii, qq = np.nonzero(light >= 0)
        np.add.at(acc, (nn, ii, light[nn, ii, qq]), w[nn, ii, qq, None] * e[nn])
    return acc.astype(np.float32), bad


def prior_gain_ref(n0, l, d_sel, w, sel) -> np.ndarray:
    """NumPy twin of :func:`_prior_gain` for n queries at once: unit rest normals n0 (n, 3),
    light directions l (n, 3), the selected acquisition lights' directions d_sel (n, k, 3), their
    weights w (n, k) and which of them count, sel (n, k) bool. Returns the gains (n,) f8."""
    nn = np.asarray(n0, np.float64)
    cd = np.maximum(np.einsum("nc,nkc->nk", nn, d_sel), 0.0)
    cb = np.sum(np.where(sel, np.asarray(w, np.float64) * cd, 0.0), axis=1)
    cn = np.maximum(np.einsum("nc,nc->n", nn, l), 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(cb < PRIOR_MIN_COS, 1.0, np.minimum(cn / cb, PRIOR_MAX_GAIN))


def light_dense_ref(p, L, has_L, kind, vec, rgb, att, base, D, k, n_face=None, cand=None,
                    count=None, cand_dir=None, out=None, n0=None, prior=False):
    """NumPy twin of :func:`light_dense` (same arguments; the index arguments are not needed;
    returns (dense, bad), into out where given; the cosine prior's gain as there):
    directions and intensities as ``PointLight.directions_at``, the map as ``Renderer._map``,
    the selection and weights of :func:`srf._kernels.ulr.light_select_ref` (dense over all
    lights, stable argsort) and the scatter of ``scatter_light_weights_ref``."""
    p = np.asarray(p, np.float32)
    n = p.shape[0]
    Lr = D.shape[1]
    kk = k + 1
    acc = np.broadcast_to(np.asarray(base, np.float64), (n, Lr, 3)).copy()
    bad = np.zeros(n, bool)
    Dt = np.asarray(D, np.float64).T  # (Lr, 3)
    for l, e, ok, bad_q in _sources_ref(p, L, has_L, kind, vec, rgb, att):
        bad |= bad_q
        # the kernels' float64 key, term by term
        key = -(l[:, 0:1] * D[0][None, :] + l[:, 1:2] * D[1][None, :] + l[:, 2:3] * D[2][None, :])
        order, m = _take_ranked(key, kk)
        pen = _angle_ref(l[:, None, :], Dt[order])
        w = blend_weights_ref(pen, m, k).astype(np.float32).astype(np.float64)
        w = np.where(ok[:, None], w, 0.0)
        sel = np.arange(k)[None, :] < np.minimum(m, k)[:, None]
        if prior:
            w = w * prior_gain_ref(n0, l, Dt[order[:, :k]], w, sel)[:, None]
        s, r = np.nonzero(sel & ok[:, None])
        np.add.at(acc, (s, order[s, r]), w[s, r, None] * e[s])
    if out is None:
        return acc.astype(np.float32), bad
    out[...] = acc
    return out, bad


def _sources_ref(p, L, has_L, kind, vec, rgb, att):
    """Per new light of the packed lights, at the points p (n, 3) f4 (NumPy, as :func:`_source_at`
    and the map of the kernels): (l (n, 3) f8 the direction toward it, mapped where has_L, 1
    where not ok; e (n, 3) f8 its intensity; ok (n,) the direction is usable; bad (n,) flagged:
    zero-length with an intensity, or not finite)."""
    p = np.asarray(p, np.float32)
    n = p.shape[0]
    for q in range(len(kind)):
        if kind[q] == POINT:
            dv = np.asarray(vec[q], np.float64)[None, :] - p.astype(np.float64)
            d = np.linalg.norm(dv, axis=1)
            at = d > 0
            l = np.zeros_like(dv)
            l[at] = dv[at] / d[at, None]
            with np.errstate(divide="ignore"):
                A = 1.0 / (att[q][0] + att[q][1] * d + att[q][2] * d * d)
            e = np.zeros_like(dv)
            e[at] = A[at, None] * np.asarray(rgb[q], np.float64)[None, :]
            l = l.astype(np.float32).astype(np.float64)
            e = e.astype(np.float32).astype(np.float64)
        else:
            l = np.broadcast_to(np.asarray(vec[q], np.float64), (n, 3))
            e = np.broadcast_to(np.asarray(rgb[q], np.float64), (n, 3))
        if has_L:
            l = _map_unit_ref(L, l)
        ll = np.einsum("ij,ij->i", l, l)
        with np.errstate(invalid="ignore"):
            ok = (ll >= ZERO_LL) & (ll <= 1e300)
        bad = ~ok & ~((ll < ZERO_LL) & np.all(e == 0, axis=1))
        yield np.where(ok[:, None], l, 1.0), e, ok, bad


# --------------------------------------------------------------------------------------------
# Camera blend statistics
# --------------------------------------------------------------------------------------------


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _extrapolation_range(i0, i1, C, p0, a, cam0, v, ang):
    """Surfels i0 <= i < i1 of :func:`extrapolation`: their angles (degrees; -1: no camera)."""
    for i in range(i0, i1):
        c = cam0[i]
        if c < 0:
            continue
        s = a[i]
        dx = C[c, 0] - np.float64(p0[s, 0])
        dy = C[c, 1] - np.float64(p0[s, 1])
        dz = C[c, 2] - np.float64(p0[s, 2])
        nd = math.sqrt(dx * dx + dy * dy + dz * dz)
        nv = math.sqrt(v[i, 0] * v[i, 0] + v[i, 1] * v[i, 1] + v[i, 2] * v[i, 2])
        cs = (dx * v[i, 0] + dy * v[i, 1] + dz * v[i, 2]) / max(nd * nv, 1e-30)
        ang[i] = math.acos(min(max(cs, -1.0), 1.0)) * _DEG


@numba.njit(cache=True, error_model="numpy")
def _extrapolation_stats(ang, thr_deg):
    """(n_seen, n_above, max_deg) of :func:`extrapolation` from the angles."""
    n = ang.shape[0]
    n_seen = 0
    n_above = 0
    mx = 0.0
    for i in range(n):
        x = ang[i]
        if x >= 0.0:
            n_seen += 1
            if x > thr_deg:
                n_above += 1
            if x > mx:
                mx = x
    return n_seen, n_above, mx


def extrapolation(C, p0, a, cam0, v, thr_deg):
    """View extrapolation of the camera blend (paper Fig. 12).

    C (V, 3) f8 camera centers; p0 (N, 3) f4 rest positions (acquisition space); a (n,) i8
    the active surfels; cam0 (n,) i4 their best camera (-1: none); v (n, 3) f8 the wanted view
    directions (acquisition space); thr_deg the threshold (degrees). The angle of surfel i is
    that between C[cam0[i]] - p0[a[i]] and v[i]. Returns (n_seen, n_above, max_deg): the
    surfels with a camera, those whose angle exceeds thr_deg, the largest angle (0 if none).
    """
    ang = np.full(a.shape[0], -1.0)
    run_ranges(_extrapolation_range, 0, a.shape[0], C, p0, a, cam0, v, ang)
    return _extrapolation_stats(ang, thr_deg)


def extrapolation_ref(C, p0, a, cam0, v, thr_deg):
    """NumPy twin of :func:`extrapolation` (the formulation of ``Renderer._shade_ulr``)."""
    seen = np.asarray(cam0) >= 0
    if not seen.any():
        return 0, 0, 0.0
    d = np.asarray(C)[cam0[seen]] - np.asarray(p0)[np.asarray(a)[seen]].astype(np.float64)
    vs = np.asarray(v, np.float64)[seen]
    cosang = np.einsum("ij,ij->i", d, vs) / np.maximum(
        np.linalg.norm(d, axis=1) * np.linalg.norm(vs, axis=1), 1e-30)
    ang = np.degrees(np.arccos(np.clip(cosang, -1.0, 1.0)))
    return int(seen.sum()), int(np.count_nonzero(ang > thr_deg)), float(ang.max())


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _light_extrapolation_range(i0, i1, kind, vec, pa, Lm, u0, v0, a, set_of, D, P, p0, near, cos_thr, order,
                               worst):
    """Surfels i0 <= i < i1 of :func:`light_extrapolation`: the smallest best-cosine over each
    one's new lights into worst (left at 2.0 where none counts)."""
    m = kind.shape[0]
    L = D.shape[1]
    mapped = Lm.shape[0] > 0
    for i in range(i0, i1):
        s = set_of[i]
        if s < 0:
            continue
        q = a[i]
        ux, uy, uz = np.float64(u0[q, 0]), np.float64(u0[q, 1]), np.float64(u0[q, 2])
        vx, vy, vz = np.float64(v0[q, 0]), np.float64(v0[q, 1]), np.float64(v0[q, 2])
        nx, ny, nz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
        for j in range(m):
            if kind[j] == 1:
                ox = vec[j, 0] - np.float64(pa[i, 0])
                oy = vec[j, 1] - np.float64(pa[i, 1])
                oz = vec[j, 2] - np.float64(pa[i, 2])
            else:
                ox, oy, oz = vec[j, 0], vec[j, 1], vec[j, 2]
            if mapped:
                lx = Lm[i, 0, 0] * ox + Lm[i, 0, 1] * oy + Lm[i, 0, 2] * oz
                ly = Lm[i, 1, 0] * ox + Lm[i, 1, 1] * oy + Lm[i, 1, 2] * oz
                lz = Lm[i, 2, 0] * ox + Lm[i, 2, 1] * oy + Lm[i, 2, 2] * oz
            else:
                lx, ly, lz = ox, oy, oz
            nl = math.sqrt(lx * lx + ly * ly + lz * lz)
            if nl <= 0.0 or lx * nx + ly * ny + lz * nz <= 0.0:
                continue
            lx, ly, lz = lx / nl, ly / nl, lz / nl
            best = -2.0
            for kk in range(L):
                k = order[s, j, kk]
                if near:
                    dx = P[s, k, 0] - np.float64(p0[q, 0])
                    dy = P[s, k, 1] - np.float64(p0[q, 1])
                    dz = P[s, k, 2] - np.float64(p0[q, 2])
                    nd = math.sqrt(dx * dx + dy * dy + dz * dz)
                    c = (dx * lx + dy * ly + dz * lz) / max(nd, 1e-30)
                else:
                    c = D[s, k, 0] * lx + D[s, k, 1] * ly + D[s, k, 2] * lz
                if c > best:
                    best = c
                    if best >= cos_thr:  # close enough: no need to find the nearest
                        break
            if best < worst[i]:
                worst[i] = best


@numba.njit(cache=True, error_model="numpy")
def _light_extrapolation_stats(worst, cos_thr):
    """(n_above, max_deg) of :func:`light_extrapolation` from the best cosines."""
    n = worst.shape[0]
    n_above = 0
    mx = 0.0
    for i in range(n):
        if worst[i] < cos_thr:
            n_above += 1
            x = math.acos(min(max(worst[i], -1.0), 1.0)) * _DEG
            if x > mx:
                mx = x
    return n_above, mx


def light_extrapolation(kind, vec, pa, Lm, u0, v0, a, set_of, D, P, p0, near, cos_thr, order):
    """Light extrapolation of the light blend: new lights far from every acquisition light.

    kind (m,) i4 per new light 1 (point: position vec[j], object space) or 0 (directional:
    unit direction vec[j] toward it); pa (n, 3) f4 the active surfels' positions (object
    space); Lm (n, 3, 3) f8 the maps object -> acquisition space, or (0, 3, 3) (none); u0, v0
    (N, 3) f4 rest tangent axes (the rest normal u0 x v0); a (n,) i8 the active surfels;
    set_of (n,) i4 the light set each surfel's blend draws from (its best camera's, 0 for a
    shared set; -1: none); D (S, L, 3) f8 the sets' light directions; P (S, L, 3) f8 their
    positions and p0 (N, 3) f4 the rest positions, read when ``near`` (directions
    normalize(P - p0)); cos_thr the cosine of the threshold angle; order (S, m, L) i4 the
    order each set's lights are tried in for each new light (nearest first: the search stops
    at the first light within the threshold, so a good order makes it one or two tries; any
    permutation gives the same result). Only lights above the surfel's tangent plane count (one
    below shades nothing). Returns (n_above, max_deg): the surfels some new light of which lies
    farther than the threshold from every light of the set, and the largest such angle (0 if
    none).
    """
    worst = np.full(pa.shape[0], 2.0)  # the smallest best-cosine over the surfel's new lights
    run_ranges(_light_extrapolation_range, 0, pa.shape[0], kind, vec, pa, Lm, u0, v0, a, set_of, D, P, p0,
               near, cos_thr, order, worst)
    return _light_extrapolation_stats(worst, cos_thr)


def light_extrapolation_ref(kind, vec, pa, Lm, u0, v0, a, set_of, D, P, p0, near, cos_thr, order=None):
    """NumPy twin of :func:`light_extrapolation` (the order only speeds the kernel up)."""
    a = np.asarray(a)
    pa = np.asarray(pa, np.float64)
    o = np.where(np.asarray(kind)[:, None, None] == 1, np.asarray(vec)[:, None, :] - pa[None],
                 np.asarray(vec, np.float64)[:, None, :] * np.ones((1, len(pa), 1)))  # (m, n, 3)
    if len(Lm):
        o = np.einsum("nij,mnj->mni", np.asarray(Lm, np.float64), o)
    nl = np.linalg.norm(o, axis=2)
    l = o / np.maximum(nl, 1e-300)[..., None]
    n0 = np.cross(np.asarray(u0, np.float64)[a], np.asarray(v0, np.float64)[a])
    s = np.asarray(set_of)
    si = np.maximum(s, 0)
    if near:
        d = np.asarray(P)[si] - np.asarray(p0)[a][:, None, :].astype(np.float64)  # (n, L, 3)
        d = d / np.maximum(np.linalg.norm(d, axis=2, keepdims=True), 1e-30)
    else:
        d = np.asarray(D)[si]
    best = np.einsum("mnc,nkc->mnk", l, d).max(axis=2)  # (m, n)
    above = (nl > 0) & (np.einsum("mnc,nc->mn", o, n0) > 0.0)
    worst = np.where(above, best, 2.0).min(axis=0)
    far = (s >= 0) & (worst < cos_thr)
    if not far.any():
        return 0, 0.0
    return int(far.sum()), float(np.degrees(np.arccos(np.clip(worst[far].min(), -1.0, 1.0))))


def light_order(vec, D):
    """(S, m, L) i4: per light set and new light, the set's lights nearest first, seen from the
    object's centre (the order :func:`light_extrapolation` tries them in): vec (m, 3) as there,
    D (S, L, 3) f8 the sets' directions."""
    # a directional light's vector is its direction, a point light's position its direction
    # from the centre: either way the vector itself
    d = np.asarray(vec, np.float64)
    d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)
    return np.ascontiguousarray(np.argsort(-np.einsum("slc,mc->sml", D, d), axis=2, kind="stable"), np.int32)



@numba.njit(cache=True, nogil=True)
def _bounds(p):
    """(lo, hi) (3,) f4: the bounding box of the points p (N >= 1, 3) (NumPy's min and max
    along axis 0 of an (N, 3) array are strided: 3 ms each for 100k points)."""
    lo = p[0].copy()
    hi = p[0].copy()
    for i in range(1, p.shape[0]):
        for c in range(3):
            x = p[i, c]
            if x < lo[c]:
                lo[c] = x
            if x > hi[c]:
                hi[c] = x
    return lo, hi


@numba.njit(cache=True, nogil=True)
def _nearest_facing_away_range(j0, j1, p, u, v, kept, q, lo, hi, out):
    """Points j0 <= j < j1 of :func:`nearest_facing_away` into out."""
    N = p.shape[0]
    use_kept = kept.shape[0] == N
    for j in range(j0, j1):
        q0, q1, q2 = q[j, 0], q[j, 1], q[j, 2]
        if not (q0 >= lo[0] and q1 >= lo[1] and q2 >= lo[2] and q0 <= hi[0] and q1 <= hi[1] and q2 <= hi[2]):
            continue
        best = np.float32(np.inf)
        k = -1
        for i in range(N):
            if use_kept and not kept[i]:
                continue
            d0 = p[i, 0] - q0
            d1 = p[i, 1] - q1
            d2 = p[i, 2] - q2
            dd = d0 * d0 + d1 * d1 + d2 * d2
            if dd < best:  # the first of equal distances, as argmin
                best = dd
                k = i
        if k < 0:
            continue
        u0, u1, u2 = np.float64(u[k, 0]), np.float64(u[k, 1]), np.float64(u[k, 2])
        v0, v1, v2 = np.float64(v[k, 0]), np.float64(v[k, 1]), np.float64(v[k, 2])
        n0, n1, n2 = u1 * v2 - u2 * v1, u2 * v0 - u0 * v2, u0 * v1 - u1 * v0
        out[j] = n0 * np.float64(q0 - p[k, 0]) + n1 * np.float64(q1 - p[k, 1]) + n2 * np.float64(q2 - p[k, 2]) < 0.0


def nearest_facing_away(p, u, v, kept, q):
    """(m,) bool: whether the surfel nearest to each point q (m, 3) f4 faces away from it (its
    normal u x v points away from q). p, u, v (N, 3) f4 object frame; kept (N,) bool, or an
    empty array for all surfels. False for a point outside the bounding box of all the surfels
    (kept or not: no search), and with no surfel kept."""
    out = np.zeros(q.shape[0], np.bool_)
    if p.shape[0] == 0 or q.shape[0] == 0:
        return out
    lo, hi = _bounds(p)
    run_ranges(_nearest_facing_away_range, 0, q.shape[0], p, u, v, kept, q, lo, hi, out)
    return out


def nearest_facing_away_ref(p, u, v, kept, q):
    """NumPy twin of :func:`nearest_facing_away`."""
    out = np.zeros(len(q), bool)
    if not len(p):
        return out
    lo, hi = p.min(axis=0), p.max(axis=0)
    inside = np.all((q >= lo) & (q <= hi), axis=1)
    if len(kept) == len(p):
        p, u, v = p[kept], u[kept], v[kept]
    if not len(p):
        return out
    for j in np.flatnonzero(inside):
        x = q[j]
        d = p - x
        k = int(np.argmin(np.einsum("ij,ij->i", d, d)))
        n = np.cross(u[k].astype(np.float64), v[k].astype(np.float64))
        out[j] = float(np.dot(n, x - p[k])) < 0.0
    return out
