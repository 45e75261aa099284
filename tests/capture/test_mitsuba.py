"""The Mitsuba 3 capture backend: conventions against the light stage, acquisition, truth, bad input.

Skipped where Mitsuba 3 is not installed, unless SRF_REQUIRE_MITSUBA=1 (CI sets it; make installs
the `mitsuba` extra)."""

from __future__ import annotations

import importlib.util
import math
import os
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

if importlib.util.find_spec("mitsuba") is None:
    if os.environ.get("SRF_REQUIRE_MITSUBA"):
        raise RuntimeError("SRF_REQUIRE_MITSUBA=1 but Mitsuba 3 is not installed (pip install 'srf[mitsuba]')")
    pytest.skip("Mitsuba 3 is not installed", allow_module_level=True)

import trimesh  # noqa: E402

from srf.capture.materials import LAMBERT, Material  # noqa: E402
from srf.capture.mesh import load_mesh  # noqa: E402
from srf.capture.mitsuba import MitsubaStage, choose_variant, llvm19_found  # noqa: E402
from srf.capture.scenes import scene_from_meshes  # noqa: E402
from srf.capture.stage import DirectionalLights, LightStage, PointLights  # noqa: E402
from srf.cli import app  # noqa: E402
from srf.errors import InputError  # noqa: E402
from srf.rig import get_preset  # noqa: E402

from tests.capture.test_mesh import _front_camera, _lambertish, _quad, write_glb  # noqa: E402


def _flat(m):
    return trimesh.Trimesh(m.vertices[m.faces].reshape(-1, 3), np.arange(len(m.faces) * 3).reshape(-1, 3), process=False)


@pytest.fixture(scope="module")
def lambert_scene():
    """Flat-shaded diffuse geometry (one normal per face in both backends) with a cast shadow."""
    sph = _flat(trimesh.creation.icosphere(subdivisions=3, radius=0.6))
    box = _flat(trimesh.creation.box(extents=(0.3, 0.3, 0.3)))
    box.apply_translation((0.5, 0.3, 0.4))
    return scene_from_meshes("conv", [("s", sph, Material("w", "plastic", LAMBERT, albedo=(0.8, 0.5, 0.3))),
                                      ("b", box, Material("g", "plastic", LAMBERT, albedo=(0.2, 0.7, 0.3)))])


def test_convention_direct_light_matches_the_stage(lambert_scene):
    """Cameras, pixel centres, light directions and positions, radiance units and the
    per-unit-intensity normalization: direct light only (max_depth 2), the two backends agree per
    image within 0.1 dB of radiance and at >= 38 dB PSNR (Monte Carlo noise at 128 spp included)."""
    rig = get_preset("tiny").rig()
    ms = MitsubaStage(lambert_scene, spp=128, max_depth=2)
    ls = LightStage(lambert_scene, spp=4)
    for v in (0, 5):
        cam = rig.camera(v)
        for lights in (DirectionalLights(rig.light_dir[v][1:4]),
                       PointLights(np.array([[1.5, -1.0, 1.2], [0.0, 2.0, 0.5]]), np.array([[4.0, 4, 4], [2, 3, 1]]))):
            a = ls.render(cam, lights)
            b = ms.render(cam, lights)
            assert np.abs(a.mask - b.mask).mean() < 0.005
            np.testing.assert_array_equal(b.material, a.material)
            for j in range(len(a.images)):
                ratio_db = 10 * math.log10(b.images[j].sum() / a.images[j].sum())
                mse = np.mean((a.images[j] - b.images[j]) ** 2)
                psnr = 10 * math.log10(np.percentile(a.images[j], 99.5) ** 2 / mse)
                assert abs(ratio_db) < 0.1 and psnr > 38, (v, type(lights).__name__, j, ratio_db, psnr)
            # the halves' noise estimate accounts for most of the difference over the object
            obj = b.mask > 0
            err = float(np.mean((a.images[:, obj] - b.images[:, obj]) ** 2))
            assert 0.2 * err < b.stats["noise_mse"] < 1.5 * err, (b.stats["noise_mse"], err)


