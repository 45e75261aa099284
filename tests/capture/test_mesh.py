"""User meshes (srf acquire --mesh): loading, conventions, the PBR BRDF, maps, bad input."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from srf.capture import materials as M
from srf.capture.maps import sample, shade_inputs, srgb_to_linear
from srf.capture.mesh import FIT_RADIUS, load_mesh
from srf.capture.scenes import carried_normals
from srf.capture.stage import DirectionalLights, LightStage
from srf.cli import app
from srf.errors import InputError
from srf.rig import Camera

ROOT = Path(__file__).resolve().parents[2]
_spec = importlib.util.spec_from_file_location("make_model", ROOT / "examples" / "make_model.py")
make_model = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(make_model)
write_glb = make_model.write_glb


# --------------------------------------------------------------------------------------------
# helpers


def _quad(n=(0.0, 0.0, 1.0)):
    """A unit square in glTF's x-y plane facing +z, UV origin at its top-left corner (x=-1, y=1)."""
    pos = np.array([[-1, 1, 0], [1, 1, 0], [1, -1, 0], [-1, -1, 0]], float)
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    faces = np.array([[0, 3, 2], [0, 2, 1]])
    return {"positions": pos, "faces": faces, "uv": uv, "normals": np.tile(n, (4, 1)), "material": 0}


def _front_camera(size=64):
    """Looks at the quad (stage frame: it faces -Y) from -Y, +Z up: image right = +X, up = +Z."""
    f = 700.0 * size / 384
    K = np.array([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1]])
    R = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # rows: right, down, forward
    eye = np.array([0.0, -3.2, 0.0])
    return Camera(K=K, R=R, t=-R @ eye, width=size, height=size)


def _lambertish(extra=None):
    m = {"name": "m", "pbrMetallicRoughness": {"metallicFactor": 0.0, "roughnessFactor": 1.0}}
    m.update(extra or {})
    return m


def _render(path, light_dir, size=64, spp=1):
    sc = load_mesh(path).scene
    return LightStage(sc, spp=spp).render(_front_camera(size), DirectionalLights(np.array([light_dir], float)),
                                          combine=True).images


# --------------------------------------------------------------------------------------------
# the PBR BRDF kind


def _random_samples(rng, N):
    def unit(a):
        return a / np.linalg.norm(a, axis=1, keepdims=True)

    n = unit(rng.normal(size=(N, 3)) + [0, 0, 2])
    wi = unit(rng.normal(size=(N, 3)) + 1.5 * n)
    wo = unit(rng.normal(size=(N, 3)) + 1.5 * n)
    tg = unit(rng.normal(size=(N, 3)))
    alb = rng.uniform(0.05, 0.95, size=(N, 3))
    return n, tg, wi, wo, alb


