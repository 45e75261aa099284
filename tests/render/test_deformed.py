"""Rendering deformed surfels: the look-up laws on a real store (design §9, §14), the look-up
baselines, the blending-field and anisotropy visualizations."""

import numpy as np
import pytest
from scipy.ndimage import binary_fill_holes

from srf.errors import InputError
from srf.render.lights import DirectionalLight, PointLight
from srf.render import Renderer, RenderOptions
from srf.viz import anisotropy_colors, anisotropy_ratio, palette
from srf.rig import Camera
from srf.store import SrfStore

LIGHTS = [PointLight(position=(1.6, -1.2, 1.4), rgb=(9.0, 7.0, 5.0)),
          PointLight(position=(-1.4, 1.6, 0.8), rgb=(2.0, 3.0, 7.0))]
CAM = Camera.orbit(40, 20, 3.6, 32, 96, 96)


@pytest.fixture(scope="module")
def store(demo_store):
    return SrfStore.open(demo_store, require=("acquire", "codes", "impostor"))


@pytest.fixture(scope="module")
def renderers(store):
    return {m: Renderer(store, RenderOptions(lookup=m))
            for m in ("rotation", "none", "inverse-jacobian")}


def _rotation(axis, deg):
    k = np.asarray(axis, np.float64)
    k /= np.linalg.norm(k)
    a = np.radians(deg)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K


def _linear(sf, A, tr=(0.0, 0.0, 0.0)):
    """Surfels moved by x -> A x + tr: (p, u, v, J)."""
    A = np.asarray(A, np.float64)
    p = sf.p0.astype(np.float64) @ A.T + np.asarray(tr)
    return (p, sf.u0 @ A.T, sf.v0 @ A.T, np.broadcast_to(A, (len(p), 3, 3)).copy())


def _psnr(a, b, m):
    peak = np.percentile(a[m], 99.5)
    return 10 * np.log10(peak**2 / np.mean((a[m] - b[m]) ** 2))


def test_identity_warp_changes_nothing(renderers):
    r = renderers["rotation"]
    sf = r.surfels
    f0 = r.render(CAM, LIGHTS)
    f1 = r.render(CAM, LIGHTS, deformed=_linear(sf, np.eye(3)))
    assert f1.stats["lookup"] == "rotation" and f0.stats["lookup"] == "identity"
    m = f0.alpha > 0.5
    assert np.array_equal(m, f1.alpha > 0.5)
    assert np.abs(f1.rgb - f0.rgb).max() <= 1e-4 * f0.rgb[m].max()


@pytest.mark.parametrize("method", ["rotation", "inverse-jacobian"])
def test_rigid_motion_commutes_with_rendering(renderers, method):
    """Moving the object, the camera and the lights by one rigid motion renders the same image
    as the original (for a rigid motion, L and J^-1 are both its inverse rotation); ignoring
    the look-up (`none`) does not."""
    r = renderers[method]
    Q, tr = _rotation((1.0, 0.5, 2.0), 40.0), np.array([0.05, -0.04, 0.03])
    f0 = r.render(CAM, LIGHTS)
    # x_cam = R x + t with x = Q^T (x* - tr): R* = R Q^T, t* = t - R Q^T tr
    cam = Camera(K=CAM.K, R=CAM.R @ Q.T, t=CAM.t - CAM.R @ Q.T @ tr, width=CAM.width, height=CAM.height)
    lights = [PointLight(Q @ l.position + tr, l.rgb) for l in LIGHTS]
    d = _linear(r.surfels, Q, tr)
    f1 = r.render(cam, lights, deformed=d)
    m = (f0.alpha > 0.99) & (f1.alpha > 0.99)
    assert m.sum() > 0.97 * (f0.alpha > 0.99).sum()
    assert _psnr(f0.rgb, f1.rgb, m) > 50.0
    fn = renderers["none"].render(cam, lights, deformed=d)
    assert _psnr(f0.rgb, fn.rgb, m) < 30.0


def test_lookup_rotation_differs_from_none_only_when_deformed(renderers):
    sf = renderers["none"].surfels
    f_rot = renderers["rotation"].render(CAM, LIGHTS)
    f_none = renderers["none"].render(CAM, LIGHTS)
    # undeformed, every method is the identity look-up
    assert np.array_equal(f_rot.rgb, f_none.rgb)
    d = _linear(sf, _rotation((0, 0, 1), 30.0))
    assert not np.allclose(renderers["rotation"].render(CAM, LIGHTS, deformed=d).rgb,
                           renderers["none"].render(CAM, LIGHTS, deformed=d).rgb, atol=1e-3)


def test_inverse_jacobian_needs_the_jacobian(renderers):
    sf = renderers["inverse-jacobian"].surfels
    p, u, v, _ = _linear(sf, np.diag([1.5, 1.0, 1.0]))
    with pytest.raises(InputError, match="Jacobian"):
        renderers["inverse-jacobian"].render(CAM, LIGHTS, deformed=(p, u, v))


def test_stretch_4_to_1_leaves_no_holes(renderers):
    """Splats follow the warped tangent axes: a 4:1 stretch keeps the surface closed."""
    r = renderers["rotation"]
    d = _linear(r.surfels, np.diag([1.0, 4.0, 1.0]))
    cam = Camera.orbit(0, 10, 7.0, 32, 128, 128)
    f = r.render(cam, LIGHTS, deformed=d)
    cover = f.alpha > 0.5
    holes = binary_fill_holes(cover) & ~cover
    assert cover.sum() > 2000
    assert holes.sum() == 0
    assert np.isfinite(f.rgb).all()


