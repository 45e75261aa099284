"""Virtual light stage: radiometry against analytic cases, coverage, shadows, kernel twins."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from srf._kernels import stage as K
from srf.capture import stage as stage_mod
from srf.capture.materials import LAMBERT, MATERIAL_CLASSES, Material
from srf.capture.scenes import builtin_scene, scene_from_meshes
from srf.capture.stage import DirectionalLights, LightStage, PointLights, StageImage, render_view
from srf.errors import InputError
from srf.rig import Camera, get_preset

ALBEDO = (0.5, 0.6, 0.7)
GREY = Material("grey", "wood", LAMBERT, albedo=ALBEDO)
GREY2 = Material("grey2", "wood", LAMBERT, albedo=(0.3, 0.3, 0.3))


def _box(lo, hi):
    """A closed box with split vertices per face (flat shading normals), outward faces."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    m = trimesh.creation.box(bounds=np.stack([lo, hi]))
    tri = m.vertices[m.faces].reshape(-1, 3)
    return tri, np.arange(len(tri)).reshape(-1, 3)


def _plane_scene():
    return scene_from_meshes("plane", [("plane", _box((-2.0, -2.0, -0.05), (2.0, 2.0, 0.0)), GREY)])


def _sphere_scene(r=0.6):
    return scene_from_meshes("sphere", [("ball", trimesh.creation.icosphere(5, r), GREY)])


def _lambert(cos):
    return np.asarray(ALBEDO)[None, :] / math.pi * np.maximum(cos, 0.0)[:, None]


def _ray_plane(cam, z0=0.0):
    """World points where the pixel-center rays meet the plane z = z0, (H*W, 3)."""
    jj, ii = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5, indexing="xy")
    o, d = cam.rays_through(jj, ii)
    o, d = o.reshape(-1, 3), d.reshape(-1, 3)
    return o + ((z0 - o[:, 2]) / d[:, 2])[:, None] * d


@pytest.fixture(scope="module")
def doll():
    return builtin_scene("doll")


@pytest.fixture(scope="module")
def doll_stage(doll):
    return LightStage(doll, spp=2)


# --------------------------------------------------------------------------------------------
# Radiometry


def test_lambert_plane_is_exact_under_a_directional_light():
    cam = Camera.look_at((0.3, -0.4, 2.5), (0, 0, 0), fov_deg=30, width=48, height=40)
    l = np.array([0.4, 0.2, 0.8])
    res = LightStage(_plane_scene(), spp=1).render(cam, DirectionalLights(l, rgb=(2.0, 1.0, 0.5)))
    assert res.images.shape == (1, 40, 48, 3) and res.images.dtype == np.float32
    assert np.all(res.mask == 1.0)
    cos = l[2] / np.linalg.norm(l)
    expect = _lambert(np.full(1, cos))[0] * np.array([2.0, 1.0, 0.5])
    np.testing.assert_allclose(res.images[0].reshape(-1, 3), np.broadcast_to(expect, (40 * 48, 3)), rtol=2e-6)
    # supersampling a uniformly lit plane changes nothing (sample sums are averaged)
    res4 = LightStage(_plane_scene(), spp=2).render(cam, DirectionalLights(l, rgb=(2.0, 1.0, 0.5)))
    np.testing.assert_allclose(res4.images, res.images, rtol=2e-6)
    # depth is the camera z of the pixel-center hit
    X = _ray_plane(cam)
    np.testing.assert_allclose(res.depth.ravel(), cam.world_to_camera(X)[:, 2], rtol=1e-5)


def test_lambert_sphere_matches_cosine_law():
    r = 0.6
    cam = Camera.look_at((0.0, -3.0, 0.8), (0, 0, 0), fov_deg=30, width=64, height=64)
    l = np.array([0.5, -0.6, 0.62])
    l /= np.linalg.norm(l)
    res = LightStage(_sphere_scene(r), spp=1).render(cam, DirectionalLights(l))
    # analytic ray-sphere hits at the pixel centers
    jj, ii = np.meshgrid(np.arange(64) + 0.5, np.arange(64) + 0.5, indexing="xy")
    o, d = cam.rays_through(jj, ii)
    o, d = o.reshape(-1, 3), d.reshape(-1, 3)
    b = np.sum(o * d, axis=1)
    disc = b * b - (np.sum(o * o, axis=1) - r * r)
    inside = disc > 0
    th = -b - np.sqrt(np.where(inside, disc, 0.0))
    nrm = (o + th[:, None] * d) / r
    cos = nrm @ l
    # away from the silhouette (tessellation) and the terminator (geometric-normal test)
    sil = np.sqrt(np.maximum(disc, 0)) > 0.15
    ok = inside & sil & (np.abs(cos) > 0.08)
    assert ok.sum() > 1000
    img = res.images[0].reshape(-1, 3)
    np.testing.assert_allclose(img[ok], _lambert(cos[ok]), rtol=0.01, atol=2e-4)
    # unlit side is black, not lit through by smooth normals
    assert np.all(img[inside & (cos < -0.05)] == 0.0)