def test_pbr_kernel_matches_twin_and_limits():
    rng = np.random.default_rng(3)
    N = 4000
    n, tg, wi, wo, alb = _random_samples(rng, N)
    table = M.MaterialTable.from_materials([
        M.Material("p", "plastic", M.PBR, albedo=(0.5, 0.5, 0.5)),
        M.Material("pl", "plastic", M.PLASTIC, albedo=(0.5, 0.5, 0.5), roughness=0.3),
        M.Material("me", "specular", M.METAL, albedo=(0.5, 0.5, 0.5), roughness=0.3, f0=(0.5, 0.5, 0.5)),
    ])
    metal = rng.uniform(0, 1, N)
    at = rng.uniform(0.02, 1.0, N)
    ab = np.where(rng.uniform(size=N) < 0.5, at, rng.uniform(0.02, 1.0, N))
    pbr = np.stack([metal, at, ab], 1)
    mid = np.zeros(N, np.int32)
    k = M.brdf_cos(table, mid, alb, n, tg, wi, wo, pbr)
    r = M.brdf_cos_ref(table, mid, alb, n, tg, wi, wo, pbr)
    np.testing.assert_allclose(k, r, rtol=2e-4, atol=1e-6)
    # reciprocity
    np.testing.assert_allclose(M.brdf(table, mid, alb, n, tg, wi, wo, pbr), M.brdf(table, mid, alb, n, tg, wo, wi, pbr),
                               rtol=1e-4, atol=1e-6)
    # metallic 0 is the glossy plastic (F0 0.04), metallic 1 the metal of the base colour
    alb5 = np.full((N, 3), 0.5)
    iso = np.stack([np.zeros(N), np.full(N, 0.3), np.full(N, 0.3)], 1)
    np.testing.assert_allclose(M.brdf_cos(table, mid, alb5, n, tg, wi, wo, iso),
                               M.brdf_cos(table, np.ones(N, np.int32), alb5, n, tg, wi, wo), rtol=1e-4, atol=1e-7)
    iso[:, 0] = 1.0
    np.testing.assert_allclose(M.brdf_cos(table, mid, alb5, n, tg, wi, wo, iso),
                               M.brdf_cos(table, np.full(N, 2, np.int32), alb5, n, tg, wi, wo), rtol=1e-4, atol=1e-7)
    # without per-sample values the material's factors apply
    np.testing.assert_allclose(M.brdf_cos(table, mid, alb, n, tg, wi, wo),
                               M.brdf_cos(table, mid, alb, n, tg, wi, wo, np.tile(table.pbr[0], (N, 1))))


def test_pbr_alphas_follow_khr_anisotropy():
    at, ab = M.pbr_alphas(0.25, 0.0)
    assert at == pytest.approx(0.25) and ab == pytest.approx(0.25)
    at, ab = M.pbr_alphas(0.25, 1.0)
    assert at == pytest.approx(1.0) and ab == pytest.approx(0.25)
    at, _ = M.pbr_alphas(0.25, 0.5)
    assert at == pytest.approx(0.25 + 0.75 * 0.25)


# --------------------------------------------------------------------------------------------
# texture maps and frames


def test_sample_is_bilinear_repeating_and_decodes_srgb():
    img = np.zeros((2, 2, 3), np.uint8)
    img[0, 0] = 255  # top-left texel
    v = sample(img, np.array([[0.25, 0.25], [0.5, 0.5], [1.25, 1.25], [0.75, 0.25]]), srgb=False)
    np.testing.assert_allclose(v[:, 0], [1.0, 0.25, 1.0, 0.0], atol=1e-12)
    g = np.full((1, 1, 3), 128, np.uint8)
    assert sample(g, np.array([[0.3, 0.7]]), srgb=True)[0, 0] == pytest.approx(srgb_to_linear(128 / 255))


