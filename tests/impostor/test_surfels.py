"""Surfels: sampling density, frames and Rodrigues vectors, bit packing, visibility against ray-cast
truth, and the evaluation tools (exact point-to-mesh distance). Masks are rendered here with
Embree from the ``tiny`` rig (4 x 4 samples per pixel)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from srf._kernels.impostor import (
    closest_on_candidates,
    closest_on_candidates_ref,
    poisson_eliminate,
    poisson_eliminate_ref,
)
from srf.errors import InputError
from srf.eval.impostor import MeshDistance, closest_points, hull_error, visibility_agreement
from srf.impostor.surfels import (
    ANTIPODAL_EPS,
    R_MAX,
    Surfels,
    _grid_cells,
    build_impostor,
    compute_visibility,
    dense_samples,
    frames_from_normals,
    matrix_from_rodrigues,
    pack_bits,
    rodrigues_from_matrix,
    sample_surfels,
    spacing_from_rig,
    spatial_order,
    unpack_bits,
)
from srf.impostor.surfels import _spread_bits
from srf.raycast import RayCaster
from srf.rig import PRESETS

PRESET = PRESETS["tiny"]


def render_masks(rig, vertices, faces, spp=4):
    """(V, H, W) f4 anti-aliased coverage of a mesh: fraction of spp x spp rays that hit it."""
    rc = RayCaster(vertices, faces)
    out = np.empty((rig.n_views, rig.height, rig.width), np.float32)
    for v in range(rig.n_views):
        o, d = rig.camera(v).pixel_rays(spp)
        out[v] = rc.intersect(o.reshape(-1, 3), d.reshape(-1, 3)).hit.reshape(
            rig.height, rig.width, -1
        ).mean(axis=2)
    return out


def random_rotations(n, rng):
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def axis_angle(axis, theta):
    k = np.asarray(axis, np.float64)
    k = k / np.linalg.norm(k, axis=-1, keepdims=True)
    K = np.zeros(k.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -k[..., 2], k[..., 1], -k[..., 0]
    K = K - np.swapaxes(K, -1, -2)
    th = np.asarray(theta)[..., None, None]
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * (K @ K)


@pytest.fixture(scope="module")
def rig():
    return PRESET.rig()


@pytest.fixture(scope="module")
def sphere_impostor(rig):
    m = trimesh.creation.icosphere(subdivisions=4, radius=0.7)
    masks = render_masks(rig, m.vertices, m.faces)
    s, hv, hf = build_impostor(rig, masks, PRESET.hull_resolution, PRESET.surfel_spacing_px, seed=0)
    return m.vertices, m.faces, s, hv, hf


@pytest.fixture(scope="module")
def torus_impostor(rig):
    """A torus tilted by 60 degrees: its hole and the concave inner ring are seen by the rig."""
    m = trimesh.creation.torus(major_radius=0.55, minor_radius=0.22, major_sections=96, minor_sections=48)
    m.apply_transform(trimesh.transformations.rotation_matrix(np.radians(60), [1, 0, 0]))
    masks = render_masks(rig, m.vertices, m.faces)
    s, hv, hf = build_impostor(rig, masks, PRESET.hull_resolution, PRESET.surfel_spacing_px, seed=1)
    return m.vertices, m.faces, s, hv, hf


# -- sampling ------------------------------------------------------------------------------------


def test_poisson_kernel_matches_numpy_twin():
    m = trimesh.creation.icosphere(subdivisions=2, radius=0.5)
    rng = np.random.default_rng(5)
    p, n = dense_samples(m.vertices, m.faces, 1500, rng)
    # flip some normals so the opposite-side rule is exercised
    n[rng.random(len(n)) < 0.2] *= -1
    for r in (0.05, 0.11):
        cell, nbr = _grid_cells(p, r)
        a = poisson_eliminate(p, n, r, -0.5, cell, nbr)
        b = poisson_eliminate_ref(p, n, r, -0.5)
        assert a.sum() > 50
        np.testing.assert_array_equal(a, b)


def test_surfel_spacing_is_near_uniform(sphere_impostor):
    _, _, s, _, _ = sphere_impostor
    h = s.spacing
    d, _ = cKDTree(s.p0).query(s.p0, k=2)
    nn = d[:, 1] / h
    assert np.mean(np.abs(nn - 1) < 0.3) > 0.95
    assert 0.95 < np.median(nn) < 1.1
    assert nn.min() > 0.94  # the Poisson radius (0.95 h), in float32
    # a near-uniform density: about one surfel per (0.9 h)^2 of area
    area = 4 * np.pi * 0.7**2
    assert 0.6 < len(s) * h * h / area < 1.2


def test_spread_bits_moves_bit_i_to_bit_3i():
    x = np.random.default_rng(1).integers(0, 2**21, 500)
    naive = np.array([sum(((int(v) >> i) & 1) << (3 * i) for i in range(21)) for v in x], np.uint64)
    np.testing.assert_array_equal(_spread_bits(x), naive)


def test_spatial_order_is_a_z_curve_of_the_points():
    g = np.arange(8, dtype=np.float64)
    p = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    rng = np.random.default_rng(2)
    p = p[rng.permutation(len(p))]
    o = spatial_order(p)
    np.testing.assert_array_equal(np.sort(o), np.arange(len(p)))
    q = p[o].astype(int)
    # on a 2^k grid the Morton curve visits each octant, recursively, before the next: the first
    # 8 points are the unit cube at the origin, the first 64 the cube of side 4
    assert {tuple(r) for r in q[:8]} == {(i, j, k) for i in (0, 1) for j in (0, 1) for k in (0, 1)}
    assert (q[:64] < 4).all() and (q[64:] >= 0).all() and not (q[64:128] < 4).all()
    assert len(spatial_order(np.zeros((0, 3)))) == 0


def test_sample_surfels_are_stored_along_the_surface(sphere_impostor):
    _, _, s, _, _ = sphere_impostor
    # consecutive surfels are neighbours in space (a random order puts them ~ the radius apart)
    step = np.linalg.norm(np.diff(s.p0.astype(np.float64), axis=0), axis=1)
    assert np.median(step) < 2.0 * s.spacing


def test_frames(sphere_impostor):
    _, _, s, _, _ = sphere_impostor
    for a in (s.p0, s.u0, s.v0, s.r0):
        assert a.dtype == np.float32 and a.shape == (len(s), 3)
    rad = 1.25 * s.spacing
    np.testing.assert_allclose(np.linalg.norm(s.u0, axis=1), rad, rtol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(s.v0, axis=1), rad, rtol=1e-5)
    u = s.u0 / rad
    v = s.v0 / rad
    n = s.n0
    assert np.abs(np.einsum("ij,ij->i", u, v)).max() < 1e-5
    R0 = np.stack([u, v, n], axis=2).astype(np.float64)
    assert np.abs(np.linalg.det(R0) - 1).max() < 1e-5  # right-handed
    # outward on a sphere about the origin
    assert np.all(np.einsum("ij,ij->i", n, s.p0) > 0)
    cosang = np.einsum("ij,ij->i", n, s.p0 / np.linalg.norm(s.p0, axis=1, keepdims=True))
    assert np.median(cosang) > np.cos(np.radians(5))
    # r0 decodes to R0
    np.testing.assert_allclose(matrix_from_rodrigues(s.r0), R0, atol=2e-5)


def test_frames_are_shortest_arc_and_finite_at_minus_e3():
    rng = np.random.default_rng(11)
    n = rng.normal(size=(2000, 3))
    n[:6] = [[0, 0, -1], [0, 0, 1], [1e-12, 0, -1], [0, 1e-5, -1], [1, 0, 0], [0, 0, -1 + 1e-7]]
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    u, v, n2, r0 = frames_from_normals(n)
    for a in (u, v, n2, r0):
        assert np.all(np.isfinite(a))
    R = np.stack([u, v, n2], axis=2)
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(R), 1, atol=1e-9)
    # n kept, except within ANTIPODAL_EPS of -e3 where it is tilted by at most that angle
    ang = np.linalg.norm(n - n2, axis=1)  # chord ~ angle, accurate near 0
    near = np.arccos(np.clip(-n[:, 2], -1, 1)) < ANTIPODAL_EPS
    assert near[[0, 2, 3, 5]].all() and not near[[1, 4]].any()
    assert ang[~near].max() < 1e-12 and ang[near].max() <= ANTIPODAL_EPS + 1e-12
    # minimal rotation: the angle of R equals the angle between e3 and n, and R e3 = n
    theta = np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1))
    np.testing.assert_allclose(theta, np.arccos(np.clip(n2[:, 2], -1, 1)), atol=1e-6)
    np.testing.assert_allclose(matrix_from_rodrigues(r0), R, atol=1e-9)
    # the rotation axis lies in the xy plane (e3 x n): no twist about n
    assert np.abs(r0[:, 2]).max() == 0


def test_rodrigues_round_trip():
    rng = np.random.default_rng(2)
    R = random_rotations(3000, rng)
    r = rodrigues_from_matrix(R)
    np.testing.assert_allclose(matrix_from_rodrigues(r), R, atol=1e-10)
    # r = k tan(theta / 2)
    theta = np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1))
    np.testing.assert_allclose(np.linalg.norm(r, axis=1), np.tan(theta / 2), rtol=1e-6)
    r1 = rng.normal(size=(1000, 3)) * 3
    np.testing.assert_allclose(rodrigues_from_matrix(matrix_from_rodrigues(r1)), r1, rtol=1e-8, atol=1e-10)


def test_rodrigues_near_and_at_pi():
    rng = np.random.default_rng(4)
    k = rng.normal(size=(200, 3))
    k /= np.linalg.norm(k, axis=1, keepdims=True)
    for eps in (1e-3, 1e-6):
        R = axis_angle(k, np.pi - eps)
        r = rodrigues_from_matrix(R)
        np.testing.assert_allclose(matrix_from_rodrigues(r), R, atol=1e-9)
        np.testing.assert_allclose(np.linalg.norm(r, axis=1), np.tan((np.pi - eps) / 2), rtol=1e-5)
    # exactly pi (and the axis-aligned cases diag(1, -1, -1), ...): finite, axis * R_MAX
    R = np.concatenate([axis_angle(k, np.pi), np.diag([1.0, -1, -1])[None], np.diag([-1.0, -1, 1])[None]])
    r = rodrigues_from_matrix(R)
    assert np.all(np.isfinite(r))
    np.testing.assert_allclose(np.linalg.norm(r, axis=1), R_MAX, rtol=1e-6)
    np.testing.assert_allclose(matrix_from_rodrigues(r), R, atol=1e-7)
    np.testing.assert_allclose(np.abs(r[-2]) / R_MAX, [1, 0, 0], atol=1e-12)
    # identity
    assert np.all(rodrigues_from_matrix(np.eye(3)[None]) == 0)


def test_sample_surfels_input_errors():
    m = trimesh.creation.icosphere(subdivisions=1)
    with pytest.raises(InputError):
        sample_surfels(m.vertices, m.faces, 0.0)
    with pytest.raises(InputError):
        sample_surfels(m.vertices, np.zeros((0, 3), int), 0.1)


def test_spacing_from_rig(rig):
    fx = rig.K[0, 0, 0]
    assert spacing_from_rig(rig, 1.5) == pytest.approx(1.5 * 4.0 / fx, rel=1e-9)


# -- visibility bits -------------------------------------------------------------------------------


@pytest.mark.parametrize("V", [1, 7, 8, 13, 24, 150])
def test_pack_unpack_round_trip(V):
    rng = np.random.default_rng(V)
    bits = rng.random((57, V)) < 0.5
    packed = pack_bits(bits)
    assert packed.dtype == np.uint8 and packed.shape == (57, (V + 7) // 8)
    np.testing.assert_array_equal(unpack_bits(packed, V), bits)
    n, c = np.nonzero(np.ones_like(bits))
    np.testing.assert_array_equal((packed[n, c >> 3] >> (c & 7)) & 1, bits[n, c].astype(np.uint8))
    with pytest.raises(InputError):
        unpack_bits(packed, V + 8)


def test_visibility_agrees_with_truth_on_sphere(rig, sphere_impostor):
    v, f, s, hv, hf = sphere_impostor
    assert s.vis.shape == (len(s), (rig.n_views + 7) // 8)
    assert visibility_agreement(s, rig, v, f) >= 0.95
    # a surfel at the +x pole is seen by the cameras at azimuth 0, hidden from those at 180
    i = np.argmax(s.p0[:, 0])
    bits = unpack_bits(s.vis[i : i + 1], rig.n_views)[0]
    az = np.degrees(np.arctan2(rig.centers[:, 1], rig.centers[:, 0]))
    el = np.degrees(np.arcsin(rig.centers[:, 2] / np.linalg.norm(rig.centers, axis=1)))
    assert bits[(np.abs(az) < 1) & (el < 30)].all()
    assert not bits[np.abs(np.abs(az) - 180) < 1].any()


def test_visibility_agrees_with_truth_on_torus(rig, torus_impostor):
    v, f, s, hv, hf = torus_impostor
    assert visibility_agreement(s, rig, v, f) >= 0.95
    # the depth test matters here: without it (infinite tolerance) agreement drops
    loose = Surfels(s.p0, s.u0, s.v0, s.r0, None, s.spacing)
    loose.vis = compute_visibility(loose, rig, hv, hf, tol=1e3)
    assert visibility_agreement(loose, rig, v, f) < visibility_agreement(s, rig, v, f) - 0.01


def test_hull_error_small(sphere_impostor, torus_impostor):
    for v, f, s, _, _ in (sphere_impostor, torus_impostor):
        e = hull_error(s.p0, v, f)
        assert e["diagonal"] == pytest.approx(np.linalg.norm(v.max(0) - v.min(0)))
        assert e["mean"] < 0.01 and e["p95"] < 0.02 and e["max"] >= e["p95"] >= 0


# -- evaluation tools ----------------------------------------------------------------------------


def test_closest_kernel_matches_twin_and_brute_force():
    rng = np.random.default_rng(9)
    box = trimesh.creation.box(extents=(1.0, 0.6, 0.3))
    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.2)
    ball.apply_translation((0.8, 0, 0))
    m = trimesh.util.concatenate([box, ball])  # big and small triangles together
    # a degenerate (zero-area) triangle must not produce NaN
    v = np.vstack([m.vertices, [[2.0, 2, 2], [2.0, 2, 2], [2.0, 2, 2]]])
    f = np.vstack([m.faces, [[len(v) - 3, len(v) - 2, len(v) - 1]]])
    pts = rng.normal(size=(700, 3)) * 0.8
    T = v[f]
    cand = np.tile(np.arange(len(f), dtype=np.int32), (len(pts), 1))
    cand[:, 5] = -1
    d1, f1, q1 = closest_on_candidates(pts, T, cand)
    d2, f2, q2 = closest_on_candidates_ref(pts, T, cand)
    assert np.all(np.isfinite(d1))
    np.testing.assert_allclose(d1, d2, atol=1e-12)
    np.testing.assert_allclose(q1, q2, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(q1 - pts, axis=1), d1, atol=1e-12)
    full = np.tile(np.arange(len(f), dtype=np.int32), (len(pts), 1))
    d0, _, _ = closest_on_candidates(pts, T, full)
    assert np.all(d0 <= d1) and np.any(d0 < d1)  # the -1 slot was skipped
    d3, q3, f3 = MeshDistance(v, f).query(pts, k=4)  # small k exercises the widening loop
    np.testing.assert_allclose(d3, d0, atol=1e-12)


def test_hull_error_of_offset_sphere():
    m = trimesh.creation.icosphere(subdivisions=5, radius=0.7)
    rng = np.random.default_rng(1)
    p = rng.normal(size=(5000, 3))
    p = p / np.linalg.norm(p, axis=1, keepdims=True) * 0.75
    e = hull_error(p, m.vertices, m.faces)
    assert e["diagonal"] == pytest.approx(1.4 * np.sqrt(3), rel=1e-3)
    assert e["mean"] == pytest.approx(0.05 / e["diagonal"], rel=0.01)
    d, q, _ = closest_points(p, m.vertices, m.faces)
    assert np.abs(np.linalg.norm(q, axis=1) - 0.7).max() < 1e-3