def test_point_light_obeys_inverse_square():
    cam = Camera.look_at((0.0, -0.5, 3.0), (0, 0, 0), fov_deg=34, width=48, height=48)
    q = np.array([0.15, -0.1, 0.7])
    st = LightStage(_plane_scene(), spp=1)
    res = st.render(cam, PointLights(q, rgb=(3.0, 3.0, 3.0)))
    X = _ray_plane(cam)
    v = q - X
    dist = np.linalg.norm(v, axis=1)
    expect = _lambert(v[:, 2] / dist) * 3.0 / dist[:, None] ** 2
    np.testing.assert_allclose(res.images[0].reshape(-1, 3), expect, rtol=1e-4)
    # doubling the height of a light above the plane quarters the irradiance right below it
    k = np.argmin(np.linalg.norm(X[:, :2], axis=1))  # the pixel whose hit is nearest the origin
    x0 = X[k]
    pair = st.render(cam, PointLights(np.array([[x0[0], x0[1], 0.5], [x0[0], x0[1], 1.0]])))
    near, far = pair.images[:, :, :, 0].reshape(2, -1)[:, k]
    assert near / far == pytest.approx(4.0, rel=1e-5)
    # custom attenuation: (1, 0, 0) means no falloff
    flat = st.render(cam, PointLights(q, attenuation=(1.0, 0.0, 0.0)))
    np.testing.assert_allclose(flat.images[0].reshape(-1, 3), _lambert(v[:, 2] / dist), rtol=1e-4)


def test_box_casts_a_shadow():
    lo, hi = np.array([-0.15, -0.15, 0.25]), np.array([0.15, 0.15, 0.45])
    scene = scene_from_meshes("shadow", [
        ("plane", _box((-2.0, -2.0, -0.05), (2.0, 2.0, 0.0)), GREY),
        ("box", _box(lo, hi), GREY2),
    ])
    cam = Camera.look_at((0.0, -0.6, 2.6), (0, 0, 0), fov_deg=40, width=64, height=64)
    l = np.array([0.55, 0.25, 0.8])
    l /= np.linalg.norm(l)
    res = LightStage(scene, spp=1).render(cam, DirectionalLights(l))
    on_plane = res.part.ravel() == scene.part_names.index("plane")
    X = _ray_plane(cam)
    # slab test: does the ray X + s l (s > 0) pass through the box?
    with np.errstate(divide="ignore"):
        t0, t1 = (lo - X) / l, (hi - X) / l
    tmin = np.max(np.minimum(t0, t1), axis=1)
    tmax = np.min(np.maximum(t0, t1), axis=1)
    margin = 0.02  # keep pixels clear of the shadow boundary
    shadow = on_plane & (tmax > tmin + margin) & (tmax > 0)
    lit = on_plane & ~((tmax > tmin - margin) & (tmax > 0))
    assert shadow.sum() > 50 and lit.sum() > 1000
    img = res.images[0].reshape(-1, 3)
    assert np.all(img[shadow] == 0.0)
    np.testing.assert_allclose(img[lit], _lambert(np.full(lit.sum(), l[2])), rtol=1e-5)


def test_smooth_normals_do_not_blacken_the_silhouette():
    # a light at the camera center: every visible point faces it, so every covered pixel is lit
    # (shading normals that face away from the viewer at the silhouette are bent back)
    # (a coarse sphere, where interpolated normals past the silhouette are common)
    coarse = scene_from_meshes("coarse", [("ball", trimesh.creation.icosphere(2, 0.6), GREY)])
    cam = Camera.look_at((0.0, -3.0, 0.5), (0, 0, 0), fov_deg=30, width=96, height=96)
    res = LightStage(coarse, spp=1).render(cam, PointLights(cam.center))
    covered = res.mask > 0
    assert covered.sum() > 1000
    assert np.all(res.images[0][covered].min(axis=-1) > 0)


# --------------------------------------------------------------------------------------------
# Coverage


