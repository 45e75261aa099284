"""Builtin scenes: closed parts inside the unit sphere, material classes, deformation laws."""

from __future__ import annotations

from importlib import resources

import numpy as np
import pytest
import trimesh

from srf.capture.materials import MATERIAL_CLASSES, builtin_materials
from srf.capture.scenes import (
    BRAID_SIDES,
    SCENE_RADIUS,
    SCENES,
    Scene,
    builtin_scene,
    orthogonal_tangents,
    scene_from_meshes,
    vertex_normals,
)
from srf.errors import InputError, SceneError


@pytest.fixture(scope="module", params=SCENES)
def scene(request) -> Scene:
    return builtin_scene(request.param)


@pytest.fixture(scope="module")
def doll() -> Scene:
    return builtin_scene("doll")


def _rot(axis, angle) -> np.ndarray:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


class Rigid:
    """x -> R x + c, with its Jacobian."""

    def __init__(self, R, c):
        self.R, self.c = np.asarray(R), np.asarray(c)

    def __call__(self, p, t):
        return p @ self.R.T + self.c

    def jacobian(self, p, t):
        return np.broadcast_to(self.R, (len(p), 3, 3)).copy()


def _twist(p, t):
    """Twist about +Z by angle 1.5 t z (nonlinear, no Jacobian: central differences)."""
    a = 1.5 * t * p[:, 2]
    c, s = np.cos(a), np.sin(a)
    return np.stack([c * p[:, 0] - s * p[:, 1], s * p[:, 0] + c * p[:, 1], p[:, 2]], 1)


class TwistWithJacobian:
    def __call__(self, p, t):
        return _twist(p, t)

    def jacobian(self, p, t):
        k = 1.5 * t
        a = k * p[:, 2]
        c, s = np.cos(a), np.sin(a)
        x, y = p[:, 0], p[:, 1]
        J = np.zeros((len(p), 3, 3))
        J[:, 0, 0], J[:, 0, 1], J[:, 0, 2] = c, -s, k * (-s * x - c * y)
        J[:, 1, 0], J[:, 1, 1], J[:, 1, 2] = s, c, k * (c * x - s * y)
        J[:, 2, 2] = 1.0
        return J


# --------------------------------------------------------------------------------------------
# Geometry


def test_scene_is_consistent(scene):
    scene.validate()
    assert scene.vertices.dtype == np.float64 and scene.faces.dtype == np.int32
    assert scene.face_material.dtype == np.int32 and scene.face_part.dtype == np.int32
    np.testing.assert_array_equal(scene.vertices, scene.rest_vertices)


def test_every_part_is_closed_and_outward(scene):
    for name in scene.part_names:
        m = scene.part_mesh(name)
        assert m.is_watertight, f"{scene.name}/{name} is not closed"
        assert m.is_winding_consistent, f"{scene.name}/{name} has inconsistent winding"
        assert m.volume > 0, f"{scene.name}/{name} faces inward"


def test_parts_share_no_vertices(scene):
    owner = np.full(len(scene.vertices), -1)
    for k in range(len(scene.part_names)):
        used = np.unique(scene.faces[scene.face_part == k])
        assert np.all(owner[used] == -1), "a vertex belongs to two parts"
        owner[used] = k
    assert np.all(owner >= 0), "unreferenced vertices"


def test_inside_unit_sphere_and_centered(scene):
    r = np.linalg.norm(scene.vertices, axis=1)
    assert r.max() <= SCENE_RADIUS
    lo, hi = scene.vertices.min(0), scene.vertices.max(0)
    assert np.all(np.abs(lo + hi) / 2 < 0.05), f"bounding box center {(lo + hi) / 2}"
    assert scene.diagonal == pytest.approx(np.linalg.norm(hi - lo))


def test_frames_are_orthonormal(scene):
    n, t = scene.vertex_normals, scene.vertex_tangents
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(t, axis=1), 1.0, atol=1e-12)
    assert np.abs(np.sum(n * t, axis=1)).max() < 1e-10


def test_normals_point_outward(scene):
    # the face centroid plus a small step along the face normal lies outside its closed
    # component (a braid part is three interpenetrating strands, tested one by one)
    comps = [c for name in scene.part_names for c in scene.part_mesh(name).split(only_watertight=False)]
    rng = np.random.default_rng(1)
    for name, m in enumerate(comps):
        fi = rng.choice(len(m.faces), size=min(200, len(m.faces)), replace=False)
        c = m.triangles_center[fi]
        step = 1e-3 * scene.diagonal
        out = m.contains(c + step * m.face_normals[fi])
        inn = m.contains(c - step * m.face_normals[fi])
        assert out.mean() < 0.05 and inn.mean() > 0.95, name


