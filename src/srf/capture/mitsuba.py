"""Mitsuba 3 as a capture backend: srf's rig rendered by a path tracer (design §5).

:class:`MitsubaStage` has :class:`srf.capture.stage.LightStage`'s interface: ``render(camera,
lights)`` returns a :class:`~srf.capture.stage.StageImage` of per-light radiance images per
unit intensity, the coverage mask and (for srf scenes) the pixel-centre depth, material and
part from Embree, so acquisition, the truth and the evaluation suites take either backend.

Conventions (checked against the stage by the convention test in tests/capture/test_mitsuba.py):

- **Camera**: an OpenCV camera (x right, y down, z forward; K, R, t) is Mitsuba's
  ``perspective`` sensor with ``to_world = [R^T diag(-1, -1, 1) | centre]`` (Mitsuba looks down
  +z with +y up and +x left), the horizontal fov from fx and the principal point as
  ``principal_point_offset_{x,y} = (c - size / 2) / size``. Square pixels only (fx = fy).
- **Pixels**: a box reconstruction filter over the pixel, i.e. the pixel-area average the
  stage's stratified samples estimate; ``rgba`` film: alpha is the coverage mask.
- **Lights**: a directional light (srf: direction toward the light, irradiance at normal
  incidence) is Mitsuba's ``directional`` emitter with the opposite direction and that
  ``irradiance``; a point light with ``1 / d^2`` falloff is a ``point`` emitter of that
  ``intensity``. Each acquisition light is one render (the emitter's parameters updated in
  place), so images are per unit intensity like the stage's.
- **Noise**: each image is the mean of two independent halves of the sample budget; their
  difference estimates the Monte Carlo noise: ``StageImage.stats["noise_mse"]`` (the mean
  image's per-value variance over the object's pixels, reported as
  :func:`srf.acquire.noise_psnr_db`) and ``stats["noise_map"]`` (H, W) (that variance summed
  over lights and channels per pixel), which the codec takes as a per-tile floor so it spends
  no bytes on noise (:func:`srf.codec.encode_view`'s ``noise``).
- **Finite lights** (``light_size_deg`` > 0): each light is a sphere of that angular diameter
  seen from the origin with a black surface (:meth:`MitsubaStage._sphere_light`), so paths
  through glass and liquids, which never reach an ideal light, see it; irradiance at normal
  incidence (directional) or intensity (point) as the ideal light's.

Scene translation (srf Scene -> Mitsuba): one PLY mesh per material (positions, the scene's
vertex normals, UVs, vertex colours), and per material kind:

- ``LAMBERT`` -> ``diffuse``; ``PLASTIC`` -> ``roughplastic`` (GGX alpha, ``int_ior`` 1.5:
  F0 = 0.04; Mitsuba's diffuse term is not the stage's Ashikhmin-Shirley coupling);
  ``METAL`` -> ``roughconductor`` (GGX, ``material="none"`` x specular reflectance F0: no
  Schlick rise at grazing angles); ``ANISO_METAL`` -> anisotropic ``roughconductor`` whose
  frame comes from UVs srf writes as ``(p . t, p . (n x t))`` per vertex, so ``dP/du`` follows
  the scene's tangent field; procedural textures are baked into vertex colours.
- ``PBR`` (user meshes) -> ``principled`` (base colour, metallic, roughness; the anisotropy as
  Disney's ``anisotropic`` with the same alpha ratio, along ``dP/du``: KHR's rotation is not
  carried) inside a ``normalmap`` where the material has one. Texture maps become bitmaps
  (base colour x factor baked into a linear EXR).

Variants: ``scalar_rgb`` works from the wheel alone; ``llvm_ad_rgb`` needs LLVM 19 (Debian's
``libllvm19``; older LLVMs abort the process), so srf selects it only when it finds that
library, and ``auto`` falls back to ``scalar_rgb``.
"""

from __future__ import annotations

import ctypes.util
import os
import tempfile
import time
import zlib
from pathlib import Path

import numpy as np

from srf import validate
from srf.capture.materials import ANISO_METAL, LAMBERT, METAL, PBR, PLASTIC, MaterialTable, albedo_at
from srf.capture.stage import DirectionalLights, PointLights, StageImage
from srf.errors import InputError
from srf.rig import Camera