def test_texture_orientation_follows_gltf(tmp_path):
    """glTF's UV origin is the image's top-left: the texture's top-left quadrant shows at the
    quad's top-left seen from the front (glTF +Y up becomes the stage's +Z)."""
    tex = np.zeros((8, 8, 3), np.uint8)  # 4x4-texel quadrants: bilinear wrapping blends only their rims
    tex[:4, :4] = (255, 0, 0)
    tex[:4, 4:] = (0, 255, 0)
    tex[4:, :4] = (0, 0, 255)
    tex[4:, 4:] = (255, 255, 255)
    p = tmp_path / "quad.glb"
    write_glb(p, [_quad()], images=[tex],
              materials=[_lambertish({"pbrMetallicRoughness": {"baseColorTexture": {"index": 0}, "metallicFactor": 0.0,
                                                               "roughnessFactor": 1.0}})])
    img = _render(p, (0, -1, 0))
    rows, cols = np.nonzero(img.sum(-1) > 0)  # the quad's extent in the image
    r0, c0, h = rows.min(), cols.min(), rows.max() + 1 - rows.min()
    q = lambda i, j: img[r0 + i * h // 2 + h // 8: r0 + (i + 1) * h // 2 - h // 8,  # noqa: E731
                         c0 + j * h // 2 + h // 8: c0 + (j + 1) * h // 2 - h // 8]

    def colour(a):  # the mean colour, its largest channel 1 (the white coat adds ~0.3 to every channel)
        c = a.reshape(-1, 3).mean(axis=0)
        return c / c.max()

    for (i, j), ch in (((0, 0), 0), ((0, 1), 1), ((1, 0), 2)):  # top-left red, top-right green, bottom-left blue
        c = colour(q(i, j))
        assert c[ch] == 1.0 and np.delete(c, ch).max() < 0.5, (i, j, c)
    assert colour(q(1, 1)).min() > 0.9


def test_normal_map_tilts_toward_tangent_and_image_up(tmp_path):
    """A normal map's +x leans toward +u (the quad's right), +y toward the image's top."""
    def tilted(x, y):
        n = np.array([x, y, 1.0])
        n /= np.linalg.norm(n)
        return np.full((4, 4, 3), np.round((0.5 * n + 0.5) * 255), np.uint8)

    s = 1 / math.sqrt(2)
    for (x, y), lit, dark in (((0.6, 0.0), (s, -s, 0), (-s, -s, 0)), ((0.0, 0.6), (0, -s, s), (0, -s, -s))):
        p = tmp_path / f"n{x}{y}.glb"
        write_glb(p, [_quad()], images=[tilted(x, y)], materials=[_lambertish({"normalTexture": {"index": 0}})])
        a, b = _render(p, lit).mean(), _render(p, dark).mean()
        assert a > 1.5 * b, (x, y, a, b)
    # without the map both sides light alike
    p = tmp_path / "flat.glb"
    write_glb(p, [_quad()], materials=[_lambertish()])
    assert _render(p, (s, -s, 0)).mean() == pytest.approx(_render(p, (-s, -s, 0)).mean(), rel=1e-3)


def test_anisotropy_direction_and_rotation(tmp_path):
    scenes = {}
    for rot in (0.0, math.pi / 2):
        p = tmp_path / f"a{rot}.glb"
        mat = {"name": "brushed", "pbrMetallicRoughness": {"metallicFactor": 1.0, "roughnessFactor": 0.3},
               "extensions": {"KHR_materials_anisotropy": {"anisotropyStrength": 0.8, "anisotropyRotation": rot}}}
        write_glb(p, [_quad()], materials=[mat], extensions_used=["KHR_materials_anisotropy"])
        lm = load_mesh(p)
        assert lm.warnings == [] and lm.info["materials"][0]["class"] == "anisotropic"
        scenes[rot] = lm.scene
    for rot, axis in ((0.0, [1, 0, 0]), (math.pi / 2, [0, 0, 1])):  # +u = stage +X; glTF bitangent = image up = +Z
        sc = scenes[rot]
        table = M.MaterialTable.from_materials(sc.materials)
        n = np.tile([0.0, -1.0, 0.0], (3, 1))
        _, pbr, _, tg = shade_inputs(sc.maps, table, np.zeros(3, np.int32), np.zeros(3, int),
                                      np.full((3, 3), 1 / 3), sc.faces, n, sc.vertex_tangents[sc.faces[0]], np.ones((3, 3), np.float32))
        np.testing.assert_allclose(np.abs(tg @ np.array(axis, float)), 1.0, atol=1e-6)
        np.testing.assert_allclose(pbr[:, 1], 0.09 + 0.91 * 0.64, rtol=1e-5)
        np.testing.assert_allclose(pbr[:, 2], 0.09, rtol=1e-5)


def test_vertex_colours_gltf_linear_ply_srgb(tmp_path):
    q = _quad()
    q["color"] = np.tile([0.2, 0.4, 0.6], (4, 1))
    p = tmp_path / "c.glb"
    write_glb(p, [q], materials=[_lambertish()])
    sc = load_mesh(p).scene
    np.testing.assert_allclose(sc.maps.color, np.tile([0.2, 0.4, 0.6], (4, 1)), atol=1e-6)
    ply = tmp_path / "c.ply"
    ply.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
                   "property uchar red\nproperty uchar green\nproperty uchar blue\nelement face 1\n"
                   "property list uchar int vertex_indices\nend_header\n"
                   "0 0 0 128 64 255\n1 0 0 128 64 255\n0 1 0 128 64 255\n3 0 1 2\n")
    sc = load_mesh(ply).scene
    np.testing.assert_allclose(sc.maps.color[0], srgb_to_linear(np.array([128, 64, 255]) / 255), atol=1e-6)


