"""Surfels on the impostor: sampling, local frames, Rodrigues vectors, visibility bits (design §6).

Each surfel (paper Table I) has a rest position ``p0``, orthogonal tangent axes ``u0, v0`` of
length equal to the splat radius, the outward normal ``n0 = u0 x v0 / |u0 x v0|``, the Rodrigues
vector ``r0`` of ``R0 = [u0/|u0|, v0/|v0|, n0]`` (columns) and one visibility bit per
acquisition camera. All quantities are in the world (= acquisition) frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from srf._kernels.impostor import poisson_eliminate
from srf.errors import InputError
from srf.rig import Rig

# Rodrigues vectors of rotations by pi are infinite; they are clamped to this length (a rotation
# by pi - 2/R_MAX, matrix error ~ 2/R_MAX), so encoding never produces inf or NaN.
R_MAX = 1e8

# Normals closer than this angle (rad) to -e3 are tilted to it before the frame is built: the
# shortest-arc rotation from e3 is undefined at -e3 and its Rodrigues vector infinite.
ANTIPODAL_EPS = 1e-3


@dataclass
class Surfels:
    """Surfels in the world (acquisition) frame.

    p0 (N, 3) f4 rest positions; u0, v0 (N, 3) f4 orthogonal tangent axes of length = splat
    radius; r0 (N, 3) f4 Rodrigues vectors of R0 = [u0/|u0|, v0/|v0|, n0]; vis (N, ceil(V/8)) u1
    packed visibility bits (camera c: ``(vis[n, c >> 3] >> (c & 7)) & 1``) or None; spacing: the
    sampling distance h; vis_own: the bits of the cameras that see the surfel's own surface (the
    photo-consistent subset of vis, :mod:`srf.impostor.consistency`), same layout, or None.
    """

    p0: np.ndarray
    u0: np.ndarray
    v0: np.ndarray
    r0: np.ndarray
    vis: np.ndarray | None
    spacing: float
    vis_own: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.p0.shape[0])

    @property
    def n0(self) -> np.ndarray:
        """(N, 3) f4 unit outward normals ``u0 x v0 / |u0 x v0|``."""
        n = np.cross(self.u0.astype(np.float64), self.v0.astype(np.float64))
        return (n / np.linalg.norm(n, axis=1, keepdims=True)).astype(np.float32)

    @property
    def radius(self) -> np.ndarray:
        """(N,) f4 splat radii |u0|."""
        return np.linalg.norm(self.u0, axis=1)


# --------------------------------------------------------------------------------------------
# Rotations
# --------------------------------------------------------------------------------------------


def _skew(r: np.ndarray) -> np.ndarray:
    z = np.zeros(r.shape[:-1], r.dtype)
    return np.stack(
        [
            np.stack([z, -r[..., 2], r[..., 1]], -1),
            np.stack([r[..., 2], z, -r[..., 0]], -1),
            np.stack([-r[..., 1], r[..., 0], z], -1),
        ],
        -2,
    )


def matrix_from_rodrigues(r: np.ndarray) -> np.ndarray:
    """Rotation matrices (N, 3, 3) f8 from Rodrigues vectors r (N, 3) (r = k tan(theta / 2)):
    ``R = ((1 - r.r) I + 2 r r^T + 2 [r]x) / (1 + r.r)``."""
    r = np.asarray(r, np.float64)
    rr = np.einsum("ni,ni->n", r, r)[:, None, None]
    eye = np.eye(3)[None]
    return ((1.0 - rr) * eye + 2.0 * r[:, :, None] * r[:, None, :] + 2.0 * _skew(r)) / (1.0 + rr)


def rodrigues_from_matrix(R: np.ndarray) -> np.ndarray:
    """Rodrigues vectors (N, 3) f8 of rotation matrices R (N, 3, 3).

    Via the unit quaternion (Shepperd's branch on the largest component, accurate at every
    angle) with w >= 0, r = (x, y, z) / w; rotations by pi (w = 0) give the axis times R_MAX.
    """
    R = np.asarray(R, np.float64)
    N = R.shape[0]
    d0, d1, d2 = R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]
    # 4 w (x, y, z) from the antisymmetric part; 4 (xy, xz, yz) from the symmetric part
    a, b, c = R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]
    sxy, sxz, syz = R[:, 0, 1] + R[:, 1, 0], R[:, 0, 2] + R[:, 2, 0], R[:, 1, 2] + R[:, 2, 1]
    # 4 q_i^2 for i = w, x, y, z: branch on the largest, so the divisor s = 4 |q_i| >= 2
    sq = np.stack([1 + d0 + d1 + d2, 1 + d0 - d1 - d2, 1 - d0 + d1 - d2, 1 - d0 - d1 + d2], 1)
    br = np.argmax(sq, axis=1)
    s = 2.0 * np.sqrt(np.maximum(sq[np.arange(N), br], 0.0))
    rows = {  # quaternion (w, x, y, z) times s, per branch
        0: (s * s / 4, a, b, c),
        1: (a, s * s / 4, sxy, sxz),
        2: (b, sxy, s * s / 4, syz),
        3: (c, sxz, syz, s * s / 4),
    }
    q = np.empty((N, 4))
    for k, comps in rows.items():
        m = br == k
        q[m] = np.stack([x[m] for x in comps], 1) / s[m, None]
    q[q[:, 0] < 0] *= -1.0
    w = q[:, 0]
    vec = q[:, 1:]
    vn = np.linalg.norm(vec, axis=1)
    big = w * R_MAX <= vn  # |r| = |vec| / w would exceed R_MAX
    out = np.empty((N, 3))
    ok = ~big
    out[ok] = vec[ok] / w[ok, None]
    out[big] = vec[big] / np.maximum(vn[big], 1e-300)[:, None] * R_MAX
    return out


def frames_from_normals(n: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Local frames for unit normals n (N, 3).

    R0 is the shortest-arc rotation taking e3 to n: u = R0 e1, v = R0 e2, and its Rodrigues
    vector has the closed form ``r0 = (e3 x n) / (1 + e3 . n) = (-n_y, n_x, 0) / (1 + n_z)``.
    Normals within ANTIPODAL_EPS of -e3 are first tilted to that angle (toward their own
    azimuth, or +x), which keeps every value finite. Returns (u, v, n, r0), each (N, 3) f8 with
    u, v, n orthonormal and right-handed (n possibly tilted).
    """
    n = np.asarray(n, np.float64)
    n = n / np.linalg.norm(n, axis=1, keepdims=True)
    nz_lim = -math.cos(ANTIPODAL_EPS)
    low = n[:, 2] < nz_lim
    if np.any(low):
        xy = n[low, :2]
        rho = np.linalg.norm(xy, axis=1, keepdims=True)
        az = np.where(rho > 1e-300, xy / np.maximum(rho, 1e-300), np.array([[1.0, 0.0]]))
        s = math.sin(ANTIPODAL_EPS)
        n = n.copy()
        n[low, 0] = az[:, 0] * s
        n[low, 1] = az[:, 1] * s
        n[low, 2] = nz_lim
    a = 1.0 / (1.0 + n[:, 2])
    nx, ny, nz = n[:, 0], n[:, 1], n[:, 2]
    b = -nx * ny * a
    u = np.stack([1.0 - nx * nx * a, b, -nx], axis=1)
    v = np.stack([b, 1.0 - ny * ny * a, -ny], axis=1)
    r0 = np.stack([-ny * a, nx * a, np.zeros_like(nx)], axis=1)
    return u, v, n, r0


