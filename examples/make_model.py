"""Write a small textured glTF model from code: a vase for `srf acquire --mesh`.

    python examples/make_model.py out/vase.glb

The vase (+Y up, 0.3 model units tall, glTF's metres) shows what srf reads from glTF 2.0:
a glazed ceramic body with a base colour texture (a painted pattern), a normal map (raised
rings) and a metallic-roughness texture (glossy glaze, rougher bands); a brushed-metal band
with KHR_materials_anisotropy, its direction along the circumference; and a wooden foot
coloured by COLOR_0 vertex colours. Everything is generated, so the file is reproducible.

:func:`write_glb` is a plain GLB writer (the JSON and one binary buffer, as the glTF 2.0
specification lays them out), also used by srf's tests to make models whose conventions they
control.
"""

from __future__ import annotations

import io
import json
import struct
import sys
from pathlib import Path

import numpy as np


def _png(image: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image, np.uint8)).save(buf, format="PNG")
    return buf.getvalue()


def write_glb(path, primitives, images=(), extensions_used=(), materials=None) -> None:
    """Write a GLB file.

    primitives: list of dicts with ``positions`` (n, 3), ``faces`` (f, 3) (counter-clockwise
    seen from outside), optional ``normals`` (n, 3) unit, ``uv`` (n, 2) in glTF's convention
    (origin at the image's top-left, v down), ``color`` (n, 3) linear, ``material`` an index
    into ``materials``, ``name`` the node's name.
    images: (H, W, 3) u1 arrays, stored as PNG; texture i samples image i (default sampler).
    materials: glTF material dicts (texture references by index).
    """
    blob = bytearray()
    views, accessors = [], []

    def add(data: bytes, target=None) -> int:
        while len(blob) % 4:
            blob.append(0)
        views.append({"buffer": 0, "byteOffset": len(blob), "byteLength": len(data)}
                     | ({"target": target} if target else {}))
        blob.extend(data)
        return len(views) - 1

    def accessor(a: np.ndarray, kind: str, comp: int, target) -> int:
        v = add(a.tobytes(), target)
        acc = {"bufferView": v, "componentType": comp, "count": len(a), "type": kind}
        if kind == "VEC3" and comp == 5126:
            acc |= {"min": a.min(axis=0).tolist(), "max": a.max(axis=0).tolist()}
        accessors.append(acc)
        return len(accessors) - 1

    meshes = []
    for p in primitives:
        attrs = {"POSITION": accessor(np.asarray(p["positions"], np.float32), "VEC3", 5126, 34962)}
        if p.get("normals") is not None:
            attrs["NORMAL"] = accessor(np.asarray(p["normals"], np.float32), "VEC3", 5126, 34962)
        if p.get("uv") is not None:
            attrs["TEXCOORD_0"] = accessor(np.asarray(p["uv"], np.float32), "VEC2", 5126, 34962)
        if p.get("color") is not None:
            attrs["COLOR_0"] = accessor(np.asarray(p["color"], np.float32), "VEC3", 5126, 34962)
        idx = accessor(np.asarray(p["faces"], np.uint32).ravel(), "SCALAR", 5125, 34963)
        prim = {"attributes": attrs, "indices": idx}
        if p.get("material") is not None:
            prim["material"] = int(p["material"])
        meshes.append({"primitives": [prim]})
    doc = {"asset": {"version": "2.0", "generator": "srf examples/make_model.py"},
           "scene": 0, "scenes": [{"nodes": list(range(len(meshes)))}],
           "nodes": [{"mesh": i, "name": p.get("name", f"part{i}")} for i, p in enumerate(primitives)],
           "meshes": meshes, "accessors": accessors}
    if images:
        doc["images"] = [{"bufferView": add(_png(im)), "mimeType": "image/png"} for im in images]
        doc["samplers"] = [{}]
        doc["textures"] = [{"sampler": 0, "source": i} for i in range(len(images))]
    if materials:
        doc["materials"] = list(materials)
    if extensions_used:
        doc["extensionsUsed"] = list(extensions_used)
    doc["bufferViews"] = views
    while len(blob) % 4:
        blob.append(0)
    doc["buffers"] = [{"byteLength": len(blob)}]
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    out = struct.pack("<4sII", b"glTF", 2, 12 + 8 + len(js) + 8 + len(blob))
    out += struct.pack("<I4s", len(js), b"JSON") + js + struct.pack("<I4s", len(blob), b"BIN\x00") + bytes(blob)
    Path(path).write_bytes(out)


def revolve(profile_r, profile_y, sections: int):
    """A surface of revolution about +Y: profile (m,) radii and heights, bottom to top.
    Returns positions (n, 3), faces (f, 3) outward, uv (n, 2) (u around, v down the profile,
    with a seam column so the texture wraps once) and smooth normals (n, 3) from the profile's
    slope."""
    m = len(profile_r)
    a = np.linspace(0.0, 2.0 * np.pi, sections + 1)
    r = np.asarray(profile_r)[:, None]
    pos = np.stack([r * np.cos(a)[None], np.broadcast_to(np.asarray(profile_y)[:, None], (m, sections + 1)),
                    -r * np.sin(a)[None]], axis=-1).reshape(-1, 3)
    u = np.broadcast_to(a[None] / (2.0 * np.pi), (m, sections + 1))
    v = np.broadcast_to(1.0 - np.linspace(0.0, 1.0, m)[:, None], (m, sections + 1))
    uv = np.stack([u, v], axis=-1).reshape(-1, 2)
    i, j = np.meshgrid(np.arange(m - 1), np.arange(sections), indexing="ij")
    v00 = (i * (sections + 1) + j).ravel()
    v01, v10, v11 = v00 + 1, v00 + sections + 1, v00 + sections + 2
    faces = np.concatenate([np.stack([v00, v01, v11], 1), np.stack([v00, v11, v10], 1)])
    dr, dy = np.gradient(np.asarray(profile_r, float)), np.gradient(np.asarray(profile_y, float))
    nr, ny = dy / np.hypot(dr, dy), -dr / np.hypot(dr, dy)  # outward in the (r, y) plane
    nrm = np.stack([nr[:, None] * np.cos(a)[None], np.broadcast_to(ny[:, None], (m, sections + 1)),
                    -nr[:, None] * np.sin(a)[None]], axis=-1).reshape(-1, 3)
    return pos, faces, uv, nrm


