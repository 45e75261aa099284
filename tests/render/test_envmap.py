"""Environment maps: the lat-long mapping, integrals of the two environment paths, and their
agreement on the virtual light stage; malformed maps."""

from __future__ import annotations

import math

import numpy as np
import OpenEXR
import pytest
from scipy.spatial import SphericalVoronoi, cKDTree

from srf._kernels.ulr import blend_weights_ref
from srf.render.envmap import EnvironmentMap, _band_solid_angles, _ulr_weights, fibonacci_sphere
from tests.helpers import one_line_error

AXES = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)


def _rand_map(H, seed, hot=0.0):
    rng = np.random.default_rng(seed)
    a = rng.gamma(2.0, 0.5, size=(H, 2 * H, 3)).astype(np.float32)
    if hot:
        a[rng.integers(H), rng.integers(2 * H)] = hot
    return a


def _one_pixel(H, i, j, value=100.0):
    a = np.zeros((H, 2 * H, 3), np.float32)
    a[i, j] = value
    return a


def _write_exr(path, channels):
    hdr = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    OpenEXR.File(hdr, channels).write(str(path))




# --------------------------------------------------------------------------------------------
# the lat-long mapping
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("H", [1, 3, 8, 64])
def test_solid_angles_sum_to_4pi(H):
    env = EnvironmentMap.from_array(np.ones((H, 2 * H, 3)))
    w = env.solid_angles()
    assert w.shape == (H, 2 * H) and w.dtype == np.float64 and np.all(w > 0)
    assert w.sum() == pytest.approx(4 * math.pi, rel=1e-12)
    np.testing.assert_allclose(w, w[::-1], rtol=1e-9)  # symmetric about the equator
    np.testing.assert_allclose(env.integral(), [4 * math.pi] * 3, rtol=1e-7)


def test_direction_mapping_is_the_documented_one():
    H, W = 4, 8
    env = EnvironmentMap.from_array(np.zeros((H, W, 3)))
    np.testing.assert_allclose(env.direction(0.0, 3.3), [0, 0, 1], atol=1e-12)  # zenith
    np.testing.assert_allclose(env.direction(H, 5.0), [0, 0, -1], atol=1e-12)  # nadir
    np.testing.assert_allclose(env.direction(H / 2, 0.0), [1, 0, 0], atol=1e-12)  # +X
    np.testing.assert_allclose(env.direction(H / 2, W / 4), [0, 1, 0], atol=1e-12)  # +Y
    np.testing.assert_allclose(env.direction(H / 2, W / 2), [-1, 0, 0], atol=1e-12)
    # pixel (1, 2) center: theta = 1.5 * 45 deg, phi = 2.5 * 45 deg
    th, ph = math.radians(67.5), math.radians(112.5)
    np.testing.assert_allclose(
        env.direction(1.5, 2.5),
        [math.sin(th) * math.cos(ph), math.sin(th) * math.sin(ph), math.cos(th)],
        atol=1e-12,
    )
    # a grid of coordinates broadcasts to (..., 3) unit vectors
    ii, jj = np.meshgrid(np.arange(H) + 0.5, np.arange(W) + 0.5, indexing="ij")
    d = env.direction(ii, jj)
    assert d.shape == (H, W, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0)


@pytest.mark.parametrize("rot", [0.0, 37.0, -90.0])
def test_coords_invert_direction(rot):
    env = EnvironmentMap.from_array(np.zeros((16, 32, 3)), rotate_deg=rot)
    rng = np.random.default_rng(4)
    row = rng.uniform(0.01, 15.99, 200)
    col = rng.uniform(0.0, 31.999, 200)
    r2, c2 = env.coords(env.direction(row, col))
    np.testing.assert_allclose(r2, row, atol=1e-9)
    np.testing.assert_allclose(c2, col, atol=1e-9)