# --------------------------------------------------------------------------------------------
# Sampling
# --------------------------------------------------------------------------------------------

# Poisson radius relative to h: greedy maximal dart throwing with radius r leaves nearest
# neighbours at r .. ~1.3 r, so r a little below h centers the distribution on h.
POISSON_FACTOR = 0.95
# dense candidates per h^2 of area before elimination
OVERSAMPLE = 12.0


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(Nv, 3) f8 unit area-weighted vertex normals (faces counter-clockwise seen from outside)."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # length = 2 * area
    vn = np.zeros_like(v)
    for k in range(3):
        np.add.at(vn, f[:, k], fn)
    nrm = np.linalg.norm(vn, axis=1, keepdims=True)
    return vn / np.where(nrm > 0, nrm, 1.0)


def _grid_cells(pts: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Cell rank (M,) i4 of each point in a hash grid of edge ``cell``, and the ranks of the 27
    neighbours of every occupied cell (C, 27) i4 (-1 where unoccupied)."""
    ijk = np.floor((pts - pts.min(axis=0)) / cell).astype(np.int64) + 1
    dims = ijk.max(axis=0) + 2
    key = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    ukey, rank = np.unique(key, return_inverse=True)
    uijk = np.stack([ukey // (dims[1] * dims[2]), (ukey // dims[2]) % dims[1], ukey % dims[2]], 1)
    off = np.stack(np.meshgrid([-1, 0, 1], [-1, 0, 1], [-1, 0, 1], indexing="ij"), -1).reshape(27, 3)
    nb = uijk[:, None, :] + off[None]
    nkey = (nb[..., 0] * dims[1] + nb[..., 1]) * dims[2] + nb[..., 2]
    pos = np.clip(np.searchsorted(ukey, nkey), 0, len(ukey) - 1)
    nbr = np.where(ukey[pos] == nkey, pos, -1).astype(np.int32)
    return rank.astype(np.int32).ravel(), nbr


def dense_samples(vertices, faces, count: int, rng: np.random.Generator):
    """``count`` area-uniform random points on the mesh with interpolated vertex normals.
    Returns points (M, 3) f8, unit normals (M, 3) f8."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    cdf = np.cumsum(area)
    tri = np.searchsorted(cdf, rng.random(count) * cdf[-1], side="right")
    tri = np.minimum(tri, len(f) - 1)
    s1 = np.sqrt(rng.random(count))
    s2 = rng.random(count)
    wa, wb, wc = 1.0 - s1, s1 * (1.0 - s2), s1 * s2
    p = wa[:, None] * a[tri] + wb[:, None] * b[tri] + wc[:, None] * c[tri]
    vn = vertex_normals(v, f)
    fi = f[tri]
    n = wa[:, None] * vn[fi[:, 0]] + wb[:, None] * vn[fi[:, 1]] + wc[:, None] * vn[fi[:, 2]]
    nn = np.linalg.norm(n, axis=1, keepdims=True)
    # a degenerate blend (opposite vertex normals) falls back to the face normal
    fn = np.cross(b - a, c - a)[tri]
    bad = nn[:, 0] < 1e-6
    n[bad] = fn[bad]
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return p, n


#: Bits per axis of the Morton code that orders surfels (:func:`spatial_order`): 2^21 cells per
#: side, below any surfel spacing a store can hold.
MORTON_BITS = 21


def _spread_bits(x: np.ndarray) -> np.ndarray:
    """The integers x (N,) below 2^21 with two zero bits inserted after each bit (bit i moves to
    bit 3 i): (N,) uint64."""
    x = x.astype(np.uint64) & np.uint64(0x1FFFFF)
    for shift, mask in ((32, 0x1F00000000FFFF), (16, 0x1F0000FF0000FF), (8, 0x100F00F00F00F00F),
                        (4, 0x10C30C30C30C30C3), (2, 0x1249249249249249)):
        x = (x | (x << np.uint64(shift))) & np.uint64(mask)
    return x


def spatial_order(p: np.ndarray) -> np.ndarray:
    """(N,) i8 the order of the points p (N, 3) along a Morton (Z-order) curve of their
    bounding box (ties by index). Surfels stored in it are near in memory where they are near
    in space, so the per-surfel reads of a frame (the surfels of a patch that one acquisition
    tile or one output tile sees) fall into a few contiguous ranges instead of all over the
    arrays."""
    p = np.asarray(p, np.float64)
    if len(p) == 0:
        return np.zeros(0, np.int64)
    lo = p.min(axis=0)
    ext = max(float((p.max(axis=0) - lo).max()), 1e-300)
    q = np.clip(np.floor((p - lo) / ext * (2**MORTON_BITS - 1)), 0, 2**MORTON_BITS - 1).astype(np.uint64)
    key = _spread_bits(q[:, 0]) | (_spread_bits(q[:, 1]) << np.uint64(1)) | (_spread_bits(q[:, 2]) << np.uint64(2))
    return np.argsort(key, kind="stable")


#: :func:`in_spatial_order`: surfels in curve order lie about one spacing apart, in random order
#: about the object's size.
SPATIAL_ORDER_STEP = 4.0


def in_spatial_order(p: np.ndarray, spacing: float) -> bool:
    """Whether the surfels p (N, 3) are stored in an order that follows the surface (as
    :func:`sample_surfels` stores them): the median distance between consecutive ones is below
    SPATIAL_ORDER_STEP spacings. Impostors built before that order fail it."""
    p = np.asarray(p, np.float64)
    if len(p) < 3:
        return True
    step = np.linalg.norm(np.diff(p, axis=0), axis=1)
    return bool(np.median(step) < SPATIAL_ORDER_STEP * float(spacing))


def sample_surfels(
    vertices: np.ndarray,
    faces: np.ndarray,
    spacing: float,
    radius_factor: float = 1.25,
    seed: int = 0,
    oversample: float = OVERSAMPLE,
) -> Surfels:
    """Surfels with near-uniform spacing ``h = spacing`` on a mesh (world frame).

    vertices (Nv, 3), faces (F, 3) outward oriented. Dense area-uniform candidates (``oversample``
    per h^2) are thinned by greedy dart throwing with radius ``POISSON_FACTOR * h`` (candidates
    facing opposite ways, dot < -0.5, do not suppress each other, so both sides of a thin part
    keep surfels). Normals interpolate area-weighted vertex normals. Tangent axes have length
    ``radius_factor * h``. ``vis`` is left None (see :func:`compute_visibility`).
    """
    if not (np.isfinite(spacing) and spacing > 0):
        raise InputError(f"surfel spacing must be positive, got {spacing}")
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise InputError("sample_surfels needs vertices (Nv, 3) and a non-empty faces (F, 3)")
    rng = np.random.default_rng(seed)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1).sum()
    count = int(math.ceil(oversample * area / spacing**2))
    if count > 50_000_000:
        raise InputError(f"surfel spacing {spacing:g} is too small for this mesh ({count} candidates)")
    p, n = dense_samples(v, f, max(count, 1), rng)  # already in random order
    r = POISSON_FACTOR * spacing
    cell, nbr = _grid_cells(p, r)
    keep = poisson_eliminate(p, n, r, -0.5, cell, nbr)
    keep = np.flatnonzero(keep)
    keep = keep[spatial_order(p[keep])]  # stored in space-filling-curve order
    p, n = p[keep], n[keep]
    u, vv, n, r0 = frames_from_normals(n)
    rad = radius_factor * spacing
    return Surfels(
        p0=p.astype(np.float32),
        u0=(u * rad).astype(np.float32),
        v0=(vv * rad).astype(np.float32),
        r0=r0.astype(np.float32),
        vis=None,
        spacing=float(spacing),
    )