def test_sphere_vertex_normals_are_radial():
    s = builtin_scene("materials")
    for k in range(len(s.part_names)):
        sel = s.part_vertex_mask(k)
        p = s.vertices[sel]
        c = 0.5 * (p.min(0) + p.max(0))
        radial = (p - c) / np.linalg.norm(p - c, axis=1, keepdims=True)
        assert np.sum(radial * s.vertex_normals[sel], axis=1).min() > 0.9995


def test_doll_has_every_material_class_and_parts(doll):
    classes = {doll.materials[m].material_class for m in np.unique(doll.face_material)}
    assert classes == set(MATERIAL_CLASSES)
    for p in ("base", "body", "head", "arm_left", "arm_right", "braid_gold", "braid_brushed"):
        assert p in doll.part_names
    assert 20_000 <= doll.n_faces <= 80_000
    cls_of_part = {}
    for k, p in enumerate(doll.part_names):
        mats = np.unique(doll.face_material[doll.face_part == k])
        assert len(mats) == 1
        cls_of_part[p] = doll.materials[mats[0]].material_class
    assert cls_of_part["base"] == "wood" and cls_of_part["body"] == "fabric"
    assert cls_of_part["braid_gold"] == "specular"
    assert cls_of_part["braid_brushed"] == "anisotropic"
    assert cls_of_part["arm_left"] == cls_of_part["arm_right"] == cls_of_part["head"] == "plastic"


def test_doll_arms_hang_from_the_shoulders(doll):
    # left arm at +Y, right at -Y; each a single connected closed component
    for name, sign in (("arm_left", 1), ("arm_right", -1)):
        m = doll.part_mesh(name)
        assert len(m.split(only_watertight=False)) == 1
        assert sign * m.vertices[:, 1].min() > 0.05
        top = m.vertices[np.argmax(m.vertices[:, 2])]
        assert top[2] > 0.25 and abs(top[1]) < 0.2


@pytest.mark.parametrize("part", ["braid_brushed", "braid_gold"])
def test_braid_tangents_follow_the_strands(doll, part):
    # strands are tubes of rings of BRAID_SIDES consecutive vertices: the tangent of a ring's
    # vertices is the direction of the strand's axis through the ring centers
    faces = doll.faces[doll.face_part == doll.part_names.index(part)]
    strands = trimesh.graph.connected_components(trimesh.graph.face_adjacency(faces), min_len=1)
    strands = [np.unique(faces[s]) for s in strands]
    assert len(strands) >= 3
    for sel in strands:
        assert np.all(np.diff(sel) == 1)
        rings = doll.vertices[sel].reshape(-1, BRAID_SIDES, 3).mean(axis=1)
        axis = np.roll(rings, -1, axis=0) - np.roll(rings, 1, axis=0)
        axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
        t = doll.vertex_tangents[sel].reshape(-1, BRAID_SIDES, 3)
        cos = np.abs(np.sum(t * axis[:, None, :], axis=-1))
        assert cos.min() > 0.98


def test_bunny_is_z_up():
    s = builtin_scene("bunny")
    with resources.as_file(resources.files("srf") / "data" / "bunny.ply") as path:
        raw = trimesh.load(str(path), force="mesh")
    ext_raw = raw.extents / np.linalg.norm(raw.extents)
    ext = s.mesh().extents / np.linalg.norm(s.mesh().extents)
    # +Y up -> +Z up: extents (x, y, z) become (x, z, y); Loop subdivision shrinks a little
    np.testing.assert_allclose(ext, ext_raw[[0, 2, 1]], atol=0.02)
    assert np.linalg.norm(s.vertices, axis=1).max() == pytest.approx(0.9)


def test_builtin_scene_returns_fresh_copies():
    a = builtin_scene("materials")
    a.vertices[:] = 0.0
    b = builtin_scene("materials")
    assert np.abs(b.vertices).max() > 0.5


def test_unknown_scene_names_the_choices():
    with pytest.raises(SceneError, match="doll, materials, bunny"):
        builtin_scene("teapot")


# --------------------------------------------------------------------------------------------
# Deformation


