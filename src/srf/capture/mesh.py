"""User meshes into the light stage: glTF / GLB, OBJ + MTL and PLY models as a Scene (design §5).

:func:`load_mesh` reads a model with trimesh, turns its materials into the stage's glTF
metallic-roughness BRDF (``PBR`` kind) with their image maps (:mod:`srf.capture.maps`), and
places it in the stage's frame:

- **Up axis**: ``up="y"`` (glTF's convention, and most OBJ / PLY exporters') turns +Y up into
  the stage's +Z up, ``(x, y, z) -> (x, -z, y)``; ``up="z"`` keeps the axes.
- **Centre and scale**: the bounding box's centre goes to the origin; ``scale="auto"`` scales the
  model so its farthest vertex lies at :data:`FIT_RADIUS` (the builtin bunny's fit); a number
  scales model units to stage units, and a model that then leaves the stage's sphere
  (:data:`srf.capture.scenes.SCENE_RADIUS`) is refused. ``stage = scale * (R_up model - centre)``
  with the centre in the rotated model's units; both are recorded (:attr:`LoadedMesh.info`).
- **Shading**: normals are the area-weighted vertex normals of the geometry (a deformed pose
  recomputes them the same way), so split vertices shade flat; normal maps add the detail.
  Tangents are the UV mapping's ``dP/du`` (:func:`srf.capture.maps.uv_tangents`).
- **Materials**: glTF's base colour (factor x texture x COLOR_0), metallic and roughness
  (factors x the metallic-roughness texture), normal texture (with its scale) and
  KHR_materials_anisotropy (strength, rotation, texture). OBJ's MTL: ``Kd`` x ``map_Kd`` as the
  base colour, metallic 0, roughness from the Phong exponent ``Ns`` (``alpha = sqrt(2 / (Ns +
  2))``, 1 where ``Ks`` is black). PLY vertex colours (sRGB) as the base colour, roughness 0.5.
  A mesh without colour is a neutral grey (linear 0.5). Roughness is clamped at 0.1 (alpha 0.01):
  finer highlights alias at the stage's sampling. Not rendered, each named in a warning:
  emission, transparency (alpha blending / masking, transmission), other glTF extensions.
- **Material class** (for the evaluation suites): metallic >= 0.5 is ``specular``, or
  ``anisotropic`` with an anisotropy strength > 0; otherwise ``plastic``.

Bad input: an unreadable or unsupported file, a mesh without faces, non-finite vertices, a scale
that does not fit are :class:`srf.errors.InputError` (one line); missing textures (a neutral
colour), unsupported extensions and features are warnings in :attr:`LoadedMesh.warnings`.
"""

from __future__ import annotations

import base64
import io
import json
import math
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from srf.capture.maps import MaterialMaps, SurfaceMaps, srgb_to_linear, uv_tangents
from srf.capture.materials import PBR, Material
from srf.capture.scenes import SCENE_RADIUS, Scene, any_tangents, orthogonal_tangents, vertex_normals
from srf.errors import InputError
from srf.files import file_digest

FORMATS = {".glb": "gltf", ".gltf": "gltf", ".obj": "obj", ".ply": "ply"}
#: glTF extensions the stage renders
GLTF_EXTENSIONS = ("KHR_materials_anisotropy",)
#: farthest vertex of a model scaled with ``scale="auto"``
FIT_RADIUS = 0.9
NEUTRAL = 0.5  # linear grey of a mesh without colour, and of a missing texture
MIN_ROUGHNESS = 0.1  # perceptual; alpha 0.01
PLY_ROUGHNESS = 0.5


@dataclass
class LoadedMesh:
    """A user's model as a stage Scene: ``info`` is what the store records (source, sha256,
    format, up, centre, scale, counts, materials), ``warnings`` what the user should hear."""

    scene: Scene
    info: dict
    warnings: list[str] = field(default_factory=list)