def spacing_from_rig(rig: Rig, px: float) -> float:
    """Surfel spacing h: ``px`` times the pixel footprint at the camera distance (the median over
    cameras of |C_c| / f_c, object at the origin)."""
    f = 0.5 * (rig.K[:, 0, 0] + rig.K[:, 1, 1])
    return float(px * np.median(np.linalg.norm(rig.centers, axis=1) / f))


# --------------------------------------------------------------------------------------------
# Visibility bits
# --------------------------------------------------------------------------------------------


def pack_bits(bits: np.ndarray) -> np.ndarray:
    """(N, V) bool -> (N, ceil(V/8)) u1 with camera c at ``(out[n, c >> 3] >> (c & 7)) & 1``."""
    return np.packbits(np.asarray(bits, bool), axis=1, bitorder="little")


def unpack_bits(packed: np.ndarray, n_views: int) -> np.ndarray:
    """(N, ceil(V/8)) u1 -> (N, V) bool (inverse of :func:`pack_bits`)."""
    packed = np.asarray(packed, np.uint8)
    if packed.shape[1] != (n_views + 7) // 8:
        raise InputError(
            f"packed bits have {packed.shape[1]} bytes per row; {n_views} views need {(n_views + 7) // 8}"
        )
    return np.unpackbits(packed, axis=1, count=n_views, bitorder="little").astype(bool)