def test_one_bright_pixel_is_where_documented_and_rotates_counter_clockwise():
    H = 32
    # the 2 x 2 pixels around (row H/2, col 0): their block is centered on +X
    a = np.zeros((H, 2 * H, 3), np.float32)
    a[H // 2 - 1:H // 2 + 1, [-1, 0]] = 50.0
    env = EnvironmentMap.from_array(a)
    look = env.lookup(np.array([[1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0]]))
    np.testing.assert_allclose(look[:, 0], [50.0, 0.0, 0.0], atol=1e-4)
    w = env.project_onto(AXES)
    assert np.argmax(w[:, 0]) == 0 and w[0, 0] == pytest.approx(w[:, 0].sum())
    dirs, rgb = env.to_directional(64, seed=2)
    top = np.argmax(rgb[:, 0])
    assert math.degrees(math.acos(min(1.0, dirs[top] @ [1.0, 0, 0]))) < 360.0 / (2 * H)
    # +90 degrees counter-clockwise seen from above: +X -> +Y
    rot = EnvironmentMap.from_array(a, rotate_deg=90.0)
    look = rot.lookup(np.array([[1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0]]))
    np.testing.assert_allclose(look[:, 0], [0.0, 50.0, 0.0], atol=1e-4)
    assert np.argmax(rot.project_onto(AXES)[:, 0]) == 2
    dirs, rgb = rot.to_directional(64, seed=2)
    assert dirs[np.argmax(rgb[:, 0])] @ [0, 1.0, 0] > math.cos(math.radians(360.0 / (2 * H)))
    np.testing.assert_allclose(rot.integral(), env.integral(), rtol=1e-12)


def test_single_pixel_maps_to_its_center_direction():
    H, (i, j) = 8, (2, 5)
    env = EnvironmentMap.from_array(_one_pixel(H, i, j))
    c = env.direction(i + 0.5, j + 0.5)
    np.testing.assert_allclose(env.lookup(c[None])[0], [100.0] * 3, rtol=1e-5)
    # the lights see the pixel from its own cell's centroid: within the pixel
    dirs, rgb = env.to_directional(16, seed=0)
    top = np.argmax(rgb[:, 0])
    r, cc = env.coords(dirs[top][None])
    assert i <= r[0] <= i + 1 and j <= cc[0] <= j + 1
    # the pixel is the map's total
    np.testing.assert_allclose(rgb.sum(0), 100.0 * env.solid_angles()[i, j], rtol=1e-9)


def test_lookup_is_bilinear_and_continuous_across_the_seam():
    H = 16
    rows = (np.arange(H) + 0.5) / H * math.pi  # theta of the row centers
    a = np.zeros((H, 2 * H, 3))
    a[..., 0] = rows[:, None]  # linear in theta
    a[..., 1] = np.arange(2 * H)[None, :]  # a ramp with a jump at the seam
    env = EnvironmentMap.from_array(a)
    rng = np.random.default_rng(7)
    th = rng.uniform(rows[0], rows[-1], 100)
    ph = rng.uniform(0, 2 * math.pi, 100)
    d = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], axis=1)
    np.testing.assert_allclose(env.lookup(d)[:, 0], th, rtol=1e-5)
    # at phi = 0 (column 0's left edge) the seam blends the last and first columns equally
    eps = 1e-7
    seam = env.lookup(np.array([[1.0, eps, 0.0], [1.0, -eps, 0.0]]))[:, 1]
    np.testing.assert_allclose(seam, (2 * H - 1) / 2.0, atol=1e-3)
    # pixel centers return the pixel values exactly
    ii, jj = np.meshgrid(np.arange(H) + 0.5, np.arange(2 * H) + 0.5, indexing="ij")
    b = _rand_map(H, 3)
    env = EnvironmentMap.from_array(b)
    np.testing.assert_allclose(env.lookup(env.direction(ii, jj).reshape(-1, 3)), b.reshape(-1, 3), rtol=1e-5)


def test_scale_multiplies_radiance():
    a = _rand_map(8, 1)
    env = EnvironmentMap.from_array(a, scale=2.5)
    np.testing.assert_allclose(env.data, 2.5 * a, rtol=1e-6)
    np.testing.assert_allclose(env.integral(), 2.5 * EnvironmentMap.from_array(a).integral(), rtol=1e-6)


# --------------------------------------------------------------------------------------------
# to_directional and project_onto
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("m, seed", [(1, 0), (12, 3), (512, 0), (512, 9)])
def test_to_directional_preserves_the_integral(m, seed):
    env = EnvironmentMap.from_array(_rand_map(32, seed, hot=500.0), rotate_deg=20.0)
    dirs, rgb = env.to_directional(m, seed=seed)
    assert dirs.shape == rgb.shape == (m, 3)
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=1), 1.0, rtol=1e-12)
    assert np.all(rgb >= 0)
    total = (env.data.astype(np.float64) * env.solid_angles()[..., None]).sum(axis=(0, 1))
    np.testing.assert_allclose(rgb.sum(axis=0), total, rtol=1e-9)