def test_mask_is_antialiased_and_matches_the_silhouette():
    r, D, W = 0.6, 3.0, 64
    cam = Camera.look_at((D, 0.0, 0.0), (0, 0, 0), fov_deg=30, width=W, height=W)
    res = LightStage(_sphere_scene(r), spp=4).render(cam, DirectionalLights([0, 0, 1.0]))
    f = cam.K[0, 0]
    rho = f * math.tan(math.asin(r / D))  # the silhouette circle's radius in pixels
    jj, ii = np.meshgrid(np.arange(W) + 0.5, np.arange(W) + 0.5, indexing="xy")
    dist = np.hypot(jj - cam.K[0, 2], ii - cam.K[1, 2])
    m = res.mask
    assert m.dtype == np.float32 and m.min() >= 0 and m.max() <= 1
    assert np.all(m[dist < rho - 0.75] == 1.0)
    assert np.all(m[dist > rho + 0.75] == 0.0)
    frac = (m > 0) & (m < 1)
    assert frac.sum() > 2 * math.pi * rho * 0.5
    assert np.all(np.abs(dist[frac] - rho) <= 0.75)
    # total coverage is the circle's area (16 stratified samples per pixel)
    assert m.sum() == pytest.approx(math.pi * rho * rho, rel=5e-3)
    # premultiplied: background is black, ids are -1 there
    bg = m == 0
    assert np.all(res.images[:, bg] == 0) and np.all(res.material[bg] == -1) and np.all(res.part[bg] == -1)
    assert np.all(np.isinf(res.depth[bg]))


# --------------------------------------------------------------------------------------------
# Combination, batching, deformation


def _few_lights(seed=3, L=6):
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(L, 3))
    d[:, 2] = np.abs(d[:, 2])
    return DirectionalLights(d, rgb=rng.uniform(0.5, 2.0, size=(L, 3)))


def test_combine_equals_the_sum_of_light_images(doll_stage):
    cam = Camera.orbit(20, 15, 4.0, 32, 64, 64)
    lights = _few_lights()
    sep = doll_stage.render(cam, lights)
    comb = doll_stage.render(cam, lights, combine=True)
    assert sep.images.shape == (6, 64, 64, 3) and comb.images.shape == (64, 64, 3)
    np.testing.assert_allclose(comb.images, sep.images.sum(axis=0), rtol=1e-5, atol=1e-7)
    np.testing.assert_array_equal(comb.mask, sep.mask)


def test_light_batches_do_not_change_the_result(doll_stage, monkeypatch):
    cam = Camera.orbit(-40, 30, 4.0, 32, 48, 48)
    lights = _few_lights(seed=5, L=7)
    ref = doll_stage.render(cam, lights)
    # force one light per batch and a thread split of tiny shadow batches
    monkeypatch.setattr(stage_mod, "_MAX_PAIRS", 1)
    monkeypatch.setattr(stage_mod, "_MIN_SPLIT", 1)
    small = doll_stage.render(cam, lights)
    comb = doll_stage.render(cam, lights, combine=True)
    np.testing.assert_array_equal(small.images, ref.images)
    np.testing.assert_allclose(comb.images, ref.images.sum(axis=0), rtol=1e-5, atol=1e-7)


def test_identity_warp_render_equals_plain_render(doll):
    cam = Camera.orbit(60, 20, 4.0, 32, 48, 48)
    lights = _few_lights(seed=7, L=3)
    plain = render_view(doll, cam, lights, spp=2)
    warped = render_view(doll, cam, lights, spp=2, warp=lambda p, t: p.copy(), t=0.5)
    np.testing.assert_allclose(warped.images, plain.images, atol=1e-6)
    np.testing.assert_array_equal(warped.mask, plain.mask)
    np.testing.assert_array_equal(warped.part, plain.part)


def test_rigid_motion_commutes_with_rendering(doll):
    # rotating the object, the camera and the lights together leaves the image unchanged
    a = math.radians(50.0)
    R = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1.0]])
    cam = Camera.orbit(10, 20, 4.0, 32, 64, 64)
    cam_r = Camera(K=cam.K, R=cam.R @ R.T, t=cam.t, width=64, height=64)
    lights = _few_lights(seed=11, L=2)
    lights_r = DirectionalLights(lights.directions @ R.T, lights.rgb)
    plain = render_view(doll, cam, lights, spp=2)
    moved = render_view(doll, cam_r, lights_r, spp=2, warp=lambda p, t: p @ R.T)
    diff = np.abs(moved.images - plain.images)
    # float32 ray casting may differ at a few edge samples only
    assert np.abs(moved.mask - plain.mask).mean() < 1e-3
    assert np.quantile(diff, 0.99) < 1e-4 * plain.images.max()
    assert diff.mean() < 1e-3 * plain.images.mean()


def test_doll_frontal_view_shows_every_material_class(doll_stage, doll):
    cam = Camera.orbit(0.0, 10.0, 4.0, 32, 128, 128)  # the demo rig's geometry (at 128 px), facing the doll
    res = doll_stage.render(cam, DirectionalLights([1.0, 0.2, 0.6]))
    classes = np.array([m.material_class for m in doll.materials])
    ids, counts = np.unique(res.material[res.material >= 0], return_counts=True)
    per_class = {c: int(counts[classes[ids] == c].sum()) for c in MATERIAL_CLASSES}
    assert all(n >= 150 for n in per_class.values()), per_class
    # and each class is actually lit somewhere (radiance > 0 on its pixels)
    for c in MATERIAL_CLASSES:
        sel = np.isin(res.material, np.flatnonzero(classes == c))
        assert res.images[0][sel].max() > 0.01, c