def test_placement_auto_and_given_scale_and_up(tmp_path):
    import trimesh

    box = trimesh.creation.box(extents=(2.0, 4.0, 1.0))
    box.apply_translation((10.0, 20.0, 5.0))
    p = tmp_path / "box.obj"
    box.export(p)
    lm = load_mesh(p)  # +Y up: the 4-unit side becomes the stage's Z
    v = lm.scene.vertices
    assert np.linalg.norm(v, axis=1).max() == pytest.approx(FIT_RADIUS)
    np.testing.assert_allclose(0.5 * (v.min(0) + v.max(0)), 0.0, atol=1e-12)
    ext = v.max(0) - v.min(0)
    assert ext[2] == pytest.approx(4.0 * lm.info["scale"]) and lm.info["up"] == "y"
    lz = load_mesh(p, up="z", scale=0.3)
    ext = lz.scene.vertices.max(0) - lz.scene.vertices.min(0)
    np.testing.assert_allclose(ext, [0.6, 1.2, 0.3], atol=1e-9)
    assert lz.info["scale"] == 0.3 and lz.info["center"] == pytest.approx([10.0, 20.0, 5.0])
    with pytest.raises(InputError, match="beyond the stage's sphere"):
        load_mesh(p, scale=1.0)


def test_normals_are_kept_and_carried_by_warps(tmp_path):
    """Split vertices at a UV seam keep the file's (smooth) normals; a rigid warp rotates them."""
    from srf import warps as W

    p = tmp_path / "vase.glb"
    make_model.make_vase(p)
    sc = load_mesh(p).scene
    assert sc.normals_carried
    # the seam: vertices at one position share one normal
    key = np.round(sc.vertices / 1e-9).astype(np.int64)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    seam = np.flatnonzero(cnt[inv] == 2)
    assert len(seam) > 100
    first = {}
    for i in seam:
        first.setdefault(inv[i], i)
    dev = max(np.linalg.norm(sc.vertex_normals[i] - sc.vertex_normals[first[inv[i]]]) for i in seam)
    assert dev < 1e-5
    warp = W.parse_warp("twist:axis=z,rate=0")  # identity
    d = sc.deformed(warp, 0.0)
    np.testing.assert_allclose(d.vertex_normals, sc.vertex_normals, atol=1e-9)
    a = math.radians(30)
    J = np.tile(np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]]), (5, 1, 1))
    n = sc.vertex_normals[:5]
    np.testing.assert_allclose(carried_normals(J, n), n @ J[0].T, atol=1e-12)
    # a stretch: the carried normal stays perpendicular to the stretched tangent plane
    S = np.tile(np.diag([2.0, 1.0, 0.5]), (5, 1, 1))
    t = sc.vertex_tangents[:5]
    cn = carried_normals(S, n)
    np.testing.assert_allclose(np.einsum("ij,ij->i", cn, t @ S[0].T), 0.0, atol=1e-12)


def test_obj_with_texture_and_a_missing_one(tmp_path):
    import trimesh
    from PIL import Image
    from trimesh.visual.material import SimpleMaterial

    m = trimesh.creation.icosphere(subdivisions=2)
    uv = np.c_[(np.arctan2(m.vertices[:, 1], m.vertices[:, 0]) / (2 * np.pi)) % 1, 0.5 + m.vertices[:, 2] / 2]
    img = Image.fromarray(np.full((4, 4, 3), (200, 30, 30), np.uint8))
    m.visual = trimesh.visual.TextureVisuals(uv=uv, material=SimpleMaterial(name="red", image=img, diffuse=[255, 255, 255, 255]))
    d = tmp_path / "obj"
    d.mkdir()
    m.export(d / "ball.obj")
    lm = load_mesh(d / "ball.obj")
    assert lm.warnings == [] and list(lm.scene.maps.materials) == [0]
    for f in d.glob("*.png"):
        f.unlink()
    lm = load_mesh(d / "ball.obj")
    assert any("missing" in w and ".png" in w for w in lm.warnings)
    assert lm.scene.maps.materials == {}