def vase_images(n: int = 256):
    """(base colour sRGB, normal map, metallic-roughness) images of the vase body, (n, n, 3) u1."""
    u, v = np.meshgrid((np.arange(n) + 0.5) / n, (np.arange(n) + 0.5) / n, indexing="xy")
    # painted pattern: a blue glaze with cream diamonds (12 around) and a red stripe
    d = np.abs(((u * 12.0) % 1.0) - 0.5) + np.abs(((v * 6.0) % 1.0) - 0.5)
    base = np.empty((n, n, 3))
    base[:] = (0.10, 0.22, 0.55)
    base[d < 0.28] = (0.93, 0.86, 0.70)
    base[np.abs(v - 0.42) < 0.025] = (0.75, 0.12, 0.10)
    # raised rings (v), as a height field's slope in the normal map's +y (up the image)
    ring = np.sin(2.0 * np.pi * 10.0 * v)
    slope = 0.35 * np.cos(2.0 * np.pi * 10.0 * v)
    nrm = np.stack([np.zeros_like(slope), slope, np.ones_like(slope)], axis=-1)
    nrm /= np.linalg.norm(nrm, axis=-1, keepdims=True)
    # glossy glaze (roughness 0.25), rougher where the rings peak (0.6); not metal
    mr = np.zeros((n, n, 3))
    mr[..., 1] = np.where(ring > 0.7, 0.6, 0.25)
    srgb = np.where(base <= 0.0031308, 12.92 * base, 1.055 * base ** (1 / 2.4) - 0.055)
    to8 = lambda x: np.clip(np.round(x * 255.0), 0, 255).astype(np.uint8)  # noqa: E731
    return to8(srgb), to8(0.5 * nrm + 0.5), to8(mr)


def make_vase(path) -> None:
    """Write the vase (see the module docstring) to ``path`` (.glb)."""
    t = np.linspace(0.0, 1.0, 96)
    body_r = 0.055 + 0.045 * np.sin(np.pi * (0.15 + 0.8 * t)) ** 2 - 0.02 * t
    body_y = 0.03 + 0.24 * t
    # a closed top: the lip turns inward to the axis
    body_r = np.concatenate([body_r, [0.75 * body_r[-1], 1e-3]])
    body_y = np.concatenate([body_y, [body_y[-1] + 0.004, body_y[-1] + 0.006]])
    # the band hugs the shoulder, 1.5 % proud of the body
    band_y = np.linspace(0.175, 0.205, 6)
    band_r = 1.015 * np.interp(band_y, body_y[:96], body_r[:96]) + 0.002 * np.sin(np.pi * np.linspace(0, 1, 6))
    foot_t = np.linspace(0.0, 1.0, 8)
    foot_r = np.concatenate([[1e-3], 0.07 * np.ones(6), [0.06]])
    foot_y = np.concatenate([[0.0], 0.03 * foot_t[:6] ** 0.5, [0.032]])
    body = revolve(body_r, body_y, 192)
    band = revolve(band_r, band_y, 192)
    foot = revolve(foot_r, foot_y, 96)
    # the foot's wood tone varies around it (vertex colours, linear)
    fa = np.arctan2(foot[0][:, 2], foot[0][:, 0])
    foot_color = np.stack([0.35 + 0.08 * np.cos(7 * fa), 0.20 + 0.04 * np.cos(7 * fa), 0.09 + 0.0 * fa], axis=1)
    images = vase_images()
    materials = [
        {"name": "glaze", "pbrMetallicRoughness": {"baseColorTexture": {"index": 0}, "metallicFactor": 1.0,
                                                   "roughnessFactor": 1.0, "metallicRoughnessTexture": {"index": 2}},
         "normalTexture": {"index": 1, "scale": 1.0}},
        {"name": "brushed_band", "pbrMetallicRoughness": {"baseColorFactor": [0.91, 0.92, 0.92, 1.0],
                                                          "metallicFactor": 1.0, "roughnessFactor": 0.35},
         "extensions": {"KHR_materials_anisotropy": {"anisotropyStrength": 0.7, "anisotropyRotation": 0.0}}},
        {"name": "wood_foot", "pbrMetallicRoughness": {"metallicFactor": 0.0, "roughnessFactor": 0.7}},
    ]
    write_glb(path, [
        {"name": "body", "positions": body[0], "faces": body[1], "uv": body[2], "normals": body[3], "material": 0},
        {"name": "band", "positions": band[0], "faces": band[1], "uv": band[2], "normals": band[3], "material": 1},
        {"name": "foot", "positions": foot[0], "faces": foot[1], "normals": foot[3], "color": foot_color,
         "material": 2},
    ], images=images, extensions_used=["KHR_materials_anisotropy"], materials=materials)


if __name__ == "__main__":
    if len(sys.argv) != 2 or not sys.argv[1].endswith(".glb"):
        sys.exit("usage: python examples/make_model.py OUT.glb")
    Path(sys.argv[1]).parent.mkdir(parents=True, exist_ok=True)
    make_vase(sys.argv[1])
    print(f"wrote {sys.argv[1]}")