@pytest.mark.parametrize("m", [32, 512])
def test_to_directional_cells_are_near_equal_and_hold_their_lights(m):
    env = EnvironmentMap.builtin("sunset")
    pts = fibonacci_sphere(m, seed=5)
    omega = env.cell_solid_angles(pts)
    assert omega.sum() == pytest.approx(4 * math.pi, rel=1e-9)
    rel = omega * m / (4 * math.pi)
    assert 0.9 < rel.min() and rel.max() < 1.1
    # the sub-pixel cells are the exact spherical Voronoi cells, up to the sub-pixel size
    exact = SphericalVoronoi(pts).calculate_areas()
    assert np.abs(omega - exact).max() < 0.03 * 4 * math.pi / m
    # each light sits inside its own cell (a centroid of a convex cell)
    dirs, _ = env.to_directional(m, seed=5)
    _, own = cKDTree(pts).query(dirs)
    np.testing.assert_array_equal(own, np.arange(m))
    # another seed turns the cells
    assert not np.allclose(env.to_directional(m, seed=6)[0], dirs)


@pytest.mark.parametrize("soft", ["voronoi", "ulr"])
def test_project_onto_preserves_the_integral(soft):
    env = EnvironmentMap.from_array(_rand_map(32, 2, hot=300.0), rotate_deg=-45.0)
    for lights in (fibonacci_sphere(30, 1), AXES, AXES[:2], np.array([[0.0, 0.0, 1.0]])):
        w = env.project_onto(lights, soft=soft)
        assert w.shape == (len(lights), 3) and np.all(w >= 0)
        np.testing.assert_allclose(w.sum(axis=0), env.integral(), rtol=1e-9)


def test_constant_map_projects_onto_cell_solid_angles():
    env = EnvironmentMap.from_array(np.full((64, 128, 3), 2.0))
    rng = np.random.default_rng(11)
    for lights in (fibonacci_sphere(30, 4), rng.normal(size=(17, 3)), AXES):
        w = env.project_onto(lights)
        np.testing.assert_allclose(w, 2.0 * env.cell_solid_angles(lights)[:, None].repeat(3, 1),
                                   rtol=1e-9)
        u = lights / np.linalg.norm(lights, axis=1, keepdims=True)
        exact = SphericalVoronoi(u).calculate_areas()
        np.testing.assert_allclose(w[:, 1], 2.0 * exact, rtol=0.02, atol=1e-3)
    # ULR cells on a symmetric light set are equal too
    np.testing.assert_allclose(env.project_onto(AXES, soft="ulr"), 2.0 * 4 * math.pi / 6, rtol=1e-3)


def test_projection_of_sampled_lights_matches_projection_of_the_map():
    # both environment paths on the same acquisition lights: projecting the M lights of
    # to_directional onto the acquisition lights (nearest light) gives project_onto's weights,
    # up to the M cells that straddle acquisition cell borders
    env = EnvironmentMap.builtin("studio")
    acq = fibonacci_sphere(30, 8)
    dirs, rgb = env.to_directional(8192, seed=1)
    _, near = cKDTree(acq).query(dirs)
    w_lights = np.stack([np.bincount(near, rgb[:, c], minlength=30) for c in range(3)], axis=1)
    w_map = env.project_onto(acq)
    np.testing.assert_allclose(w_lights, w_map, rtol=0.05, atol=0.002 * w_map.sum(0).max())
    # the same with ULR light interpolation (what a renderer does with each of the M lights)
    dist, idx = cKDTree(acq).query(dirs, k=4)
    a = _ulr_weights(dist, 3)
    w_lights = np.stack(
        [np.bincount(idx[:, :3].ravel(), (a * rgb[:, c, None]).ravel(), minlength=30) for c in range(3)],
        axis=1,
    )
    w_map = env.project_onto(acq, soft="ulr", k=3)
    np.testing.assert_allclose(w_lights, w_map, rtol=0.02, atol=0.002 * w_map.sum(0).max())


def test_ulr_weights_are_a_partition_of_unity():
    rng = np.random.default_rng(0)
    d = np.sort(rng.uniform(0, 2, size=(100, 4)), axis=1)
    w = _ulr_weights(d, 3)
    assert w.shape == (100, 3) and np.all(w >= 0)
    np.testing.assert_allclose(w.sum(axis=1), 1.0)
    assert np.all(np.diff(w, axis=1) <= 1e-12)  # nearer lights weigh more
    np.testing.assert_allclose(_ulr_weights(np.ones((2, 4)), 3), 1.0 / 3)  # ties share
    # the formula: penalties are angles, w = 1 - pen / pen_(k+1) over the k best (no 1 / pen)
    ang = np.radians([[10.0, 20.0, 30.0, 40.0]])
    w = _ulr_weights(2 * np.sin(ang / 2), 3)
    np.testing.assert_allclose(w, [[0.75, 0.5, 0.25]] / np.float64(1.5), rtol=1e-9)
    w = _ulr_weights(d[:, :2], 3)  # fewer lights than k + 1
    assert w.shape == (100, 2) and np.all(w >= 0)
    np.testing.assert_allclose(w.sum(axis=1), 1.0)