def load_mesh(path, up: str = "y", scale: str | float = "auto") -> LoadedMesh:
    """The model at ``path`` as a Scene in the stage's frame (see the module docstring)."""
    import trimesh

    path = Path(path)
    fmt = FORMATS.get(path.suffix.lower())
    if fmt is None:
        raise InputError(f"{path}: unsupported mesh format {path.suffix or '(no suffix)'!r} "
                         f"(expected {', '.join(FORMATS)})")
    if not path.is_file():
        raise InputError(f"{path}: no such mesh file")
    if up not in ("y", "z"):
        raise InputError(f"--up must be y or z, got {up!r}")
    scale = _check_scale(scale)
    warnings: list[str] = []
    doc, binchunk = _gltf_json(path) if fmt == "gltf" else (None, None)
    if doc is not None:
        _gltf_warnings(path, doc, warnings)
    if fmt == "obj":
        _obj_texture_warnings(path, warnings)
    try:
        loaded = trimesh.load(str(path), force="scene", process=False)
    except Exception as e:  # trimesh raises many kinds for broken files
        raise InputError(f"{path}: cannot read the mesh ({type(e).__name__}: {_short(e)})") from None

    mats, maps, colors, uvs, signs_needed = [], {}, [], [], False
    V, F, FM, FP, N, part_uv, part_n = [], [], [], [], [], [], []
    off = 0
    R = _up_rotation(up)
    names = []
    for node in loaded.graph.nodes_geometry:
        xf, gname = loaded.graph[node]
        g = loaded.geometry.get(gname)
        if not isinstance(g, trimesh.Trimesh) or len(g.faces) == 0:
            continue
        v = np.asarray(g.vertices, np.float64)
        if not np.all(np.isfinite(v)):
            bad = int(np.sum(~np.all(np.isfinite(v), axis=1)))
            raise InputError(f"{path}: {bad} of {len(v)} vertices of {gname!r} are not finite (NaN or inf)")
        M = np.asarray(xf, np.float64)[:3, :3]
        nrm = _file_normals(g)
        v = (v @ M.T + np.asarray(xf, np.float64)[:3, 3]) @ R.T
        f = np.asarray(g.faces, np.int64)
        mat, mmaps, vcol = _material(path, fmt, g, doc, binchunk, len(mats), warnings)
        uv = _uv(g)
        if nrm is not None:  # the file's normals, as normals transform: M^-T n
            nrm = (nrm @ np.linalg.inv(M)) @ R.T
        elif fmt == "gltf":  # glTF without normals is flat shaded (the specification)
            v, f, uv, vcol = _flat(v, f, uv, vcol)
            nrm = vertex_normals(v, f)
        else:  # OBJ / PLY without normals: smooth across split vertices (UV seams)
            nrm = _welded_normals(v, f)
        N.append(nrm)
        mid = len(mats)
        mats.append(mat)
        if mmaps is not None and mmaps.items():
            if uv is None:
                warnings.append(f"{path}: {gname!r} has texture maps but no UVs: they are not used")
            else:
                maps[mid] = mmaps
        colors.append(vcol if vcol is not None else np.ones((len(v), 3), np.float32))
        uvs.append(uv if uv is not None else np.zeros((len(v), 2)))
        signs_needed |= uv is not None
        pname = str(node)
        names.append(pname)
        V.append(v)
        F.append(f + off)
        FM.append(np.full(len(f), mid, np.int32))
        FP.append(np.full(len(f), len(names) - 1, np.int32))
        part_uv.append(uv is not None)
        part_n.append(len(v))
        off += len(v)
    if not F:
        raise InputError(f"{path}: the file holds no triangles (an empty mesh, or only points / lines)")
    verts = np.concatenate(V)
    faces = np.concatenate(F)
    area = np.linalg.norm(np.cross(verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]]), axis=1)
    keep = area > 0.0
    if not keep.any():
        raise InputError(f"{path}: every triangle has zero area")
    faces, fm, fp = faces[keep], np.concatenate(FM)[keep], np.concatenate(FP)[keep]

    center = 0.5 * (verts.min(axis=0) + verts.max(axis=0))
    radius = float(np.linalg.norm(verts - center, axis=1).max())
    if not radius > 0:
        raise InputError(f"{path}: the mesh has no extent (all vertices at one point)")
    s = FIT_RADIUS / radius if scale == "auto" else float(scale)
    if s * radius > SCENE_RADIUS:
        raise InputError(f"{path}: at --scale {s:g} the model reaches {s * radius:.3g} stage units from its centre, "
                         f"beyond the stage's sphere of radius {SCENE_RADIUS} (use --scale auto, or at most "
                         f"{SCENE_RADIUS / radius:.4g})")
    verts = (verts - center) * s

    normals = np.concatenate(N)
    ln = np.linalg.norm(normals, axis=1)
    lost = ~(ln > 1e-12) | ~np.all(np.isfinite(normals), axis=1)
    normals = normals / np.where(lost, 1.0, ln)[:, None]
    if lost.any():  # zero or broken normals in the file: the mesh's own there
        normals[lost] = vertex_normals(verts, faces.astype(np.int32))[lost]
    uv_all = np.concatenate(uvs)
    tangents = any_tangents(normals)
    sign = np.ones(len(verts))
    if signs_needed:
        ut, us = uv_tangents(verts, faces, uv_all, normals)
        has_uv = np.concatenate([np.full(n, t) for n, t in zip(part_n, part_uv)])
        tangents[has_uv] = ut[has_uv]
        sign[has_uv] = us[has_uv]
    color = np.concatenate(colors).astype(np.float32)
    # material names must be unique in a scene
    mats = [_renamed(m, f"{i}:{m.name}") for i, m in enumerate(mats)]
    smaps = SurfaceMaps(uv=uv_all if signs_needed else None,
                        color=None if np.all(color == 1.0) else color,
                        tangent_sign=sign, materials=maps)
    scene = Scene(name=path.stem, vertices=verts, rest_vertices=verts.copy(), faces=faces.astype(np.int32),
                  face_material=fm, face_part=fp, part_names=names, materials=mats,
                  vertex_normals=normals, vertex_tangents=orthogonal_tangents(tangents, normals), maps=smaps,
                  normals_carried=True)
    scene.validate()
    info = {
        "source": str(path.resolve()), "sha256": file_digest(path), "format": fmt, "up": up,
        "center": [float(x) for x in center], "scale": float(s), "scale_mode": "auto" if scale == "auto" else "given",
        "vertices": int(len(verts)), "faces": int(len(faces)), "faces_dropped": int((~keep).sum()),
        "materials": [{"name": m.name, "class": m.material_class, "metallic": m.metallic,
                       "roughness": math.sqrt(m.roughness), "anisotropy": m.anisotropy,
                       "maps": [k for k, _ in maps[i].items()] if i in maps else []}
                      for i, m in enumerate(mats)],
    }
    return LoadedMesh(scene, info, warnings)


