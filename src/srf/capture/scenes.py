"""Builtin scenes of the virtual light stage (design §5).

A :class:`Scene` is one triangle mesh made of closed parts, each face tagged with a material and a
part, with smooth per-vertex shading normals and a per-vertex tangent field (the direction of
anisotropy). World frame = acquisition frame: +Z up, object centered at the origin, inside the
unit sphere (radius <= 0.95).

Builtin scenes (:data:`SCENES`):

- ``doll``: a doll-like figure with the paper's material classes. Front faces +X, so the doll's
  left (``arm_left``) is at +Y. Parts: ``base`` (wooden disc, class wood), ``body`` (bell dress
  and torso, patterned fabric), ``head`` (skin, glossy plastic), ``arm_left`` / ``arm_right``
  (skin, separate closed capsules hanging from the shoulders, so a skinning warp can lift one),
  ``braid_gold`` (cords of three twisted strands: a belt at the waist and a circlet around the
  head, specular gold) and
  ``braid_brushed`` (the same kind of cord along the hem, anisotropic brushed metal, tangents
  along the strands).
- ``materials``: five spheres (radius 0.29) on a horizontal ring of radius 0.6, one per
  material class (wood, fabric, specular, anisotropic, plastic): sphere k at azimuth
  90 + 72 k degrees, the ring shifted so the bounding box is centered.
- ``bunny``: the Stanford bunny (``srf/data/bunny.ply``, public domain), rotated +Y up to +Z
  up, centered, scaled to radius 0.9, Loop-subdivided once, glossy plastic.
- ``mug``: the paper's second object, a glass beer mug about half full (:data:`MUG`): part
  ``glass`` (a thin revolved wall with a rounded rim, a thick base, a D-shaped solid handle at
  +Y), ``beer`` (an absorbing amber liquid) and ``foam``. Its materials carry Mitsuba BSDFs
  (class glass, liquid, foam): only the Mitsuba backend captures it
  (:data:`srf.capture.MITSUBA_SCENES`).

Deformation: :meth:`Scene.deformed` warps the vertices, recomputes the normals from the warped
mesh and carries the tangents by the warp's Jacobian. That is the ground truth for deformed
renders.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, replace
from importlib import resources

import numpy as np
import trimesh

from srf.capture import SCENES, doll  # SCENES re-exported: the builtin names
from srf.capture.maps import SurfaceMaps
from srf.capture.materials import LAMBERT, MATERIAL_CLASSES, PLASTIC, Material, builtin_materials
from srf.errors import InputError, SceneError

# Radius that every builtin scene stays inside (the rig presets assume the unit sphere).
SCENE_RADIUS = 0.95
# Vertices per cross-section ring of the braid strands (rings are consecutive vertices).
BRAID_SIDES = 10


# --------------------------------------------------------------------------------------------
# Scene
# --------------------------------------------------------------------------------------------


@dataclass
class Scene:
    """A triangle mesh of closed parts with materials, shading normals and tangents.

    vertices (Nv, 3) f8 current (possibly deformed) positions, world frame;
    rest_vertices (Nv, 3) f8 rest (acquisition-space) positions, where textures are evaluated;
    faces (F, 3) i4, counter-clockwise seen from outside (outward normals);
    face_material (F,) i4 index into ``materials``; face_part (F,) i4 index into ``part_names``;
    vertex_normals (Nv, 3) f8 unit smooth normals (area-weighted face normals of ``vertices``);
    vertex_tangents (Nv, 3) f8 unit, orthogonal to the normals (anisotropy direction; the UV
    tangent of a textured user mesh);
    maps: UVs, vertex colours and image maps of a user mesh (:mod:`srf.capture.maps`), or None;
    normals_carried: a deformed pose carries ``vertex_normals`` by the warp's Jacobian (``J^-T
    n``: a user mesh's own normals, whose split vertices at UV seams and hard edges a
    recomputation would not keep) instead of recomputing them from the warped mesh.
    Parts share no vertices, so every vertex belongs to exactly one part.
    """

    name: str
    vertices: np.ndarray
    rest_vertices: np.ndarray
    faces: np.ndarray
    face_material: np.ndarray
    face_part: np.ndarray
    part_names: list[str]
    materials: list[Material]
    vertex_normals: np.ndarray
    vertex_tangents: np.ndarray
    maps: SurfaceMaps | None = None
    normals_carried: bool = False

    # -- geometry ---------------------------------------------------------------------------
    @property
    def diagonal(self) -> float:
        """Diagonal of the axis-aligned bounding box of the current vertices."""
        return float(np.linalg.norm(self.vertices.max(axis=0) - self.vertices.min(axis=0)))

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])

    def mesh(self) -> trimesh.Trimesh:
        """The current geometry as a trimesh (not processed: vertex order kept)."""
        return trimesh.Trimesh(self.vertices.copy(), self.faces.copy(), process=False)

    def part_mesh(self, part: int | str) -> trimesh.Trimesh:
        """The current geometry of one part (by index or name), unreferenced vertices dropped."""
        idx = self._part_index(part)
        m = trimesh.Trimesh(self.vertices, self.faces[self.face_part == idx], process=False)
        m.remove_unreferenced_vertices()
        return m

    def part_vertex_mask(self, part: int | str) -> np.ndarray:
        """(Nv,) bool: the vertices of one part."""
        idx = self._part_index(part)
        mask = np.zeros(len(self.vertices), bool)
        mask[self.faces[self.face_part == idx].ravel()] = True
        return mask

    def _part_index(self, part: int | str) -> int:
        if isinstance(part, str):
            if part not in self.part_names:
                raise InputError(
                    f"scene {self.name!r} has no part {part!r} (parts: {', '.join(self.part_names)})"
                )
            return self.part_names.index(part)
        if not 0 <= int(part) < len(self.part_names):
            raise InputError(f"part index {part} out of range 0..{len(self.part_names) - 1}")
        return int(part)

    @property
    def material_classes(self) -> list[str]:
        """Material class of each material (index = material id)."""
        return [m.material_class for m in self.materials]

    # -- deformation ------------------------------------------------------------------------
    def deformed(self, warp, t: float = 0.0) -> "Scene":
        """A new Scene with the current vertices warped by ``warp`` at time ``t``.

        ``warp(points (N, 3) f8, t) -> (N, 3)``; if it has ``warp.jacobian(points, t) ->
        (N, 3, 3)`` the tangents are carried by it, otherwise by central differences along each
        tangent with eps = 1e-4 * diagonal. Normals are recomputed from the warped mesh (carried
        as ``J^-T n`` when ``normals_carried``), tangents become ``J t`` Gram-Schmidt'ed against
        the new normal. ``rest_vertices``, faces, materials
        and parts are unchanged (so textures stay attached). Warps compose: deforming a deformed
        scene applies the new warp to its current vertices.
        """
        if not callable(warp):
            raise InputError(f"a warp must be callable as warp(points, t), got {type(warp).__name__}")
        p = self.vertices
        n = len(p)
        new = _check_points(warp(p.copy(), t), n, "warp")
        tan = self.vertex_tangents
        if self.normals_carried or callable(getattr(warp, "jacobian", None)):
            J = self._jacobian(warp, t)
            Jt = np.einsum("nij,nj->ni", J, tan)
        else:  # only the tangents are carried: differences along them (2 warp calls, not 6)
            eps = 1e-4 * self.diagonal
            plus = _check_points(warp(p + eps * tan, t), n, "warp")
            minus = _check_points(warp(p - eps * tan, t), n, "warp")
            Jt = (plus - minus) / (2.0 * eps)
        normals = vertex_normals(new, self.faces)
        if self.normals_carried:
            carried = carried_normals(J, self.vertex_normals)
            ok = np.all(np.isfinite(carried), axis=1)  # a degenerate Jacobian: the warped mesh's own normal there
            normals[ok] = carried[ok]
        tangents = orthogonal_tangents(Jt, normals)
        return replace(
            self,
            vertices=new,
            rest_vertices=self.rest_vertices.copy(),
            faces=self.faces.copy(),
            face_material=self.face_material.copy(),
            face_part=self.face_part.copy(),
            part_names=list(self.part_names),
            materials=list(self.materials),
            vertex_normals=normals,
            vertex_tangents=tangents,
            maps=None if self.maps is None else self.maps.copy(),
        )

    def _jacobian(self, warp, t: float) -> np.ndarray:
        """(Nv, 3, 3) the warp's Jacobian at the current vertices (central differences, eps =
        1e-4 * diagonal, where the warp has no ``jacobian``)."""
        p = self.vertices
        n = len(p)
        jac = getattr(warp, "jacobian", None)
        if callable(jac):
            J = np.asarray(jac(p.copy(), t), np.float64)
            if J.shape != (n, 3, 3):
                raise InputError(f"warp.jacobian must return shape ({n}, 3, 3), got {J.shape}")
            if not np.all(np.isfinite(J)):
                raise InputError("warp.jacobian returned non-finite values")
            return J
        eps = 1e-4 * self.diagonal
        cols = []
        for k in range(3):
            e = np.zeros(3)
            e[k] = eps
            cols.append((_check_points(warp(p + e, t), n, "warp") - _check_points(warp(p - e, t), n, "warp")) / (2 * eps))
        return np.stack(cols, axis=2)

    def copy(self) -> "Scene":
        return replace(
            self,
            vertices=self.vertices.copy(),
            rest_vertices=self.rest_vertices.copy(),
            faces=self.faces.copy(),
            face_material=self.face_material.copy(),
            face_part=self.face_part.copy(),
            part_names=list(self.part_names),
            materials=list(self.materials),
            vertex_normals=self.vertex_normals.copy(),
            vertex_tangents=self.vertex_tangents.copy(),
            maps=None if self.maps is None else self.maps.copy(),
        )

    # -- checks -----------------------------------------------------------------------------
    def validate(self) -> None:
        """Raise :class:`SceneError` naming the first inconsistency found."""
        nv, nf = len(self.vertices), len(self.faces)
        for nm, a, shape in (
            ("vertices", self.vertices, (nv, 3)),
            ("rest_vertices", self.rest_vertices, (nv, 3)),
            ("vertex_normals", self.vertex_normals, (nv, 3)),
            ("vertex_tangents", self.vertex_tangents, (nv, 3)),
            ("faces", self.faces, (nf, 3)),
            ("face_material", self.face_material, (nf,)),
            ("face_part", self.face_part, (nf,)),
        ):
            if a.shape != shape:
                raise SceneError(f"scene {self.name!r}: {nm} has shape {a.shape}, expected {shape}")
            if not np.all(np.isfinite(a)):
                raise SceneError(f"scene {self.name!r}: {nm} contains non-finite values")
        if nf == 0:
            raise SceneError(f"scene {self.name!r} has no faces")
        if self.faces.min() < 0 or self.faces.max() >= nv:
            raise SceneError(f"scene {self.name!r}: face indices out of range")
        if self.face_material.min() < 0 or self.face_material.max() >= len(self.materials):
            raise SceneError(f"scene {self.name!r}: face_material out of range")
        if self.face_part.min() < 0 or self.face_part.max() >= len(self.part_names):
            raise SceneError(f"scene {self.name!r}: face_part out of range")
        if self.maps is not None:
            self.maps.validate(nv, len(self.materials), self.name)


def _check_points(a, n: int, what: str) -> np.ndarray:
    a = np.asarray(a, np.float64)
    if a.shape != (n, 3):
        raise InputError(f"{what} must return points of shape ({n}, 3), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{what} returned non-finite points")
    return a


# --------------------------------------------------------------------------------------------
# Normals and tangents
# --------------------------------------------------------------------------------------------


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted smooth vertex normals, (Nv, 3) f8 unit.

    The sum of the unnormalized face normals (twice the area times the unit normal) at each
    vertex; rotation-equivariant, so a rigid warp rotates them exactly. Vertices with no faces
    or a zero sum get +Z.
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    idx = f.ravel()
    out = np.empty((len(v), 3))
    for c in range(3):
        out[:, c] = np.bincount(idx, weights=np.repeat(fn[:, c], 3), minlength=len(v))
    nrm = np.linalg.norm(out, axis=1)
    bad = nrm <= 1e-300
    out[bad] = (0.0, 0.0, 1.0)
    nrm[bad] = 1.0
    return out / nrm[:, None]


def carried_normals(J: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Normals (N, 3) carried by Jacobians J (N, 3, 3): unit ``J^-T n`` (the normal of the warped
    tangent plane), oriented as ``n`` where the warp mirrors; NaN rows where J is singular."""
    det = np.linalg.det(J)
    ok = np.abs(det) > 1e-12 * np.maximum(1.0, np.abs(J).max(axis=(1, 2)) ** 3)
    out = np.full_like(normals, np.nan)
    if ok.any():
        m = np.linalg.solve(np.transpose(J[ok], (0, 2, 1)), normals[ok][:, :, None])[:, :, 0]
        m *= np.sign(det[ok])[:, None]
        out[ok] = m / np.linalg.norm(m, axis=1, keepdims=True)
    return out


