"""Ray casting against triangle meshes with Embree (embreex).

A thin, array-in/array-out facade: build once per mesh, then cast batches of rays. Embree works
in float32; callers offset shadow-ray origins themselves (embreex exposes no tnear).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from embreex import rtcore_scene as rtcs
from embreex.mesh_construction import TriangleMesh

# Batches bound the temporary memory of one embreex call (its outputs are per ray).
_BATCH = 1 << 21


@dataclass
class Hits:
    """First hits of a batch of N rays.

    t (N,) f4 distance along the unit ray (inf where missed), face (N,) i4 triangle index (-1 where
    missed), u, v (N,) f4 barycentrics of vertices 1 and 2 of that face (vertex 0 weight 1-u-v).
    """

    t: np.ndarray
    face: np.ndarray
    u: np.ndarray
    v: np.ndarray

    @property
    def hit(self) -> np.ndarray:
        return self.face >= 0


class RayCaster:
    """Embree scene over one triangle mesh: vertices (Nv, 3), faces (F, 3) int."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        self.vertices = np.ascontiguousarray(vertices, np.float32)
        self.faces = np.ascontiguousarray(faces, np.int32)
        self._scene = rtcs.EmbreeScene()
        TriangleMesh(self._scene, self.vertices, self.faces)

    def intersect(self, origins: np.ndarray, directions: np.ndarray) -> Hits:
        """First hit of rays (N, 3) origins, (N, 3) unit directions (world frame)."""
        o = np.ascontiguousarray(origins, np.float32).reshape(-1, 3)
        d = np.ascontiguousarray(directions, np.float32).reshape(-1, 3)
        n = len(o)
        t = np.empty(n, np.float32)
        face = np.empty(n, np.int32)
        u = np.empty(n, np.float32)
        v = np.empty(n, np.float32)
        for s in range(0, n, _BATCH):
            e = min(n, s + _BATCH)
            r = self._scene.run(o[s:e], d[s:e], output=1)
            face[s:e] = r["primID"]
            t[s:e] = r["tfar"]
            u[s:e] = r["u"]
            v[s:e] = r["v"]
        t[face < 0] = np.inf
        return Hits(t=t, face=face, u=u, v=v)

    def occluded(self, origins: np.ndarray, directions: np.ndarray, tfar=None) -> np.ndarray:
        """(N,) bool: does anything block the ray before ``tfar`` (scalar or (N,); default inf)?"""
        o = np.ascontiguousarray(origins, np.float32).reshape(-1, 3)
        d = np.ascontiguousarray(directions, np.float32).reshape(-1, 3)
        n = len(o)
        if tfar is None:
            far = np.full(n, 1e30, np.float32)
        else:
            far = np.ascontiguousarray(np.broadcast_to(np.asarray(tfar, np.float32), (n,)))
        out = np.empty(n, bool)
        for s in range(0, n, _BATCH):
            e = min(n, s + _BATCH)
            r = self._scene.run(o[s:e], d[s:e], dists=far[s:e].copy(), query="OCCLUDED")
            out[s:e] = r != -1
        return out