# --------------------------------------------------------------------------------------------
# Inputs


def _check_scale(scale):
    if isinstance(scale, str):
        if scale == "auto":
            return "auto"
        try:
            scale = float(scale)
        except ValueError:
            raise InputError(f"--scale must be auto or a positive number, got {scale!r}") from None
    if not (isinstance(scale, (int, float)) and math.isfinite(scale) and scale > 0):
        raise InputError(f"--scale must be auto or a positive number, got {scale!r}")
    return float(scale)


def _short(e: Exception, n: int = 160) -> str:
    s = " ".join(str(e).split())
    return s if len(s) <= n else s[: n - 3] + "..."


def _up_rotation(up: str) -> np.ndarray:
    if up == "z":
        return np.eye(3)
    return np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # +Y up -> +Z up


def _renamed(m: Material, name: str) -> Material:
    from dataclasses import replace

    return replace(m, name=name)


def _uv(g):
    uv = getattr(g.visual, "uv", None)
    if uv is None or len(uv) != len(g.vertices):
        return None
    uv = np.asarray(uv, np.float64)[:, :2].copy()
    if not np.all(np.isfinite(uv)):
        return None
    uv[:, 1] = 1.0 - uv[:, 1]  # trimesh's UVs have their origin at the bottom-left
    return uv


def _file_normals(g) -> np.ndarray | None:
    """The normals the file gives for a geometry ((Nv, 3), before any transform), or None.
    (trimesh keeps loaded normals in its cache: nothing is computed by asking there.)"""
    cache = getattr(getattr(g, "_cache", None), "cache", None)
    if not isinstance(cache, dict) or "vertex_normals" not in cache:
        return None
    n = np.asarray(cache["vertex_normals"], np.float64)
    return n if n.shape == g.vertices.shape and np.all(np.isfinite(n)) else None