# rays per Embree call (several cameras at once)
_RAY_BATCH = 1 << 20


def visible_from_cameras(points, normals, rig: Rig, caster, tol) -> np.ndarray:
    """(N, V) bool: point inside camera c's image, facing it (n . (C_c - p) > 0) and not hidden:
    the first hit of the ray from C_c toward p is at most ``tol`` (scalar or (N,)) before p.

    points, normals (N, 3) world; caster a :class:`srf.raycast.RayCaster` of the occluders.
    Rays of several cameras are cast together, about ``_RAY_BATCH`` per Embree call.
    """
    p = np.asarray(points, np.float64)
    nrm = np.asarray(normals, np.float64)
    N, V = len(p), rig.n_views
    tol = np.broadcast_to(np.asarray(tol, np.float64), (N,))
    out = np.zeros((N, V), bool)
    C = rig.centers
    batch: list[tuple[int, np.ndarray, np.ndarray, np.ndarray]] = []  # (camera, idx, dir, tmin)

    def cast():
        o = np.concatenate([np.broadcast_to(C[c], (len(i), 3)) for c, i, _, _ in batch])
        hit = caster.intersect(o, np.concatenate([d for _, _, d, _ in batch]))
        ok = hit.t >= np.concatenate([t for _, _, _, t in batch])
        s = 0
        for c, i, _, _ in batch:
            out[i, c] = ok[s : s + len(i)]
            s += len(i)
        batch.clear()

    queued = 0
    for c in range(V):
        cam = rig.camera(c)
        xy, z = cam.project(p)
        x, y = xy[:, 0], xy[:, 1]
        inside = (z > 0) & (x >= 0) & (x < cam.width) & (y >= 0) & (y < cam.height)
        to_cam = C[c] - p
        front = np.einsum("ij,ij->i", nrm, to_cam) > 0
        idx = np.flatnonzero(inside & front)
        if idx.size == 0:
            continue
        d = -to_cam[idx]
        dist = np.linalg.norm(d, axis=1)
        batch.append((c, idx, d / dist[:, None], dist - tol[idx]))
        queued += idx.size
        if queued >= _RAY_BATCH:
            cast()
            queued = 0
    if batch:
        cast()
    return out


