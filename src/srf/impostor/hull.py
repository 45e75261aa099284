"""Visual hull from anti-aliased silhouette masks (design §6).

The hull is the iso-surface at 0.5 of a continuous field on a voxel grid: per voxel, the minimum
over the views that see its center (in front of the camera and inside its image; the others do
not constrain it, and a voxel no view sees gets 1) of the bilinearly sampled mask at the voxel
center's projection. Because the masks are
anti-aliased coverage, the field crosses 0.5 at the silhouette with sub-pixel accuracy, and
marching cubes places the surface with sub-voxel accuracy.

Frames: world (= acquisition) frame throughout; the grid is axis-aligned in it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from srf._kernels.impostor import carve_field
from srf.errors import InputError
from srf.rig import Rig

DEFAULT_BOUNDS = (np.full(3, -1.0), np.full(3, 1.0))


@dataclass
class VoxelGrid:
    """A carved field. field (nx, ny, nz) f4; voxel (i, j, k) has its center at
    ``origin + (i + 0.5, j + 0.5, k + 0.5) * voxel`` (world frame)."""

    field: np.ndarray
    origin: np.ndarray
    voxel: float

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) (3,) f8 corners of the grid."""
        return self.origin.copy(), self.origin + np.asarray(self.field.shape) * self.voxel


def projection_matrices(rig: Rig) -> np.ndarray:
    """(V, 3, 4) f8 ``K [R | t]``: world point (homogeneous) -> image coordinates times depth."""
    Rt = np.concatenate([rig.R, rig.t[:, :, None]], axis=2)
    return np.einsum("vij,vjk->vik", rig.K, Rt)


def check_masks(rig: Rig, masks: np.ndarray) -> np.ndarray:
    """Validate masks (V, H, W) against the rig; return them as contiguous float32."""
    masks = np.asarray(masks)
    V, W, H = rig.n_views, rig.width, rig.height
    if masks.shape != (V, H, W):
        raise InputError(f"masks must have shape (V, H, W) = {(V, H, W)}, got {masks.shape}")
    masks = np.ascontiguousarray(masks, np.float32)
    if not np.all(np.isfinite(masks)):
        raise InputError("masks contain non-finite values")
    if masks.min() < 0 or masks.max() > 1:
        raise InputError("mask values must lie in [0, 1]")
    return masks


def _grid_for(lo: np.ndarray, hi: np.ndarray, resolution: int) -> tuple[np.ndarray, float, tuple]:
    ext = hi - lo
    voxel = float(ext.max()) / resolution
    dims = tuple(max(1, int(math.ceil(e / voxel - 1e-9))) for e in ext)
    return lo.astype(np.float64), voxel, dims


def carve(rig: Rig, masks: np.ndarray, resolution: int, bounds=None) -> VoxelGrid:
    """Carve the field on a grid with ``resolution`` voxels along the longest side of ``bounds``
    ((lo, hi) world corners, default the cube [-1, 1]^3)."""
    masks = check_masks(rig, masks)
    lo, hi = (np.asarray(b, np.float64) for b in (bounds or DEFAULT_BOUNDS))
    if resolution < 2:
        raise InputError(f"hull resolution must be at least 2, got {resolution}")
    if not np.all(hi > lo):
        raise InputError("hull bounds must have hi > lo on every axis")
    origin, voxel, (nx, ny, nz) = _grid_for(lo, hi, int(resolution))
    field = carve_field(projection_matrices(rig), masks, origin, voxel, nx, ny, nz)
    return VoxelGrid(field=field, origin=origin, voxel=voxel)