def _flat(v, f, uv, vcol):
    """Every face with its own three vertices (flat shading)."""
    idx = f.reshape(-1)
    return (v[idx], np.arange(len(idx)).reshape(-1, 3), None if uv is None else uv[idx],
            None if vcol is None else vcol[idx])


def _welded_normals(v, f) -> np.ndarray:
    """Area-weighted normals summed over vertices at one position (split vertices of UV seams
    share a normal)."""
    scale = max(float(np.ptp(v, axis=0).max()), 1e-300)
    key = np.round((v - v.min(axis=0)) / (1e-7 * scale)).astype(np.int64)
    _, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    pos = np.zeros((inv.max() + 1, 3))
    pos[inv] = v
    return vertex_normals(pos, inv[f].astype(np.int32))[inv]


def _image(img) -> np.ndarray | None:
    """A PIL image (or None) as (H, W, 3) u1."""
    if img is None:
        return None
    try:
        a = np.asarray(img.convert("RGB"), np.uint8)
    except Exception:
        return None
    return np.ascontiguousarray(a) if a.ndim == 3 and min(a.shape[:2]) >= 1 else None


# --------------------------------------------------------------------------------------------
# glTF's JSON (extensions trimesh does not read)


def _gltf_json(path: Path):
    """(document, binary chunk or None) of a .gltf / .glb file; InputError when unreadable."""
    try:
        data = path.read_bytes()
    except OSError as e:
        raise InputError(f"{path}: cannot read the file ({e.strerror})") from None
    try:
        if data[:4] == b"glTF":
            if len(data) < 20:
                raise ValueError("truncated GLB header")
            n0, t0 = struct.unpack_from("<I4s", data, 12)
            if t0 != b"JSON":
                raise ValueError("the first GLB chunk is not JSON")
            doc = json.loads(data[20: 20 + n0])
            binchunk = None
            o = 20 + n0
            if len(data) >= o + 8:
                n1, t1 = struct.unpack_from("<I4s", data, o)
                if t1 == b"BIN\x00":
                    binchunk = data[o + 8: o + 8 + n1]
            return doc, binchunk
        return json.loads(data), None
    except (ValueError, UnicodeDecodeError, struct.error) as e:
        raise InputError(f"{path}: not a glTF file ({_short(e)})") from None


def _gltf_warnings(path: Path, doc: dict, warnings: list[str]) -> None:
    used = [e for e in doc.get("extensionsUsed", []) if isinstance(e, str)]
    unsupported = [e for e in used if e not in GLTF_EXTENSIONS]
    if unsupported:
        warnings.append(f"{path}: glTF extensions not rendered: {', '.join(unsupported)}")
    for img in doc.get("images", []) or []:
        uri = img.get("uri") if isinstance(img, dict) else None
        if isinstance(uri, str) and not uri.startswith("data:") and not (path.parent / uri).is_file():
            warnings.append(f"{path}: texture image {uri!r} is missing: its maps use a neutral value")


def _gltf_material(doc, g) -> dict | None:
    """The glTF material (JSON) of a trimesh geometry: by name, then by factors."""
    if doc is None:
        return None
    mats = doc.get("materials", []) or []
    tm = getattr(g.visual, "material", None)
    name = getattr(tm, "name", None)
    cands = [m for m in mats if isinstance(m, dict) and m.get("name") == name] if name else []
    if len(cands) == 1:
        return cands[0]
    pool = cands or [m for m in mats if isinstance(m, dict)]
    for m in pool:
        pm = m.get("pbrMetallicRoughness", {}) or {}
        if (np.allclose(pm.get("metallicFactor", 1.0), _num(getattr(tm, "metallicFactor", None), 1.0))
                and np.allclose(pm.get("roughnessFactor", 1.0), _num(getattr(tm, "roughnessFactor", None), 1.0))):
            return m
    return None


def _num(x, default):
    return default if x is None else float(x)