def test_acquisition_view_gives_reflectance_images(doll_stage):
    rig = get_preset("tiny").rig()
    res = doll_stage.render_rig_view(rig, 3)
    assert isinstance(res, StageImage)
    assert res.images.shape == (rig.n_lights, rig.height, rig.width, 3)
    assert np.all(np.isfinite(res.images)) and res.images.min() >= 0
    assert res.stats["shadow_rays"] > 0 and res.stats["primary_rays"] >= rig.width * rig.height * 4


# --------------------------------------------------------------------------------------------
# Kernel twins


@pytest.mark.parametrize("is_point", [False, True])
def test_shadow_ray_kernel_matches_reference(is_point):
    rng = np.random.default_rng(21)
    N, L = 500, 7
    p = rng.uniform(-1, 1, (N, 3))
    ng = rng.normal(size=(N, 3))
    ng /= np.linalg.norm(ng, axis=1, keepdims=True)
    n = ng + 0.3 * rng.normal(size=(N, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    light = rng.uniform(-3, 3, (L, 3)) if is_point else rng.normal(size=(L, 3))
    if not is_point:
        light /= np.linalg.norm(light, axis=1, keepdims=True)
    live = np.ones(L, bool)
    live[2] = False
    atten = np.array([0.2, 0.1, 1.0])
    a = K.shadow_rays(p, ng, n, light, live, is_point, atten, 1e-4)
    b = K.shadow_rays_ref(p, ng, n, light, live, is_point, atten, 1e-4)
    for x, y in zip(a, b):
        assert x.shape == y.shape
        np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-7)
    ps, pl, org, dirs, tfar, att, start = a
    assert np.all(np.diff(pl) >= 0) and start[3] == start[2]  # light-major; dead light empty
    assert np.all(np.sum(ng[ps] * dirs, axis=1) > 0) and np.all(np.sum(n[ps] * dirs, axis=1) > 0)


def test_accumulate_kernel_matches_reference():
    rng = np.random.default_rng(22)
    P, N, L, HW = 4000, 900, 5, 300
    pair_light = np.sort(rng.integers(0, L, P)).astype(np.int32)
    start = np.searchsorted(pair_light, np.arange(L + 1)).astype(np.int64)
    pair_sample = rng.integers(0, N, P).astype(np.int32)
    sample_pixel = rng.integers(0, HW, N).astype(np.int64)
    value = rng.uniform(0, 1, (P, 3)).astype(np.float32)
    att = rng.uniform(0, 2, P).astype(np.float32)
    rgb = rng.uniform(0, 3, (L, 3))
    out_a = np.zeros((L, HW, 3), np.float32)
    out_b = np.zeros((L, HW, 3), np.float32)
    K.accumulate(value, att, pair_sample, start, sample_pixel, rgb, 0.25, out_a)
    K.accumulate_ref(value, att, pair_sample, start, sample_pixel, rgb, 0.25, out_b)
    np.testing.assert_allclose(out_a, out_b, rtol=1e-5, atol=1e-6)
    total = (value * att[:, None] * rgb[pair_light]).sum(axis=0) * 0.25
    np.testing.assert_allclose(out_a.sum(axis=(0, 1)), total, rtol=1e-4)


# --------------------------------------------------------------------------------------------
# Validation


def test_inputs_are_validated(doll_stage, doll):
    cam = Camera.orbit(0, 0, 4.0, 32, 16, 16)
    with pytest.raises(InputError, match="DirectionalLights or PointLights"):
        doll_stage.render(cam, np.array([[0, 0, 1.0]]))
    with pytest.raises(InputError, match="Camera"):
        doll_stage.render("front", DirectionalLights([0, 0, 1.0]))
    with pytest.raises(InputError, match="spp"):
        LightStage(doll, spp=0)
    with pytest.raises(InputError, match="nonzero"):
        DirectionalLights([[0, 0, 0.0]])
    with pytest.raises(InputError, match="shape"):
        DirectionalLights([[0, 0, 1.0]], rgb=np.ones((2, 3)))
    with pytest.raises(InputError, match="attenuation"):
        PointLights([0, 0, 2.0], attenuation=(0, 0, 0))
    with pytest.raises(InputError, match="non-negative"):
        PointLights([0, 0, 2.0], rgb=(-1.0, 0, 0))
    with pytest.raises(InputError, match="Scene"):
        LightStage("doll")