def any_tangents(normals: np.ndarray) -> np.ndarray:
    """Some unit tangent orthogonal to each normal, (N, 3) f8 (for isotropic materials).

    The projection of +X, or of +Y where the normal is close to +-X.
    """
    n = np.asarray(normals, np.float64)
    a = np.zeros_like(n)
    near_x = np.abs(n[:, 0]) > 0.9
    a[~near_x, 0] = 1.0
    a[near_x, 1] = 1.0
    t = a - np.sum(a * n, axis=1, keepdims=True) * n
    return t / np.linalg.norm(t, axis=1, keepdims=True)


def orthogonal_tangents(tangents: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Gram-Schmidt ``tangents`` (N, 3) against unit ``normals`` (N, 3); unit, f8.

    Where a tangent is (nearly) parallel to its normal or zero, :func:`any_tangents` fills in.
    """
    t = np.asarray(tangents, np.float64)
    n = np.asarray(normals, np.float64)
    t = t - np.sum(t * n, axis=1, keepdims=True) * n
    ln = np.linalg.norm(t, axis=1)
    scale = np.linalg.norm(tangents, axis=1)
    bad = ~(ln > 1e-6 * np.maximum(scale, 1e-300))
    out = np.empty_like(t)
    out[~bad] = t[~bad] / ln[~bad, None]
    if bad.any():
        out[bad] = any_tangents(n[bad])
    return out


# --------------------------------------------------------------------------------------------
# Mesh builders (each returns a closed, outward-oriented part)
# --------------------------------------------------------------------------------------------


@dataclass
class _Part:
    """A closed mesh with a per-vertex tangent field (need not be orthogonal to the normal)."""

    vertices: np.ndarray  # (n, 3) f8
    faces: np.ndarray  # (f, 3) i8
    tangents: np.ndarray  # (n, 3) f8
    #: (f,) index into the part's tuple of material names (one closed part of several materials)
    face_slot: np.ndarray | None = None

    def transformed(self, R: np.ndarray, c: np.ndarray) -> "_Part":
        return _Part(self.vertices @ R.T + c, self.faces, self.tangents @ R.T, self.face_slot)


def _revolve(r: np.ndarray, z: np.ndarray, sections: int) -> _Part:
    """Surface of revolution about +Z of the profile (r, z), from the bottom pole to the top pole.

    r (P,), z (P,): r[0] = r[-1] = 0 are the poles (single vertices), the inner points become
    rings of ``sections`` vertices. Tangents are azimuthal (counter-clockwise about +Z).
    """
    r = np.asarray(r, np.float64)
    z = np.asarray(z, np.float64)
    if r[0] != 0.0 or r[-1] != 0.0 or np.any(r[1:-1] <= 0.0):
        raise ValueError("revolve profile must start and end on the axis")
    rings = len(r) - 2
    phi = 2.0 * np.pi * np.arange(sections) / sections
    c, s = np.cos(phi), np.sin(phi)
    ring_v = np.stack(
        [r[1:-1, None] * c[None, :], r[1:-1, None] * s[None, :], np.repeat(z[1:-1, None], sections, 1)],
        axis=-1,
    ).reshape(-1, 3)
    verts = np.concatenate([[[0.0, 0.0, z[0]]], ring_v, [[0.0, 0.0, z[-1]]]])
    top = len(verts) - 1
    tang = np.concatenate(
        [[[1.0, 0.0, 0.0]], np.tile(np.stack([-s, c, np.zeros_like(c)], 1), (rings, 1)), [[1.0, 0.0, 0.0]]]
    )

    def ring(i, j):
        return 1 + i * sections + (j % sections)

    j = np.arange(sections)
    faces = [np.stack([np.zeros(sections, int), ring(0, j + 1), ring(0, j)], 1)]
    for i in range(rings - 1):
        a, b = ring(i, j), ring(i, j + 1)
        cc, d = ring(i + 1, j + 1), ring(i + 1, j)
        faces.append(np.stack([a, b, cc], 1))
        faces.append(np.stack([a, cc, d], 1))
    faces.append(np.stack([np.full(sections, top), ring(rings - 1, j), ring(rings - 1, j + 1)], 1))
    return _Part(verts, np.concatenate(faces), tang)


def _sphere(radius: float, center, rings: int = 32, sections: int = 64) -> _Part:
    th = np.linspace(0.0, np.pi, rings + 1)  # from the south pole up
    r = radius * np.sin(th)
    r[0] = r[-1] = 0.0
    p = _revolve(r, -radius * np.cos(th), sections)
    return p.transformed(np.eye(3), np.asarray(center, np.float64))


def _capsule(p0, p1, r0: float, r1: float, rings: int = 12, length_rings: int = 16,
             sections: int = 24) -> _Part:
    """A tapered capsule from p0 (radius r0) to p1 (radius r1): hemispherical caps, closed."""
    p0, p1 = np.asarray(p0, np.float64), np.asarray(p1, np.float64)
    L = np.linalg.norm(p1 - p0)
    th = np.linspace(0.0, np.pi / 2, rings + 1)
    # bottom cap (at p0, z = 0), the tapered side, top cap (at p1, z = L)
    rb, zb = r0 * np.sin(th), -r0 * np.cos(th)
    zs = np.linspace(0.0, L, length_rings + 2)[1:-1]
    rs = r0 + (r1 - r0) * zs / L
    rt, zt = r1 * np.cos(th), L + r1 * np.sin(th)
    r = np.concatenate([rb, rs, rt])
    z = np.concatenate([zb, zs, zt])
    r[0] = r[-1] = 0.0
    part = _revolve(r, z, sections)
    R = _frame_from_z((p1 - p0) / L)
    return part.transformed(R, p0)


def _frame_from_z(axis: np.ndarray) -> np.ndarray:
    """A rotation taking +Z to the unit ``axis`` (columns: x', y', axis)."""
    a = axis / np.linalg.norm(axis)
    helper = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = helper - (helper @ a) * a
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(a, x), a], axis=1)


def _tube(path: np.ndarray, radius: float, sides: int = BRAID_SIDES, up=(0.0, 0.0, 1.0)) -> _Part:
    """A closed tube of constant ``radius`` around the closed polyline ``path`` (M, 3).

    Vertices come in rings of ``sides``, one ring per path point. The cross-section frame uses
    the component of ``up`` (default +Z) orthogonal to the path tangent, so the path must never
    run along ``up`` (fine for the horizontal cords here, and for the mug's handle, which lies
    in a plane normal to its ``up``). Tangents follow the path (the anisotropy direction
    of a brushed strand). Raises ValueError where the path bends tighter than the radius (the
    tube would fold through itself).
    """
    M = len(path)
    T = np.roll(path, -1, axis=0) - np.roll(path, 1, axis=0)
    T /= np.linalg.norm(T, axis=1, keepdims=True)
    seg = np.linalg.norm(np.roll(path, -1, axis=0) - path, axis=1)
    kappa = np.linalg.norm(np.roll(T, -1, axis=0) - T, axis=1) / seg
    if kappa.max() * radius >= 0.9:
        raise ValueError(f"tube folds: bend radius {1 / kappa.max():.4g} vs tube radius {radius:.4g}")
    up = np.asarray(up, np.float64)
    N = up - (T @ up)[:, None] * T
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    B = np.cross(T, N)
    a = 2.0 * np.pi * np.arange(sides) / sides
    off = np.cos(a)[None, :, None] * N[:, None, :] + np.sin(a)[None, :, None] * B[:, None, :]
    verts = (path[:, None, :] + radius * off).reshape(-1, 3)
    tang = np.repeat(T, sides, axis=0)
    i = np.arange(M)[:, None]
    k = np.arange(sides)[None, :]

    def vid(ii, kk):
        return ((ii % M) * sides + (kk % sides)).ravel()

    a0, b0 = vid(i, k), vid(i + 1, k)
    c0, d0 = vid(i + 1, k + 1), vid(i, k + 1)
    faces = np.concatenate([np.stack([a0, d0, c0], 1), np.stack([a0, c0, b0], 1)])
    return _Part(verts, faces, tang)


def _cord(radius: float, z0: float, strand_radius: float, twists: int,
          samples_per_twist: int = 32, sides: int = BRAID_SIDES) -> list[_Part]:
    """Three strands twisted into a cord that runs around a horizontal circle (a braid/belt).

    The cord's core is the circle of ``radius`` at height ``z0``; strand k winds about it at
    distance a = 1.16 * strand_radius (so neighbouring strands just touch) with phase
    phi = twists * theta + 2 pi k / 3, i.e. ``twists`` full turns per loop. Each strand is a
    closed tube, ``samples_per_twist`` rings per turn.
    """
    a = 1.16 * strand_radius
    M = twists * samples_per_twist
    theta = 2.0 * np.pi * np.arange(M) / M
    er = np.stack([np.cos(theta), np.sin(theta), np.zeros(M)], 1)
    core = radius * er + np.array([0.0, 0.0, z0])
    parts = []
    for k in range(3):
        phi = twists * theta + 2.0 * np.pi * k / 3.0
        path = core + a * (np.cos(phi)[:, None] * er + np.sin(phi)[:, None] * np.array([0.0, 0.0, 1.0]))
        parts.append(_tube(path, strand_radius, sides))
    return parts


def _profile_revolve(z_ctrl, r_ctrl, n: int, sections: int) -> _Part:
    """Revolve a smooth (monotone cubic) radius profile r(z) with flat end discs.

    z_ctrl increasing; the ends get a flat disc from the axis to r at the first/last z.
    """
    from scipy.interpolate import PchipInterpolator

    z = np.linspace(z_ctrl[0], z_ctrl[-1], n)
    r = PchipInterpolator(z_ctrl, r_ctrl)(z)
    # flat discs: a few rings from the axis out to the rim so the caps are not long slivers
    disc = np.linspace(0.0, 1.0, 5)[:-1]
    rr = np.concatenate([disc * r[0], r, disc[::-1] * r[-1]])
    zz = np.concatenate([np.full(4, z[0]), z, np.full(4, z[-1])])
    return _revolve(rr, zz, sections)


def _rounded_cylinder(radius: float, z0: float, z1: float, fillet: float, sections: int = 96) -> _Part:
    th = np.linspace(0.0, np.pi / 2, 7)
    disc = np.linspace(0.0, radius - fillet, 6)[:-1]
    r = np.concatenate([
        disc,
        radius - fillet + fillet * np.sin(th),
        np.full(4, radius),
        radius - fillet + fillet * np.cos(th),
        disc[::-1],
    ])
    z = np.concatenate([
        np.full(5, z0),
        z0 + fillet - fillet * np.cos(th),
        np.linspace(z0 + fillet, z1 - fillet, 6)[1:-1],
        z1 - fillet + fillet * np.sin(th),
        np.full(5, z1),
    ])
    return _revolve(r, z, sections)


# --------------------------------------------------------------------------------------------
# Assembling scenes
# --------------------------------------------------------------------------------------------


def _assemble(name: str, parts: list[tuple[str, str, _Part]], materials: list[Material]) -> Scene:
    """parts: (part name, material name, mesh); parts with one name are merged into one part. A
    tuple of material names assigns them by the mesh's ``face_slot``."""
    mat_names = [m.name for m in materials]
    part_names: list[str] = []
    V, Fs, T, FM, FP = [], [], [], [], []
    off = 0
    for pname, mname, p in parts:
        if pname not in part_names:
            part_names.append(pname)
        Fs.append(p.faces + off)
        V.append(p.vertices)
        T.append(p.tangents)
        if isinstance(mname, tuple):  # several materials on one closed part, by face slot
            FM.append(np.array([mat_names.index(n) for n in mname], np.int32)[p.face_slot])
        else:
            FM.append(np.full(len(p.faces), mat_names.index(mname), np.int32))
        FP.append(np.full(len(p.faces), part_names.index(pname), np.int32))
        off += len(p.vertices)
    verts = np.concatenate(V)
    faces = np.concatenate(Fs).astype(np.int32)
    normals = vertex_normals(verts, faces)
    scene = Scene(
        name=name,
        vertices=verts,
        rest_vertices=verts.copy(),
        faces=faces,
        face_material=np.concatenate(FM),
        face_part=np.concatenate(FP),
        part_names=part_names,
        materials=list(materials),
        vertex_normals=normals,
        vertex_tangents=orthogonal_tangents(np.concatenate(T), normals),
    )
    scene.validate()
    return scene


def _build_doll() -> Scene:
    bm = builtin_materials()
    mats = [bm["wood"], bm["fabric"], bm["skin"], bm["gold"], bm["brushed"]]
    # z levels as modelled (lifted by 0.05 below): base -0.80..-0.62, hem braid ~-0.575,
    # waist (gold belt) 0.0, shoulders ~0.27, head center 0.53 (top 0.70)
    base = _rounded_cylinder(0.40, -0.80, -0.62, 0.03, sections=96)
    body = _profile_revolve(doll.BODY_Z, doll.BODY_R, n=72, sections=96)
    head = _sphere(0.17, (0.0, 0.0, 0.53), rings=36, sections=72)
    # arms hang from the shoulders, slightly forward (+X) and outward; left = +Y
    # (the measurements and the skinning rig that lifts the arms: srf.capture.doll)
    arm_l = _capsule(*doll.arm("left"), *doll.ARM_RADII)
    arm_r = _capsule(*doll.arm("right"), *doll.ARM_RADII)
    gold = _cord(radius=doll.BELT_RADIUS, z0=doll.BELT_Z, strand_radius=doll.BELT_STRAND, twists=6)
    # a gold circlet around the head (more specular pixels at 128 x 128)
    gold += _cord(radius=0.168, z0=0.6, strand_radius=0.02, twists=8)
    brushed = _cord(radius=0.342, z0=-0.578, strand_radius=0.025, twists=14, samples_per_twist=24)
    parts = [("base", "wood", base), ("body", "fabric", body), ("head", "skin", head),
             ("arm_left", "skin", arm_l), ("arm_right", "skin", arm_r)]
    parts += [("braid_gold", "gold", p) for p in gold]
    parts += [("braid_brushed", "brushed", p) for p in brushed]
    # center the bounding box (z spans -0.80..0.70 as modelled)
    parts = [(pn, mn, p.transformed(np.eye(3), doll.LIFT)) for pn, mn, p in parts]
    return _assemble("doll", parts, mats)


def _build_materials() -> Scene:
    bm = builtin_materials()
    mats = [bm["wood"], bm["fabric"], bm["gold"], bm["brushed"], bm["plastic"]]
    assert [m.material_class for m in mats] == list(MATERIAL_CLASSES)
    centers = np.array([[np.cos(a), np.sin(a), 0.0] for a in np.radians(90.0 + 72.0 * np.arange(5))])
    centers *= 0.6
    centers -= 0.5 * (centers.min(axis=0) + centers.max(axis=0))  # center the bounding box
    parts = [(f"swatch_{m.material_class}", m.name, _sphere(0.29, c, rings=40, sections=80))
             for m, c in zip(mats, centers)]
    return _assemble("materials", parts, mats)


#: The mug as modelled (scene units, before centring): the glass's outer radius at the foot and
#: at the rim, its foot and rim heights, the wall and base thickness, the beer's level (the
#: glass about half full) and the foam's height.
MUG = {"r_foot": 0.33, "r_rim": 0.37, "z_foot": -0.58, "z_rim": 0.52, "wall": 0.025, "base": 0.10,
       "z_beer": 0.0, "foam": 0.11, "gap": 0.004, "handle_radius": 0.035}


def _mug_materials() -> list[Material]:
    """The mug's materials: Mitsuba BSDFs (their stage kinds are stand-ins, never used to capture).

    ``glass``: the outer and rim surfaces of the thin wall, Mitsuba's ``thindielectric`` (IOR
    1.5; a glass sheet's reflection and transmission without the wall's sub-millimetre lateral
    shift, which lets shadow rays reach the beer and the foam through the wall);
    ``glass_inner``: the wall's inner surface, ``null`` (the sheet above is the whole wall);
    ``glass_solid``: the handle, solid ``dielectric`` glass; ``beer``: a ``dielectric`` of IOR
    1.33 around an absorbing amber medium; ``foam``: diffuse.
    """
    beer_medium = {"type": "homogeneous", "albedo": {"type": "rgb", "value": [0.0, 0.0, 0.0]},
                   "sigma_t": {"type": "rgb", "value": [0.09, 0.32, 1.0]}, "scale": 5.0}
    return [
        Material("glass", "glass", PLASTIC, albedo=(0.02, 0.02, 0.02), roughness=0.02,
                 mitsuba={"type": "thindielectric", "int_ior": 1.5, "ext_ior": 1.0}),
        Material("glass_inner", "glass", PLASTIC, albedo=(0.02, 0.02, 0.02), roughness=0.02,
                 mitsuba={"type": "null"}),
        Material("glass_solid", "glass", PLASTIC, albedo=(0.02, 0.02, 0.02), roughness=0.02,
                 mitsuba={"type": "dielectric", "int_ior": 1.5, "ext_ior": 1.0}),
        Material("beer", "liquid", PLASTIC, albedo=(0.55, 0.30, 0.05), roughness=0.02,
                 mitsuba={"type": "dielectric", "int_ior": 1.33, "ext_ior": 1.0, "medium": beer_medium}),
        Material("foam", "foam", LAMBERT, albedo=(0.90, 0.86, 0.76)),
    ]


def _build_mug() -> Scene:
    """A glass beer mug, about half full, with a foam head and a D-shaped handle at +Y."""
    m = MUG
    zf, zr, w, g = m["z_foot"], m["z_rim"], m["wall"], m["gap"]
    z_in = zf + m["base"]  # the inner bottom

    def r_out(z):
        return m["r_foot"] + (m["r_rim"] - m["r_foot"]) * (np.asarray(z) - zf) / (zr - zf)

    def fillet(rc, zc, rad, a0, a1, n=5):  # an arc of (r, z) points about (rc, zc)
        a = np.linspace(a0, a1, n)
        return rc + rad * np.cos(a), zc + rad * np.sin(a)

    f = 0.02
    # the glass: up the outside, over the rounded rim, down the inside to the inner bottom's centre
    rs, zs = [], []
    rs += list(np.linspace(0.0, r_out(zf) - f, 6)); zs += [zf] * 6
    a, b = fillet(r_out(zf) - f, zf + f, f, -np.pi / 2, 0.0); rs += list(a[1:]); zs += list(b[1:])
    zw = np.linspace(zf + f, zr - w / 2, 24)[1:]
    rs += list(r_out(zw)); zs += list(zw)
    a, b = fillet(r_out(zr) - w / 2, zr - w / 2, w / 2, 0.0, np.pi, 7); rs += list(a[1:]); zs += list(b[1:])
    n_outer = len(rs)  # profile points up to the rim's top... and the inside from here on
    zi = np.linspace(zr - w / 2, z_in + f, 24)[1:]
    rs += list(r_out(zi) - w); zs += list(zi)
    a, b = fillet(r_out(z_in + f) - w - f, z_in + f, f, 0.0, -np.pi / 2); rs += list(a[1:]); zs += list(b[1:])
    rs += list(np.linspace(r_out(z_in) - w - f, 0.0, 6)[1:]); zs += [z_in] * 5
    rs[0] = rs[-1] = 0.0
    sections = 96
    shell = _revolve(np.array(rs), np.array(zs), sections)
    # faces by the profile segment they span: fan, then two per section per segment, then fan
    seg = np.concatenate([np.zeros(sections, int), 1 + np.arange(2 * sections * (len(rs) - 3)) // (2 * sections),
                          np.full(sections, len(rs) - 2)])
    rim_top = n_outer - 4  # the rim's middle point: the outer sheet ends there
    shell.face_slot = (seg >= rim_top).astype(np.int64)  # 0: the outer sheet, 1: the inner surface

    def solid(z0, z1, top_dome=0.0):
        # a rounded-bottom solid of revolution inside the wall, gap g from the glass
        ff = f - g
        rr, zz = list(np.linspace(0.0, r_out(z0) - w - g - ff, 5)), [z0] * 5
        a, b = fillet(r_out(z0) - w - g - ff, z0 + ff, ff, -np.pi / 2, 0.0); rr += list(a[1:]); zz += list(b[1:])
        zl = np.linspace(z0 + ff, z1, 12)[1:]
        rr += list(r_out(zl) - w - g); zz += list(zl)
        rt = np.linspace(r_out(z1) - w - g, 0.0, 6)[1:]
        rr += list(rt); zz += list(z1 + top_dome * (1.0 - (rt / rt[0]) ** 2))
        rr[0] = rr[-1] = 0.0
        return _revolve(np.array(rr), np.array(zz), sections)

    beer = solid(z_in + g, m["z_beer"])
    foam = solid(m["z_beer"] + g, m["z_beer"] + m["foam"], top_dome=0.02)
    # the handle: a rounded D in the y-z plane, its straight side against the wall
    hr = m["handle_radius"]
    t = 2.0 * np.pi * np.arange(160) / 160
    c, s = np.cos(t), np.sin(t)
    e = 2.0 / 3.0  # superellipse exponent 2 / 3: a rounded rectangle
    ay, az, zc = 0.13, 0.27, 0.02
    y0 = float(r_out(zc)) + hr * 0.8 + ay
    path = np.stack([np.zeros_like(t), y0 + ay * np.sign(c) * np.abs(c) ** e, zc + az * np.sign(s) * np.abs(s) ** e], 1)
    handle = _tube(path, hr, sides=16, up=(1.0, 0.0, 0.0))
    parts = [("glass", ("glass", "glass_inner"), shell), ("glass", "glass_solid", handle),
             ("beer", "beer", beer), ("foam", "foam", foam)]
    allv = np.concatenate([p.vertices for _, _, p in parts])
    shift = -0.5 * (allv.min(axis=0) + allv.max(axis=0))
    parts = [(pn, mn, p.transformed(np.eye(3), shift)) for pn, mn, p in parts]
    return _assemble("mug", parts, _mug_materials())


def _data_path(name: str):
    return resources.files("srf") / "data" / name


def _build_bunny() -> Scene:
    path = _data_path("bunny.ply")
    try:
        with resources.as_file(path) as p:
            m = trimesh.load(str(p), force="mesh", process=True)
    except (OSError, ValueError) as e:
        raise SceneError(f"cannot load the bunny mesh {path}: {e}") from None
    v = np.asarray(m.vertices, np.float64)
    f = np.asarray(m.faces)
    # +Y up -> +Z up: rotation by +90 degrees about X, (x, y, z) -> (x, -z, y)
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    v, f = trimesh.remesh.subdivide_loop(v @ Rx.T, f, iterations=1)
    v = v - 0.5 * (v.min(axis=0) + v.max(axis=0))
    v *= 0.9 / np.linalg.norm(v, axis=1).max()
    bm = builtin_materials()
    part = _Part(v, f, any_tangents(vertex_normals(v, f)))
    return _assemble("bunny", [("bunny", "plastic", part)], [bm["plastic"]])


def scene_from_meshes(name: str, parts, tangents=None) -> Scene:
    """A Scene from closed meshes: ``parts`` is a list of (part name, mesh, Material), the mesh
    a ``trimesh.Trimesh`` or a ``(vertices (n, 3), faces (f, 3))`` pair, faces outward.

    Parts with the same name merge into one part; equal materials share one index. ``tangents``
    optionally gives one (n, 3) tangent field per part (default: any tangent; fine for
    isotropic materials). Normals are the area-weighted vertex normals of each mesh as given,
    so split vertices give flat shading.
    """
    if not parts:
        raise InputError("a scene needs at least one part")
    if tangents is not None and len(tangents) != len(parts):
        raise InputError(f"got {len(tangents)} tangent fields for {len(parts)} parts")
    mats: list[Material] = []
    built = []
    for k, item in enumerate(parts):
        try:
            pname, mesh, mat = item
        except (TypeError, ValueError):
            raise InputError("each part must be (part name, mesh, Material)") from None
        if not isinstance(mat, Material):
            raise InputError(f"part {pname!r}: expected a Material, got {type(mat).__name__}")
        if isinstance(mesh, trimesh.Trimesh):
            v, f = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)
        else:
            v, f = (np.asarray(a) for a in mesh)
            v, f = v.astype(np.float64), f.astype(np.int64)
        if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
            raise InputError(f"part {pname!r}: need vertices (n, 3) and faces (f, 3)")
        if f.min() < 0 or f.max() >= len(v):
            raise InputError(f"part {pname!r}: face indices out of range")
        if not np.all(np.isfinite(v)):
            raise InputError(f"part {pname!r}: non-finite vertices")
        tg = any_tangents(vertex_normals(v, f)) if tangents is None else np.asarray(tangents[k], np.float64)
        if tg.shape != v.shape:
            raise InputError(f"part {pname!r}: tangents must have shape {v.shape}, got {tg.shape}")
        if mat not in mats:
            mats.append(mat)
        built.append((str(pname), mat.name, _Part(v, f, tg)))
    names = [m.name for m in mats]
    if len(set(names)) != len(names):
        raise InputError(f"different materials share a name: {names}")
    return _assemble(name, built, mats)