def _gltf_texture(path: Path, doc: dict, binchunk, ref) -> np.ndarray | None:
    """The image of a glTF texture reference ``{"index": i}`` as (H, W, 3) u1, or None."""
    from PIL import Image

    try:
        tex = doc["textures"][int(ref["index"])]
        img = doc["images"][int(tex["source"])]
        if "bufferView" in img:
            bv = doc["bufferViews"][int(img["bufferView"])]
            if int(bv.get("buffer", 0)) != 0 or binchunk is None:
                buf = _gltf_buffer(path, doc, int(bv.get("buffer", 0)))
            else:
                buf = binchunk
            o = int(bv.get("byteOffset", 0))
            raw = buf[o: o + int(bv["byteLength"])]
        else:
            uri = img["uri"]
            raw = base64.b64decode(uri.split(",", 1)[1]) if uri.startswith("data:") else (path.parent / uri).read_bytes()
        return _image(Image.open(io.BytesIO(raw)))
    except Exception:
        return None


def _gltf_buffer(path: Path, doc: dict, i: int) -> bytes:
    uri = doc["buffers"][i]["uri"]
    return base64.b64decode(uri.split(",", 1)[1]) if uri.startswith("data:") else (path.parent / uri).read_bytes()


# --------------------------------------------------------------------------------------------
# Materials


def _obj_texture_warnings(path: Path, warnings: list[str]) -> None:
    """Name the MTL files and texture maps an OBJ refers to that are missing."""
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError as e:
        raise InputError(f"{path}: cannot read the file ({e.strerror})") from None
    for ln in lines:
        if ln.startswith("mtllib "):
            mtl = path.parent / ln.split(None, 1)[1].strip()
            if not mtl.is_file():
                warnings.append(f"{path}: material library {mtl.name!r} is missing: a neutral colour is used")
                continue
            for ml in mtl.read_text(errors="replace").splitlines():
                parts = ml.split()
                if parts and parts[0].lower() in ("map_kd", "map_ka", "map_bump", "bump", "map_ks", "norm") and len(parts) > 1:
                    tex = mtl.parent / parts[-1]
                    if not tex.is_file():
                        warnings.append(f"{path}: texture {parts[-1]!r} ({parts[0]}) is missing: a neutral colour is used")