def carved_bounds(rig: Rig, masks: np.ndarray, bounds=None, resolution: int = 32, iterations: int = 4):
    """Conservative bounding box (lo, hi) of the visual hull inside ``bounds``.

    A coarse carve with masks dilated by the projected half-diagonal of a coarse voxel (plus the
    two pixels a bilinear sample reaches), so no part of the hull, however thin, is lost; every
    surviving coarse voxel is kept, with one voxel of margin, clipped to ``bounds``. The
    dilation assumes the nearest depth of the current box, so the carve is repeated in the
    shrunk box (tighter depth, finer voxels) until it stops shrinking.
    The dilation extends the edge pixels beyond the image border (a silhouette that touches the
    border continues outside); a region that survives only because it projects outside some
    image next to an empty border may be cut off.
    """
    masks = check_masks(rig, masks)
    lo, hi = (np.asarray(b, np.float64) for b in (bounds or DEFAULT_BOUNDS))
    P = projection_matrices(rig)
    for _ in range(iterations):
        origin, voxel, dims = _grid_for(lo, hi, resolution)
        half_diag = 0.5 * math.sqrt(3.0) * voxel
        corners = np.array(
            [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
        )
        dil = np.empty_like(masks)
        for v in range(rig.n_views):
            # the nearest possible depth of a point of the box bounds its projected voxel size
            zmin = float((corners @ rig.R[v][2] + rig.t[v][2]).min())
            if zmin <= 1e-6:
                return lo, hi  # a camera inside the box: no safe shrinking
            fmax = max(rig.K[v, 0, 0], rig.K[v, 1, 1]) + abs(rig.K[v, 0, 1])
            r = int(math.ceil(half_diag * fmax / zmin)) + 2
            dil[v] = ndimage.maximum_filter(masks[v], size=2 * r + 1, mode="nearest")
        field = carve_field(P, dil, origin, voxel, *dims)
        idx = np.argwhere(field > 0)
        if idx.size == 0:
            raise InputError("the visual hull is empty: the masks have no common support")
        new_lo = np.maximum(origin + (idx.min(axis=0) - 1) * voxel, lo)
        new_hi = np.minimum(origin + (idx.max(axis=0) + 2) * voxel, hi)
        shrunk = float(np.max(np.concatenate([new_lo - lo, hi - new_hi])))
        lo, hi = new_lo, new_hi
        if shrunk < voxel:
            break
    return lo, hi


def hull_grid(rig: Rig, masks: np.ndarray, resolution: int, bounds=None, shrink: bool = True) -> VoxelGrid:
    """The carved field; with ``shrink`` the grid is first fitted to the carved region (so the
    ``resolution`` voxels along the longest side span the object, not the whole bounds)."""
    if shrink:
        bounds = carved_bounds(rig, masks, bounds, resolution=max(16, int(resolution) // 2))
    return carve(rig, masks, resolution, bounds)


def extract_surface(grid: VoxelGrid, level: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Marching cubes at ``level``; the field is padded with 0 so the surface is closed (clipped
    by the grid's box). Returns vertices (Nv, 3) f8 world, faces (F, 3) i4 outward oriented."""
    from skimage.measure import marching_cubes

    f = np.pad(grid.field, 1, mode="constant", constant_values=0.0)
    if float(f.max()) <= level:
        raise InputError("the visual hull is empty: no voxel is inside every mask")
    verts, faces, _, _ = marching_cubes(f, level=level, allow_degenerate=False)
    # padded index coordinates -> world: index i is the center of voxel i - 1
    verts = grid.origin + (verts.astype(np.float64) - 0.5) * grid.voxel
    faces = faces.astype(np.int32)
    # orient outward: the signed volume of a closed, outward mesh is positive
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    if np.einsum("ij,ij->i", a, np.cross(b, c)).sum() < 0:
        faces = faces[:, ::-1].copy()
    return verts, np.ascontiguousarray(faces)


def visual_hull(
    rig: Rig, masks: np.ndarray, resolution: int, bounds=None, shrink: bool = True, level: float = 0.5
) -> tuple[np.ndarray, np.ndarray]:
    """Visual hull mesh of the masks (V, H, W) f4 seen by ``rig``.

    resolution: voxels along the longest side of the (shrunk) bounds; bounds (lo, hi) world
    corners, default [-1, 1]^3. Returns vertices (Nv, 3) f8 world, faces (F, 3) i4 outward.
    """
    return extract_surface(hull_grid(rig, masks, resolution, bounds, shrink), level)