def compute_visibility(surfels: Surfels, rig: Rig, hull_vertices, hull_faces, tol=None) -> np.ndarray:
    """Visibility bits (N, ceil(V/8)) u1 of the surfels' p0 against the impostor mesh.

    Camera c's bit is set when p0 projects inside its image, n0 faces it and the first hit of the
    ray from C_c toward p0 on the hull mesh is at most ``tol`` (default 1.5 h) before p0.
    """
    from srf.raycast import RayCaster

    tol = 1.5 * surfels.spacing if tol is None else float(tol)
    caster = RayCaster(hull_vertices, hull_faces)
    bits = visible_from_cameras(surfels.p0, surfels.n0, rig, caster, tol)
    return pack_bits(bits)


def build_impostor(rig: Rig, masks: np.ndarray, resolution: int, spacing_px: float, seed: int = 0,
                   bounds=None, tolerance: float = 0.0):
    """Visual hull, surfels and their visibility from masks (V, H, W) f4; ``bounds`` (lo, hi)
    the box the object lies in (world frame; default the hull's [-1, 1]^3); ``tolerance`` the
    carving tolerance in [0, 0.5) (:func:`srf.impostor.hull.carve`).

    Returns (surfels with vis set, hull_vertices (Nv, 3) f8, hull_faces (F, 3) i4).
    """
    from srf.impostor.hull import visual_hull

    hv, hf = visual_hull(rig, masks, resolution, bounds=bounds, tolerance=tolerance)
    surfels = sample_surfels(hv, hf, spacing_from_rig(rig, spacing_px), seed=seed)
    surfels.vis = compute_visibility(surfels, rig, hv, hf)
    return surfels, hv, hf