def _material(path, fmt, g, doc, binchunk, index, warnings):
    """(Material, MaterialMaps or None, vertex colours (Nv, 3) f4 linear or None) of a geometry."""
    from trimesh.visual.material import PBRMaterial, SimpleMaterial

    vis = g.visual
    vcol = None
    va = getattr(vis, "vertex_attributes", None)
    if getattr(vis, "kind", None) == "vertex":
        c = np.asarray(vis.vertex_colors, np.float64)[:, :3] / 255.0
        # glTF's COLOR_0 is linear; PLY and OBJ vertex colours are sRGB by custom
        vcol = (c if fmt == "gltf" else srgb_to_linear(c)).astype(np.float32)
    elif va is not None and "color" in va and len(va["color"]) == len(g.vertices):
        c = np.asarray(va["color"])  # a textured glTF primitive's COLOR_0, as stored
        c = c / np.iinfo(c.dtype).max if c.dtype.kind in "ui" else c.astype(np.float64)
        if c.ndim == 2 and c.shape[1] >= 3 and np.all(np.isfinite(c[:, :3])):
            vcol = np.clip(c[:, :3], 0.0, 1.0).astype(np.float32)
    tm = getattr(vis, "material", None)
    mm = MaterialMaps()
    metallic, rough, strength, rotation = 0.0, 1.0, 0.0, 0.0
    base = np.ones(3) if vcol is not None else np.full(3, NEUTRAL)
    name = f"mesh{index}"
    if isinstance(tm, PBRMaterial):
        name = tm.name or name
        bc = tm.baseColorFactor
        base = np.ones(3) if bc is None else np.asarray(bc, np.float64)[:3] / (255.0 if np.asarray(bc).dtype.kind in "ui" else 1.0)
        metallic = _num(tm.metallicFactor, 1.0)  # glTF's defaults
        rough = _num(tm.roughnessFactor, 1.0)
        mm.base_color = _image(tm.baseColorTexture)
        mm.metal_rough = _image(tm.metallicRoughnessTexture)
        mm.normal = _image(tm.normalTexture)
        gm = _gltf_material(doc, g)
        if gm is not None:
            _gltf_extras(path, doc, binchunk, gm, mm, warnings)
            an = (gm.get("extensions") or {}).get("KHR_materials_anisotropy")
            if isinstance(an, dict):
                strength = float(an.get("anisotropyStrength", 0.0))
                rotation = float(an.get("anisotropyRotation", 0.0))
                if "anisotropyTexture" in an:
                    mm.anisotropy = _gltf_texture(path, doc, binchunk, an["anisotropyTexture"])
                    if mm.anisotropy is None:
                        warnings.append(f"{path}: material {name!r}: its anisotropy texture cannot be read: not used")
            pm = gm.get("pbrMetallicRoughness") or {}
            if "baseColorTexture" in pm and mm.base_color is None:
                warnings.append(f"{path}: material {name!r}: its base colour texture cannot be read: a neutral colour is used")
                base = base * NEUTRAL
        if tm.emissiveFactor is not None and np.any(np.asarray(tm.emissiveFactor) > 0) or tm.emissiveTexture is not None:
            warnings.append(f"{path}: material {name!r}: emission is not rendered")
        if tm.alphaMode not in (None, "OPAQUE"):
            warnings.append(f"{path}: material {name!r}: alpha mode {tm.alphaMode} is rendered opaque")
    elif isinstance(tm, SimpleMaterial):
        name = tm.name or name
        kd = getattr(tm, "diffuse", None)
        base = np.full(3, NEUTRAL) if kd is None else np.asarray(kd, np.float64)[:3] / 255.0
        mm.base_color = _image(getattr(tm, "image", None))
        ks = getattr(tm, "specular", None)
        ns = getattr(tm, "glossiness", None)
        if ks is not None and np.any(np.asarray(ks)[:3] > 0) and ns is not None and float(ns) > 0:
            rough = math.sqrt(math.sqrt(2.0 / (float(ns) + 2.0)))  # alpha = sqrt(2 / (Ns + 2))
        metallic = 0.0
    elif fmt != "gltf":  # PLY / OBJ without a material: vertex colours or grey
        rough = PLY_ROUGHNESS
    base = np.clip(np.where(np.isfinite(base), base, NEUTRAL), 0.0, 1.0)
    metallic = min(max(metallic, 0.0), 1.0)
    if rough < MIN_ROUGHNESS:
        warnings.append(f"{path}: material {name!r}: roughness {rough:.3g} renders as {MIN_ROUGHNESS} "
                        "(finer highlights alias at the stage's sampling)")
    rough = min(max(rough, MIN_ROUGHNESS), 1.0)
    strength = min(max(strength, 0.0), 1.0)
    mean_metal = metallic * (float(mm.metal_rough[..., 2].mean()) / 255.0 if mm.metal_rough is not None else 1.0)
    cls = ("anisotropic" if strength > 0 else "specular") if mean_metal >= 0.5 else "plastic"
    mat = Material(name, cls, PBR, albedo=tuple(float(x) for x in base), roughness=rough * rough,
                   metallic=metallic, anisotropy=strength, anisotropy_rotation=rotation)
    return mat, mm, vcol


def _gltf_extras(path, doc, binchunk, gm, mm: MaterialMaps, warnings) -> None:
    """What trimesh does not keep of a glTF material: the normal map's scale and unsupported
    features (transmission and other material extensions are named by the document's
    extensionsUsed)."""
    nt = gm.get("normalTexture")
    if isinstance(nt, dict):
        mm.normal_scale = float(nt.get("scale", 1.0))
        if mm.normal is None:
            mm.normal = _gltf_texture(path, doc, binchunk, nt)
    pm = gm.get("pbrMetallicRoughness") or {}
    if isinstance(pm.get("metallicRoughnessTexture"), dict) and mm.metal_rough is None:
        mm.metal_rough = _gltf_texture(path, doc, binchunk, pm["metallicRoughnessTexture"])