# --------------------------------------------------------------------------------------------
# bad input


def test_bad_meshes_are_one_line_errors(tmp_path):
    cases = {}
    (tmp_path / "nan.obj").write_text("v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n")
    cases["nan.obj"] = "not finite"
    (tmp_path / "empty.obj").write_text("v 0 0 0\nv 1 0 0\n")
    cases["empty.obj"] = "no triangles"
    (tmp_path / "junk.glb").write_bytes(b"glTF\x02\x00\x00\x00garbage")
    cases["junk.glb"] = "glTF|cannot read"
    (tmp_path / "model.fbx").write_text("x")
    cases["model.fbx"] = "unsupported mesh format"
    cases["absent.glb"] = "no such mesh file"
    for name, msg in cases.items():
        with pytest.raises(InputError, match=msg) as e:
            load_mesh(tmp_path / name)
        assert "\n" not in str(e.value)
    with pytest.raises(InputError, match="--up"):
        load_mesh(tmp_path / "nan.obj", up="x")
    with pytest.raises(InputError, match="--scale"):
        load_mesh(tmp_path / "nan.obj", scale="-2")


def test_unsupported_extensions_and_features_warn(tmp_path):
    p = tmp_path / "t.glb"
    mat = _lambertish({"emissiveFactor": [1.0, 0.5, 0.0], "alphaMode": "BLEND",
                       "extensions": {"KHR_materials_transmission": {"transmissionFactor": 1.0}}})
    write_glb(p, [_quad()], materials=[mat], extensions_used=["KHR_materials_transmission"])
    w = load_mesh(p).warnings
    assert any("KHR_materials_transmission" in x for x in w)
    assert any("emission" in x for x in w) and any("opaque" in x for x in w)


def test_cli_mesh_errors_exit_2_and_write_nothing(tmp_path):
    (tmp_path / "nan.obj").write_text("v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n")
    runner = CliRunner()
    for args in (["--mesh", str(tmp_path / "nan.obj")], ["--mesh", str(tmp_path / "none.glb")],
                 ["--mesh", str(tmp_path / "nan.obj"), "--scene", "bunny"], ["--up", "z"],
                 ["--mesh", str(tmp_path / "nan.obj"), "--scale", "big"]):
        r = runner.invoke(app, ["acquire", "--preset", "tiny", "-o", str(tmp_path / "s.srf"), *args])
        assert r.exit_code == 2, (args, r.output)
        assert "Traceback" not in r.output and r.output.strip().count("\n") == 0, r.output
        assert not (tmp_path / "s.srf").exists() and not (tmp_path / "s.srf.partial").exists()


# --------------------------------------------------------------------------------------------
# into a store: acquire, build, truth, eval


@pytest.fixture(scope="module")
def vase_store(tmp_path_factory):
    from srf.acquire import acquire
    from srf.build import build

    d = tmp_path_factory.mktemp("vase")
    glb = d / "vase.glb"
    make_model.make_vase(glb)
    path = d / "vase.srf"
    acquire(path, preset="tiny", mesh=glb)
    build(path)
    return path, glb