_BUILDERS = {"doll": _build_doll, "materials": _build_materials, "bunny": _build_bunny, "mug": _build_mug}


@functools.lru_cache(maxsize=None)
def _cached(name: str) -> Scene:
    return _BUILDERS[name]()


def is_stage_scene(attrs: dict) -> bool:
    """True when a store's attributes name a scene the light stage can render: a builtin scene
    or a user mesh the store records (``srf acquire --mesh``)."""
    sc = attrs.get("scene") or {}
    if not isinstance(sc, dict):
        return False
    return bool(sc.get("builtin") and sc.get("name") in SCENES) or isinstance(sc.get("mesh"), dict)


def stage_scene(store) -> tuple[str, Scene]:
    """(name, Scene) of the scene a store was captured from: a builtin scene, or the user mesh
    recorded in the store. SceneError for a store of neither (an import of a real capture)."""
    sc = store.attrs.get("scene") or {}
    if not is_stage_scene(store.attrs):
        name = sc.get("name") if isinstance(sc, dict) else sc
        raise SceneError(f"{store.path}: the ground truth needs a store of a builtin scene ({', '.join(SCENES)}) "
                         f"or of a user mesh (srf acquire --mesh); this one holds {name!r}")
    if isinstance(sc.get("mesh"), dict):
        return str(sc["name"]), store.read_scene()
    return str(sc["name"]), builtin_scene(sc["name"])


def builtin_scene(name: str) -> Scene:
    """A fresh copy of the builtin scene ``name`` (one of :data:`SCENES`)."""
    if name not in _BUILDERS:
        raise SceneError(f"unknown scene {name!r}; choose one of {', '.join(SCENES)}")
    return _cached(name).copy()