def test_projection_weights_are_the_shared_ulr_weights():
    """project_onto(soft="ulr") shares each sub-pixel's radiance among its nearest lights with
    the weights of srf._kernels.ulr.blend_weights_ref (epipole=False), the renderer's ULR
    weight function, and the penalties are the angles to the lights."""
    env = EnvironmentMap.from_array(_rand_map(8, 5, hot=50.0), rotate_deg=20.0)
    lights = fibonacci_sphere(12, 3)
    H, W = env.shape
    s = 2  # the supersampling of maps this small
    rr, cc = (x.ravel() for x in np.meshgrid(np.arange(H * s), np.arange(W * s), indexing="ij"))
    d = env.direction((rr + 0.5) / s, (cc + 0.5) / s)
    Ld = env.data[rr // s, cc // s].astype(np.float64) * _band_solid_angles(H * s, W * s)[rr, None]
    for k in (1, 3, 12):  # 12: no more lights than k (the THR_MARGIN threshold)
        dist, idx = cKDTree(lights).query(d, k=min(k + 1, len(lights)))
        pen = np.arccos(np.clip(np.einsum("nc,nqc->nq", d, lights[idx]), -1.0, 1.0))
        Q = pen.shape[1]
        w = blend_weights_ref(pen, np.full(len(pen), Q), k, epipole=False)[:, : min(k, Q)]
        np.testing.assert_allclose(_ulr_weights(dist, k), w, atol=1e-6)
        np.testing.assert_array_equal(
            _ulr_weights(dist, k),
            blend_weights_ref(2 * np.arcsin(dist / 2), np.full(len(pen), Q), k,
                              epipole=False)[:, : min(k, Q)])
        want = np.zeros((len(lights), 3))
        np.add.at(want, idx[:, : w.shape[1]], w[..., None] * Ld[:, None, :])
        np.testing.assert_allclose(env.project_onto(lights, soft="ulr", k=k), want, rtol=1e-5)


def test_environment_paths_agree_on_the_light_stage():
    """The undeformed object lit by M sampled lights vs the projected acquisition lights: the
    agreement grows with the density of the acquisition lights (the gap is their sampling)."""
    from srf.capture.scenes import builtin_scene
    from srf.capture.stage import DirectionalLights, LightStage
    from srf.rig import Camera

    env = EnvironmentMap.builtin("sunset")
    stage = LightStage(builtin_scene("doll"), spp=1)
    cam = Camera.orbit(30.0, 20.0, 4.0, width=48, height=48)
    dirs, rgb = env.to_directional(512, seed=0)
    ref = stage.render(cam, DirectionalLights(dirs, rgb), combine=True)
    m = ref.mask > 0.5
    peak = np.percentile(ref.images[m], 99.5)
    psnr, bias = [], []
    for n in (30, 400):
        acq = fibonacci_sphere(n, 2)
        R = stage.render(cam, DirectionalLights(acq)).images
        img = np.einsum("lc,lhwc->hwc", env.project_onto(acq), R)
        psnr.append(10 * math.log10(peak**2 / np.mean((img[m] - ref.images[m]) ** 2)))
        bias.append(abs(img[m].mean() / ref.images[m].mean() - 1))
    assert psnr[1] > 33.0 and bias[1] < 0.01
    assert psnr[1] > psnr[0] + 10.0


# --------------------------------------------------------------------------------------------
# EXR files and bad maps
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["studio", "sunset"])
def test_builtin_maps_read(name):
    env = EnvironmentMap.builtin(name)
    assert env.shape == (256, 512) and env.data.dtype == np.float32
    assert np.all(np.isfinite(env.data)) and env.data.min() >= 0
    assert np.all(env.integral() > 0)
    assert not env.data.flags.writeable