def test_store_records_the_placed_model(vase_store):
    from srf.capture.scenes import stage_scene
    from srf.store import SrfStore

    path, glb = vase_store
    s = SrfStore.open(path, require=("codes", "impostor"))
    sc = s.attrs["scene"]
    assert sc["builtin"] is False and sc["mesh"]["format"] == "gltf" and sc["mesh"]["source"] == str(glb.resolve())
    assert s.attrs["provenance"] == "virtual light stage"
    name, rec = stage_scene(s)
    ref = load_mesh(glb).scene
    assert name == "vase" and rec.normals_carried
    for a in ("vertices", "faces", "face_material", "vertex_normals", "vertex_tangents"):
        np.testing.assert_array_equal(getattr(rec, a), getattr(ref, a))
    np.testing.assert_array_equal(rec.maps.uv, ref.maps.uv)
    assert rec.materials == ref.materials
    for mid, mm in ref.maps.materials.items():
        for kind, img in mm.items():
            np.testing.assert_array_equal(getattr(rec.maps.materials[mid], kind), img)
    # the hull is scored against the model, as for builtin scenes
    imp = s.stage("impostor")
    assert 0 < imp["hull_error_mean"] < 0.05 and imp["vis_agreement"] > 0.8
    # the stage renders the recorded model like the loaded one
    cam = s.rig.camera(3)
    lights = DirectionalLights(s.rig.light_dir[3])
    a = LightStage(rec, spp=1).render(cam, lights).images
    b = LightStage(ref, spp=1).render(cam, lights).images
    np.testing.assert_array_equal(a, b)


def test_static_eval_runs_on_a_user_mesh(vase_store):
    from srf.eval.static import run_static_suite

    recs = run_static_suite(vase_store[0], cases=["captured", "novel_view"])
    got = {r["case"]: r for r in recs}
    assert got["captured"]["psnr_db"] > 21 and got["novel_view"]["psnr_db"] > 17  # tiny preset; the doll: 18.5, 17.6


def test_deform_truth_of_a_user_mesh(vase_store):
    """The deform suite's truth is the recorded model, warped, with its normals carried."""
    from srf.eval.deform import run_deform_suite

    recs = run_deform_suite([vase_store[0]], warps=["rigid"], methods=("rotation", "none"))
    T = {(r["material"], r["lookup"]): r for r in recs if r["warp"] == "rigid"}
    assert {"all", "anisotropic"} <= {c for c, _ in T}
    assert all(math.isfinite(r["psnr_db"]) and r["psnr_db"] > 14 for r in T.values())
    # rigid motion commutes with rendering, as on the builtin scenes (truth rendered from the store's model)
    assert abs(T["all", "rotation"]["psnr_db"] - T["all", "undeformed"]["psnr_db"]) < 0.5


def test_cli_acquire_mesh_warns_and_info_reports_it(tmp_path):
    p = tmp_path / "t.glb"
    write_glb(p, [_quad()], materials=[_lambertish({"extensions": {"KHR_materials_sheen": {}}})],
              extensions_used=["KHR_materials_sheen"])
    runner = CliRunner()
    r = runner.invoke(app, ["acquire", "--mesh", str(p), "--preset", "tiny", "-o", str(tmp_path / "t.srf")])
    assert r.exit_code == 0, r.output
    assert "warning:" in r.output and "KHR_materials_sheen" in r.output
    r = runner.invoke(app, ["info", str(tmp_path / "t.srf"), "--json", "--no-verify"])
    assert r.exit_code == 0, r.output
    info = json.loads(r.output)
    assert info["scene"] == "t" and info["mesh"]["format"] == "gltf" and info["mesh"]["up"] == "y"


def test_mesh_acquisition_resumes_and_refuses_another_model(tmp_path):
    from srf.acquire import acquire
    from srf.errors import StoreError

    a, b = tmp_path / "a.glb", tmp_path / "b.glb"
    write_glb(a, [_quad()], materials=[_lambertish()])
    q = _quad()
    q["positions"] = q["positions"] * [1.0, 0.5, 1.0]
    write_glb(b, [q], materials=[_lambertish()])
    out = tmp_path / "q.srf"
    r = acquire(out, preset="tiny", mesh=a, max_views=3)
    assert r.views_rendered == 3 and not out.exists()
    with pytest.raises(StoreError, match="other settings"):
        acquire(out, preset="tiny", mesh=b)
    r = acquire(out, preset="tiny", mesh=a)
    assert r.resumed and r.views_rendered == 21 and out.exists()