VARIANTS = ("auto", "scalar_rgb", "llvm_ad_rgb")
DEFAULT_SPP = 64
DEFAULT_MAX_DEPTH = 8
#: Distance of a finite directional light's sphere from the origin (scene units): far enough
#: that its direction and irradiance vary by 0.1 % over the unit sphere.
FAR_LIGHT = 1000.0
MAX_LIGHT_SIZE_DEG = 30.0


def import_mitsuba():
    """The mitsuba module, or InputError saying how to install it."""
    try:
        import mitsuba
    except ImportError:
        raise InputError("--backend mitsuba needs Mitsuba 3: pip install 'srf[mitsuba]'") from None
    return mitsuba


def llvm19_found() -> bool:
    """True when an LLVM 19 shared library is on this machine (llvm_ad_rgb's requirement)."""
    env = os.environ.get("DRJIT_LIBLLVM_PATH")
    if env:
        return "19" in Path(env).name and Path(env).is_file()
    name = ctypes.util.find_library("LLVM-19") or ""
    if name:
        return True
    for d in ("/usr/lib/x86_64-linux-gnu", "/usr/lib/aarch64-linux-gnu", "/usr/lib", "/usr/lib/llvm-19/lib"):
        if any(Path(d).glob("libLLVM*19*.so*")) if Path(d).is_dir() else False:
            return True
    return False


def choose_variant(variant: str = "auto") -> str:
    """The Mitsuba variant srf will use for ``variant`` (auto, scalar_rgb, llvm_ad_rgb)."""
    if variant not in VARIANTS:
        raise InputError(f"unknown Mitsuba variant {variant!r} (choose {', '.join(VARIANTS)})")
    if variant == "auto":
        return "llvm_ad_rgb" if llvm19_found() else "scalar_rgb"
    if variant == "llvm_ad_rgb" and not llvm19_found():
        raise InputError("the llvm_ad_rgb variant needs LLVM 19 (apt-get install libllvm19); "
                         "use --mitsuba-variant scalar_rgb")
    return variant


def sensor_dict(mi, camera: Camera, spp: int, seed: int) -> dict:
    """Mitsuba's sensor for an srf (OpenCV) camera; see the module docstring."""
    K = camera.K
    W, H = camera.width, camera.height
    if not np.isclose(K[0, 0], K[1, 1], rtol=1e-6):
        raise InputError(f"the Mitsuba backend needs square pixels (fx = fy), got fx {K[0, 0]:g}, fy {K[1, 1]:g}")
    M = np.eye(4)
    M[:3, :3] = camera.R.T @ np.diag([-1.0, -1.0, 1.0])
    M[:3, 3] = camera.center
    return {
        "type": "perspective", "fov_axis": "x", "fov": float(np.degrees(2.0 * np.arctan(W / (2.0 * K[0, 0])))),
        "to_world": mi.ScalarTransform4f(M.tolist()),
        "principal_point_offset_x": float((K[0, 2] - W / 2.0) / W),
        "principal_point_offset_y": float((K[1, 2] - H / 2.0) / H),
        "film": {"type": "hdrfilm", "width": int(W), "height": int(H), "rfilter": {"type": "box"},
                 "pixel_format": "rgba", "component_format": "float32"},
        "sampler": {"type": "independent", "sample_count": int(spp), "seed": int(seed)},
    }