def test_studio_has_two_strong_small_lights():
    # a check of the mapping on real data: the studio's lights are up in the sky
    env = EnvironmentMap.builtin("studio")
    dirs, rgb = env.to_directional(512, seed=0)
    lum = rgb @ [0.2126, 0.7152, 0.0722]
    top = np.argsort(lum)[::-1][:2]
    assert lum[top].sum() > 0.3 * lum.sum()
    assert np.all(dirs[top, 2] > 0)


def test_from_exr_reads_float_rgb_and_grey(tmp_path):
    a = _rand_map(8, 5)
    _write_exr(tmp_path / "rgb.exr", {"RGB": a})
    env = EnvironmentMap.from_exr(tmp_path / "rgb.exr", rotate_deg=10.0, scale=2.0)
    np.testing.assert_allclose(env.data, 2.0 * a, rtol=1e-6)
    assert env.rotate_deg == 10.0
    _write_exr(tmp_path / "y.exr", {"Y": a[..., 0].astype(np.float16)})
    env = EnvironmentMap.from_exr(str(tmp_path / "y.exr"))
    np.testing.assert_allclose(env.data, np.repeat(a[..., :1].astype(np.float16), 3, -1), rtol=1e-3)
    # negative ringing of lossy codecs is clamped
    b = a.copy()
    b[0, 0] = -1.0
    _write_exr(tmp_path / "neg.exr", {"RGB": b})
    assert EnvironmentMap.from_exr(tmp_path / "neg.exr").data.min() == 0.0


def test_from_exr_rejects_bad_files(tmp_path):
    from PIL import Image

    one_line_error(EnvironmentMap.from_exr, tmp_path / "missing.exr", match="no such file")
    one_line_error(EnvironmentMap.from_exr, tmp_path, match="not a file")
    png = tmp_path / "fake.exr"
    Image.fromarray(np.zeros((8, 16, 3), np.uint8)).save(png, format="PNG")
    one_line_error(EnvironmentMap.from_exr, png, match="PNG")
    (tmp_path / "junk.exr").write_bytes(b"hello world, not an image")
    one_line_error(EnvironmentMap.from_exr, tmp_path / "junk.exr", match="not an OpenEXR")
    good = tmp_path / "good.exr"
    _write_exr(good, {"RGB": _rand_map(8, 0)})
    (tmp_path / "trunc.exr").write_bytes(good.read_bytes()[:60])
    one_line_error(EnvironmentMap.from_exr, tmp_path / "trunc.exr", match="cannot read")
    u = np.ones((8, 16), np.uint32)
    _write_exr(tmp_path / "int.exr", {"R": u, "G": u, "B": u})
    one_line_error(EnvironmentMap.from_exr, tmp_path / "int.exr", match="not HDR")
    _write_exr(tmp_path / "wide.exr", {"RGB": np.ones((8, 24, 3), np.float32)})
    one_line_error(EnvironmentMap.from_exr, tmp_path / "wide.exr", match="2:1")
    nan = _rand_map(8, 0)
    nan[3, 4, 1] = np.nan
    _write_exr(tmp_path / "nan.exr", {"RGB": nan})
    one_line_error(EnvironmentMap.from_exr, tmp_path / "nan.exr", match="non-finite")
    _write_exr(tmp_path / "alpha.exr", {"A": np.ones((8, 16), np.float32)})
    one_line_error(EnvironmentMap.from_exr, tmp_path / "alpha.exr", match="no R, G, B")
    one_line_error(EnvironmentMap.from_exr, good, rotate_deg=np.inf, match="rotate_deg")


@pytest.mark.parametrize(
    "arr, kw, match",
    [
        (np.ones((8, 24, 3)), {}, "2:1"),
        (np.ones((8, 16)), {}, "shape"),
        (np.ones((8, 16, 4)), {}, "shape"),
        (np.full((8, 16, 3), np.nan), {}, "non-finite"),
        (-np.ones((8, 16, 3)), {}, "non-negative"),
        (np.ones((8, 16, 3)), {"scale": -1.0}, "scale"),
        (np.ones((8, 16, 3)), {"scale": 1e39}, "overflow"),
        ([["a"]], {}, "numeric"),
    ],
)
def test_from_array_rejects_bad_maps(arr, kw, match):
    one_line_error(EnvironmentMap.from_array, arr, match=match, **kw)