@pytest.mark.parametrize("with_jacobian", [True, False])
def test_identity_warp_changes_nothing(doll, with_jacobian):
    if with_jacobian:
        warp = Rigid(np.eye(3), np.zeros(3))
    else:
        def warp(p, t):
            return p.copy()
    d = doll.deformed(warp, 0.3)
    np.testing.assert_array_equal(d.vertices, doll.vertices)
    np.testing.assert_array_equal(d.rest_vertices, doll.rest_vertices)
    np.testing.assert_allclose(d.vertex_normals, doll.vertex_normals, atol=1e-14)
    np.testing.assert_allclose(d.vertex_tangents, doll.vertex_tangents, atol=1e-9)
    np.testing.assert_array_equal(d.faces, doll.faces)


@pytest.mark.parametrize("with_jacobian", [True, False])
def test_rigid_warp_rotates_normals_and_tangents(doll, with_jacobian):
    R = _rot([0.3, -0.5, 0.8], 0.9)
    c = np.array([0.1, -0.2, 0.05])
    rigid = Rigid(R, c)
    warp = rigid if with_jacobian else (lambda p, t: rigid(p, t))
    d = doll.deformed(warp)
    np.testing.assert_allclose(d.vertices, doll.vertices @ R.T + c, atol=1e-13)
    np.testing.assert_allclose(d.vertex_normals, doll.vertex_normals @ R.T, atol=1e-10)
    np.testing.assert_allclose(d.vertex_tangents, doll.vertex_tangents @ R.T, atol=1e-8)
    np.testing.assert_array_equal(d.rest_vertices, doll.rest_vertices)
    assert d is not doll and doll.vertices is not d.vertices


def test_central_differences_match_the_jacobian(doll):
    a = doll.deformed(_twist, 1.0)
    b = doll.deformed(TwistWithJacobian(), 1.0)
    np.testing.assert_allclose(a.vertices, b.vertices)
    np.testing.assert_allclose(a.vertex_tangents, b.vertex_tangents, atol=1e-6)
    # a genuinely nonrigid warp: tangents moved off their rigid images, still orthonormal
    assert np.abs(np.sum(a.vertex_tangents * a.vertex_normals, axis=1)).max() < 1e-10


def test_stretch_carries_tangents_by_the_jacobian():
    s = builtin_scene("materials")
    S = np.diag([2.0, 1.0, 0.5])
    d = s.deformed(Rigid(S, np.zeros(3)))
    Jt = s.vertex_tangents @ S.T
    expect = orthogonal_tangents(Jt, vertex_normals(d.vertices, d.faces))
    np.testing.assert_allclose(d.vertex_tangents, expect, atol=1e-12)
    # normals of a stretched mesh follow the inverse transpose (up to tessellation)
    n_it = s.vertex_normals @ np.linalg.inv(S)
    n_it /= np.linalg.norm(n_it, axis=1, keepdims=True)
    assert np.median(np.sum(n_it * d.vertex_normals, axis=1)) > 0.9999


def test_deforming_composes(doll):
    R1, R2 = _rot([0, 0, 1], 0.4), _rot([1, 0, 0], -0.3)
    two = doll.deformed(Rigid(R1, np.zeros(3))).deformed(Rigid(R2, np.zeros(3)))
    one = doll.deformed(Rigid(R2 @ R1, np.zeros(3)))
    np.testing.assert_allclose(two.vertices, one.vertices, atol=1e-13)
    np.testing.assert_allclose(two.vertex_tangents, one.vertex_tangents, atol=1e-10)


def test_bad_warps_raise_input_error(doll):
    with pytest.raises(InputError, match="shape"):
        doll.deformed(lambda p, t: p[:10])
    with pytest.raises(InputError, match="non-finite"):
        doll.deformed(lambda p, t: p * np.nan)
    with pytest.raises(InputError, match="callable"):
        doll.deformed(np.eye(3))

    class BadJac(Rigid):
        def jacobian(self, p, t):
            return np.eye(3)

    with pytest.raises(InputError, match="jacobian"):
        doll.deformed(BadJac(np.eye(3), np.zeros(3)))


def test_scene_from_meshes_validates():
    m = builtin_materials()
    s = scene_from_meshes("x", [("ball", trimesh.creation.icosphere(2, 0.5), m["wood"])])
    assert s.part_names == ["ball"] and len(s.materials) == 1
    with pytest.raises(InputError):
        scene_from_meshes("x", [])
    with pytest.raises(InputError, match="Material"):
        scene_from_meshes("x", [("ball", trimesh.creation.icosphere(1), "wood")])