def write_ply(path, v, f, normals=None, uv=None, color=None) -> None:
    """A binary little-endian PLY of float vertex properties (x y z [nx ny nz] [u v] [r g b],
    colours linear) and int triangles, as Mitsuba's ``ply`` plugin reads them."""
    cols = [("x", v[:, 0]), ("y", v[:, 1]), ("z", v[:, 2])]
    if normals is not None:
        cols += [("nx", normals[:, 0]), ("ny", normals[:, 1]), ("nz", normals[:, 2])]
    if uv is not None:
        cols += [("u", uv[:, 0]), ("v", uv[:, 1])]
    if color is not None:
        cols += [("r", color[:, 0]), ("g", color[:, 1]), ("b", color[:, 2])]
    a = np.empty(len(v), dtype=[(n, "<f4") for n, _ in cols])
    for n, c in cols:
        a[n] = c
    fa = np.empty(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    fa["n"] = 3
    fa["i"] = f
    head = ("ply\nformat binary_little_endian 1.0\n" + f"element vertex {len(v)}\n"
            + "".join(f"property float {n}\n" for n, _ in cols)
            + f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n")
    with open(path, "wb") as fh:
        fh.write(head.encode())
        fh.write(a.tobytes())
        fh.write(fa.tobytes())


def _write_exr(path, img) -> None:
    from srf.files import write_exr

    write_exr(path, np.ascontiguousarray(img, np.float32))


class MitsubaStage:
    """Renders an srf Scene (or a Mitsuba XML scene file) with Mitsuba 3 under srf's cameras and
    lights, one render per light. ``spp`` samples per pixel (split into two halves for the noise
    estimate), ``max_depth`` the path length (2 = direct light only), ``variant`` as
    :func:`choose_variant`, ``seed`` the sampler's."""

    def __init__(self, scene, spp: int = DEFAULT_SPP, max_depth: int = DEFAULT_MAX_DEPTH,
                 variant: str = "auto", seed: int = 0, light_size_deg: float = 0.0):
        from srf.capture.scenes import Scene

        validate.positive_int(spp, "Mitsuba samples per pixel")
        if spp < 2:
            raise InputError(f"Mitsuba samples per pixel must be at least 2 (two halves), got {spp}")
        if not isinstance(max_depth, (int, np.integer)) or max_depth < 2:
            raise InputError(f"max_depth must be an integer >= 2 (2: direct light only), got {max_depth!r}")
        self.mi = import_mitsuba()
        self.variant = choose_variant(variant)
        self.mi.set_variant(self.variant)
        self.spp, self.max_depth, self.seed = int(spp), int(max_depth), int(seed)
        if not (isinstance(light_size_deg, (int, float, np.floating)) and np.isfinite(light_size_deg)
                and 0.0 <= light_size_deg <= MAX_LIGHT_SIZE_DEG):
            raise InputError(f"light size must be an angle in [0, {MAX_LIGHT_SIZE_DEG:g}] degrees, got {light_size_deg!r}")
        self.light_size_deg = float(light_size_deg)
        self._tmp = tempfile.TemporaryDirectory(prefix="srf-mitsuba-")
        self.xml: Path | None = None
        # set by the translation: a material brings its own Mitsuba BSDF / a medium; then the
        # ``volpath`` integrator renders (its shadow rays pass null and thin-dielectric surfaces)
        self.volumetric = self.media = False
        if isinstance(scene, Scene):
            self.scene = scene
            self._shapes = self._translate(scene, Path(self._tmp.name))
            from srf.capture.stage import LightStage

            self._ids = LightStage(scene, spp=1)  # pixel-centre depth, material and part (Embree)
        else:
            self.scene = None
            self.xml = Path(scene)
            self._ids = None
            self._shapes = self._xml_shapes()

    # -- scene translation --------------------------------------------------------------------
    def _translate(self, sc, tmp: Path) -> dict:
        table = MaterialTable.from_materials(sc.materials)
        shapes = {}
        maps = sc.maps
        for mid, m in enumerate(sc.materials):
            fsel = sc.face_material == mid
            if not fsel.any():
                continue
            fm = sc.faces[fsel]
            used = np.unique(fm)
            remap = np.full(len(sc.vertices), -1, np.int64)
            remap[used] = np.arange(len(used))
            v, n = sc.vertices[used], sc.vertex_normals[used]
            kind = int(table.kind[mid])
            uv = color = None
            if maps is not None and maps.uv is not None:
                uv = maps.uv[used]
            if kind == ANISO_METAL or (kind == PBR and uv is None and m.anisotropy > 0):
                t = sc.vertex_tangents[used]
                p = sc.rest_vertices[used]
                uv = np.stack([np.sum(p * t, 1), np.sum(p * np.cross(n, t), 1)], 1)
            if kind == PBR:
                if maps is not None and maps.color is not None:
                    color = maps.color[used]
            elif int(table.params[mid, 6]) != 0:  # a procedural texture: baked per vertex
                color = albedo_at(table, np.full(len(used), mid, np.int32), sc.rest_vertices[used])
            ply = tmp / f"m{mid}.ply"
            write_ply(ply, v, remap[fm], n, uv, color)
            shape = {"type": "ply", "filename": str(ply), "face_normals": False}
            if m.mitsuba is not None:  # the material's own Mitsuba BSDF (glass, liquids), its medium inside
                bsdf = {k: val for k, val in m.mitsuba.items() if k != "medium"}
                if "medium" in m.mitsuba:
                    shape["interior"] = dict(m.mitsuba["medium"])
                    self.media = True
                shape["bsdf"] = bsdf
                self.volumetric = True
            else:
                shape["bsdf"] = self._bsdf(m, kind, mid, color is not None, maps, tmp)
            shapes[f"m{mid}"] = shape
        return shapes

    def _bsdf(self, m, kind, mid, has_color, maps, tmp: Path) -> dict:
        rgb = {"type": "rgb", "value": [float(x) for x in m.albedo]}
        base = {"type": "mesh_attribute", "name": "vertex_color"} if has_color else rgb
        if kind == LAMBERT:
            return {"type": "diffuse", "reflectance": base}
        if kind == PLASTIC:
            return {"type": "roughplastic", "distribution": "ggx", "alpha": float(m.roughness), "int_ior": 1.5,
                    "diffuse_reflectance": base, "nonlinear": False}
        if kind == METAL:
            return {"type": "roughconductor", "distribution": "ggx", "alpha": float(m.roughness), "material": "none",
                    "specular_reflectance": {"type": "rgb", "value": [float(x) for x in m.f0]}}
        if kind == ANISO_METAL:
            return {"type": "roughconductor", "distribution": "ggx", "alpha_u": float(m.roughness_u),
                    "alpha_v": float(m.roughness_v), "material": "none",
                    "specular_reflectance": {"type": "rgb", "value": [float(x) for x in m.f0]}}
        # PBR: principled, with the maps
        from srf.capture.maps import _LINEAR_LUT, _SRGB_LUT
        from srf.capture.materials import pbr_alphas

        mm = maps.materials.get(mid) if maps is not None else None
        at, ab = pbr_alphas(m.roughness, m.anisotropy)
        aniso = float(np.clip((1.0 - ab / at) / 0.9, 0.0, 1.0)) if at > ab else 0.0
        d = {"type": "principled", "base_color": base, "metallic": float(m.metallic),
             "roughness": float(np.sqrt(np.sqrt(at * ab))), "anisotropic": aniso, "specular": 0.5}
        if mm is not None and mm.base_color is not None:
            p = tmp / f"m{mid}_base.exr"
            _write_exr(p, _SRGB_LUT[mm.base_color] * np.asarray(m.albedo)[None, None])
            d["base_color"] = {"type": "bitmap", "filename": str(p), "raw": True, "filter_type": "bilinear"}
        if mm is not None and mm.metal_rough is not None:
            mr = _LINEAR_LUT[mm.metal_rough]
            for ch, key, scale in ((2, "metallic", m.metallic), (1, "roughness", np.sqrt(m.roughness))):
                p = tmp / f"m{mid}_{key}.exr"
                _write_exr(p, np.repeat((mr[..., ch] * scale)[..., None], 3, axis=2))
                d[key] = {"type": "bitmap", "filename": str(p), "raw": True, "filter_type": "bilinear"}
        if mm is not None and mm.normal is not None:
            nm = 2.0 * _LINEAR_LUT[mm.normal] - 1.0
            nm[..., :2] *= mm.normal_scale
            nm /= np.maximum(np.linalg.norm(nm, axis=-1, keepdims=True), 1e-9)
            p = tmp / f"m{mid}_normal.exr"
            _write_exr(p, 0.5 * nm + 0.5)
            return {"type": "normalmap", "normalmap": {"type": "bitmap", "filename": str(p), "raw": True,
                                                       "filter_type": "bilinear"}, "bsdf": d}
        return d

    # -- rendering ----------------------------------------------------------------------------
    def _scene(self, point: bool, camera: Camera, where=None, rgb=None):
        """The scene with one light to be set per render, or (``where``, ``rgb`` given) with
        all those lights at once."""
        mi = self.mi
        sensor = sensor_dict(mi, camera, self.spp // 2, self.seed)

        def emitter(p, c):
            # many lights at once: sampled in proportion to their power
            w = {"sampling_weight": float(max(c))} if where is not None else {}
            if self.light_size_deg > 0.0:
                centre, radius, radiance = self._sphere_light(point, p, c)
                return {"type": "sphere", "center": centre, "radius": radius,
                        "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.0, 0.0, 0.0]}},
                        "emitter": {"type": "area", "radiance": {"type": "rgb", "value": radiance}, **w}}
            c = {"type": "rgb", "value": [float(x) for x in c]}
            if point:
                return {"type": "point", "position": [float(x) for x in p], "intensity": c, **w}
            return {"type": "directional", "direction": [-float(x) for x in p], "irradiance": c, **w}

        if where is None:
            lights = {"srf_light": emitter([0.0, 0.0, 10.0] if point else [0.0, 0.0, 1.0], [1.0, 1.0, 1.0])}
        else:
            lights = {f"srf_light_{j}": emitter(p, c) for j, (p, c) in enumerate(zip(where, rgb)) if max(c) > 0}
        integ = {"type": "volpath" if self.volumetric else "path", "max_depth": self.max_depth,
                 "hide_emitters": True}
        return mi.load_dict({"type": "scene", "integrator": integ, "sensor": sensor, **lights, **self._shapes})

    def _sphere_light(self, point: bool, p, c):
        """(centre, radius, radiance) of a finite light of ``light_size_deg`` (its angular
        diameter seen from the origin): a point light of intensity c at p becomes a sphere of
        radius |p| sin(size / 2) and radiance c / (pi r^2) (the same intensity toward every
        far point); a directional light of irradiance c a sphere at :data:`FAR_LIGHT` along
        its direction with radiance c / (pi sin^2(size / 2)), which gives irradiance c at
        normal incidence."""
        sa = float(np.sin(np.radians(self.light_size_deg) / 2.0))
        p = np.asarray(p, np.float64)
        if point:
            d = float(np.linalg.norm(p))
            radius = d * sa
            if radius <= 0.0:
                raise InputError("a finite point light needs a position away from the origin")
            centre, radiance = p, np.asarray(c, np.float64) / (np.pi * radius * radius)
        else:
            centre, radius = FAR_LIGHT * p, FAR_LIGHT * sa
            radiance = np.asarray(c, np.float64) / (np.pi * sa * sa)
        return [float(x) for x in centre], float(radius), [float(x) for x in radiance]

    def _xml_shapes(self) -> dict:
        """The shapes of the user's XML scene (its sensors, emitters and integrator dropped),
        loaded once; InputError when Mitsuba cannot load the file."""
        import xml.etree.ElementTree as ET

        mi = self.mi
        try:
            root = ET.parse(self.xml).getroot()
        except (OSError, ET.ParseError) as e:
            raise InputError(f"{self.xml}: cannot read the Mitsuba scene ({e})") from None
        for child in list(root):
            if child.tag in ("sensor", "emitter", "integrator"):
                root.remove(child)
        stripped = Path(self._tmp.name) / "scene_stripped.xml"
        ET.ElementTree(root).write(stripped)
        fr = mi.file_resolver() if hasattr(mi, "file_resolver") else mi.Thread.thread().file_resolver()
        fr.prepend(str(self.xml.parent.resolve()))
        try:
            user = mi.load_file(str(stripped))
        except Exception as e:  # Mitsuba raises RuntimeError with a long message
            raise InputError(f"{self.xml}: Mitsuba cannot load the scene ({' '.join(str(e).split())[:200]})") from None
        shapes = {f"user_{i}": s for i, s in enumerate(user.shapes())}
        if not shapes:
            raise InputError(f"{self.xml}: the Mitsuba scene has no shapes")
        return shapes

    def render(self, camera: Camera, lights, combine: bool = False) -> StageImage:
        """Per-light images (L, H, W, 3) per unit intensity (or their sum with ``combine``),
        the coverage mask, and for srf scenes Embree's pixel-centre depth / material / part."""
        t0 = time.perf_counter()
        mi = self.mi
        mi.set_variant(self.variant)
        if not isinstance(camera, Camera):
            raise InputError(f"expected a Camera, got {type(camera).__name__}")
        if isinstance(lights, PointLights):
            if tuple(lights.attenuation) != (0.0, 0.0, 1.0):
                raise InputError("the Mitsuba backend renders point lights with 1/d^2 falloff only")
            point, where = True, lights.positions
        elif isinstance(lights, DirectionalLights):
            point, where = False, lights.directions
        else:
            raise InputError(f"lights must be DirectionalLights or PointLights, got {type(lights).__name__}")
        H, W = camera.height, camera.width
        L = len(where)
        # independent halves per view: the seeds come from the camera (views differ) and the stage's seed
        key = zlib.crc32(camera.K.tobytes() + camera.R.tobytes() + camera.t.tobytes())
        seeds = [(key * 2 + h + 7919 * self.seed) % (1 << 31) for h in range(2)]
        if combine:  # all lights in one scene: one render (Mitsuba samples among the emitters)
            live = np.any(lights.rgb > 0, axis=1)
            a = np.zeros((1, H, W, 4), np.float32)
            b = np.zeros((1, H, W, 4), np.float32)
            if live.any():
                scene = self._scene(point, camera, where[live], lights.rgb[live])
                a[0] = np.asarray(mi.render(scene, seed=seeds[0]), np.float32)
                b[0] = np.asarray(mi.render(scene, seed=seeds[1]), np.float32)
            L = 1
        else:
            scene = self._scene(point, camera)
            params = mi.traverse(scene)
            a = np.zeros((L, H, W, 4), np.float32)
            b = np.zeros((L, H, W, 4), np.float32)
        for j in range(L if not combine else 0):
            rgb = [float(x) for x in lights.rgb[j]]
            if max(rgb) <= 0:
                continue
            if self.light_size_deg > 0.0:
                centre, radius, radiance = self._sphere_light(point, where[j], rgb)
                params["srf_light.to_world"] = mi.ScalarTransform4f().translate(centre).scale([radius] * 3)
                params["srf_light.emitter.radiance.value"] = mi.Color3f(*radiance)
            elif point:
                params["srf_light.position"] = mi.ScalarPoint3f(*[float(x) for x in where[j]])
                params["srf_light.intensity.value"] = mi.Color3f(*rgb)
            else:
                d = -np.asarray(where[j], np.float64)
                up = [0.0, 0.0, 1.0] if abs(d[2]) < 0.9 else [1.0, 0.0, 0.0]
                params["srf_light.to_world"] = mi.ScalarTransform4f().look_at(origin=[0.0, 0.0, 0.0],
                                                                               target=d.tolist(), up=up)
                params["srf_light.irradiance.value"] = mi.Color3f(*rgb)
            params.update()
            a[j] = np.asarray(mi.render(scene, seed=seeds[0]), np.float32)
            b[j] = np.asarray(mi.render(scene, seed=seeds[1]), np.float32)
        img = 0.5 * (a[..., :3] + b[..., :3])
        mask = np.clip(0.5 * (a[..., 3] + b[..., 3]), 0.0, 1.0).max(axis=0) if L else np.zeros((H, W), np.float32)
        obj = mask > 0
        # the variance of the mean of two independent halves, over the object's pixels
        noise_mse = float(np.mean((a[:, obj, :3] - b[:, obj, :3]) ** 2) / 4.0) if obj.any() and L else 0.0
        # per pixel: the variance of each mean value, summed over lights and channels (the codec's floor)
        noise_map = (np.sum((a[..., :3] - b[..., :3]) ** 2, axis=(0, 3)) / 4.0).astype(np.float32)
        if self._ids is not None:
            ids = self._ids.render(camera, DirectionalLights(np.array([[0.0, 0.0, 1.0]]), np.zeros((1, 3))))
            depth, material, part = ids.depth, ids.material, ids.part
        else:
            depth = np.full((H, W), np.inf, np.float32)
            material = np.where(mask > 0.5, 0, -1).astype(np.int32)
            part = material.copy()
        out = img[0] if combine else img
        stats = {"samples": int(H * W * self.spp * L), "spp": self.spp, "noise_mse": noise_mse,
                 "seconds": time.perf_counter() - t0, "variant": self.variant,
                 "light_size_deg": self.light_size_deg, "noise_map": noise_map}
        return StageImage(images=np.maximum(out, 0.0).astype(np.float32), mask=mask.astype(np.float32),
                          depth=depth, material=material, part=part, stats=stats)
