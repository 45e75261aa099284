"""The look-up function L: a rotation; identity for the identity warp; inverse rotation for rigid motion."""

import numpy as np
from scipy.spatial.transform import Rotation

from srf.impostor.surfels import frames_from_normals
from srf.render.lookup import apply, frame_from_axes, lookup_rotation


def _rest_axes(n=500, seed=0):
    rng = np.random.default_rng(seed)
    nrm = rng.normal(size=(n, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    u, v, n0, _ = frames_from_normals(nrm)
    r = 0.02
    return u * r, v * r, n0


def test_rest_frame_matches_axes():
    u0, v0, n0 = _rest_axes()
    R0 = frame_from_axes(u0, v0)
    assert np.allclose(R0[:, :, 0], u0 / np.linalg.norm(u0, axis=1, keepdims=True), atol=1e-6)
    assert np.allclose(R0[:, :, 2], n0, atol=1e-6)


def test_identity_warp_gives_identity():
    u0, v0, _ = _rest_axes()
    L = lookup_rotation(u0, v0, u0, v0)
    assert np.allclose(L, np.eye(3), atol=1e-6)


def test_rigid_motion_gives_inverse_rotation():
    u0, v0, _ = _rest_axes()
    Q = Rotation.from_rotvec([0.3, -1.1, 0.7]).as_matrix()
    L = lookup_rotation(u0, v0, u0 @ Q.T, v0 @ Q.T)
    assert np.allclose(L, Q.T, atol=1e-6)
    d = np.random.default_rng(1).normal(size=(len(u0), 3))
    assert np.allclose(apply(L, d @ Q.T), d, atol=1e-6)


def test_L_is_a_rotation_under_stretch_and_shear():
    u0, v0, _ = _rest_axes()
    rng = np.random.default_rng(2)
    A = np.eye(3) + 0.6 * rng.normal(size=(len(u0), 3, 3))
    A[np.linalg.det(A) <= 0.1] = np.eye(3)
    u = np.einsum("nij,nj->ni", A, u0)
    v = np.einsum("nij,nj->ni", A, v0)
    L = lookup_rotation(u0, v0, u, v)
    assert np.allclose(np.einsum("nij,nkj->nik", L, L), np.eye(3), atol=1e-6)
    assert np.allclose(np.linalg.det(L), 1.0, atol=1e-6)
    # the deformed normal maps to the rest normal
    n = np.cross(u, v)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    n0 = np.cross(u0, v0)
    n0 /= np.linalg.norm(n0, axis=1, keepdims=True)
    assert np.allclose(apply(L, n), n0, atol=1e-6)


def test_frame_is_symmetric_in_u_and_v():
    # swapping u and v mirrors the frame: the bisector b stays, the normal flips
    u0, v0, _ = _rest_axes(50)
    u = u0 * 2.0 + 0.3 * v0
    M1 = frame_from_axes(u, v0)
    M2 = frame_from_axes(v0, u)
    b1 = M1[:, :, 0] + M1[:, :, 1]
    b2 = M2[:, :, 0] + M2[:, :, 1]
    assert np.allclose(b1, b2, atol=1e-9)
    assert np.allclose(M1[:, :, 2], -M2[:, :, 2], atol=1e-9)