def test_textures_and_normal_maps_follow_the_stage(tmp_path):
    """A user mesh's base colour texture shows the same way up, and a normal map leans the same
    way, in both backends."""
    tex = np.zeros((8, 8, 3), np.uint8)
    tex[:4, :4], tex[:4, 4:], tex[4:, :4], tex[4:, 4:] = (255, 0, 0), (0, 255, 0), (0, 0, 255), (255, 255, 255)
    p = tmp_path / "q.glb"
    write_glb(p, [_quad()], images=[tex], materials=[_lambertish(
        {"pbrMetallicRoughness": {"baseColorTexture": {"index": 0}, "metallicFactor": 0.0, "roughnessFactor": 1.0}})])
    sc = load_mesh(p).scene
    cam = _front_camera(48)
    lights = DirectionalLights(np.array([[0.0, -1.0, 0.0]]))
    a = LightStage(sc, spp=2).render(cam, lights).images[0]
    b = MitsubaStage(sc, spp=32, max_depth=2).render(cam, lights).images[0]
    for img in (a, b):
        rows, cols = np.nonzero(img.sum(-1) > 0)
        r0, c0, h = rows.min(), cols.min(), rows.max() + 1 - rows.min()
        tl = img[r0 + h // 8: r0 + 3 * h // 8, c0 + h // 8: c0 + 3 * h // 8].reshape(-1, 3).mean(0)
        br = img[r0 + 5 * h // 8: r0 + 7 * h // 8, c0 + h // 8: c0 + 3 * h // 8].reshape(-1, 3).mean(0)
        assert tl.argmax() == 0 and br.argmax() == 2  # red top-left, blue bottom-left
    n = np.array([0.6, 0.0, 1.0]) / np.linalg.norm([0.6, 0.0, 1.0])
    write_glb(p, [_quad()], images=[np.full((4, 4, 3), np.round((0.5 * n + 0.5) * 255), np.uint8)],
              materials=[_lambertish({"normalTexture": {"index": 0}})])
    sc = load_mesh(p).scene
    s = 1 / math.sqrt(2)
    two = DirectionalLights(np.array([[s, -s, 0.0], [-s, -s, 0.0]]))
    for st in (LightStage(sc, spp=2), MitsubaStage(sc, spp=32, max_depth=2)):
        im = st.render(cam, two).images
        assert im[0].mean() > 1.5 * im[1].mean()


def test_variants():
    assert choose_variant("scalar_rgb") == "scalar_rgb"
    assert choose_variant("auto") in ("scalar_rgb", "llvm_ad_rgb")
    with pytest.raises(InputError, match="unknown Mitsuba variant"):
        choose_variant("cuda")
    if not llvm19_found():
        assert choose_variant("auto") == "scalar_rgb"
        with pytest.raises(InputError, match="LLVM 19"):
            choose_variant("llvm_ad_rgb")


@pytest.fixture(scope="module")
def mitsuba_store(tmp_path_factory):
    from srf.acquire import acquire
    from srf.build import build

    path = tmp_path_factory.mktemp("mi") / "bunny.srf"
    res = acquire(path, scene="bunny", preset="tiny", backend="mitsuba", mitsuba_spp=16, max_depth=3)
    build(path)
    return path, res


def test_acquisition_records_the_backend_and_its_noise(mitsuba_store):
    from srf.store import SrfStore

    path, res = mitsuba_store
    s = SrfStore.open(path, require=("codes", "impostor"))
    assert s.settings["backend"] == "mitsuba"
    assert s.settings["mitsuba"] == {"spp": 16, "max_depth": 3, "variant": choose_variant("auto")}
    noise = s.stage("acquire")["noise_psnr_db"]
    assert len(noise) == s.n_views and all(20 < x < 80 for x in noise.values())
    # the codec stops at the noise floor: no view's codes aim above its noise PSNR
    psnr = s.read("codes/psnr_db")
    for v, x in noise.items():
        assert psnr[int(v)] >= min(40.5, x) - 0.5
    assert s.stage("impostor")["hull_error_mean"] < 0.05  # the bunny's truth, as for stage captures
    from srf.build import store_info

    info = store_info(s)
    assert info["backend"] == "mitsuba" and info["mitsuba"]["spp"] == 16
    assert min(noise.values()) == pytest.approx(info["noise_psnr_db_min"])


def test_truth_comes_from_the_capturing_backend(mitsuba_store):
    from srf.capture.mitsuba import MitsubaStage as MS
    from srf.capture.stage import stage_for
    from srf.eval.static import run_static_suite
    from srf.store import SrfStore

    path, _ = mitsuba_store
    s = SrfStore.open(path, require=("codes",))
    assert isinstance(stage_for(load_bunny(), s.settings), MS)
    recs = {r["case"]: r for r in run_static_suite(path, cases=["captured"])}
    assert recs["captured"]["psnr_db"] > 20


def load_bunny():
    from srf.capture.scenes import builtin_scene

    return builtin_scene("bunny")


def test_mitsuba_scene_file_is_captured_as_is(tmp_path):
    from srf.acquire import acquire
    from srf.store import SrfStore

    xml = tmp_path / "s.xml"
    xml.write_text("""<scene version="3.0.0">
  <integrator type="path"/>
  <sensor type="perspective"><film type="hdrfilm"><integer name="width" value="8"/><integer name="height" value="8"/></film></sensor>
  <emitter type="constant"/>
  <shape type="sphere"><float name="radius" value="0.5"/>
    <bsdf type="diffuse"><rgb name="reflectance" value="0.6, 0.4, 0.2"/></bsdf></shape>
</scene>""")
    out = tmp_path / "x.srf"
    acquire(out, preset="tiny", backend="mitsuba", mitsuba_scene=xml, mitsuba_spp=8, max_depth=2, max_views=2)
    s = SrfStore.open(out.with_name("x.srf.partial"), require=())
    m = s.mask(0)
    assert 0.1 < (m > 0.5).mean() < 0.6  # the sphere, not the constant emitter the file had
    assert s.attrs["scene"]["mitsuba_scene"]["source"] == str(xml.resolve())
    bad = tmp_path / "bad.xml"
    bad.write_text("<scene version='3.0.0'><shape type='nope'/></scene>")
    with pytest.raises(InputError, match="Mitsuba cannot load"):
        acquire(tmp_path / "y.srf", preset="tiny", backend="mitsuba", mitsuba_scene=bad, mitsuba_spp=8)


def test_cli_backend_errors_are_one_line(tmp_path):
    runner = CliRunner()
    for args in (["--backend", "nope"], ["--spp", "8"], ["--max-depth", "3"],
                 ["--backend", "mitsuba", "--mitsuba-scene", str(tmp_path / "none.xml")],
                 ["--backend", "mitsuba", "--spp", "1"], ["--backend", "mitsuba", "--mitsuba-variant", "cuda"],
                 ["--backend", "mitsuba", "--mitsuba-scene", str(tmp_path / "none.xml"), "--scene", "bunny"],
                 ["--workers", "0"], ["--workers", "2", "--scheduler", "tcp://localhost:1"]):
        r = runner.invoke(app, ["acquire", "--preset", "tiny", "-o", str(tmp_path / "s.srf"), *args])
        assert r.exit_code == 2, (args, r.output)
        assert "Traceback" not in r.output and r.output.strip().count("\n") == 0, (args, r.output)
        assert not (tmp_path / "s.srf").exists() and not Path(str(tmp_path / "s.srf") + ".partial").exists()


def test_combined_lights_render_once_and_match_the_sum(lambert_scene):
    """combine=True puts every light in one scene (the truth's many-light environments): it
    matches the sum of the per-light images within the noise."""
    rig = get_preset("tiny").rig()
    ms = MitsubaStage(lambert_scene, spp=64, max_depth=2)
    cam = rig.camera(5)
    lights = DirectionalLights(rig.light_dir[5][1:5], np.array([[1.0, 1, 1], [0.5, 0.2, 0.1], [0, 0, 0], [2, 2, 2]]))
    per = ms.render(cam, lights).images.sum(axis=0)
    one = ms.render(cam, lights, combine=True)
    assert one.images.shape == per.shape
    assert abs(10 * math.log10(one.images.sum() / per.sum())) < 0.1


def test_acquisition_on_a_dask_cluster_equals_the_local_one(tmp_path):
    """Views rendered on worker processes (each opens the partial store and renders from what it
    records) are the views a local acquisition writes: the stage bit for bit; Mitsuba's with the
    same seeds too."""
    from srf.acquire import acquire
    from srf.store import SrfStore

    for backend, kw in (("stage", {}), ("mitsuba", {"mitsuba_spp": 4, "max_depth": 2})):
        a, b = tmp_path / f"{backend}_a.srf", tmp_path / f"{backend}_b.srf"
        acquire(a, scene="bunny", preset="tiny", backend=backend, **kw)
        res = acquire(b, scene="bunny", preset="tiny", backend=backend, workers=2, **kw)
        assert res.views_rendered == 24
        sa, sb = SrfStore.open(a, require=("codes",)), SrfStore.open(b, require=("codes",))
        np.testing.assert_array_equal(sa.masks(), sb.masks())
        for v in (0, 11, 23):
            np.testing.assert_array_equal(sa.read("codes/coef", v), sb.read("codes/coef", v))
        if backend == "mitsuba":
            assert sa.stage("acquire")["noise_psnr_db"] == sb.stage("acquire")["noise_psnr_db"]


def test_rebuilt_codes_keep_the_noise_floor(tmp_path):
    """srf build --force re-encodes a Mitsuba capture's raw images at each view's recorded noise
    floor, reproducing the acquisition's codes."""
    from srf.acquire import acquire
    from srf.build import build
    from srf.store import SrfStore

    p = tmp_path / "k.srf"
    acquire(p, scene="bunny", preset="tiny", backend="mitsuba", mitsuba_spp=4, max_depth=2, keep_raw=True)
    before = SrfStore.open(p, require=("codes",)).read("codes/psnr_db").copy()
    build(p, force=True)
    after = SrfStore.open(p, require=("codes",)).read("codes/psnr_db")
    np.testing.assert_allclose(after, before, atol=1e-4)
    assert before.max() < 40.0  # 4 spp: every view's codes stopped below the 40.5 dB default


def test_finite_lights_keep_the_ideal_lights_irradiance(lambert_scene):
    """A finite light (a sphere of 6 degrees seen from the origin) gives a diffuse object the
    ideal light's irradiance: directional and point lights, within 0.1 dB of radiance."""
    rig = get_preset("tiny").rig()
    ideal = MitsubaStage(lambert_scene, spp=64, max_depth=2, variant="scalar_rgb")
    finite = MitsubaStage(lambert_scene, spp=64, max_depth=2, variant="scalar_rgb", light_size_deg=6.0)
    cam = rig.camera(5)
    for lights in (DirectionalLights(rig.light_dir[5][1:3]),
                   PointLights(np.array([[1.5, -1.0, 1.2]]), np.array([[4.0, 3.0, 2.0]]))):
        a, b = ideal.render(cam, lights), finite.render(cam, lights)
        np.testing.assert_allclose(a.mask, b.mask, atol=1e-6)
        assert b.stats["light_size_deg"] == 6.0
        for j in range(len(a.images)):
            ratio_db = 10 * math.log10(b.images[j].sum() / a.images[j].sum())
            assert abs(ratio_db) < 0.1, (type(lights).__name__, j, ratio_db)
    with pytest.raises(InputError, match="light size"):
        MitsubaStage(lambert_scene, spp=4, light_size_deg=45.0)
    with pytest.raises(InputError, match="away from the origin"):
        finite.render(cam, PointLights(np.zeros((1, 3)), np.ones((1, 3))))


def test_the_mug_refracts_and_needs_finite_lights():
    """The builtin mug: its glass, beer and foam render through Mitsuba's own BSDFs (volpath);
    ideal lights reach the beer behind the glass never (a path tracer cannot connect them
    through refraction), finite lights do, and the backlit beer shows amber (red > blue)."""
    from srf.capture.scenes import builtin_scene
    from srf.rig import Camera

    mug = builtin_scene("mug")
    assert set(mug.material_classes) == {"glass", "liquid", "foam"}
    cam = Camera.orbit(0.0, 10.0, 4.0, 32.0, 48, 48)
    back = DirectionalLights(np.array([[-0.94, 0.0, 0.34]]))  # behind the mug, seen through it
    ideal = MitsubaStage(mug, spp=16, max_depth=16, variant="scalar_rgb")
    finite = MitsubaStage(mug, spp=16, max_depth=16, variant="scalar_rgb", light_size_deg=16.0)
    assert finite.volumetric and finite.media
    a, b = ideal.render(cam, back), finite.render(cam, back)
    beer = (a.material == mug.materials.index(next(m for m in mug.materials if m.name == "glass"))) & (
        np.arange(48)[:, None] > 28)  # the glass's lower half: the beer behind it
    assert beer.sum() > 50
    assert a.images[0][beer].max() < 1e-6
    lit = b.images[0][beer]
    assert lit.sum() > 0 and lit[:, 0].sum() > 1.5 * lit[:, 2].sum(), lit.sum(axis=0)
    assert a.mask.sum() > 200 and np.abs(a.mask - b.mask).mean() < 0.01


def test_the_mug_needs_the_mitsuba_backend(tmp_path):
    runner = CliRunner()
    r = runner.invoke(app, ["acquire", "--scene", "mug", "--preset", "tiny", "--backend", "stage", "-o",
                            str(tmp_path / "m.srf")])
    assert r.exit_code == 2 and "Mitsuba backend" in r.output and "Traceback" not in r.output, r.output
    r = runner.invoke(app, ["acquire", "--scene", "doll", "--preset", "tiny", "--light-size", "5", "-o",
                            str(tmp_path / "m.srf")])
    assert r.exit_code == 2 and "need --backend mitsuba" in r.output, r.output
    assert not (tmp_path / "m.srf").exists() and not (tmp_path / "m.srf.partial").exists()


def test_a_mug_store_captures_relights_and_deforms(tmp_path):
    """The mug through the whole pipeline on a small rig: Mitsuba by default with its own
    settings (depth 16, 8-degree lights, recorded), the per-pixel noise kept, the impostor
    built, and the deform suite scored against Mitsuba's truth of the warped mug."""
    from srf.acquire import acquire
    from srf.build import build
    from srf.eval.deform import run_deform_suite
    from srf.rig import Rig, TurntableSpec
    from srf.store import SrfStore

    rig = Rig.turntable(TurntableSpec(name="mini", camera_elevations_deg=(5.0, 35.0), steps=4, width=32,
                                      height=32, light_elevations_deg=(20.0, 60.0), light_rotations=2))
    p = tmp_path / "mug.srf"
    acquire(p, scene="mug", preset="tiny", rig=rig, mitsuba_spp=8, mitsuba_variant="scalar_rgb")
    build(p)
    st = SrfStore.open(p, require=("codes", "impostor"))
    assert st.settings["backend"] == "mitsuba"
    assert st.settings["mitsuba"] == {"spp": 8, "max_depth": 16, "variant": "scalar_rgb", "light_size_deg": 8.0}
    noise = st.noise(3)
    assert noise.shape == (32, 32) and noise.max() > 0 and np.all(noise[st.mask(3) == 0] == 0)
    recs = run_deform_suite([p], warps=["rigid"], methods=("rotation", "none"), spp=8)
    got = {(r["material"], r["lookup"]) for r in recs}
    assert ("glass", "rotation") in got and ("all", "undeformed") in got
    assert all(np.isfinite(r["psnr_db"]) for r in recs)