def test_deformed_input_is_validated(renderers):
    sf = renderers["rotation"].surfels
    p, u, v, J = _linear(sf, np.eye(3))
    with pytest.raises(InputError, match="shape"):
        renderers["rotation"].render(CAM, LIGHTS, deformed=(p[:10], u, v))
    p = p.copy()
    p[5] = np.nan
    with pytest.raises(InputError, match="not finite"):
        renderers["rotation"].render(CAM, LIGHTS, deformed=(p, u, v))


# ---------------------------------------------------------------------------- visualizations


def test_anisotropy_ratio_and_ramp():
    u = np.array([[1.0, 0, 0], [2.0, 0, 0], [4.0, 0, 0], [8.0, 0, 0], [1.0, 1.0, 0]])
    v = np.array([[0, 1.0, 0], [0, 1.0, 0], [0, 1.0, 0], [0, 1.0, 0], [1.0, -1.0, 0]])
    assert np.allclose(anisotropy_ratio(u, v), [1, 2, 4, 8, 1])
    # skewed axes: the ratio of the principal axes, not of |u| and |v|
    assert anisotropy_ratio(np.array([[1.0, 0, 0]]), np.array([[1.0, 0.01, 0]]))[0] > 100
    c = anisotropy_colors(u, v)
    assert np.argmax(c[0]) == 2 and np.argmax(c[1]) == 1 and np.argmax(c[2]) == 0
    assert np.array_equal(c[2], c[3])
    assert ((c >= 0) & (c <= 1)).all()


def test_palette_is_seeded_and_in_range():
    a, b = palette(50, 3), palette(50, 3)
    assert np.array_equal(a, b) and not np.array_equal(a, palette(50, 4))
    assert a.shape == (50, 3) and a.min() >= 0 and a.max() <= 1
    assert (a.max(axis=1) - a.min(axis=1)).min() > 0.5  # saturated, not grey


def test_blend_cameras_at_an_acquisition_view_is_that_cameras_color(store):
    r = Renderer(store, RenderOptions(viz="blend-cameras", seed=5))
    v = 77
    f = r.render(store.rig.camera(v))
    m = f.alpha > 0.99
    assert m.sum() > 1000
    want = palette(store.rig.n_views, 5)[v]
    # the epipole-consistent ULR weight gives the camera itself weight 1 along its own rays
    assert np.median(np.abs(f.rgb[m] - want).max(axis=1)) < 1e-3


def test_blend_lights_under_an_acquisition_light_is_that_lights_color(store):
    r = Renderer(store, RenderOptions(viz="blend-lights", seed=2))
    j = 13
    f = r.render(CAM, [DirectionalLight(direction=store.rig.light_dir[0, j])])
    m = f.alpha > 0.99
    want = palette(store.rig.n_lights, 3)[j]
    assert np.abs(f.rgb[m] - want).max() < 1e-3


def test_anisotropy_viz_undeformed_is_blue_and_stretch_is_red(store):
    r = Renderer(store, RenderOptions(viz="anisotropy"))
    f0 = r.render(CAM)
    m = f0.alpha > 0.99
    assert np.mean(np.argmax(f0.rgb[m], axis=1) == 2) > 0.99
    # stretch 4:1 along y seen from +x: surfaces facing the camera are stretched 4:1 -> red
    d = _linear(r.surfels, np.diag([1.0, 4.0, 1.0]))
    f1 = r.render(Camera.orbit(0, 0, 7.0, 32, 96, 96), deformed=d)
    m1 = f1.alpha > 0.99
    assert np.mean(np.argmax(f1.rgb[m1], axis=1) == 0) > 0.5


def test_view_extrapolation_under_the_arm_lift_is_counted_and_closed(renderers):
    """Lifting the doll's arm (paper Fig. 12) exposes surfels no acquisition camera saw from the
    new direction: the statistics count them, and the render stays finite and closed."""
    from srf import warps

    r = renderers["rotation"]
    d = r.deform(warps.parse_warp("skin:rig=doll,arm=left,angle=110"), 0.0)
    cam = Camera.orbit(60, 5, 3.4, 32, 128, 128)
    f = r.render(cam, LIGHTS, deformed=d)
    f0 = r.render(cam, LIGHTS)
    assert np.isfinite(f.rgb).all() and f.rgb.max() > 0
    # the lifted arm's surfels are wanted from directions no camera saw them from
    assert f.stats["surfels_extrapolated"] > 2 * f0.stats["surfels_extrapolated"] + 100
    assert f.stats["extrapolation_max_deg"] > 30
    assert "surfels_no_camera" in f.stats and "surfels_fallback" in f.stats
    # no holes where the deformed true surface is (the raised arm may enclose real background)
    from scipy.ndimage import binary_erosion

    from srf.capture.scenes import builtin_scene
    from srf.capture.stage import DirectionalLights, LightStage

    warp = warps.parse_warp("skin:rig=doll,arm=left,angle=110")
    gt = LightStage(builtin_scene("doll").deformed(warp), spp=1).render(
        cam, DirectionalLights(np.array([[0.0, 0.0, 1.0]])))
    inside = binary_erosion(gt.mask > 0.99, iterations=2)
    assert inside.sum() > 2000
    # the lift opens no holes beyond the rest pose's pinholes (sub-pixel cords at 128 px)
    gt0 = LightStage(builtin_scene("doll"), spp=1).render(cam, DirectionalLights(np.array([[0.0, 0.0, 1.0]])))
    inside0 = binary_erosion(gt0.mask > 0.99, iterations=2)
    rest_holes = np.mean(f0.alpha[inside0] < 0.5)
    assert rest_holes < 0.01
    assert np.mean(f.alpha[inside] < 0.5) < rest_holes + 0.002