def test_bad_arguments_of_the_environment_paths():
    env = EnvironmentMap.from_array(np.ones((8, 16, 3)))
    one_line_error(env.to_directional, 0, match="m must be")
    one_line_error(env.to_directional, 2.5, match="m must be")
    one_line_error(env.to_directional, 8, seed="x", match="seed")
    one_line_error(env.project_onto, np.zeros((3, 3)), match="nonzero")
    one_line_error(env.project_onto, np.ones((3, 2)), match="shape")
    one_line_error(env.project_onto, AXES, soft="gauss", match="soft")
    one_line_error(env.lookup, np.ones((2, 4)), match="shape")
    one_line_error(EnvironmentMap.builtin, "forest", match="unknown environment map")



def test_posed_maps_share_their_sampled_lights():
    """A map turned and scaled by posed() samples the same lights as one built turned and scaled
    (the lattice turns with the map, the intensities scale with it), and its frames reuse the
    first sampling instead of integrating the map again."""
    base = EnvironmentMap.from_array(_rand_map(16, 4, hot=80.0))
    d0, c0 = base.to_directional(48, seed=3)
    posed = base.posed(35.0, 0.5)
    built = EnvironmentMap.from_array(_rand_map(16, 4, hot=80.0), rotate_deg=35.0, scale=0.5)
    d1, c1 = posed.to_directional(48, seed=3)
    d2, c2 = built.to_directional(48, seed=3)
    np.testing.assert_allclose(d1, d2, atol=1e-12)
    np.testing.assert_allclose(c1, c2, rtol=1e-6)
    np.testing.assert_allclose(c1, 0.5 * c0, rtol=1e-12)
    t = math.radians(35.0)  # +35 degrees about +Z
    np.testing.assert_allclose(d1[:, 0], math.cos(t) * d0[:, 0] - math.sin(t) * d0[:, 1], atol=1e-12)
    np.testing.assert_allclose(c1.sum(0), posed.integral(), rtol=1e-5)
    assert posed._lights is base._lights and (48, 3) in base._lights
    assert np.array_equal(posed.data, built.data)


# --------------------------------------------------------------------------------------------
# a deformed object's environment: weights per cluster of direction maps
# --------------------------------------------------------------------------------------------


def test_map_clusters_group_equal_maps_up_to_scale():
    from srf.errors import InputError
    from srf.render.ulr import map_clusters

    rng = np.random.default_rng(3)
    R = np.linalg.qr(rng.normal(size=(5, 3, 3)))[0]  # 5 distinct rotations
    pick = rng.integers(0, 5, 400)
    scale = rng.uniform(0.5, 3.0, 400)[:, None, None]
    L = R[pick] * scale  # a map acts on directions up to scale
    rep, inv = map_clusters(L, 32)
    assert len(rep) == 5
    np.testing.assert_array_equal(pick[rep][inv], pick)  # each surfel with its own rotation's cluster
    # maps apart by more than a step of the largest entry are apart; nearer ones may share
    M = np.repeat(np.eye(3)[None], 2, 0)
    M[1, 0, 1] = 1.5 / 32
    assert len(map_clusters(M, 32)[0]) == 2
    M[1, 0, 1] = 0.2 / 32
    assert len(map_clusters(M, 32)[0]) == 1
    with pytest.raises(InputError, match="levels"):
        map_clusters(L, 64)


def test_clustered_environment_weights_render_as_the_exact_ones(tiny_store, monkeypatch):
    """The deformed doll under the sunset map: weights per cluster of direction maps render what
    weights per surfel render, to well below the sampling's own error, with far fewer
    selections."""
    from srf import warps
    from srf.render import Renderer, RenderOptions
    from srf.render import renderer as rmod
    from srf.rig import Camera
    from srf.store import SrfStore

    store = SrfStore.open(tiny_store)
    env = EnvironmentMap.builtin("sunset")
    cam = Camera.orbit(40.0, 20.0, 3.6, 32.0, 96, 96)
    frames = {}
    for levels in (0, 32):
        monkeypatch.setattr(rmod, "ENV_MAP_LEVELS", levels)
        r = Renderer(store, RenderOptions())
        d = r.deform(warps.parse_warp("sinusoid:speed=0.5"), 0.5)
        frames[levels] = r.render(cam, env=env, deformed=d)
    exact, clus = frames[0].rgb, frames[32].rgb
    m = frames[0].alpha > 0.5
    peak = np.percentile(exact[m], 99.5)
    psnr = 10 * math.log10(peak**2 / np.mean((clus[m] - exact[m]) ** 2))
    assert psnr > 45.0, psnr
    assert 0 < frames[32].stats["env_map_clusters"] < frames[32].stats["surfels_shown"]
    assert "env_map_clusters" not in frames[0].stats
